"""The trees' run folders + the row layout -> one count for the row: each fruit once, in the cell holding its centre.

Neighbouring trees' ROIs overlap by `row.margin`, so a fruit near a boundary may be counted by both jobs, and each
job's centre for it differs a little. A fruit found by the job of the cell its centre falls in is primary; one
found only in a neighbour's margin (that job missed it, or put it across the line) is kept only where no other
fruit lies within one diameter; two primaries across a boundary within one diameter are one fruit, kept where its
job saw it deepest inside its own cell.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from fruitsplat.row.layout import RowLayout

TREES = "trees"  # sub-folder of the row's run folder holding one run folder per tree


def tree_folder(row_dir: Path, tree_id: int) -> Path:
    return Path(row_dir) / TREES / f"tree_{tree_id}"


@dataclass
class TreeRun:
    """What one tree's job left: its counted fruit in the row frame, or why there are none."""

    id: int
    status: str  # complete | failed | missing
    centres: np.ndarray  # (M, 3) row frame
    radius: float | None  # the fruit radius the job counted with (row frame units)
    seconds: float | None
    error: str | None = None


def read_tree_run(row_dir: Path, tree_id: int) -> TreeRun:
    folder = tree_folder(row_dir, tree_id)
    failed = folder / "failed.json"
    metrics_path = folder / "metrics.json"
    empty = np.empty((0, 3))
    if failed.is_file():
        return TreeRun(tree_id, "failed", empty, None, None, json.loads(failed.read_text()).get("error"))
    try:
        metrics = json.loads(metrics_path.read_text())
    except (OSError, ValueError):
        return TreeRun(tree_id, "missing", empty, None, None, f"{metrics_path}: not written (the job did not finish)")
    if metrics.get("status") != "complete":
        return TreeRun(tree_id, "missing", empty, None, None, f"{metrics_path}: status {metrics.get('status')!r}")
    with open(folder / "fruits.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    xyz = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(-1, 3)
    # fruits.csv is in the input frame (or metres when fruit.size_m was given): back to the working (row) frame
    to_output = np.asarray(metrics["frame"]["to_output"], float)
    working = (xyz - to_output[:3, 3]) @ np.linalg.inv(to_output[:3, :3]).T
    size = metrics.get("fruit_size") or {}
    return TreeRun(tree_id, "complete", working, size.get("radius"), metrics.get("seconds_total"))


@dataclass
class RowCount:
    centres: np.ndarray  # (K, 3) row frame
    tree: np.ndarray  # (K,) id of the cell holding each centre
    found_by: np.ndarray  # (K,) id of the tree whose job counted it
    radius: float  # the fruit radius the merge matched with (row frame)
    removed_twice: int  # fruit dropped because a neighbouring job had counted them already


def merge_trees(layout: RowLayout, runs: list[TreeRun]) -> RowCount:
    done = [r for r in runs if r.status == "complete"]
    radii = [r.radius for r in done if r.radius]
    radius = float(np.median(radii)) if radii else 0.0
    gate = 2 * radius
    centres = np.concatenate([r.centres for r in done]) if done else np.empty((0, 3))
    found_by = np.concatenate([np.full(len(r.centres), r.id) for r in done]) if done else np.empty(0, int)
    cell = layout.cell_of(centres[:, 0]) if len(centres) else np.empty(0, int)
    primary = cell == found_by
    keep = primary.copy()
    x = centres[:, 0]
    # primaries across a boundary closer than a diameter: one fruit, kept where it lies deepest in its own cell
    depth = np.array([_depth_in_cell(layout, c, xi) for c, xi in zip(cell, x)]) if len(x) else np.empty(0)
    if gate > 0 and keep.any():
        idx = np.flatnonzero(keep)
        for i, j in sorted(cKDTree(centres[idx]).query_pairs(gate)):
            a, b = idx[i], idx[j]
            if cell[a] != cell[b] and keep[a] and keep[b]:
                keep[b if depth[a] >= depth[b] else a] = False
    # a fruit only a neighbour's margin holds: kept where nothing kept lies within a diameter
    for s in np.flatnonzero(~primary):
        kept = np.flatnonzero(keep)
        if gate <= 0 or not len(kept) or np.min(np.linalg.norm(centres[kept] - centres[s], axis=1)) > gate:
            keep[s] = True
    return RowCount(centres[keep], cell[keep], found_by[keep], radius, int((~keep).sum()))


def _depth_in_cell(layout: RowLayout, tree_id: int, x: float) -> float:
    lo, hi = layout.tree(int(tree_id)).cell
    return float(min(x - lo, hi - x))
