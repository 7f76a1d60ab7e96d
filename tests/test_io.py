import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fruitsplat.capture import Capture
from fruitsplat.errors import DatasetError
from fruitsplat.frames import opencv_to_opengl_c2w
from fruitsplat.io import LoadOptions, read_colmap, read_nerfstudio, write_nerfstudio
from fruitsplat.io.colmap import write_colmap
from fruitsplat.io.images import read_mask
from fruitsplat.io.nerfstudio import source_frame
from scenes import small_capture


def quantised(cap: Capture) -> Capture:
    """What an 8-bit PNG round trip can preserve."""
    cap.images = np.round(cap.images * 255) / 255
    return cap


@pytest.fixture
def dataset(tmp_path) -> tuple[Capture, Path]:
    cap = quantised(small_capture(n_views=5))
    write_nerfstudio(cap, tmp_path / "ds")
    return cap, tmp_path / "ds"


def in_input_frame(cap: Capture) -> Capture:
    """A capture loaded in its canonical working frame, expressed in the frame of its files."""
    return cap.transformed(cap.to_input)


def test_round_trip_is_lossless(dataset):
    cap, root = dataset
    loaded = read_nerfstudio(root)
    assert loaded.source.frame["up_from"] in ("ground", "cameras")  # no ROI given: the canonical frame
    back = in_input_frame(loaded)
    assert back.names == cap.names
    np.testing.assert_allclose(back.cameras.c2w, cap.cameras.c2w, atol=1e-12)
    for key in ("fx", "fy", "cx", "cy"):
        np.testing.assert_allclose(getattr(back.cameras, key), getattr(cap.cameras, key))
    np.testing.assert_allclose(back.float_images(), cap.images, atol=1e-6)
    assert back.images.dtype == np.uint8  # kept as read: a quarter of float32's memory
    np.testing.assert_array_equal(back.masks, cap.masks)
    assert back.fruit.name == cap.fruit.name and back.fruit.radius == pytest.approx(cap.fruit.radius, rel=1e-12)


def test_round_trip_per_frame_intrinsics_and_applied_transform(tmp_path):
    cap = quantised(small_capture(n_views=4))
    cap.cameras.fx = cap.cameras.fx * np.array([1.0, 1.1, 0.9, 1.05])
    applied = [[0.0, 1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, -2.0]]
    cap.source.applied_transform = applied
    cap.source.applied_scale = 0.5
    write_nerfstudio(cap, tmp_path / "ds")
    meta = json.loads((tmp_path / "ds" / "transforms.json").read_text())
    assert "fl_x" in meta["frames"][0] and "fl_x" not in meta
    assert meta["applied_transform"] == applied and meta["applied_scale"] == 0.5
    back = read_nerfstudio(tmp_path / "ds")
    np.testing.assert_allclose(back.cameras.fx, cap.cameras.fx)
    # source_frame undoes applied_scale * applied_transform
    p = np.array([[1.0, 2.0, 3.0]])
    fwd = 0.5 * (p @ np.array(applied)[:, :3].T + np.array(applied)[:, 3])
    np.testing.assert_allclose(source_frame(back).apply_points(fwd), p, atol=1e-12)


def test_downscaled_folders_are_used_with_scaled_intrinsics(tmp_path):
    cap = quantised(small_capture(n_views=3, width=64, height=48))
    write_nerfstudio(cap, tmp_path / "ds", downscales=(2,))
    assert (tmp_path / "ds" / "images_2").is_dir() and (tmp_path / "ds" / "semantics_2").is_dir()
    small = read_nerfstudio(tmp_path / "ds", LoadOptions(downscale=2))
    expected = cap.downscaled(2)
    assert small.images.shape == (3, 24, 32, 3)
    np.testing.assert_allclose(small.cameras.fx, cap.cameras.fx / 2)
    np.testing.assert_allclose(small.cameras.cx, cap.cameras.cx / 2)
    np.testing.assert_allclose(small.float_images(), expected.float_images(), atol=1 / 255 + 1e-6)
    # without images_4 the reader downscales itself
    tiny = read_nerfstudio(tmp_path / "ds", LoadOptions(downscale=4))
    assert tiny.images.shape == (3, 12, 16, 3)


