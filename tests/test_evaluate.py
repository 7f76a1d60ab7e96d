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
