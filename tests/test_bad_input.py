"""Bad input through the command line: every case exits with status 2 and one line `fruitsplat: error: ...` that
names the key or file at fault, with no traceback, no result written and nothing that was there lost.

The commands run in this process (fruitsplat.app.main with its argv), so 70-odd cases take seconds, not minutes.
Dataset cases stop after loading the data: a check that failed to fire ends the case at once instead of fitting.
"""

import functools
import json
import math
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fruitsplat.io import write_nerfstudio
from scenes import small_capture


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad") / "clean"
    write_nerfstudio(small_capture(n_views=6), root)
    return root


def cli(entry: str, args: list[str], run_dir: Path, capsys) -> tuple[int, str]:
    """(exit status, stderr) of `fruitsplat ARGS` (entry main) or `fruitsplat-synth ARGS` (synth_main), the
    console scripts' own functions with their argv."""
    from fruitsplat import app

    capsys.readouterr()
    argv = sys.argv
    tail = ["record=false"] if entry == "fruitsplat" else []
    sys.argv = [entry, *args, f"hydra.run.dir={run_dir}", *tail]
    try:
        status = exit_status(app.main if entry == "fruitsplat" else app.synth_main)
    finally:
        sys.argv = argv
    return status, capsys.readouterr().err


def exit_status(call) -> int:
    """The status a console script would exit with after `call()`: 0 when it returns."""
    try:
        call()
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1
    return 0


@functools.lru_cache(maxsize=None)
def composed(groups: tuple[str, ...]):
    from fruitsplat.config import compose

    return compose("config", list(groups), typed=False)


def run(args: list[str], run_dir: Path, capsys) -> tuple[int, str]:
    """What `fruitsplat ARGS` does once Hydra has composed the config (app.run under the command line's error
    handling), with the composition of each group choice done once: Hydra's composing is a second a case."""
    from omegaconf import OmegaConf

    from fruitsplat import app

    groups = tuple(a for a in args if "." not in a.split("=")[0])
    dotted = [a for a in args if a not in groups]
    cfg = OmegaConf.merge(composed(groups), OmegaConf.from_dotlist([*dotted, "record=false"]))
    capsys.readouterr()

    def command():
        with app.one_line_errors():
            app.run(cfg, run_dir)

    return exit_status(command), capsys.readouterr().err


