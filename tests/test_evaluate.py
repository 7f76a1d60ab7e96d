import numpy as np
import pytest

from fruitsplat.capture import Truth
from fruitsplat.evaluate import evaluate, match_greedy, match_hungarian


def test_hand_made_tp_fp_fn():
    truth = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    pred = np.array([[0.01, 0, 0], [1.02, 0, 0], [2.5, 0, 0], [9, 9, 9], [3, 0.05, 0]])
    m = match_hungarian(pred, truth, gate=0.1)
    assert (m.tp, m.fp, m.fn) == (3, 2, 1)
    assert m.precision == pytest.approx(3 / 5) and m.recall == pytest.approx(3 / 4)
    assert m.f1 == pytest.approx(2 * 0.6 * 0.75 / 1.35)
    assert m.count_error == 1 and m.detection_rate == pytest.approx(5 / 4)


def test_hungarian_beats_greedy_on_a_crossing_case():
    # greedy lets the first prediction take the truth the second one needs
    truth = np.array([[0.0, 0, 0], [0.12, 0, 0]])
    pred = np.array([[0.03, 0, 0], [-0.06, 0, 0]])
    assert match_hungarian(pred, truth, gate=0.1).tp == 2
    assert match_greedy(pred, truth, gate=0.1).tp == 1


@pytest.mark.parametrize("n_pred,n_truth", [(0, 0), (0, 3), (3, 0)])
def test_degenerate_cases_are_defined(n_pred, n_truth):
    m = match_hungarian(np.zeros((n_pred, 3)) + np.arange(n_pred)[:, None], np.zeros((n_truth, 3)) + np.arange(n_truth)[:, None], 0.1)
    values = [m.precision, m.recall, m.f1]
    assert all(np.isfinite(values))
    assert m.f1 == (1.0 if n_pred == n_truth == 0 else 0.0)
    assert m.detection_rate is None if n_truth == 0 else m.detection_rate == 0.0


def test_only_on_tree_in_roi_fruit_is_truth():
    truth = Truth(ids=np.arange(4), centres=np.array([[0, 0, 1], [1, 0, 1], [0, 0, 0.04], [9, 0, 1]], float),
                  radii=np.full((4, 3), 0.04), on_tree=np.array([True, True, False, True]),
                  in_roi=np.array([True, True, False, False]), n_views=np.array([5, 1, 4, 9]))
    pred = np.array([[0, 0, 1.01], [1, 0, 1], [0, 0, 0.04]])
    res = evaluate(pred, truth, fruit_radius=0.04)
    assert res["hungarian"]["truth"] == 2 and res["hungarian"]["tp"] == 2 and res["hungarian"]["fp"] == 1
    assert res["hungarian_visible"]["truth"] == 1  # only fruit seen in >= 3 views
    assert res["greedy_paper"]["matching"] == "greedy"


def test_every_miss_and_false_positive_gets_its_cause():
    from fruitsplat.evaluate import explain

    x = [0, 1, 2, 3, 4, 5, 5.15, 7, 8, 9]
    truth = Truth(ids=np.arange(10) + 100, centres=np.array([[v, 0, 0] for v in x], float), radii=np.full((10, 3), 0.1),
                  on_tree=np.arange(10) != 9, in_roi=np.ones(10, bool), n_views=np.array([9, 9, 1, 9, 9, 9, 9, 9, 9, 9]))
    ring = np.array([[0, 0.05, 0], [0, -0.05, 0], [0, 0, 0.05]])
    points = np.concatenate([ring + [c, 0, 0] for c in (0, 3, 4, 5, 5.15, 8)])
    point_cluster = np.repeat([0, 1, -1, 2, 2, 3], 3)
    cluster_k = [1, 0, 1, 1, 2, 1]  # cluster 1 pruned; cluster 4 holds two predictions
    pred = np.array([[0.01, 0, 0], [5.02, 0, 0], [8.3, 0, 0], [0.1, 0, 0], [20, 0, 0], [9.05, 0, 0]])
    found = explain(pred, truth, 0.2, points, point_cluster, cluster_k, inside_roi=lambda p: np.abs(p[:, 0] - 7) > 0.5)
    causes = {m["id"] - 100: m["cause"] for m in found.missed}
    assert causes == {1: "no_point", 2: "not_seen", 3: "pruned", 4: "outlier", 6: "merged", 7: "outside_roi",
                      8: "offset"}
    assert {f["index"]: f["cause"] for f in found.false} == {2: "fragment", 3: "duplicate", 4: "spurious",
                                                             5: "distractor"}
    counts = found.counts()
    assert counts["missed"]["merged"] == 1 and sum(counts["missed"].values()) == 7
    assert sum(counts["false"].values()) == 4
