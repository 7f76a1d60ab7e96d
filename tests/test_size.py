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


def write_run(run_dir, centres, cams, names):
    run_dir.mkdir(parents=True)
    with (run_dir / "fruits.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["id", "x", "y", "z", "kind"])
        for i, c in enumerate(centres):
            w.writerow([i, *c, "single"])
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
    with pytest.raises(DatasetError, match="cameras.json"):
        (tmp_path / "run" / "cameras.json").unlink()
        align_and_evaluate(tmp_path / "run", tmp_path / "truth")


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