def assert_one_line_error(status: int, err: str, *needles: str) -> str:
    assert status == 2, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    lines = [line for line in err.splitlines() if line.startswith("fruitsplat: error: ")]
    assert len(lines) == 1, err[-2000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def no_results(run_dir: Path) -> bool:
    from fruitsplat.pipeline import RUN_FILES

    return not any((run_dir / name).exists() for name in RUN_FILES)


# --- config values outside their domain (checked before any stage runs) --------------------------------------
CONFIG_CASES = [
    (["fruit.radius=-0.1"], "fruit.radius=-0.1"),
    (["fruit.radius=0"], "fruit.radius=0"),
    (["fruit.radius=nan"], "fruit.radius=nan"),
    (["fruit.radius=inf"], "fruit.radius=inf"),
    (["fruit.size_m=0"], "fruit.size_m=0"),
    (["fruit.size_m=-0.08"], "fruit.size_m"),
    (["fruit.axes=[1,0,1]"], "fruit.axes.1"),
    (["fruit.estimate.views=0"], "fruit.estimate.views"),
    (["export.fruit_threshold=1.5"], "export.fruit_threshold=1.5"),
    (["export.fruit_threshold=-0.1"], "export.fruit_threshold"),
    (["export.density_threshold=1.5"], "export.density_threshold"),
    (["export.density_threshold=0"], "export.density_threshold"),
    (["export.voxels_per_radius=0"], "export.voxels_per_radius"),
    (["export.voxel_size=-1"], "export.voxel_size"),
    (["backend.steps=0"], "backend.steps=0"),
    (["backend.steps=-5"], "backend.steps"),
    (["backend=nerf", "backend.steps=0"], "backend.steps"),
    (["backend=nerf", "backend.samples_per_ray=1"], "backend.samples_per_ray"),
    (["backend=nerf", "backend.rays_per_step=0"], "backend.rays_per_step"),
    (["backend=nerf", "backend.lr_grid=0"], "backend.lr_grid"),
    (["backend=nerf", "backend.sfm_init_alpha=1"], "backend.sfm_init_alpha"),
    (["backend=nerf", "backend.init_alpha_unseeded=0"], "backend.init_alpha_unseeded"),
    (["backend=nerf", "backend.fog_condense_at=1"], "backend.fog_condense_at"),
    (["backend.lr.means=0"], "backend.lr.means"),
    (["backend.lr.fruit=-0.01"], "backend.lr.fruit"),
    (["backend.densify.max_gaussians=0"], "backend.densify.max_gaussians"),
    (["backend.densify.cap_side=-1"], "backend.densify.cap_side"),
    (["backend.densify.every=0"], "backend.densify.every"),
    (["backend.densify.fruit_room=2"], "backend.densify.fruit_room"),
    (["backend.densify.fruit_overflow=-1"], "backend.densify.fruit_overflow"),
    (["backend.densify.overflow_per_edge=-1"], "backend.densify.overflow_per_edge"),
    (["backend.densify.reset_opacity=1"], "backend.densify.reset_opacity"),
    (["backend.fruit_share=1.5"], "backend.fruit_share"),
    (["backend.init.n_box=0"], "backend.init.n_box"),
    (["cameras.n_views=0"], "cameras.n_views=0"),
    (["cameras.resolution=8"], "cameras.resolution=8"),
    (["cameras.fill=1.5"], "cameras.fill"),
    (["cameras.focal_mm=0"], "cameras.focal_mm"),
    (["scene.fruit.count=-1"], "scene.fruit.count"),
    (["scene.fruit.radius=0"], "scene.fruit.radius"),
    (["scene.leaves.count=-10"], "scene.leaves.count"),
    (["render.supersample=0"], "render.supersample"),
    (["data.resolution=8"], "data.resolution"),
    (["data.views.mode=first", "data.views.n=0"], "data.views.n"),
    (["data.views.every=0"], "data.views.every"),
    (["data.roi=[0,0,0,1,1,0]"], "data.roi"),
    (["data.roi=[1,1,1,0,0,0]"], "data.roi"),
    (["data.roi=[0,0,0,1,1]"], "data.roi"),
    (["device=gpu"], "device='gpu'"),
    (["device=cuda:x"], "device"),
    (["holdout_every=-1"], "holdout_every"),
    (["threads=-1"], "threads"),
    (["seed=-1"], "seed"),
    (["count.min_points=0"], "count.min_points"),
    (["count.max_k=0"], "count.max_k"),
    (["count.outlier_fill=2"], "count.outlier_fill"),
    (["count.dbscan_min_samples=0"], "count.dbscan_min_samples"),
    (["count.split_gain_solid=-1"], "count.split_gain_solid"),
    (["count.instance_min_pairs=0"], "count.instance_min_pairs"),
    (["count.instance_prior_views=0"], "count.instance_prior_views"),
    (["count.merge_radii=-1"], "count.merge_radii"),
    (["fruit.colour.hue=[[340.0,400.0]]"], "fruit.colour.hue.0.1"),
]


@pytest.mark.parametrize("args,needle", CONFIG_CASES, ids=[" ".join(a) for a, _ in CONFIG_CASES])
def test_config_value_outside_its_domain(args, needle, tmp_path, capsys):
    status, err = run(args, tmp_path / "run", capsys)
    assert_one_line_error(status, err, needle, "expected")
    assert no_results(tmp_path / "run")


@pytest.mark.parametrize("args,needle", CONFIG_CASES[::10], ids=[" ".join(a) for a, _ in CONFIG_CASES[::10]])
def test_config_value_outside_its_domain_through_the_console_script(args, needle, tmp_path, capsys):
    status, err = cli("fruitsplat", args, tmp_path / "run", capsys)
    assert_one_line_error(status, err, needle, "expected")
    assert no_results(tmp_path / "run")


def test_missing_required_key(tmp_path, capsys):
    status, err = cli("fruitsplat", ["data=folder"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "config key 'data.path' is required")


# --- datasets on disk -------------------------------------------------------------------------------------
def edit_transforms(edit):
    def apply(root: Path):
        meta = json.loads((root / "transforms.json").read_text())
        edit(meta)
        (root / "transforms.json").write_text(json.dumps(meta))
    return apply


def set_frame(i, key, value):
    def edit(meta):
        meta["frames"][i][key] = value
    return edit_transforms(edit)


def set_top(key, value):
    def edit(meta):
        for frame in meta["frames"]:
            frame.pop(key, None)
        meta[key] = value
    return edit_transforms(edit)


def drop(i, key):
    return edit_transforms(lambda meta: meta["frames"][i].pop(key))


def write_text(name, text):
    return lambda root: (root / name).write_text(text)


def remove(rel):
    return lambda root: (root / rel).unlink()


def first(root: Path, folder: str) -> Path:
    return sorted((root / folder).iterdir())[0]


def corrupt_first_image(root):
    first(root, "images").write_bytes(b"not an image at all")


def resize_first_image(root):
    path = first(root, "images")
    cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (40, 30)))


