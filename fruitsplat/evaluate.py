"""Predicted fruit centres + ground truth -> TP/FP/FN, precision, recall, F1, count error and detection rate.

Our matching is one-to-one and optimal (Hungarian, scipy's linear_sum_assignment) with a distance
gate, one fruit diameter by default. The FruitNeRF code matched greedily to the nearest free truth
within a 0.15 gate; `match_greedy` reproduces that so numbers can be put side by side.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from fruitsplat.capture import Truth

PAPER_GATE = 0.15  # the FruitNeRF code's greedy gate, in the dataset's own (input-frame) units


@dataclass
class Metrics:
    count: int
    truth: int
    tp: int
    fp: int
    fn: int
    precision: float  # 1.0 when nothing was predicted (no false claims)
    recall: float  # 1.0 when there is no truth
    f1: float
    count_error: int  # count - truth
    detection_rate: float | None  # count / truth; None without truth
    gate: float
    matching: str
    mean_match_distance: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def _metrics(count: int, truth: int, pairs: list[tuple[int, int]], dists: np.ndarray, gate: float, how: str) -> Metrics:
    tp = len(pairs)
    fp, fn = count - tp, truth - tp
    precision = tp / count if count else 1.0
    recall = tp / truth if truth else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    if count == 0 and truth > 0:
        f1 = 0.0
    mean = float(np.mean([dists[i, j] for i, j in pairs])) if pairs else None
    return Metrics(count, truth, tp, fp, fn, precision, recall, f1, count - truth,
                   count / truth if truth else None, gate, how, mean)


def match_hungarian(pred: np.ndarray, truth: np.ndarray, gate: float) -> Metrics:
    """One-to-one matching minimising total distance; pairs farther apart than `gate` do not count."""
    pred, truth = np.asarray(pred).reshape(-1, 3), np.asarray(truth).reshape(-1, 3)
    if len(pred) == 0 or len(truth) == 0:
        return _metrics(len(pred), len(truth), [], np.empty((len(pred), len(truth))), gate, "hungarian")
    d = cdist(pred, truth)
    # gated pairs cost more than any real pair, so they are only used where nothing else is left
    cost = np.where(d <= gate, d, gate * 1e3 + d)
    rows, cols = linear_sum_assignment(cost)
    pairs = [(i, j) for i, j in zip(rows, cols) if d[i, j] <= gate]
    return _metrics(len(pred), len(truth), pairs, d, gate, "hungarian")


def match_greedy(pred: np.ndarray, truth: np.ndarray, gate: float = PAPER_GATE) -> Metrics:
    """The paper's matching: each prediction in turn takes its nearest unmatched truth within `gate`."""
    pred, truth = np.asarray(pred).reshape(-1, 3), np.asarray(truth).reshape(-1, 3)
    d = cdist(pred, truth) if len(pred) and len(truth) else np.empty((len(pred), len(truth)))
    free = np.ones(len(truth), bool)
    pairs = []
    for i in range(len(pred)):
        if not free.any():
            break
        cand = np.where(free, d[i], np.inf)
        j = int(np.argmin(cand))
        if cand[j] <= gate:
            pairs.append((i, j))
            free[j] = False
    return _metrics(len(pred), len(truth), pairs, d, gate, "greedy")


def truth_centres(truth: Truth, min_views: int = 0) -> np.ndarray:
    """Centres that count as truth: on the tree, inside the ROI, and seen in at least `min_views` views."""
    keep = truth.on_tree & truth.in_roi & (truth.n_views >= min_views)
    return truth.centres[keep]


def truth_radius(truth: Truth, nominal: float | None = None) -> float:
    """The fruit radius that sets the match gate: the scene's nominal one when known, else the median long
    semi-axis of the truth fruit (never the run's own estimate, which would move the gate with the error)."""
    return float(nominal) if nominal else float(np.median(truth.radii.max(1)))


def evaluate(pred: np.ndarray, truth: Truth, fruit_radius: float, gate_diameters: float = 1.0,
             visible_min_views: int = 3, paper_gate: float = PAPER_GATE) -> dict[str, dict]:
    """All metrics of a run: Hungarian vs all truth and vs visible truth, and the paper's greedy matching."""
    gate = gate_diameters * 2 * fruit_radius
    all_truth = truth_centres(truth)
    return {
        "hungarian": match_hungarian(pred, all_truth, gate).as_dict(),
        "hungarian_visible": match_hungarian(pred, truth_centres(truth, visible_min_views), gate).as_dict(),
        "greedy_paper": match_greedy(pred, all_truth, paper_gate).as_dict(),
    }


def match_map(pred: np.ndarray, truth, gate: float) -> dict[int, int]:
    """prediction index -> truth id of its Hungarian match (the same matching as the metrics)."""
    centres = truth_centres(truth)
    pred = np.asarray(pred).reshape(-1, 3)
    if not len(pred) or not len(centres):
        return {}
    ids = np.asarray(truth.ids)[truth.on_tree & truth.in_roi]  # the rows truth_centres keeps
    d = cdist(pred, centres)
    rows, cols = linear_sum_assignment(np.where(d <= gate, d, gate * 1e3 + d))
    return {int(i): int(ids[j]) for i, j in zip(rows, cols) if d[i, j] <= gate}
