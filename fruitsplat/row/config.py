"""Typed `row` config (the root config's `row:`): hints about a row's layout and which tree a job fits."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from fruitsplat.domains import at_least, fraction, knob, positive


@dataclass
class RowConfig:
    # how many trees the row has, when known (else found from the trunks)
    trees: Optional[int] = knob(None, at_least(1)("an integer >= 1, or null (find the trees)"))
    # distance between trunks in the input frame's units, when known
    spacing_m: Optional[float] = knob(None, positive("a length > 0, or null"))
    layout: Optional[str] = None  # a row.json to use (e.g. one edited by hand) instead of finding the layout
    # set by fruitsplat-row for each job: fit only this tree of `layout`
    tree: Optional[int] = knob(None, at_least(0)("a tree id >= 0 of row.layout, or null"))
    # a tree's ROI reaches this share of the trunk spacing into its neighbours' cells
    margin: float = knob(0.25, fraction("a share of the trunk spacing in [0, 1]"))
    # a tree at the row's end counts when this share of the median tree's views see it
    min_view_share: float = knob(0.5, fraction)