def duplicate_frame(meta):
    meta["frames"].append(dict(meta["frames"][0]))


def same_pose(meta):
    meta["frames"][1]["transform_matrix"] = meta["frames"][0]["transform_matrix"]


def not_rigid(meta):
    m = np.asarray(meta["frames"][0]["transform_matrix"])
    m[:3, :3] *= 2
    meta["frames"][0]["transform_matrix"] = m.tolist()


def stale_half_size_copies(root):
    """images_2/ of another aspect ratio: a leftover from another dataset, not a half-size copy of these."""
    for path in sorted((root / "images").iterdir()):
        out = root / "images_2" / path.name
        out.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(out), cv2.resize(cv2.imread(str(path)), (32, 32)))


def bad_scene_roi(root):
    (root / "scene.json").write_text(json.dumps({"roi": [0, 0, 0, 1, 1]}))


def bad_fruits(root):
    (root / "fruits.json").write_text(json.dumps({"fruits": [{"id": 0}]}))


DATASET_CASES = [
    ("no transforms.json", remove("transforms.json"), [], "transforms.json: file not found"),
    ("empty transforms.json", write_text("transforms.json", ""), [], "file is empty"),
    ("invalid JSON", write_text("transforms.json", "{frames: [}"), [], "not valid JSON"),
    ("top-level list", write_text("transforms.json", "[]"), [], "expected a JSON object"),
    ("no frames", edit_transforms(lambda m: m.update(frames=[])), [], "'frames' must be a non-empty list"),
    ("frame without file_path", drop(0, "file_path"), [], "missing 'file_path'"),
    ("frame without transform_matrix", drop(1, "transform_matrix"), [], "missing 'transform_matrix'"),
    ("3x4 transform_matrix", set_frame(0, "transform_matrix", [[1, 0, 0, 0]] * 3), [], "transform_matrix"),
    ("scaled rotation", edit_transforms(not_rigid), [], "transform_matrix"),
    ("zero focal length", set_top("fl_x", 0.0), [], "focal length"),
    ("negative focal length", set_top("fl_y", -50.0), [], "focal length"),
    ("focal as text", set_top("fl_x", "fifty"), [], "'fl_x' is 'fifty'"),
    ("NaN focal length", set_top("fl_x", math.nan), [], "expected finite numbers"),
    ("principal point off the image", set_top("cx", 500.0), [], "principal point"),
    ("negative principal point", set_top("cy", -3.0), [], "principal point"),
    ("infinite distortion", set_top("k1", math.inf), [], "k1=inf"),
    ("no image width", edit_transforms(lambda m: [d.pop("w", None) for d in (m, *m["frames"])]), [],
     "missing intrinsic 'w'"),
    ("unknown camera model", set_top("camera_model", "EQUIRECTANGULAR"), [], "unknown camera_model"),
    ("distortion without undistort", edit_transforms(lambda m: m.update(camera_model="OPENCV", k1=0.1)),
     ["data.undistort=false"], "data.undistort"),
    ("missing image", lambda root: first(root, "images").unlink(), [], "file not found"),
    ("corrupt image", corrupt_first_image, [], "not a readable image"),
    ("image of another size", resize_first_image, [], "but transforms.json says"),
    ("frame listed twice", edit_transforms(duplicate_frame), [], "expected each image once"),
    ("two photos at one pose", edit_transforms(same_pose), [], "same transform_matrix"),
    ("a mask missing", lambda root: first(root, "semantics").unlink(), [], "have no mask file"),
    ("stale images_2 of another aspect", stale_half_size_copies, ["data.downscale=2"], "stale images_2/"),
    ("resolution with downscale", lambda root: None, ["data.resolution=32", "data.downscale=2"], "both set"),
    ("bad ROI in scene.json", bad_scene_roi, [], "scene.json: key 'roi'"),
    ("bad fruit record", bad_fruits, [], "fruits.json: a fruit record lacks key"),
    ("masks folder not found", lambda root: None, ["segment.path=/nonexistent/masks"], "mask folder not found"),
    ("gt masks of a real dataset", lambda root: None, ["segment=gt"], "segment=gt"),
    ("U-Net weights not found", lambda root: None, ["segment=unet", "segment.weights=/nonexistent/unet.pt"],
     "no such file"),
]


