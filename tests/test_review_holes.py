"""The holes a code review found, each with a test that names the defect: code run from a planted kernel, crashes
on accepted configs, outputs written over inputs, stale results, unreadable outputs, waits without end.

The SfM cases (a kept model, recovery from a kill) live in test_sfm.py beside the other SfM tests.
"""

import ctypes
import json
import logging
import os
import stat
import sys
from dataclasses import fields, is_dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fruitsplat.backends import kernels
from fruitsplat.errors import ConfigError, DatasetError
from fruitsplat.io import read_nerfstudio, write_nerfstudio
from scenes import small_capture
from test_bad_input import assert_one_line_error, run

HAS_CC = kernels.compiler() is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="no C compiler")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    root = tmp_path_factory.mktemp("review") / "clean"
    write_nerfstudio(small_capture(n_views=6), root)
    return root


@pytest.fixture
def fresh_kernels(monkeypatch, tmp_path):
    """A kernel cache of this test's own, and no library loaded by an earlier test."""
    monkeypatch.setenv("FRUITSPLAT_CACHE", str(tmp_path / "cache"))
    kernels.load.cache_clear()
    yield tmp_path / "cache"
    kernels.load.cache_clear()


def grid_lib():
    from fruitsplat.backends.nerf.grid import GRID_SIGNATURES

    return kernels.load("grid", GRID_SIGNATURES)


# --- 1. a planted kernel library -------------------------------------------------------------------------------
def _own_grid_source(monkeypatch, tmp_path) -> Path:
    """A copy of grid.c with a name of its own: a library this process loaded once stays mapped under its path."""
    source = tmp_path / "src" / "grid.c"
    source.parent.mkdir()
    source.write_text((kernels.SOURCES / "grid.c").read_text() + f"\n/* {tmp_path.name} */\n")
    monkeypatch.setattr(kernels, "SOURCES", source.parent)
    return source


@needs_cc
def test_a_library_planted_under_the_kernels_name_is_rebuilt_not_run(fresh_kernels, monkeypatch, tmp_path):
    """A file at the cached library's (predictable) name whose bytes this code did not build must never be
    loaded: here a library whose constructor writes a marker file."""
    source = _own_grid_source(monkeypatch, tmp_path)
    target = kernels.private_dir(kernels.kernel_dir()) / kernels.library_name(source, kernels.compiler())
    marker = tmp_path / "planted-ran"
    planted = tmp_path / "planted.c"
    planted.write_text(f'#include <stdio.h>\n__attribute__((constructor)) static void run(void) '
                       f'{{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n')
    assert os.system(f"{' '.join(kernels.compiler())} -shared -fPIC {planted} -o {target}") == 0
    assert grid_lib() is not None
    assert not marker.exists(), "the planted library's code ran"
    assert kernels.file_digest(target) == Path(f"{target}.sha256").read_text()


@needs_cc
def test_kernels_are_not_loaded_from_a_folder_others_can_write(fresh_kernels):
    folder = kernels.kernel_dir()
    folder.mkdir(parents=True)
    folder.chmod(0o777)
    lib = grid_lib()
    assert lib is not None
    assert not Path(lib._name).is_relative_to(folder), "loaded code from a world-writable folder"
    assert not list(folder.iterdir())


@needs_cc
def test_a_library_that_does_not_load_is_built_again(fresh_kernels, monkeypatch, tmp_path):
    source = _own_grid_source(monkeypatch, tmp_path)
    target = kernels.private_dir(kernels.kernel_dir()) / kernels.library_name(source, kernels.compiler())
    target.write_bytes(b"not an ELF file")
    Path(f"{target}.sha256").write_text(kernels.file_digest(target))  # as if the build itself had gone wrong
    lib = grid_lib()
    assert lib is not None and isinstance(lib, ctypes.CDLL)
    assert target.read_bytes()[:4] == b"\x7fELF"


@needs_cc
def test_built_kernels_are_readable_by_others_in_an_owner_only_folder(fresh_kernels):
    target = Path(grid_lib()._name)
    assert stat.S_IMODE(target.parent.stat().st_mode) == 0o700
    assert stat.S_IMODE(target.stat().st_mode) & 0o044 == 0o044 & ~_umask()


