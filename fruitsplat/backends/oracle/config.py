"""Typed config of the oracle backend (conf/backend/oracle.yaml)."""

from __future__ import annotations

from dataclasses import dataclass

from fruitsplat.backends.base import FitConfig


@dataclass
class OracleConfig(FitConfig):
    name: str = "oracle"
    steps: int = 0  # nothing to train: the surfaces are read from the dataset's depth and instance maps
    eval_every: int = 0
    checkpoint_every: int = 0
    samples_per_radius: float = 8.0  # surface samples are thinned to this spacing per fruit radius (the export grid's)
    min_views: int = 2  # a surface point counts when this many training views see it (what a fit needs)
    depth_tolerance: float = 0.01  # relative depth agreement that counts as "seen" (as the simulated SfM points)
    margin_radii: float = 2.0  # surfaces are kept this many fruit radii beyond the ROI, so its faces are not cut