@pytest.mark.parametrize("name,damage,extra,needle", DATASET_CASES, ids=[c[0] for c in DATASET_CASES])
def test_bad_dataset(name, damage, extra, needle, clean, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(clean, root)
    damage(root)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    stop = [] if any(a.startswith("segment") for a in extra) else ["stop_after=data"]
    status, err = run(["data=folder", f"data.path={root}", *stop, *extra], tmp_path / "run", capsys)
    assert_one_line_error(status, err, needle)
    assert no_results(tmp_path / "run")
    assert sorted(p.relative_to(root) for p in root.rglob("*") if not p.name.startswith(".")) == \
        [p for p in before if not p.name.startswith(".")]  # the dataset is left as it was


def test_data_path_not_found(tmp_path, capsys):
    status, err = cli("fruitsplat", ["data=folder", f"data.path={tmp_path / 'nowhere'}"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "folder not found")


class Payload:
    """Unpickling this runs code; a checkpoint a user hands in must never get that far."""

    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_unet_weights_that_would_run_code_are_refused(clean, tmp_path, capsys, monkeypatch):
    import torch

    weights = tmp_path / "evil.pt"
    torch.save({"state": Payload(), "depth": 2, "base_channels": 4}, weights)
    monkeypatch.chdir(tmp_path)
    status, err = run(["data=folder", f"data.path={clean}", "segment=unet", f"segment.weights={weights}"],
                      tmp_path / "run", capsys)
    assert_one_line_error(status, err, "evil.pt", "objects beyond tensors")
    assert not (tmp_path / "PWNED").exists()


def test_a_model_that_would_run_code_is_refused(tmp_path):
    import torch

    from fruitsplat.backends import make_backend
    from fruitsplat.config import compose
    from fruitsplat.errors import DatasetError

    path = tmp_path / "model.pt"
    torch.save({"backend": "splat", "model": Payload()}, path)
    with pytest.raises(DatasetError, match="objects beyond tensors"):
        make_backend(compose("config").backend, "cpu").load(path)
    assert not (Path.cwd() / "PWNED").exists()


def test_a_rerun_that_fails_leaves_no_result_of_the_run_before(clean, tmp_path, capsys):
    """A folder that held a finished run, rerun with input that fails in a later stage (the masks), holds none of
    the old run's files afterwards: no old metrics.json beside whatever the new run got to write."""
    folder = tmp_path / "run"
    folder.mkdir()
    for name in ("metrics.json", "model.pt", "fruits.csv", "fruit_points.ply"):
        (folder / name).write_text("{}")
    status, err = cli("fruitsplat", ["data=folder", f"data.path={clean}", "segment.path=/nonexistent/masks"], folder,
                      capsys)
    assert_one_line_error(status, err, "mask folder not found")
    assert no_results(folder)


# --- the generator's output folder ---------------------------------------------------------------------------
SYNTH = ["scene.fruit.count=5", "scene.leaves.count=200", "cameras.n_views=2", "cameras.resolution=32"]


def test_synth_refuses_to_overwrite_a_folder_that_is_not_its_dataset(tmp_path, capsys, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("a user's file")
    monkeypatch.chdir(work)
    status, err = cli("fruitsplat-synth", [*SYNTH, "out=.", "overwrite=true"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "not a fruitsplat-synth dataset")
    assert (work / "notes.txt").read_text() == "a user's file"


def test_synth_refuses_a_file_as_its_output(tmp_path, capsys):
    (tmp_path / "out").write_text("x")
    status, err = cli("fruitsplat-synth", [*SYNTH, f"out={tmp_path / 'out'}"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "a file is there")


def test_synth_overwrite_replaces_only_its_own_dataset(tmp_path, capsys):
    out = tmp_path / "ds"
    assert cli("fruitsplat-synth", [*SYNTH, f"out={out}"], tmp_path / "run", capsys)[0] == 0
    status, err = cli("fruitsplat-synth", [*SYNTH, f"out={out}"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "a dataset exists already")
    assert cli("fruitsplat-synth", [*SYNTH, "scene.seed=4", f"out={out}", "overwrite=true"], tmp_path / "run",
               capsys)[0] == 0
    assert json.loads((out / "scene.json").read_text())["seed"] == 4
    assert not [p for p in tmp_path.iterdir() if ".old-" in p.name or ".tmp-" in p.name]


def test_synth_bad_value(tmp_path, capsys):
    status, err = cli("fruitsplat-synth", ["cameras.n_views=0", f"out={tmp_path / 'x'}"], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "cameras.n_views=0")
    assert not (tmp_path / "x").exists()
