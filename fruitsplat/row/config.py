"""Typed `row` config (the root config's `row:`): hints about a row's layout and which tree a job fits."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class RowConfig:
    trees: Optional[int] = None  # how many trees the row has, when known (else found from the trunks)
    spacing_m: Optional[float] = None  # distance between trunks in the input frame's units, when known
    layout: Optional[str] = None  # a row.json to use (e.g. one edited by hand) instead of finding the layout
    tree: Optional[int] = None  # set by fruitsplat-row for each job: fit only this tree of `layout`
    margin: float = 0.25  # a tree's ROI reaches this share of the trunk spacing into its neighbours' cells
    min_view_share: float = 0.5  # a tree at the row's end counts when this share of the median tree's views see it