def test_mask_encodings(tmp_path):
    m = np.zeros((6, 8), np.uint8)
    m[2:4, 3:6] = 1
    cv2.imwrite(str(tmp_path / "zero_one.png"), m)
    cv2.imwrite(str(tmp_path / "zero_255.png"), m * 255)
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[..., 2] = m * 255  # cv2 writes BGR: channel 2 is the file's first (red) channel
    rgb[..., 0] = 255  # blue full everywhere must be ignored
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    big = cv2.resize(m * 255, (80, 60), interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(tmp_path / "mask.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 60])
    for name in ("zero_one.png", "zero_255.png", "rgb.png"):
        np.testing.assert_array_equal(read_mask(tmp_path / name), m.astype(np.float32), err_msg=name)
    jpg = read_mask(tmp_path / "mask.jpg")
    assert set(np.unique(jpg).tolist()) <= {0.0, 1.0}
    expected = cv2.resize(m, (80, 60), interpolation=cv2.INTER_NEAREST)
    assert (jpg != expected).mean() < 0.02


def _edit_transforms(root: Path, edit) -> None:
    path = root / "transforms.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def test_the_generators_truth_is_not_read_for_poses_sfm_found(dataset):
    """scene.json and fruits.json are in the frame of the poses they were written with; poses SfM found are in a
    frame of its own, so a photo dataset's truth read beside them scored every fruit of a tree's job as missed."""
    _, root = dataset
    (root / "fruits.json").write_text(json.dumps({"fruits": [
        {"id": 0, "centre": [0.0, 0.0, 0.5], "radii": [0.12] * 3, "on_tree": True, "in_roi": True, "n_views": 3}]}))
    posed = read_nerfstudio(root)
    assert posed.truth is not None and posed.source.scene is not None and posed.fruit is not None
    _edit_transforms(root, lambda m: m.update(sfm={"n_images": 5, "n_registered": 5}))
    found = read_nerfstudio(root)
    assert found.truth is None and found.source.roi is None and found.source.scene is None and found.fruit is None


def test_missing_and_empty_transforms(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="transforms.json: file not found"):
        read_nerfstudio(tmp_path / "empty")
    (tmp_path / "empty" / "transforms.json").write_text("")
    with pytest.raises(DatasetError, match="empty"):
        read_nerfstudio(tmp_path / "empty")
    (tmp_path / "empty" / "transforms.json").write_text('{"frames": []}')
    with pytest.raises(DatasetError, match="non-empty list"):
        read_nerfstudio(tmp_path / "empty")


def test_missing_image_and_mask_files_are_named(dataset):
    _, root = dataset
    (root / "semantics" / "view_002.png").unlink()
    (root / "semantics" / "view_004.png").unlink()
    with pytest.raises(DatasetError, match=r"2 of 5 frames have no mask file: .*view_002.png.*view_004.png"):
        read_nerfstudio(root)
    assert read_nerfstudio(root, LoadOptions(masks=False)).masks is None
    (root / "images" / "view_001.png").unlink()
    with pytest.raises(DatasetError, match=r"view_001.png: file not found"):
        read_nerfstudio(root, LoadOptions(masks=False))


def test_mask_size_mismatch_resized_with_warning_or_refused(dataset):
    cap, root = dataset
    path = root / "semantics" / "view_000.png"
    cv2.imwrite(str(path), cv2.resize((cap.masks[0] * 255).astype(np.uint8), (128, 96), interpolation=cv2.INTER_NEAREST))
    with pytest.warns(UserWarning, match="view_000.png: mask is 128x96, image is 64x48"):
        back = read_nerfstudio(root)
    np.testing.assert_array_equal(back.masks[0], cap.masks[0])
    cv2.imwrite(str(path), np.zeros((40, 40), np.uint8))
    with pytest.raises(DatasetError, match="different aspect ratio"):
        read_nerfstudio(root)


def test_corrupt_image(dataset):
    _, root = dataset
    (root / "images" / "view_003.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(DatasetError, match="view_003.png: not a readable image"):
        read_nerfstudio(root)


def test_unknown_camera_model(dataset):
    _, root = dataset
    _edit_transforms(root, lambda m: m.update(camera_model="EQUIRECTANGULAR"))
    with pytest.raises(DatasetError, match="unknown camera_model 'EQUIRECTANGULAR'"):
        read_nerfstudio(root)


def test_non_invertible_transform(dataset):
    _, root = dataset

    def break_frame(meta):
        meta["frames"][2]["transform_matrix"][0][:3] = [0, 0, 0]

    _edit_transforms(root, break_frame)
    with pytest.raises(DatasetError, match=r"frame 2 .*view_002.png.*not invertible"):
        read_nerfstudio(root)


def test_distortion_is_undistorted_or_refused(dataset):
    cap, root = dataset
    _edit_transforms(root, lambda m: m.update(camera_model="OPENCV", k1=-0.2, k2=0.05))
    with pytest.raises(DatasetError, match="lens distortion"):
        read_nerfstudio(root, LoadOptions(undistort=False))
    und = read_nerfstudio(root)
    assert und.images.shape == cap.images.shape
    assert np.abs(und.float_images() - cap.float_images()).mean() > 1e-3  # pixels moved
    assert not np.allclose(und.cameras.fx, cap.cameras.fx)  # the new pinhole K is returned
    assert und.masks.min() >= 0 and und.masks.max() <= 1


@pytest.mark.parametrize("downscale", [1, 2])
def test_masks_from_another_folder_are_undistorted_and_resized_like_the_dataset_own(dataset, downscale):
    """segment=files segment.path=DIR: masks made on the photo files (distorted, full size) must land on the
    capture's undistorted, downscaled images exactly as the dataset's own semantics/ do."""
    from fruitsplat.segment.stage import read_mask_folder

    cap, root = dataset
    _edit_transforms(root, lambda m: m.update(camera_model="OPENCV", k1=-0.2, k2=0.05))
    loaded = read_nerfstudio(root, LoadOptions(downscale=downscale))
    external = read_mask_folder(root / "semantics", loaded)
    np.testing.assert_allclose(external, loaded.masks, atol=1e-6)
    assert np.abs(loaded.masks - cap.downscaled(downscale).masks).max() > 0.1  # undistortion moved them


def test_opencv_opengl_and_colmap_projections_agree(tmp_path):
    import pycolmap

    cap = small_capture(n_views=4)
    point = np.array([0.15, -0.05, 0.75])
    root = tmp_path / "ds"
    write_nerfstudio(cap, root)
    meta = json.loads((root / "transforms.json").read_text())
    write_colmap(cap, tmp_path / "colmap_bin")
    write_colmap(cap, tmp_path / "colmap_txt", text=True)
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap_bin"))
    for i in range(len(cap)):
        uv_cv = cap.cameras.project(i, point[None])[0][0]
        # OpenGL: camera looks down -z, y up
        c2w_gl = np.asarray(meta["frames"][i]["transform_matrix"])
        x, y, z = (np.linalg.inv(c2w_gl) @ np.append(point, 1))[:3]
        uv_gl = [meta["fl_x"] * x / -z + meta["cx"], meta["cy"] - meta["fl_y"] * y / -z]
        image = rec.find_image_with_name(cap.names[i])
        uv_colmap = rec.camera(image.camera_id).img_from_cam(image.cam_from_world() * point)
        np.testing.assert_allclose(uv_gl, uv_cv, atol=1e-9)
        np.testing.assert_allclose(uv_colmap, uv_cv, atol=1e-6)


@pytest.mark.parametrize("model", ["colmap_bin", "colmap_txt"])
def test_read_colmap_model(tmp_path, model):
    cap = quantised(small_capture(n_views=4))
    write_nerfstudio(cap, tmp_path / "ds")
    write_colmap(cap, tmp_path / "ds" / "sparse" / "0", text=model == "colmap_txt")
    (tmp_path / "ds" / "transforms.json").unlink()
    back = in_input_frame(read_colmap(tmp_path / "ds"))
    assert back.names == cap.names
    np.testing.assert_allclose(back.cameras.c2w, cap.cameras.c2w, atol=1e-9)
    np.testing.assert_allclose(back.cameras.fx, cap.cameras.fx)
    np.testing.assert_array_equal(back.masks, cap.masks)


def test_colmap_folder_without_model(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(DatasetError, match="no COLMAP model found"):
        read_colmap(tmp_path)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "sparse" / "0" / "cameras.bin").write_bytes(b"junk")
    with pytest.raises(DatasetError, match="could not read the COLMAP model"):
        read_colmap(tmp_path)


def test_writes_leave_no_temp_files(dataset):
    _, root = dataset
    assert not list(root.rglob("*.tmp"))


def test_pycolmap_import_order_guard():
    """Importing fruitsplat (any module) brings numpy and cv2 in before anything can import pycolmap."""
    code = """
import sys
order = []
class Spy:
    def find_spec(self, name, path=None, target=None):
        if name in ("numpy", "cv2", "pycolmap"):
            order.append(name)
        return None
sys.meta_path.insert(0, Spy())
import fruitsplat
assert {"numpy", "cv2"} <= set(order), f"the package __init__ must import numpy and cv2 first: {order}"
import fruitsplat.io.colmap, fruitsplat.io.sfm, fruitsplat.app
import pycolmap
assert order.index("numpy") < order.index("pycolmap") and order.index("cv2") < order.index("pycolmap"), order
print("ok", order)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")


def disk_dataset(root: Path, width: int, height: int, radius_px: float, n_views: int = 3) -> Capture:
    """A capture whose masks hold whole fruit of `radius_px` pixels, written as a dataset folder."""
    cap = quantised(small_capture(n_views=n_views, width=width, height=height))
    masks = np.zeros((n_views, height, width), np.float32)
    for mask in masks:
        for cx in np.arange(3 * radius_px, width - 3 * radius_px, 4 * radius_px):
            cv2.circle(mask, (int(cx), height // 2), int(radius_px), 1.0, -1)
    cap.masks = masks
    write_nerfstudio(cap, root)
    return cap


def test_resolution_auto_sizes_images_so_a_fruit_spans_the_target_radius(tmp_path):
    cap = disk_dataset(tmp_path / "ds", 640, 480, radius_px=20)
    opts = LoadOptions(resolution="auto")
    opts.resolution_auto.min_long_side = 64
    small = read_nerfstudio(tmp_path / "ds", opts)
    wanted = 640 * opts.resolution_auto.fruit_radius_px / 20  # 192 px: a 20 px fruit becomes 6 px
    assert abs(small.width - wanted) <= 2 and small.height == round(480 * small.width / 640)
    np.testing.assert_allclose(small.cameras.fx, cap.cameras.fx * small.width / 640)
    assert small.images.dtype == np.uint8 and small.masks.shape == (3, small.height, small.width)
    # the masks were area-resized with the images: the fruit fraction is kept
    assert small.masks.mean() == pytest.approx(cap.masks.mean(), rel=0.03)


def test_resolution_explicit_caps_the_long_side_and_never_enlarges(tmp_path):
    disk_dataset(tmp_path / "ds", 64, 48, radius_px=4)
    assert read_nerfstudio(tmp_path / "ds", LoadOptions(resolution="32")).images.shape[1:3] == (24, 32)
    assert read_nerfstudio(tmp_path / "ds", LoadOptions(resolution="4000")).images.shape[1:3] == (48, 64)
    with pytest.raises(DatasetError, match="data.resolution='big'"):
        read_nerfstudio(tmp_path / "ds", LoadOptions(resolution="big"))
    with pytest.raises(DatasetError, match="set one of them"):
        read_nerfstudio(tmp_path / "ds", LoadOptions(resolution="32", downscale=2))
    # auto is data=colmap's default: an explicit downscale overrides it
    assert read_nerfstudio(tmp_path / "ds", LoadOptions(resolution="auto", downscale=2)).images.shape[1:3] == (24, 32)


def test_resolution_auto_reads_a_mask_folder_outside_the_dataset(tmp_path):
    """segment=files segment.path=DIR: the dataset has no masks, the folder does (at the photos' size)."""
    disk_dataset(tmp_path / "ds", 640, 480, radius_px=40)
    shutil.move(str(tmp_path / "ds" / "semantics"), str(tmp_path / "masks"))
    opts = LoadOptions(resolution="auto", masks=False)
    opts.resolution_auto.min_long_side = 64
    opts.resolution_auto.without_masks = 320
    assert read_nerfstudio(tmp_path / "ds", opts).width == 320  # nothing to measure: the fallback
    small = read_nerfstudio(tmp_path / "ds", opts, mask_dir=tmp_path / "masks")
    assert abs(small.width - 640 * opts.resolution_auto.fruit_radius_px / 40) <= 2


def test_large_photos_are_resized_one_at_a_time(tmp_path):
    """The load's peak memory follows the working size: 6 photos of 3000x2000 held at full size would take
    6 x (18 MB of uint8 RGB + 24 MB of float32 mask) = 252 MB; read one at a time, about one photo's worth."""
    import tracemalloc

    from scenes import ring_cameras

    cams = ring_cameras(6, 3.5, 1.6, (0, 0, 0.5), 3000, 2000)
    root = tmp_path / "big"
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 255, (125, 188, 3), dtype=np.uint8), (3000, 2000))
    frames = []
    for i in range(6):
        stem = f"view_{i}"
        (root / "images").mkdir(parents=True, exist_ok=True)
        (root / "semantics").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "images" / f"{stem}.jpg"), texture)
        mask = np.zeros((2000, 3000), np.uint8)
        cv2.circle(mask, (1500, 1000), 100, 255, -1)
        cv2.imwrite(str(root / "semantics" / f"{stem}.png"), mask)
        frames.append({"file_path": f"images/{stem}.jpg", "transform_matrix": opencv_to_opengl_c2w(cams.c2w[i]).tolist()})
    meta = {"camera_model": "OPENCV", "w": 3000, "h": 2000, "fl_x": float(cams.fx[0]),
            "fl_y": float(cams.fy[0]), "cx": 1500.0, "cy": 1000.0, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    tracemalloc.start()
    try:
        small = read_nerfstudio(root, LoadOptions(resolution="300"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert small.images.shape == (6, 200, 300, 3) and small.images.dtype == np.uint8
    assert peak < 100 * 2**20, f"peak {peak / 2**20:.0f} MB"


def test_rgba_images_are_composited_over_white_not_stripped(tmp_path):
    from fruitsplat.io.images import read_image

    bgra = np.zeros((4, 4, 4), np.uint8)
    bgra[..., 2] = 200  # red
    bgra[:, :2, 3] = 255  # left half opaque, right half transparent
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    rgb = read_image(tmp_path / "a.png")
    assert np.allclose(rgb[:, :2], [200 / 255, 0, 0]) and np.allclose(rgb[:, 2:], 1.0)


def test_mask_scale_follows_the_bit_depth_and_jpeg_binary_masks_survive(tmp_path):
    mask16 = np.zeros((8, 8), np.uint16)
    mask16[:4] = 200  # a 16-bit mask whose peak happens to be under 256 is still 16-bit
    cv2.imwrite(str(tmp_path / "m16.png"), mask16)
    assert np.allclose(read_mask(tmp_path / "m16.png")[:4], 200 / 65535)
    binary = np.zeros((32, 32), np.uint8)
    binary[8:24, 8:24] = 1  # 0/1 saved as JPEG: compression leaves it within a few levels of 0 and 1
    cv2.imwrite(str(tmp_path / "m01.jpg"), binary, [cv2.IMWRITE_JPEG_QUALITY, 90])
    read = read_mask(tmp_path / "m01.jpg")
    assert read[10:22, 10:22].all() and not read[:4].any()


def test_opencv_undistortion_matches_opencv_without_k4_and_applies_nerfstudios_r8_term():
    from fruitsplat.io.images import undistort

    rng = np.random.default_rng(0)
    image = rng.random((60, 80)).astype(np.float32)
    K = np.array([[70.0, 0, 41], [0, 72.0, 29], [0, 0, 1]])
    dist = {"k1": -0.12, "k2": 0.03, "k3": 0.01, "k4": 0.0, "p1": 0.001, "p2": -0.002}
    ours, new_k = undistort(image, K, dist, "OPENCV", cv2.INTER_LINEAR)
    coeffs = np.array([dist[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    m1, m2 = cv2.initUndistortRectifyMap(K, coeffs, None, new_k, (80, 60), cv2.CV_32FC1)
    reference = cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(ours - reference).max() < 1e-3
    with_k4, _ = undistort(image, K, {**dist, "k4": 0.05}, "OPENCV", cv2.INTER_LINEAR)
    assert np.abs(with_k4 - ours).max() > 0.05  # the r^8 term moves the corners


def test_a_roi_away_from_where_the_cameras_look_warns_with_its_numbers(tmp_path):
    write_nerfstudio(small_capture(n_views=6), tmp_path / "ds")
    with pytest.warns(UserWarning, match=r"\[10.0, 10.0, 10.0\] .. \[11.0, 11.0, 11.0\]\) does not contain the point"):
        read_nerfstudio(tmp_path / "ds", LoadOptions(roi=[10, 10, 10, 11, 11, 11]))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_nerfstudio(tmp_path / "ds", LoadOptions(roi=[-3, -3, -1, 3, 3, 3]))
