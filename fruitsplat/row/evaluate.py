"""A row's counted fruit (truth frame) and their trees + the truth folder (fruits.json, row_true.json) -> scores per
tree and for the row.

The row: Hungarian matching of every counted fruit to the fruit on the row's trees, gated at one diameter. A tree:
the fruit counted in its cell against the true fruit whose centre lies in its true cell (halfway between true
trunks), our trees paired with the true ones by trunk position. A fruit counted in two cells is one true fruit
with counted fruit of two trees within its gate: those are counted apart, as `duplicates_across_cells`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from fruitsplat.errors import DatasetError
from fruitsplat.evaluate import match_hungarian
from fruitsplat.io.nerfstudio import load_json

TRUE_ROW = "row_true.json"


def read_row_truth(truth_dir: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(centres (K, 3), true cell index (K,)) of the fruit on the row's trees, and row_true.json's content."""
    truth_dir = Path(truth_dir)
    path = truth_dir / TRUE_ROW
    if not path.is_file():
        raise DatasetError(f"{truth_dir}: no {TRUE_ROW}; scoring per tree needs the row's true trunks")
    row = load_json(path)
    fruits = load_json(truth_dir / "fruits.json").get("fruits", [])
    on_row = [f for f in fruits if f.get("on_tree") and isinstance(f.get("tree"), int)]
    centres = np.array([f["centre"] for f in on_row], float).reshape(-1, 3)
    axis = np.asarray(row["axis"], float)
    cells = np.asarray(row["cells"], float)
    along = centres @ axis
    cell = np.clip(np.searchsorted(cells[:, 0], along, side="right") - 1, 0, len(cells) - 1)
    return centres, cell, row


def _pair_trees(ours: np.ndarray, true_trunks: np.ndarray, reach: float) -> dict[int, int]:
    """Our tree index -> true tree index, by trunk position (one-to-one, closer than `reach`)."""
    d = np.linalg.norm(ours[:, None, :2] - true_trunks[None, :, :2], axis=-1)
    rows, cols = linear_sum_assignment(d)
    return {int(i): int(j) for i, j in zip(rows, cols) if d[i, j] < reach}


def duplicates_across_cells(pred: np.ndarray, pred_tree: np.ndarray, truth: np.ndarray, gate: float) -> int:
    """Counted fruit beyond the first, per true fruit, that lie within its gate and come from another cell."""
    if not len(pred) or not len(truth):
        return 0
    d = np.linalg.norm(truth[:, None] - pred[None], axis=-1)
    nearest = d.argmin(0)  # each counted fruit belongs to at most one true fruit: its nearest
    close = d[nearest, np.arange(len(pred))] <= gate
    extra = 0
    for j in np.unique(nearest[close]):
        extra += len(np.unique(pred_tree[close & (nearest == j)])) - 1
    return int(extra)


def evaluate_row(pred: np.ndarray, pred_tree: np.ndarray, trunks: np.ndarray, truth_dir: Path, radius: float) -> dict:
    """Scores of a row count: `pred` (K, 3) and `trunks` (T, 3) in the truth's frame, `pred_tree` (K,) indices into
    `trunks`; `radius` the truth's fruit radius (the gate is one diameter)."""
    centres, true_cell, row = read_row_truth(truth_dir)
    true_trunks = np.asarray(row["trunks"], float)
    gate = 2 * radius
    total = match_hungarian(pred, centres, gate).as_dict()
    spacing = float(np.median(np.diff(np.sort(true_trunks @ np.asarray(row["axis"], float))))) if len(
        true_trunks) > 1 else np.inf
    pairs = _pair_trees(trunks, true_trunks, spacing / 2)
    per_tree = []
    for t in range(len(trunks)):
        mine = pred[pred_tree == t]
        j = pairs.get(t)
        theirs = centres[true_cell == j] if j is not None else np.empty((0, 3))
        m = match_hungarian(mine, theirs, gate).as_dict()
        per_tree.append({"tree": t, "true_tree": j, "count": len(mine), "truth": len(theirs),
                         "precision": m["precision"], "recall": m["recall"], "f1": m["f1"],
                         "count_error": (len(mine) - len(theirs)) / len(theirs) if len(theirs) else None})
    dup = duplicates_across_cells(pred, pred_tree, centres, gate)
    unpaired = sorted(set(range(len(true_trunks))) - set(pairs.values()))
    return {"count": len(pred), "truth": len(centres), "precision": total["precision"], "recall": total["recall"],
            "f1": total["f1"], "gate": gate, "duplicates_across_cells": dup,
            "duplicates_share": dup / len(pred) if len(pred) else 0.0, "trees": per_tree,
            "true_trees": len(true_trunks), "true_trees_unpaired": unpaired,
            "max_tree_count_error": max((abs(p["count_error"]) for p in per_tree if p["count_error"] is not None),
                                        default=None)}


def read_row_run(row_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A row's run folder -> counted fruit (K, 3), their tree index into the trunks (K,), and the trunks (T, 3), all in
    its output (input) frame, from fruits.csv and trees.csv."""
    import csv

    def rows(name: str) -> list[dict]:
        path = Path(row_dir) / name
        if not path.is_file():
            raise DatasetError(f"{path}: file not found; expected a finished fruitsplat-row folder")
        with path.open(newline="") as f:
            return list(csv.DictReader(f))

    try:
        trees = rows("trees.csv")
        ids = [int(t["tree"]) for t in trees]
        trunks = np.array([[float(t["x"]), float(t["y"]), float(t["z"])] for t in trees]).reshape(-1, 3)
        fruits = rows("fruits.csv")
        centres = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in fruits]).reshape(-1, 3)
        tree_index = np.array([ids.index(int(r["tree"])) for r in fruits], np.int64)
    except (KeyError, ValueError) as e:
        raise DatasetError(f"{row_dir}: trees.csv / fruits.csv lack a column or a number ({e})") from None
    return centres, tree_index, trunks
