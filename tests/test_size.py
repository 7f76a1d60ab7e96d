"""The fruit radius read from mask blobs and depth, and fruitsplat-evaluate's alignment of a run to a truth frame."""

import csv
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fruitsplat.align import align_and_evaluate
from fruitsplat.errors import DatasetError
from fruitsplat.frames import Similarity, opencv_to_opengl_c2w
from fruitsplat.size import SizeOptions, blob_semi_axes, radius_from_masks, shape_factor
from scenes import ring_cameras


def test_blob_semi_axes_read_an_ellipse_and_skip_blobs_on_the_border():
    mask = np.zeros((120, 160), np.float32)
    cv2.ellipse(mask, (60, 60), (20, 8), 30, 0, 360, 1.0, -1)
    cv2.circle(mask, (158, 10), 6, 1.0, -1)  # cut by the border: not a whole fruit
    semi, pixels = blob_semi_axes(mask, 6, 100)
    assert len(semi) == 1 and semi[0] == pytest.approx(20, rel=0.05)
    assert len(pixels[0]) == int((mask > 0.5).sum()) - int((mask[:, 140:] > 0.5).sum())


def test_radius_from_masks_of_discs_at_known_depth():
    rng = np.random.default_rng(0)
    f, r, n = 300.0, 0.04, 4
    masks = np.zeros((n, 200, 200), np.float32)
    depths = np.zeros_like(masks)
    for i in range(n):
        for _ in range(12):
            z = rng.uniform(2.0, 4.0)
            c = rng.integers(20, 180, 2)
            disc = np.zeros((200, 200), np.float32)
            cv2.circle(disc, (int(c[0]), int(c[1])), int(round(r * f / z)), 1.0, -1)
            if (masks[i] * disc).any():
                continue  # keep the test's fruit apart
            masks[i] += disc
            depths[i][disc > 0] = z
    radius, blobs, _ = radius_from_masks(masks, depths, np.full(n, f))
    assert blobs >= 20 and radius == pytest.approx(r, rel=0.1)
    with pytest.raises(ValueError, match="too few"):
        radius_from_masks(masks[:, :30, :30] * 0, depths[:, :30, :30], np.full(n, f), opts=SizeOptions())


def test_shape_factor_is_one_for_a_sphere_and_below_one_for_elongated_fruit():
    assert shape_factor([1, 1, 1]) == pytest.approx(1.0)
    assert 0.75 < shape_factor([0.75, 0.75, 1.0]) < 1.0


