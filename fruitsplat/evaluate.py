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
VISIBLE_MIN_VIEWS = 3  # a fruit seen in fewer views cannot be placed in 3D by any method: "not seen"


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
             visible_min_views: int = VISIBLE_MIN_VIEWS, paper_gate: float = PAPER_GATE) -> dict[str, dict]:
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


# --- why a fruit was missed, why a prediction is false -----------------------------------------------
MISS_CAUSES = ("not_seen", "outside_roi", "no_point", "outlier", "pruned", "merged", "offset")
FALSE_CAUSES = ("duplicate", "distractor", "fragment", "spurious")
NEAR_RADII = 1.2  # exported points this many of a fruit's radii from its centre belong to it: its surface,
# with room for the cloud's blur
FRAGMENT_GATES = 2.0  # a false prediction this many match gates from a truth fruit is a piece of it


@dataclass
class Explained:
    """A cause for every missed truth fruit and every false prediction."""

    missed: list[dict]  # {"id", "cause", "views", "near_points"}, one per missed truth fruit
    false: list[dict]  # {"index", "cause", "distance"}: prediction index, its cause, distance to the nearest fruit

    def counts(self) -> dict[str, dict[str, int]]:
        return {"missed": {c: sum(m["cause"] == c for m in self.missed) for c in MISS_CAUSES},
                "false": {c: sum(f["cause"] == c for f in self.false) for c in FALSE_CAUSES}}


def explain(pred: np.ndarray, truth: Truth, gate: float, points: np.ndarray, point_cluster: np.ndarray,
            cluster_k: list[int], inside_roi, min_views: int = VISIBLE_MIN_VIEWS) -> Explained:
    """Causes of the misses and false positives of the Hungarian matching against all truth.

    pred (P, 3) counted centres, in the order of their clusters; points (M, 3) the exported cloud and
    point_cluster (M,) each point's cluster index (-1: removed as an outlier or DBSCAN noise); cluster_k the
    fruit each cluster counted (0: pruned); inside_roi(points (K, 3)) -> (K,) bool, the run's ROI. A missed fruit
    is, in this order: not_seen (< min_views views), outside_roi (of the run), no_point (no exported point within
    NEAR_RADII radii), outlier (all its points removed), pruned (its points' cluster was dropped as too small),
    merged (they lie in a cluster whose fruit matched another truth) or offset (their cluster counted, but no
    centre within the gate). A false prediction is a duplicate (within the gate of a fruit matched to another
    prediction), distractor (within the gate of a fruit that is not truth: fallen, on the neighbour tree, outside
    the ROI), fragment (within FRAGMENT_GATES gates of a truth fruit) or spurious (nothing near: leaves, wood)."""
    from scipy.spatial import cKDTree

    pred = np.asarray(pred).reshape(-1, 3)
    is_truth = truth.on_tree & truth.in_roi
    rows = np.flatnonzero(is_truth)
    matched = match_map(pred, truth, gate)  # prediction -> truth id
    found = {v: k for k, v in matched.items()}  # truth id -> prediction
    owner = np.repeat(np.arange(len(cluster_k)), cluster_k)  # prediction -> cluster
    cluster_matched = np.zeros(len(cluster_k), bool)
    cluster_matched[owner[list(matched)]] = True
    tree = cKDTree(points) if len(points) else None
    outside = ~np.asarray(inside_roi(truth.centres[rows]), bool) if len(rows) else np.zeros(0, bool)
    missed = []
    for row, out in zip(rows, outside):
        fid = int(truth.ids[row])
        if fid in found:
            continue
        near = (tree.query_ball_point(truth.centres[row], NEAR_RADII * float(truth.radii[row].max()))
                if tree is not None else [])
        labels = point_cluster[near] if len(near) else np.zeros(0, int)
        if truth.n_views[row] < min_views:
            cause = "not_seen"
        elif out:
            cause = "outside_roi"
        elif not len(near):
            cause = "no_point"
        elif (labels < 0).all():
            cause = "outlier"
        else:
            kept = labels[labels >= 0]
            main = int(np.bincount(kept).argmax())
            if cluster_k[main] == 0:
                cause = "pruned"
            elif cluster_matched[main]:
                cause = "merged"
            else:
                cause = "offset"
        missed.append({"id": fid, "cause": cause, "views": int(truth.n_views[row]), "near_points": len(near)})
    false = []
    if len(truth.centres):
        d = cdist(pred, truth.centres) if len(pred) else np.empty((0, len(truth.centres)))
        for i in range(len(pred)):
            if i in matched:
                continue
            j = int(np.argmin(d[i]))
            in_truth = d[i] <= gate
            if (in_truth & is_truth).any():
                cause = "duplicate"  # a truth fruit this close is matched: else the matching would have paired them
            elif in_truth.any():
                cause = "distractor"
            elif (d[i, is_truth] <= FRAGMENT_GATES * gate).any():
                cause = "fragment"
            else:
                cause = "spurious"
            false.append({"index": i, "cause": cause, "distance": float(d[i, j])})
    else:
        false = [{"index": i, "cause": "spurious", "distance": None} for i in range(len(pred))]
    return Explained(missed, false)


def causes_line(counts: dict[str, int], no_point: dict[str, int] | None = None) -> str:
    """{"merged": 3, "no_point": 2, ...} -> "no_point 2 (empty 1, not_learned 1), merged 3" (zeros left out)."""
    parts = []
    for cause, n in counts.items():
        if not n:
            continue
        detail = ", ".join(f"{k} {v}" for k, v in (no_point or {}).items() if v) if cause == "no_point" else ""
        parts.append(f"{cause} {n}" + (f" ({detail})" if detail else ""))
    return ", ".join(parts) or "none"
