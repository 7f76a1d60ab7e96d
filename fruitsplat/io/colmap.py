"""COLMAP sparse models (binary or text, read with pycolmap) -> transforms.json content -> Capture.

A COLMAP model is converted to the nerfstudio layout's `transforms.json` content (OpenGL poses,
OPENCV/OPENCV_FISHEYE intrinsics) so one parser, `read_nerfstudio`, handles both. COLMAP's world
frame becomes the capture's world frame unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fruitsplat.capture import Capture
from fruitsplat.errors import DatasetError
from fruitsplat.frames import opencv_to_opengl_c2w
from fruitsplat.io.nerfstudio import LoadOptions, read_nerfstudio

MODEL_FILES = ("cameras.bin", "cameras.txt")
SPARSE_PLY = "sparse_pc.ply"


def find_model_dir(folder: Path) -> Path | None:
    """The sparse model folder of a COLMAP dataset: sparse/0, sparse, or the folder itself."""
    for candidate in (folder / "sparse" / "0", folder / "sparse", folder):
        if any((candidate / f).is_file() for f in MODEL_FILES):
            return candidate
    return None


def load_reconstruction(model_dir: Path):
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeErrors with C++ messages
        raise DatasetError(f"{model_dir}: could not read the COLMAP model ({e})") from None
    if rec.num_reg_images() == 0:
        raise DatasetError(f"{model_dir}: the COLMAP model has no registered images")
    return rec


def _camera_intrinsics(camera, where: str) -> dict[str, Any]:
    """pycolmap camera -> transforms.json intrinsics keys (OpenCV distortion names)."""
    model = camera.model.name
    p = [float(x) for x in camera.params]
    out: dict[str, Any] = {"w": int(camera.width), "h": int(camera.height)}
    if model == "SIMPLE_PINHOLE":
        out.update(camera_model="PINHOLE", fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2])
    elif model == "PINHOLE":
        out.update(camera_model="PINHOLE", fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3])
    elif model == "SIMPLE_RADIAL":
        out.update(camera_model="OPENCV", fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3])
    elif model == "RADIAL":
        out.update(camera_model="OPENCV", fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2], k1=p[3], k2=p[4])
    elif model == "OPENCV":
        out.update(camera_model="OPENCV", fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3], k1=p[4], k2=p[5], p1=p[6], p2=p[7])
    elif model == "OPENCV_FISHEYE":
        out.update(camera_model="OPENCV_FISHEYE", fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3],
                   k1=p[4], k2=p[5], k3=p[6], k4=p[7])
    else:
        raise DatasetError(
            f"{where}: COLMAP camera model {model} is not supported; use SIMPLE_PINHOLE, PINHOLE, "
            "SIMPLE_RADIAL, RADIAL, OPENCV or OPENCV_FISHEYE"
        )
    return out


def transforms_from_reconstruction(rec, model_dir: Path, image_dir: str = "images") -> dict[str, Any]:
    """transforms.json content for a reconstruction; images sorted by name (frame order is stable)."""
    frames = []
    for image in sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name):
        w2c = np.eye(4)
        w2c[:3] = image.cam_from_world().matrix()
        frame = {"file_path": f"{image_dir}/{image.name}",
                 "transform_matrix": opencv_to_opengl_c2w(np.linalg.inv(w2c)).tolist()}
        frame.update(_camera_intrinsics(rec.camera(image.camera_id), f"{model_dir} camera {image.camera_id}"))
        frames.append(frame)
    return {"frames": frames, "colmap_model": str(model_dir)}


def sparse_points(rec) -> np.ndarray:
    """(P, 3) positions of the reconstruction's 3D points."""
    pts = [p.xyz for p in rec.points3D.values()]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def read_colmap(folder: str | Path, options: LoadOptions | None = None, mask_dir: Path | None = None,
                names=None) -> Capture:
    """Load `folder/images/` posed by the COLMAP model in `folder/sparse/0` (or `sparse/`); `mask_dir` and `names` as
    in `read_nerfstudio`."""
    root = Path(folder)
    if not root.is_dir():
        raise DatasetError(f"{root}: folder not found")
    model_dir = find_model_dir(root)
    if model_dir is None:
        raise DatasetError(
            f"{root}: no COLMAP model found (looked for cameras.bin/cameras.txt in sparse/0, sparse and the folder "
            "itself); use data=colmap with data.sfm.run=true to reconstruct from images/"
        )
    rec = load_reconstruction(model_dir)
    points = sparse_points(rec)
    capture = read_nerfstudio(root, options, meta=transforms_from_reconstruction(rec, model_dir),
                              points=points if len(points) else None, mask_dir=mask_dir, names=names)
    capture.source.format, capture.source.model = "colmap", str(model_dir)
    return capture


def write_colmap(capture: Capture, model_dir: str | Path, text: bool = False) -> Path:
    """Write the capture's cameras (input world frame) as a COLMAP model of PINHOLE cameras, no points."""
    import pycolmap

    cap = capture if capture.to_input.is_identity() else capture.transformed(capture.to_input)
    cams = cap.cameras
    rec = pycolmap.Reconstruction()
    for i in range(len(cams)):
        camera = pycolmap.Camera.create_from_model_name(i + 1, "PINHOLE", float(cams.fx[i]), cams.width, cams.height)
        camera.params = [cams.fx[i], cams.fy[i], cams.cx[i], cams.cy[i]]
        rec.add_camera_with_trivial_rig(camera)
        w2c = np.linalg.inv(cams.c2w[i])
        image = pycolmap.Image(name=cap.names[i], camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c[:3]))
    out = Path(model_dir)
    out.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(out))
    return out