def test_a_compiler_command_with_a_wrapper_is_two_words(monkeypatch):
    monkeypatch.setenv("CC", "env gcc")
    assert kernels.compiler() == ["env", "gcc"] or kernels.compiler() is None and not _which("env")
    monkeypatch.setenv("CC", "/no/such/cc")
    assert kernels.compiler() is None


def test_kernel_c_without_a_compiler_is_one_line_naming_the_key(monkeypatch, clean, tmp_path, capsys, fresh_kernels):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    status, err = run(["backend=splat_tiny", "data=folder", f"data.path={clean}", "backend.kernel=c",
                       "backend.steps=2", "fit_cache_dir="], tmp_path / "run", capsys)
    assert_one_line_error(status, err, "backend.kernel=c", "CC")


def _umask() -> int:
    from fruitsplat.io.images import umask

    return umask()


def _which(name):
    import shutil

    return shutil.which(name)


# --- 2. every config key has a domain; no kernel crashes on an accepted value ------------------------------------
def _schema_fields(node_type, prefix=""):
    """(dotted key, field, type hint) of every field of a config schema and the schemas nested in it."""
    import typing

    hints = typing.get_type_hints(node_type)
    for f in fields(node_type):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        base = args[0] if typing.get_origin(hint) is typing.Union and len(args) == 1 else hint
        item = typing.get_args(base)[0] if typing.get_origin(base) in (list, tuple) else None
        if is_dataclass(base):
            yield from _schema_fields(base, f"{prefix}{f.name}.")
        elif item is not None and is_dataclass(item):  # backend.schedule
            yield from _schema_fields(item, f"{prefix}{f.name}.*.")
        else:
            yield f"{prefix}{f.name}", f, base


def _all_schemas():
    from fruitsplat.backends import registered
    from fruitsplat.config import FruitsplatConfig, SynthConfig
    from fruitsplat.io.config import ColmapDataConfig, SyntheticDataConfig
    from fruitsplat.segment.config import SEGMENTERS

    yield "", FruitsplatConfig
    yield "", SynthConfig
    yield "data.", ColmapDataConfig
    yield "data.", SyntheticDataConfig
    for backend in registered().values():
        yield "backend.", backend.config_type
    for segmenter in SEGMENTERS.values():
        yield "segment.", segmenter


def _numeric(hint) -> bool:
    import typing

    while typing.get_origin(hint) in (list, tuple):
        hint = typing.get_args(hint)[0]
    return hint in (int, float)


def test_every_numeric_config_field_declares_its_domain():
    """A numeric field with no domain takes any value (a block side of 512 crashed the compositing kernel): each
    one, in every schema a run or the generator composes, declares its domain beside its default (knob)."""
    from fruitsplat.domains import DOMAIN

    missing = sorted({prefix + key for prefix, schema in _all_schemas()
                      for key, f, hint in _schema_fields(schema) if _numeric(hint) and DOMAIN not in f.metadata})
    assert not missing, f"numeric config fields without a domain (declare them with fruitsplat.domains.knob): {missing}"


def test_a_list_item_outside_its_domain_names_its_index():
    from fruitsplat.config import compose
    from fruitsplat.validate import validate_config

    with pytest.raises(ConfigError, match=r"fruit\.colour\.hue\.0\.1=400\.0: expected hue bounds"):
        validate_config(compose("config", ["fruit.colour.hue=[[340.0,400.0]]"]))


@pytest.mark.parametrize("override", ["backend.sh_degree=7", "backend.init.colour_views=0",
                                      "backend.densify.every=0"])
def test_splat_keys_out_of_their_domain_are_one_line(override, clean, tmp_path, capsys):
    status, err = run(["backend=splat_tiny", "data=folder", f"data.path={clean}", override], tmp_path, capsys)
    assert_one_line_error(status, err, override.split("=")[0])


