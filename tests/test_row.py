"""Orchard rows: the synthetic hedgerow and its truth, the layout found from the data, the merge, and a small row
counted end to end per tree, one job per tree through Hydra's submitit launcher."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fruitsplat.config import compose
from fruitsplat.frames import Similarity
from fruitsplat.row.config import RowConfig
from fruitsplat.row.evaluate import duplicates_across_cells
from fruitsplat.row.layout import RowLayout, TreeCell, find_layout
from fruitsplat.row.merge import TreeRun, merge_trees
from fruitsplat.synth.dataset import generate

# a small hedgerow: three trees, few leaves and fruit, a short walk at a small size
SMALL_ROW = ["scene=row_apple", "scene.row.trees=3", "scene.fruit.count=40", "scene.leaves.count=2500",
             "cameras=row_walk", "cameras.stride=0.6", "cameras.resolution=192", "render.supersample=1"]


@pytest.fixture(scope="module")
def small_row(tmp_path_factory):
    conf = compose("synth", [*SMALL_ROW, "out=unused"])
    out = tmp_path_factory.mktemp("row") / "ds"
    generate(conf.scene, conf.cameras, conf.render, out, progress=False)
    return out, conf


def _layout_of(folder):
    from fruitsplat.row.app import layout_capture

    conf = compose("config", ["data=folder", f"data.path={folder}"])
    capture = layout_capture(conf)
    return capture, find_layout(capture.cameras, capture.points, capture.names, RowConfig())


def test_a_synthetic_row_holds_every_fruit_with_its_tree_and_the_true_trunks(small_row):
    folder, conf = small_row
    fruits = json.loads((folder / "fruits.json").read_text())["fruits"]
    row = json.loads((folder / "row_true.json").read_text())
    trunks, cells = np.array(row["trunks"]), np.array(row["cells"])
    assert len(trunks) == 3 and np.all(np.diff(trunks[:, 0]) > 0)
    assert np.allclose(cells[1:, 0], cells[:-1, 1]) and np.allclose(cells[1:, 0], (trunks[1:, 0] + trunks[:-1, 0]) / 2)
    on_row = [f for f in fruits if f["on_tree"] and isinstance(f["tree"], int)]
    assert {f["tree"] for f in on_row} == {0, 1, 2}
    assert any(f["tree"] == "neighbour" for f in fruits)  # the neighbouring rows' fruit are distractors
    x = np.array([f["centre"][0] for f in on_row])
    assert np.all((x >= cells[0, 0]) & (x < cells[-1, 1]))  # every tree's fruit lies in some true cell
    # the crowns touch: a tree's fruit reach into its neighbours' cells
    tree = np.array([f["tree"] for f in on_row])
    cell = np.searchsorted(cells[:, 0], x, side="right") - 1
    assert (cell != tree).sum() > 0
    assert conf.scene.row.spacing < 2 * conf.scene.tree.crown_radii[0]
    assert "roi" not in json.loads((folder / "scene.json").read_text())  # the layout is for the pipeline to find


def test_the_layout_finds_each_tree_at_its_trunk_and_the_views_that_see_it(small_row):
    folder, conf = small_row
    capture, layout = _layout_of(folder)
    true = np.array(json.loads((folder / "row_true.json").read_text())["trunks"])
    found = layout.to_row.inverse().apply_points(np.array([t.trunk for t in layout.trees]))
    assert layout.found_from == "trunks" and len(layout.trees) == 3  # the end posts carry no crown: not trees
    assert np.abs(found[:, :2] - true[:, :2]).max() < 0.15 * conf.scene.row.spacing
    for t in layout.trees:
        assert 2 <= len(t.views) < len(capture)  # each tree's job reads the views that see it, not the whole walk
        assert t.roi[0] < t.cell[0] and t.roi[3] > t.cell[1]  # its ROI reaches past the cell into the neighbours'
    assert layout.tree(1).cell[0] == layout.tree(0).cell[1]
    # row.trees as the only hint finds the same trees
    hinted = find_layout(capture.cameras, capture.points, capture.names, RowConfig(trees=3))
    assert [t.trunk for t in hinted.trees] == [t.trunk for t in layout.trees]
    # with the trunks hidden (no points between the ground and the crowns) the hint still gives three cells
    pts = layout.to_row.apply_points(capture.points)
    crowns = capture.points[(pts[:, 2] < 0.05) | (pts[:, 2] > 0.8)]
    equal = find_layout(capture.cameras, crowns, capture.names, RowConfig(trees=3))
    assert equal.found_from == "row.trees" and len(equal.trees) == 3


def test_a_layout_round_trips_through_row_json_and_a_bad_one_is_one_line(tmp_path):
    from fruitsplat.errors import DatasetError
    from fruitsplat.row.layout import read_layout, write_layout

    layout = RowLayout(Similarity(), [TreeCell(0, [0, 0, 0], [-1, 1], [-1.5, -1, 0, 1.5, 1, 3], ["a.png"]),
                                      TreeCell(1, [2, 0, 0], [1, 3], [0.5, -1, 0, 3.5, 1, 3], ["b.png"])], "trunks", 3.0)
    write_layout(layout, tmp_path / "row.json")
    again = read_layout(tmp_path / "row.json")
    assert again.to_json() == layout.to_json()
    record = layout.to_json()
    record["trees"][1]["cell"] = [0.5, 3]  # overlaps tree 0's cell
    (tmp_path / "bad.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError, match="must not overlap"):
        read_layout(tmp_path / "bad.json")


def _two_cells() -> RowLayout:
    return RowLayout(Similarity(), [TreeCell(0, [-1, 0, 0], [-2, 0], [-2.5, -1, 0, 0.5, 1, 3], []),
                                    TreeCell(1, [1, 0, 0], [0, 2], [-0.5, -1, 0, 2.5, 1, 3], [])], "trunks", 3.0)


def test_a_fruit_two_neighbouring_jobs_count_is_counted_once_in_the_cell_holding_it():
    layout = _two_cells()
    r = 0.04
    both = [-0.01, 0, 1.5]  # on the boundary: both jobs count it, a little apart
    only_in_margin = [0.3, 0.5, 1.5]  # in tree 1's cell; tree 1's job missed it, tree 0's margin holds it
    runs = [TreeRun(0, "complete", np.array([[-1, 0, 1.5], both, only_in_margin]), r, 1.0),
            TreeRun(1, "complete", np.array([[1, 0, 1.5], [0.02, 0.01, 1.5]]), r, 1.0)]
    merged = merge_trees(layout, runs)
    assert len(merged.centres) == 4  # the two trees' own fruit, the boundary fruit once, the margin fruit
    assert merged.removed_twice == 1
    boundary = np.flatnonzero(np.abs(merged.centres[:, 0]) < 0.05)
    assert len(boundary) == 1 and merged.centres[boundary[0], 0] == 0.02  # kept where it lies deeper in its cell
    assert sorted(merged.tree.tolist()) == [0, 1, 1, 1]
    margin = np.flatnonzero(np.isclose(merged.centres[:, 0], 0.3))
    assert len(margin) == 1 and merged.tree[margin[0]] == 1  # it belongs to the cell holding its centre
    # a failed tree loses its own fruit only
    runs[1] = TreeRun(1, "failed", np.empty((0, 3)), None, None, "boom")
    assert len(merge_trees(layout, runs).centres) == 3


def test_duplicates_across_cells_count_a_true_fruit_counted_by_two_trees():
    truth = np.array([[0.0, 0, 1], [1.0, 0, 1]])
    pred = np.array([[0.01, 0, 1], [-0.01, 0, 1], [1.0, 0, 1]])
    assert duplicates_across_cells(pred, np.array([0, 1, 1]), truth, 0.08) == 1
    assert duplicates_across_cells(pred, np.array([0, 0, 1]), truth, 0.08) == 0  # two in one cell: not across cells


def _run_row(args, cwd, env):
    return subprocess.run([sys.executable, "-c", "from fruitsplat.row.app import main; main()", *args],
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


def test_a_small_row_is_counted_per_tree_with_no_fruit_counted_twice(small_row, tmp_path):
    """Three trees, the oracle backend, one job per tree through submitit's local executor: every tree's count close to
    its true count, the row's F1 high, no true fruit counted in two cells; a rerun redoes nothing, and a tree whose job
    fails is reported while the others keep their counts."""
    folder, _ = small_row
    env = {**os.environ, "FRUITSPLAT_CACHE": str(tmp_path / "cache")}
    run_dir = tmp_path / "run"
    args = ["data=folder", f"data.path={folder}", "backend=oracle", f"hydra.run.dir={run_dir}"]
    out = _run_row([*args, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"], tmp_path, env)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    e = metrics["evaluation"]
    assert metrics["status"] == "complete" and metrics["trees"] == 3
    assert e["f1"] >= 0.9, e
    assert e["duplicates_across_cells"] == 0
    for t in e["trees"]:
        assert abs(t["count"] - t["truth"]) <= max(2, 0.1 * t["truth"]), t
    with open(run_dir / "trees.csv", newline="") as f:
        trees = list(csv.DictReader(f))
    assert [int(t["tree"]) for t in trees] == [0, 1, 2] and {"count", "truth", "f1"} <= set(trees[0])
    with open(run_dir / "fruits.csv", newline="") as f:
        fruits = list(csv.DictReader(f))
    assert len(fruits) == metrics["count"] == sum(int(t["count"]) for t in trees)
    assert (run_dir / "counts.png").is_file() and (run_dir / "row.json").is_file()

    evaluated = subprocess.run([sys.executable, "-m", "fruitsplat.align", str(run_dir), str(folder)],
                               capture_output=True, text=True, env=env, timeout=120)
    assert evaluated.returncode == 0, evaluated.stderr
    assert "row " in evaluated.stdout and evaluated.stdout.count("\n") >= 5  # a line per tree and the row's
    assert json.loads((run_dir / "evaluation.json").read_text())["evaluation"]["trees"] == e["trees"]

    stamp = (run_dir / "trees" / "tree_1" / "metrics.json").stat().st_mtime_ns
    again = _run_row(args, tmp_path, env)
    assert again.returncode == 0 and "running" not in again.stdout  # every tree is finished: none is run again
    assert (run_dir / "trees" / "tree_1" / "metrics.json").stat().st_mtime_ns == stamp
    from fruitsplat.record import entity_paths

    entities = set(entity_paths(run_dir / "run.rrd"))  # the row in 3D: cameras, and each tree's cell and fruit
    assert "/world/cameras" in entities
    assert all(f"/world/trees/{t}/{part}" in entities for t in range(3) for part in ("cell", "fruit_cloud", "fruit"))

    layout = json.loads((run_dir / "row.json").read_text())
    layout["trees"][1]["views"] = ["no_such_view.png"]  # tree 1's job cannot load its views
    (tmp_path / "edited.json").write_text(json.dumps(layout))
    broken = _run_row([*args, f"row.layout={tmp_path / 'edited.json'}"], tmp_path, env)
    assert broken.returncode == 3, broken.stderr[-2000:]
    assert "failed       tree 1:" in broken.stdout and "no_such_view.png" in broken.stdout
    partial = json.loads((run_dir / "metrics.json").read_text())
    assert partial["status"] == "partial" and [f["tree"] for f in partial["failed"]] == [1]
    kept = {t["tree"]: t["count"] for t in partial["evaluation"]["trees"]}
    assert kept[0] == e["trees"][0]["count"] and kept[2] == e["trees"][2]["count"]