def write_run(run_dir, centres, cams, names, clusters=None):
    run_dir.mkdir(parents=True)
    with (run_dir / "fruits.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["id", "x", "y", "z", "kind"] + (["cluster"] if clusters is not None else []))
        for i, c in enumerate(centres):
            w.writerow([i, *c, "single"] + ([clusters[i]] if clusters is not None else []))
    frames = [{"name": n, "transform_matrix": opencv_to_opengl_c2w(m).tolist()} for n, m in zip(names, cams.c2w)]
    (run_dir / "cameras.json").write_text(json.dumps({"frames": frames}))


def write_truth(truth_dir, centres, cams, names, radius):
    truth_dir.mkdir(parents=True)
    fruits = [{"id": i, "centre": c.tolist(), "radii": [radius] * 3, "on_tree": True, "in_roi": True, "n_views": 9}
              for i, c in enumerate(centres)]
    (truth_dir / "fruits.json").write_text(json.dumps({"fruits": fruits}))
    frames = [{"file_path": f"images/{n}", "transform_matrix": opencv_to_opengl_c2w(m).tolist()}
              for n, m in zip(names, cams.c2w)]
    (truth_dir / "transforms.json").write_text(json.dumps({"frames": frames}))


def test_evaluate_aligns_a_run_in_another_frame_to_the_truth(tmp_path):
    rng = np.random.default_rng(5)
    cams = ring_cameras(10, 3.5, 1.8, (0, 0, 1), 64, 48)
    names = [f"view_{i:03d}.png" for i in range(10)]
    truth = rng.uniform(-0.5, 0.5, (30, 3)) + [0, 0, 1]
    write_truth(tmp_path / "truth", truth, cams, names, 0.04)
    sim = Similarity(0.37, Rotation.random(random_state=5).as_matrix(), np.array([3.0, -2.0, 7.0]))
    found = truth[:25] + rng.normal(0, 0.005, (25, 3))  # 25 found, 5 missed
    spurious = np.array([[2.0, 2.0, 2.0]])  # one false positive far from every fruit
    # the SfM images are JPEGs: names match by stem
    write_run(tmp_path / "run", sim.apply_points(np.concatenate([found, spurious])), cams.transformed(sim),
              [n.replace(".png", ".jpg") for n in names])
    out = align_and_evaluate(tmp_path / "run", tmp_path / "truth")
    assert (out["count"], out["truth"]) == (26, 30)
    assert out["metrics"]["hungarian"]["tp"] == 25 and out["alignment"]["rms_residual"] < 1e-9
    assert out["alignment"]["scale"] == pytest.approx(1 / 0.37)
    assert json.loads((tmp_path / "run" / "evaluation.json").read_text())["f1"] == pytest.approx(out["f1"])
    assert out["diagnosis"] is None and "cluster" in out["diagnosis_unavailable"]  # a run without its clusters
    with pytest.raises(DatasetError, match="cameras.json"):
        (tmp_path / "run" / "cameras.json").unlink()
        align_and_evaluate(tmp_path / "run", tmp_path / "truth")


def test_evaluate_gives_every_miss_and_false_fruit_of_a_run_in_another_frame_its_cause(tmp_path, capsys):
    """fruitsplat-evaluate reads the run's clusters.ply, the fruit's clusters in fruits.csv and the ROI of
    metrics.json (its working frame, neither the output nor the truth frame) and names each miss's cause."""
    from fruitsplat.align import main
    from fruitsplat.capture import ROI
    from fruitsplat.cloud import save_points
    from fruitsplat.collect import row_of

    rng = np.random.default_rng(3)
    r = 0.04
    cams = ring_cameras(10, 3.5, 1.8, (0, 0, 1), 64, 48)
    names = [f"view_{i:03d}.png" for i in range(10)]
    grid = np.stack(np.meshgrid(*[np.arange(4) * 0.25] * 2, np.arange(2) * 0.25, indexing="ij"), -1).reshape(-1, 3)
    truth = (grid - grid.mean(0) + [0, 0, 1])[:30]  # fruit 0.25 apart: no fruit's points reach another
    truth[29] = [3.0, -3.0, 1.0]  # outside the run's ROI
    write_truth(tmp_path / "truth", truth, cams, names, r)
    work = Similarity(2.0, Rotation.random(random_state=7).as_matrix(), np.array([1.0, 2.0, 3.0]))  # truth -> working
    to_output = Similarity(0.37, Rotation.random(random_state=5).as_matrix(), np.array([3.0, -2.0, 7.0]))
    roi = ROI(tuple(work.apply_points(truth[:29]).min(0) - 0.2), tuple(work.apply_points(truth[:29]).max(0) + 0.2))

    def shell(centre, n=30):
        d = rng.normal(size=(n, 3))
        return centre + 0.9 * r * d / np.linalg.norm(d, axis=1, keepdims=True)

    spurious = np.array([0.0, 0.0, 2.5])
    parts = [(shell(truth[i]), i) for i in range(25)]  # fruit 0-24 found, cluster i each
    parts += [(shell(truth[25]), 0), (shell(truth[27]), -1), (shell(truth[28]), 25), (shell(spurious), 26)]
    # 25: in fruit 0's cluster (merged); 26: no point; 27: outliers only; 28: a pruned cluster
    points = np.concatenate([p for p, _ in parts])
    labels = np.concatenate([np.full(len(p), k) for p, k in parts])
    centres = np.concatenate([truth[:1], truth[:1] + [0.5 * r, 0, 0], truth[1:25], spurious[None]])
    clusters = [0, 0, *range(1, 25), 26]  # cluster 0 counted two fruit: one is a duplicate
    run = tmp_path / "run"
    to_run = to_output.compose(work)
    write_run(run, to_run.apply_points(centres), cams.transformed(to_run), names, clusters)
    save_points(run / "clusters.ply", to_run.apply_points(points), np.zeros((len(points), 3)),
                cluster=labels.astype(np.int32))
    (run / "metrics.json").write_text(json.dumps({"frame": {"roi": roi.to_list(),
                                                            "to_output": to_output.matrix().tolist()}}))
    main([str(run), str(tmp_path / "truth")])
    printed = capsys.readouterr().out
    assert "missed       outside_roi 1, no_point 1, outlier 1, pruned 1, merged 1" in printed
    assert "false        duplicate 1, spurious 1" in printed
    d = json.loads((run / "evaluation.json").read_text())["diagnosis"]
    assert {m["id"]: m["cause"] for m in d["fruit"]} == {25: "merged", 26: "no_point", 27: "outlier",
                                                          28: "pruned", 29: "outside_roi"}
    row = row_of(run, tmp_path)  # fruitsplat-collect scores a run without truth of its own by its evaluation
    assert (row["count"], row["truth"], row["fn_merged"], row["fp_duplicate"]) == (27, 30, 1, 1)


def test_size_m_makes_the_output_frame_metric():
    """With fruit.size_m the files are in the input frame's orientation and origin, in metres."""
    from fruitsplat.config import compose
    from fruitsplat.pipeline import known_size, output_frame, size_stage
    from scenes import small_capture

    cap = small_capture(n_views=4)  # radius 0.12 in its own frame
    sim = Similarity(0.25, Rotation.random(random_state=1).as_matrix(), np.array([1.0, 2.0, 3.0]))
    moved = cap.transformed(sim)  # working frame = moved, input frame = the original
    conf = compose("config", ["fruit.size_m=0.08", "fruit.radius=0.12"])
    size = size_stage(None, moved, conf)
    assert size.source == "fruit.radius" and size.radius == pytest.approx(0.12 * 0.25)
    out = output_frame(moved, size)
    # the fruit's 0.12-unit radius in the input frame comes out as 0.04 m
    assert out.scale * size.radius == pytest.approx(0.04)
    p = np.random.default_rng(0).normal(size=(5, 3))  # working-frame points land at the input frame's, in metres
    np.testing.assert_allclose(out.apply_points(p), moved.to_input.apply_points(p) * 0.04 / 0.12, atol=1e-12)
    with pytest.raises(Exception, match="fruit.radius=-1"):
        known_size(compose("config", ["fruit.radius=-1"]), moved)


def test_radius_from_masks_does_not_drift_with_the_resolution():
    """Leaves cut slivers off fruit; at twice the resolution four times as many slivers clear a fixed pixel floor.
    The same scene of fruit and slivers drawn at 200 and 800 px must give the same radius."""
    f0, r, rng = 150.0, 0.04, np.random.default_rng(1)
    fruit = [(rng.uniform(0.15, 0.85, 2), rng.uniform(2.0, 3.0)) for _ in range(25)]
    slivers = [(rng.uniform(0.1, 0.9, 2), rng.uniform(2.0, 3.0), rng.uniform(0.2, 0.45)) for _ in range(60)]
    estimates = []
    for scale in (1, 4):
        size, f = 200 * scale, f0 * scale
        mask, depth = np.zeros((size, size), np.float32), np.zeros((size, size), np.float32)
        for (c, z) in fruit:
            cv2.circle(mask, tuple(int(v) for v in c * size), int(round(r * f / z)), 1.0, -1)
            depth[mask > 0] = np.where(depth[mask > 0] > 0, depth[mask > 0], z)
        for (c, z, part) in slivers:  # a fruit mostly hidden: a small piece of its disc
            piece = np.zeros_like(mask)
            cv2.circle(piece, tuple(int(v) for v in c * size), int(round(part * r * f / z)), 1.0, -1)
            depth[(piece > 0) & (mask == 0)] = z
            mask = np.maximum(mask, piece)
        radius, _, _ = radius_from_masks(mask[None], depth[None], np.array([f]))
        estimates.append(radius)
    assert estimates[1] == pytest.approx(estimates[0], rel=0.1)
    assert estimates[1] == pytest.approx(r, rel=0.15)