@pytest.mark.parametrize("override", ["backend.chunk_rays=0", "backend.outer_samples=-1", "backend.outer_res=1"])
def test_nerf_keys_out_of_their_domain_are_one_line(override, clean, tmp_path, capsys):
    status, err = run(["backend=nerf_tiny", "data=folder", f"data.path={clean}", override], tmp_path, capsys)
    assert_one_line_error(status, err, override.split("=")[0])


@needs_cc
@pytest.mark.parametrize("block", [1, 64])
def test_the_compositing_kernel_matches_torch_at_the_extreme_accepted_block_sizes(block):
    """Block buffers sized by the user's block side live on the heap: the largest accepted block composites (and
    back-propagates) like the torch path instead of overflowing a thread's stack."""
    from test_splat_raster import fast_render, random_problem

    from fruitsplat.backends.splat.rasterize import RasterSettings

    means, quats, scales, opacities, feats, cam = random_problem(0)
    out = {}
    for path in ("c", "torch"):
        leaves = [t.clone().requires_grad_(True) for t in (means, scales, opacities, feats)]
        img, _ = fast_render(leaves[0], quats, leaves[1], leaves[2], leaves[3], cam,
                             RasterSettings(block=block, kernel=path), 3, None)
        img.square().sum().backward()
        out[path] = (img.detach(), [t.grad for t in leaves])
    torch.testing.assert_close(out["c"][0], out["torch"][0], rtol=1e-4, atol=1e-5)  # float32 rounding apart
    for a, b in zip(out["c"][1], out["torch"][1]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


@needs_cc
@pytest.mark.parametrize("res", [2, 3])
def test_the_grid_kernel_matches_torch_at_the_smallest_accepted_grid(res):
    from fruitsplat.backends.nerf.grid import DenseGrid

    g = torch.Generator().manual_seed(0)
    grids = {k: DenseGrid(res, 4, kernel=k) for k in ("c", "torch")}
    grids["torch"].load_state_dict(grids["c"].state_dict())
    x = torch.rand(257, 3, generator=g) * 2.2 - 1.1  # beyond the box on every side too
    outs = {}
    for k, grid in grids.items():
        y = grid(x)
        y.square().sum().backward()
        outs[k] = (y.detach(), next(grid.parameters()).grad.clone())
    torch.testing.assert_close(outs["c"][0], outs["torch"][0])
    torch.testing.assert_close(outs["c"][1], outs["torch"][1])


@needs_cc
@pytest.mark.parametrize("max_cells,level_factor,cell_scale", [(1, 2, 1e-3), (1, 64, 100.0), (100000, 2, 0.25)])
def test_the_field_query_kernel_matches_torch_at_extreme_lookup_settings(max_cells, level_factor, cell_scale):
    from test_splat import brute_force, random_gaussians

    from fruitsplat.backends.splat.field import FieldSettings, SplatField
    from fruitsplat.capture import ROI

    g = random_gaussians(200, seed=2)
    args = (g.means.detach().double(), g.params["quats"].detach().double(), g.scales.detach().double(),
            g.opacities.detach().double(), g.fruit_prob.detach().double(), torch.rand(200, 3, dtype=torch.float64))
    args[2][:3] *= 30
    bounds = ROI((-1, -1, -1), (1, 1, 1))
    pts = torch.rand(2000, 3, dtype=torch.float64) * 2 - 1
    ref, _ = brute_force(args, pts)
    for kernel in ("c", "torch"):
        settings = FieldSettings(max_cells=max_cells, level_factor=level_factor, cell_scale=cell_scale, kernel=kernel)
        density, _, _ = SplatField(*args, bounds, settings).query(pts)
        torch.testing.assert_close(density, ref, rtol=1e-9, atol=1e-9)


# --- 3. errors reach the terminal as one line -----------------------------------------------------------------
def test_an_internal_error_puts_no_traceback_on_stdout_and_names_where_it_is(monkeypatch, clean, tmp_path, capsys):
    from fruitsplat import pipeline

    def broken(*args, **kwargs):
        raise ZeroDivisionError("planted")

    monkeypatch.setattr(pipeline, "load_stage", broken)
    console = logging.StreamHandler(sys.stdout)  # Hydra's console handler writes to stdout
    logging.getLogger().addHandler(console)
    try:
        from fruitsplat import app

        capsys.readouterr()
        with pytest.raises(SystemExit) as done:
            with app.one_line_errors():
                app.run(_cfg(["data=folder", f"data.path={clean}"]), tmp_path / "run")
        out, err = capsys.readouterr()
    finally:
        logging.getLogger().removeHandler(console)
    assert done.value.code == 1
    assert "Traceback" not in out + err, out + err
    line = [ln for ln in err.splitlines() if ln.startswith("fruitsplat: error: internal error")][0]
    where = Path(line.split("the traceback is in ")[1].split(", please")[0])
    assert "ZeroDivisionError: planted" in where.read_text()


def test_a_cuda_device_on_a_torch_without_cuda_is_one_line(clean, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    status, err = run(["data=folder", f"data.path={clean}", "device=cuda"], tmp_path, capsys)
    assert_one_line_error(status, err, "device=cuda", "cpu")


def _cfg(args):
    from omegaconf import OmegaConf

    from fruitsplat.config import compose

    groups = [a for a in args if "." not in a.split("=")[0]]
    return OmegaConf.merge(compose("config", groups, typed=False),
                           OmegaConf.from_dotlist([a for a in args if a not in groups] + ["record=false"]))


# --- 4. no output over an input -------------------------------------------------------------------------------
def _dataset_with(root: Path, edit) -> Path:
    write_nerfstudio(small_capture(n_views=6), root)
    meta = json.loads((root / "transforms.json").read_text())
    edit(meta, root)
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def _escape_dotdot(meta, root):
    other = root.parent / "other"
    other.mkdir()
    name = Path(meta["frames"][0]["file_path"]).name
    (root / meta["frames"][0]["file_path"]).rename(other / name)
    meta["frames"][0]["file_path"] = f"images/../../other/{name}"


def _escape_absolute(meta, root):
    meta["frames"][0]["file_path"] = str((root / meta["frames"][0]["file_path"]).resolve())


def _escape_symlink(meta, root):
    outside = root.parent / f"{root.name}-outside"
    outside.mkdir()
    src = root / meta["frames"][0]["file_path"]
    src.rename(outside / src.name)
    (root / "images" / "link.png").symlink_to(outside / src.name)
    meta["frames"][0]["file_path"] = "images/link.png"


@pytest.mark.parametrize("escape", [_escape_dotdot, _escape_absolute, _escape_symlink])
def test_a_file_path_out_of_the_dataset_folder_is_refused(escape, tmp_path):
    """images/../other/x.png made a mask name of ../other/x.png, and the mask cache wrote the mask over the photo."""
    root = _dataset_with(tmp_path / "ds", escape)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*.png") if p.is_file()}
    with pytest.raises(DatasetError, match="leads out of the dataset folder"):
        read_nerfstudio(root)
    assert before == {p: p.read_bytes() for p in tmp_path.rglob("*.png") if p.is_file()}


def test_a_file_path_through_dotdot_inside_the_folder_names_its_image_inside_the_mask_folder(tmp_path, monkeypatch):
    """images/../other/x.png is inside the dataset, but its name was ../other/x.png: a segmenter's mask cache then
    wrote semantics_*/../other/x.png, the photo itself."""
    from fruitsplat.config import compose
    from fruitsplat.pipeline import load_stage, segment_stage

    def through_dotdot(meta, root):
        (root / "other").mkdir()
        name = Path(meta["frames"][0]["file_path"]).name
        (root / meta["frames"][0]["file_path"]).rename(root / "other" / name)
        meta["frames"][0]["file_path"] = f"images/../other/{name}"

    root = _dataset_with(tmp_path / "ds", through_dotdot)
    photo = next((root / "other").iterdir())
    before = photo.read_bytes()
    conf = compose("config", ["data=folder", f"data.path={root}", "segment=color", "fruit.radius=0.1",
                              f"fit_cache_dir={tmp_path / 'fits'}"])
    capture = segment_stage(load_stage(conf), conf, progress=False)
    assert all(".." not in name for name in capture.names)
    assert photo.read_bytes() == before


def test_the_mask_cache_never_writes_outside_its_folder(tmp_path):
    from fruitsplat.segment.config import SegmentConfig
    from fruitsplat.segment.stage import write_mask_folder

    capture = small_capture(n_views=2)
    photo = tmp_path / "images" / "x.png"
    photo.parent.mkdir()
    photo.write_bytes(b"photo")
    capture.names = ["../images/x.png", "b.png"]
    with pytest.raises(DatasetError, match="leads out of the mask folder"):
        write_mask_folder(tmp_path / "semantics_color_0", capture, np.zeros(capture.images.shape[:3]), SegmentConfig())
    assert photo.read_bytes() == b"photo"


# --- 7. the fit key holds the sparse points ---------------------------------------------------------------------
def test_two_captures_that_differ_only_in_their_sparse_points_have_two_fit_keys():
    from fruitsplat.cache import capture_fingerprint

    a, b = small_capture(n_views=3), small_capture(n_views=3)
    a.points = np.zeros((10, 3))
    b.points = np.ones((10, 3))
    assert capture_fingerprint(a) != capture_fingerprint(b)
    b.points = None
    assert capture_fingerprint(a) != capture_fingerprint(b)


# --- 8. a rerun into a folder keeps nothing of the old run -----------------------------------------------------
def test_an_old_evaluation_json_is_removed_by_a_rerun_and_not_merged_into_its_row(clean, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "evaluation.json").write_text(json.dumps({"count": 999, "f1": 0.123}))
    (run_dir / "metrics.json").write_text(json.dumps({"status": "complete", "count": 999}))
    status, _ = run(["data=folder", f"data.path={clean}", "stop_after=data"], run_dir, capsys)
    assert status == 0
    assert not (run_dir / "evaluation.json").exists() and not (run_dir / "metrics.json").exists()
    assert (run_dir / "config.yaml").is_file()


def test_run_rrd_is_closed_before_metrics_json_says_complete(monkeypatch, tmp_path):
    from fruitsplat import pipeline
    from fruitsplat.record import RunRecorder

    order = []
    real_close, real_write = RunRecorder.close, pipeline.write_json
    monkeypatch.setattr(RunRecorder, "close", lambda self: (order.append("close"), real_close(self))[1])
    monkeypatch.setattr(pipeline, "write_json", lambda path, obj: (
        order.append("metrics") if Path(path).name == pipeline.METRICS else None, real_write(path, obj))[1])
    from fruitsplat.config import compose
    from test_quality import SMALL_TREE

    conf = compose("config", [*SMALL_TREE, "scene.fruit.count=4", "cameras.n_views=8", "cameras.resolution=64",
                              f"data.cache_dir={tmp_path / 'synthetic'}", "fit_cache_dir="])
    out = tmp_path / "run"
    out.mkdir()
    pipeline.run_pipeline(conf, out, recorder=RunRecorder(out / "run.rrd", images=1), progress=False)
    assert order.index("close") < order.index("metrics"), order


# --- 9. two frames, one mask ------------------------------------------------------------------------------------
def test_frames_whose_images_share_a_name_are_refused(tmp_path):
    def two_folders(meta, root):
        for k, side in ((0, "left"), (1, "right")):
            src = root / meta["frames"][k]["file_path"]
            (root / side).mkdir()
            src.rename(root / side / "0001.png")
            meta["frames"][k]["file_path"] = f"{side}/0001.png"

    root = _dataset_with(tmp_path / "ds", two_folders)
    with pytest.raises(DatasetError, match=r"left/0001.png\) and 1 \(right/0001.png\) both use the image name"):
        read_nerfstudio(root)


# --- 10. label maps are not read as faint fruit -------------------------------------------------------------------
def _palette_png(path, indices, colours):
    from PIL import Image

    im = Image.fromarray(indices.astype(np.uint8), "P")
    im.putpalette([c for rgb in colours for c in rgb] + [0] * (768 - 3 * len(colours)))
    im.save(path)


def test_label_maps_with_one_class_read_that_class_as_fruit(tmp_path):
    from fruitsplat.io.images import read_mask

    fruit = np.zeros((20, 30), np.uint8)
    fruit[4:9, 5:12] = 1
    cv2.imwrite(str(tmp_path / "index.png"), fruit)  # class index 1: read as 1/255 before
    voc = fruit.copy()
    voc[0, :] = 255  # VOC's void border
    _palette_png(tmp_path / "voc.png", voc, [(0, 0, 0), (128, 0, 0)] + [(0, 0, 0)] * 253 + [(224, 224, 192)])
    green = np.zeros((20, 30, 3), np.uint8)
    green[fruit == 1] = (0, 255, 0)
    cv2.imwrite(str(tmp_path / "green.png"), green)  # read as 0 from the red channel before
    for name in ("index.png", "voc.png", "green.png"):
        np.testing.assert_array_equal(read_mask(tmp_path / name), fruit.astype(np.float32), err_msg=name)


def test_a_label_map_with_several_classes_is_refused(tmp_path):
    from fruitsplat.io.images import read_mask

    classes = np.zeros((20, 30), np.uint8)
    classes[4:9, 5:12], classes[12:15] = 1, 2
    cv2.imwrite(str(tmp_path / "classes.png"), classes)
    with pytest.raises(DatasetError, match=r"classes.png: a label map of class indices \[0, 1, 2\]"):
        read_mask(tmp_path / "classes.png")


def test_masks_that_never_reach_fruit_say_so():
    from fruitsplat.backends.loop import warn_about_masks
    from fruitsplat.backends.oracle.backend import OracleBackend

    capture = small_capture(n_views=2)
    capture.masks = np.full(capture.images.shape[:3], 2 / 255, np.float32)
    with pytest.warns(UserWarning, match="peak at 0.008"):
        warn_about_masks(OracleBackend(), capture)


# --- 12. outputs honour the umask -------------------------------------------------------------------------------
def test_outputs_and_cache_folders_are_readable_by_others_under_the_usual_umask(tmp_path):
    from fruitsplat.cloud import save_points
    from fruitsplat.io.images import write_json
    from fruitsplat.segment.config import SegmentConfig
    from fruitsplat.segment.stage import write_mask_folder

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "metrics.json", {})
        save_points(tmp_path / "fruit_points.ply", np.zeros((3, 3)), np.zeros((3, 3)))
        capture = small_capture(n_views=2)
        write_mask_folder(tmp_path / "masks", capture, np.zeros(capture.images.shape[:3]), SegmentConfig())
    finally:
        os.umask(old)
    for path, mode in ((tmp_path / "metrics.json", 0o644), (tmp_path / "fruit_points.ply", 0o644),
                       (tmp_path / "masks", 0o755), (next((tmp_path / "masks").glob("*.png")), 0o644)):
        assert stat.S_IMODE(path.stat().st_mode) == mode, path


# --- 11. no refit for what cannot change the model --------------------------------------------------------------
def test_the_fit_key_ignores_what_cannot_change_the_model_and_code_outside_the_fit():
    from fruitsplat.cache import _sources_run_by
    from fruitsplat.config import compose
    from fruitsplat.pipeline import fit_key

    capture = small_capture(n_views=3)
    for backend, neutral in (("splat", ["backend.eval_every=7", "backend.eval_views=5", "backend.checkpoint_every=3",
                                        "threads=1", "backend.kernel=torch"]),
                             ("nerf", ["backend.eval_every=7", "threads=1", "backend.kernel=torch"])):
        base = fit_key(compose("config", [f"backend={backend}"]), capture)
        for override in neutral:
            assert fit_key(compose("config", [f"backend={backend}", override]), capture) == base, override
        assert fit_key(compose("config", [f"backend={backend}", "backend.steps=7"]), capture) != base
    root = Path(kernels.__file__).parents[2]
    fit_code = {str(p.relative_to(root)) for p in _sources_run_by("fruitsplat.backends")}
    assert "backends/kernels/composite.c" in fit_code and "capture.py" in fit_code
    assert not {"count/cascade.py", "export.py", "pipeline.py", "evaluate.py"} & fit_code


def _short_splat_fit(threads: int | None = None, **changes):
    import dataclasses

    from test_splat import TINY

    from fruitsplat.backends.loop import fit
    from fruitsplat.backends.splat import SplatBackend

    capture = small_capture(n_views=6, width=48, height=36)
    backend = SplatBackend(dataclasses.replace(TINY, steps=30, **changes))
    before = torch.get_num_threads()
    torch.set_num_threads(threads or before)
    try:
        fit(backend, capture, eval_capture=small_capture(n_views=2, width=48, height=36, seed=1), progress=False)
    finally:
        torch.set_num_threads(before)
    return {k: v.detach().clone() for k, v in backend.state_dict(training=False)["params"].items()}


def test_eval_and_checkpoint_settings_leave_the_fitted_model_bit_for_bit_the_same():
    plain, evaluated = _short_splat_fit(eval_every=0), _short_splat_fit(eval_every=10, eval_views=1)
    for name in plain:
        torch.testing.assert_close(evaluated[name], plain[name], rtol=0, atol=0, msg=name)


@needs_cc
def test_threads_and_the_kernel_switch_change_the_fitted_model_by_float_rounding_only():
    from fruitsplat.backends.base import Kernel

    reference = _short_splat_fit(threads=2)
    one_thread = _short_splat_fit(threads=1)
    in_torch = _short_splat_fit(kernel=Kernel.torch)
    for other in (one_thread, in_torch):
        for name in reference:
            torch.testing.assert_close(other[name], reference[name], rtol=1e-3, atol=1e-4, msg=name)


@pytest.mark.skipif(not hasattr(os, "fork") or os.geteuid() != 0, reason="acting as a second user needs root")
def test_a_second_user_reads_the_run_folder_and_shares_the_caches(tmp_path):
    """Outputs were 0600 and cache folders 0700: a colleague could not read a run, and a second user of a shared
    cache failed with PermissionError. A forked child that becomes `nobody` reads every output and takes a
    cache entry's lock that the first user made."""
    import shutil
    import tempfile

    from fruitsplat.cache import entry_lock
    from fruitsplat.io.images import write_json
    from fruitsplat.segment.config import SegmentConfig
    from fruitsplat.segment.stage import write_mask_folder

    base = Path(tempfile.mkdtemp(prefix="fruitsplat-shared-"))  # pytest's own folders are the owner's alone
    old = os.umask(0o022)
    try:
        base.chmod(0o755)
        write_json(base / "run" / "metrics.json", {"count": 3})
        capture = small_capture(n_views=2)
        write_mask_folder(base / "masks", capture, np.zeros(capture.images.shape[:3]), SegmentConfig())
        with entry_lock(base / "fits" / "key", "fit"):
            pass
        pid = os.fork()
        if pid == 0:  # the child: no torch, no threads, only files
            code = 1
            try:
                os.setgid(65534)
                os.setuid(65534)
                assert json.loads((base / "run" / "metrics.json").read_text()) == {"count": 3}
                assert all(p.read_bytes() for p in (base / "masks").iterdir())
                with entry_lock(base / "fits" / "key", "fit", wait_s=5):
                    code = 0
            finally:
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        os.umask(old)
        shutil.rmtree(base, ignore_errors=True)


# --- 13. waiting for a lock -----------------------------------------------------------------------------------------
def test_a_job_waiting_for_a_lock_names_its_holder_and_gives_up_after_its_time(tmp_path):
    from fruitsplat.cache import entry_lock
    from fruitsplat.errors import LockTimeout

    entry = tmp_path / "fits" / "abc"
    with entry_lock(entry, "fit"):  # flock locks conflict between two opens of one file, in one process too
        with pytest.raises(LockTimeout, match=rf"gave up after \d+ s waiting for the fit, held by pid {os.getpid()} "):
            with entry_lock(entry, "fit", wait_s=0.2):
                pass
    with entry_lock(entry, "fit", wait_s=0.2):  # released: taken at once
        pass


def test_a_file_system_without_locks_is_said_once_and_the_work_goes_on(tmp_path, monkeypatch, capsys):
    import errno
    import fcntl

    from fruitsplat import cache

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(fcntl, "flock", no_locks)
    ran = []
    for name in ("a", "b"):
        with cache.entry_lock(tmp_path / name, "fit"):
            ran.append(name)
    assert ran == ["a", "b"]
    assert capsys.readouterr().err.count("file locks do not work in") == 1


# --- 14. smaller holes ------------------------------------------------------------------------------------------
def test_huge_images_in_a_folder_work_at_the_auto_resolution(tmp_path):
    capture = small_capture(n_views=4, width=64, height=48)
    big = tmp_path / "big"
    write_nerfstudio(capture, big)
    for path in (big / "images").iterdir():  # the same views at 2000 x 1500 px
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (2000, 1500), interpolation=cv2.INTER_NEAREST))
    for path in (big / "semantics").iterdir():
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), (2000, 1500),
                                          interpolation=cv2.INTER_NEAREST))
    meta = json.loads((big / "transforms.json").read_text())
    scale = 2000 / 64
    for key in ("w", "h", "fl_x", "fl_y", "cx", "cy"):
        if key in meta:
            meta[key] *= scale
    for frame in meta["frames"]:
        for key in ("w", "h", "fl_x", "fl_y", "cx", "cy"):
            if key in frame:
                frame[key] *= scale
    (big / "transforms.json").write_text(json.dumps(meta))
    from fruitsplat.io import LoadOptions

    with pytest.warns(UserWarning, match="2000 px on the long side, above data.resolution_auto.max_long_side=1600"):
        loaded = read_nerfstudio(big, LoadOptions())
    assert max(loaded.width, loaded.height) <= 1600


