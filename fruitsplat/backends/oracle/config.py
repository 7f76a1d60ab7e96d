"""Typed config of the oracle backend (conf/backend/oracle.yaml)."""

from __future__ import annotations

from dataclasses import dataclass

from fruitsplat.backends.base import FitConfig
from fruitsplat.domains import at_least, knob, non_negative, positive


@dataclass
class OracleConfig(FitConfig):
    name: str = "oracle"
    steps: int = knob(0, at_least(0))  # nothing to train: the surfaces are read from the dataset's depth and instance maps
    eval_every: int = knob(0, at_least(0))
    checkpoint_every: int = knob(0, at_least(0))
    samples_per_radius: float = knob(8.0, positive)  # surface samples are thinned to this spacing per fruit radius (the export grid's)
    min_views: int = knob(2, at_least(1))  # a surface point counts when this many training views see it (what a fit needs)
    depth_tolerance: float = knob(0.01, positive("a relative depth > 0"))  # relative depth agreement that counts as "seen" (as the simulated SfM points)
    margin_radii: float = knob(2.0, non_negative("a number of fruit radii >= 0"))  # surfaces are kept this many fruit radii beyond the ROI, so its faces are not cut