def test_one_view_is_refused_and_holdout_every_1_is_a_config_error(tmp_path, capsys):
    root = tmp_path / "one"
    write_nerfstudio(small_capture(n_views=6), root)
    status, err = run(["data=folder", f"data.path={root}", "data.views.mode=first", "data.views.n=1"], tmp_path / "r1",
                      capsys)
    assert_one_line_error(status, err, "1 view", "at least 2")
    status, err = run(["data=folder", f"data.path={root}", "holdout_every=1"], tmp_path / "r2", capsys)
    assert_one_line_error(status, err, "holdout_every=1", "none to train on")


def test_a_matrix_entry_that_is_not_a_number_names_the_file_and_frame(tmp_path):
    def bad_entry(meta, root):
        meta["frames"][2]["transform_matrix"][0][3] = "1.0m"

    root = _dataset_with(tmp_path / "ds", bad_entry)
    with pytest.raises(DatasetError, match=r"transforms.json frame 2 \(.*\): 'transform_matrix' is .*expected a 4x4"):
        read_nerfstudio(root)


def test_instance_maps_of_distorted_photos_are_undistorted_like_the_photos(tmp_path):
    from fruitsplat.io.nerfstudio import read_instance_maps

    capture = small_capture(n_views=3, width=64, height=48)
    root = tmp_path / "ds"
    ids = np.zeros((48, 64), np.uint16)
    ids[:, 48:] = 7  # a band near the right edge, where k1 moves pixels most
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"ids_{i}.png"), ids)
    write_nerfstudio(capture, root)
    meta = json.loads((root / "transforms.json").read_text())
    meta["k1"], meta["camera_model"] = -0.2, "OPENCV"
    for i, frame in enumerate(meta["frames"]):
        (tmp_path / f"ids_{i}.png").rename(root / f"ids_{i}.png")
        frame["instance_path"] = f"ids_{i}.png"
    (root / "transforms.json").write_text(json.dumps(meta))
    loaded = read_nerfstudio(root)
    expected, _ = __import__("fruitsplat.io.images", fromlist=["undistort"]).undistort(
        ids, np.asarray(loaded.source.image_geometry[loaded.names[0]]["K"]), {"k1": -0.2}, "OPENCV",
        cv2.INTER_NEAREST)
    maps = read_instance_maps(loaded)
    assert (maps[0] != ids).any(), "the band did not move: the test's distortion is too weak"
    np.testing.assert_array_equal(maps[0], expected)
