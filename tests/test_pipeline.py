"""The whole job through the `fruitsplat` command on a tiny synthetic tree: outputs, reuse, recording, sweeps."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# every test here runs the fruitsplat command end to end: minutes on 2 cores (pytest -m 'not slow' skips them)
pytestmark = pytest.mark.slow

TINY = ["scene.fruit.count=20", "scene.leaves.count=1000", "cameras.n_views=20", "cameras.resolution=64",
        "render.sparse_points=2000", "backend=splat_tiny", "holdout_every=5",
        # a 150-step fit is rough: low thresholds so the counter still gets a cloud to work on
        "export.voxels_per_radius=2", "export.density_threshold=0.01", "export.fruit_threshold=0.3", "threads=2"]
OUTPUTS = ["config.yaml", "metrics.json", "fruit_points.ply", "clusters.ply", "fruits.csv", "model.pt", "gaussians.ply"]


def fruitsplat(*args, cwd, cache, code=None):
    env = {**os.environ, "FRUITSPLAT_CACHE": str(cache)}
    argv = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "fruitsplat", *args]
    return subprocess.run(argv, capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


def only_run_dir(root: Path) -> Path:
    runs = [p.parent for p in root.rglob("metrics.json")]
    assert len(runs) == 1, runs
    return runs[0]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("pipeline")
    out = fruitsplat(*TINY, "hydra.run.dir=run1", cwd=work, cache=work / "cache")
    assert out.returncode == 0, out.stderr[-3000:]
    return work, out


def test_default_command_runs_every_stage_and_writes_all_outputs(first_run):
    work, out = first_run
    run = work / "run1"
    for name in OUTPUTS + ["run.rrd"]:
        assert (run / name).is_file(), name
    m = json.loads((run / "metrics.json").read_text())
    assert m["truth"] == 20 and m["backend"] == "splat" and m["preset"] == "splat_tiny"
    assert m["fit_steps"] == 150  # splat_tiny's, on whole views: nothing to plan
    assert set(m["stages"]) == {"data", "segment", "fit", "size", "export", "count", "evaluate"}
    assert m["segment"] == {"name": "files"}  # the dataset's own masks: no agreement score to give
    assert all(s["seconds"] >= 0 and s["peak_rss_mb"] > 0 for s in m["stages"].values())
    assert 0 <= m["f1"] <= 1 and m["metrics"]["hungarian"]["count"] == m["count"]
    assert "psnr" in m["heldout"] and m["versions"]["torch"]
    with (run / "fruits.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == m["count"]
    tp = sum(1 for r in rows if r["truth_id"] != "")
    assert tp == m["metrics"]["hungarian"]["tp"]  # the CSV's matches are the metrics' matches
    assert f"count        {m['count']} (truth 20)" in out.stdout and "outputs" in out.stdout
    # every miss and every false positive has a cause
    d, h = m["diagnosis"], m["metrics"]["hungarian"]
    assert sum(d["missed"].values()) == h["fn"] == len(d["fruit"]) and sum(d["false"].values()) == h["fp"]
    assert sum(d["no_point"].values()) == d["missed"]["no_point"]
    assert all("field" in f for f in d["fruit"] if f["cause"] == "no_point")
    assert "missed       " in out.stdout and "false        " in out.stdout
    # a synthetic dataset has per-view instance maps, which the count reads by default (count.instances=auto)
    assert m["count_params"]["instance_views"] > 0 and "chosen by the fruit instances" in out.stdout


def test_recording_holds_the_expected_entities(first_run):
    from fruitsplat.record import entity_paths

    work, _ = first_run
    paths = set(entity_paths(work / "run1" / "run.rrd"))
    expected = {"/world/roi", "/world/fruit_cloud", "/world/clusters", "/world/dense", "/world/centres/tp",
                "/world/centres/fp", "/world/centres/fn", "/heldout/rgb", "/heldout/fruit", "/heldout/depth",
                "/summary", "/curves/train/loss", "/curves/train/gaussians", "/curves/eval/psnr",
                "/world/missed/no_point", "/world/missed/merged"}
    assert expected <= paths, expected - paths
    assert any(p.startswith("/world/cameras/") and p.endswith("/image") for p in paths)


def test_rerun_reuses_the_fit_and_record_false_never_imports_rerun(first_run):
    work, _ = first_run
    code = ("import sys; sys.argv = ['fruitsplat', *sys.argv[1:]]; from fruitsplat.app import main\n"
            "try:\n    main()\nfinally:\n    print('rerun imported:', 'rerun' in sys.modules)")
    out = fruitsplat(*TINY, "record=false", "hydra.run.dir=run2", cwd=work, cache=work / "cache", code=code)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "fit 0.0 s (reused)" in out.stdout or "(reused)" in out.stdout.split("stages")[1].split("\n")[0]
    assert "rerun imported: False" in out.stdout
    assert not (work / "run2" / "run.rrd").exists()
    a = json.loads((work / "run1" / "metrics.json").read_text())
    b = json.loads((work / "run2" / "metrics.json").read_text())
    assert b["stages"]["fit"]["reused"] and a["count"] == b["count"]


def test_empty_fruit_cloud_still_writes_metrics_saying_why(first_run):
    work, _ = first_run
    out = fruitsplat(*TINY, "export.density_threshold=0.9999", "record=false", "hydra.run.dir=run3",
                     cwd=work, cache=work / "cache")
    assert out.returncode == 0, out.stderr[-3000:]
    m = json.loads((work / "run3" / "metrics.json").read_text())
    assert m["count"] == 0 and m["f1"] == 0.0
    said = [w for w in m["warnings"] if "density threshold removed nearly everything" in w]
    assert said and all(w.startswith("export: ") and not w.startswith("export: export:") for w in said)
    assert (work / "run3" / "fruit_points.ply").is_file()


def test_interrupted_run_leaves_no_outputs_and_resumes_its_fit(first_run):
    """Ctrl-C during the fit (SIGINT in the middle of step 60 of 150): the step is finished, no result file is
    written, the fit's checkpoint is (after step 60), and the same command then continues from step 61 and
    finishes the run."""
    code = ("import signal, sys; sys.argv = ['fruitsplat', *sys.argv[1:]]\n"
            "from fruitsplat.backends.splat import gaussians\n"
            "refine = gaussians.Densifier.refine\n"
            "def interrupt(self, g, step, gen):\n"
            "    if step == 60:\n        signal.raise_signal(signal.SIGINT)\n"
            "    return refine(self, g, step, gen)\n"
            "gaussians.Densifier.refine = interrupt\n"
            "from fruitsplat.app import main\nmain()")
    work, _ = first_run
    cache = work / "cache"  # its data is reused; backend.seed=1 makes a fit of its own
    args = [*TINY, "backend.seed=1", "record=false", "hydra.run.dir=run_interrupted"]
    out = fruitsplat(*args, cwd=work, cache=cache, code=code)
    assert out.returncode != 0
    run = work / "run_interrupted"
    assert not [f for f in OUTPUTS if f != "config.yaml" and (run / f).exists()]
    assert not list(run.glob(".*.tmp")) and not list(run.glob(".*.ply"))  # no half-written temporaries either
    assert len(list(cache.rglob("model.partial.pt"))) == 1
    out = fruitsplat(*args, cwd=work, cache=cache)
    assert out.returncode == 0, out.stderr[-3000:]
    # the bar starts where the fit stopped: its first frame (no rate yet) shows step 61
    assert "61/150 [00:00<?" in out.stderr and " 0/150" not in out.stderr
    assert json.loads((run / "metrics.json").read_text())["truth"] == 20
    assert not list(cache.rglob("model.partial.pt"))


KILL_AT = {  # where `kill -9` strikes: the fit after its checkpoint at step 50, the first export or count call
    "fit": ("from fruitsplat.backends.splat import gaussians\n"
            "refine = gaussians.Densifier.refine\n"
            "def refine_or_die(self, g, step, gen):\n"
            "    if step == 60:\n        os.kill(os.getpid(), signal.SIGKILL)\n"
            "    return refine(self, g, step, gen)\n"
            "gaussians.Densifier.refine = refine_or_die\n"),
    "export": ("import fruitsplat.pipeline as p\n"
               "p.export_fruit_cloud = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"),
    "count": ("import fruitsplat.pipeline as p\n"
              "p.count_fruit = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"),
}


@pytest.mark.parametrize("stage", list(KILL_AT))
def test_kill_9_in_a_stage_then_the_same_command_gives_the_uninterrupted_result(first_run, stage):
    """SIGKILL (no handler runs, nothing is flushed) in the fit, the export or the count; the same command then
    completes, and its count and centres equal those of run1, which ran the same config without interruption.
    The fit's kill has a cache of its own, so its fit starts fresh, dies after its step-50 checkpoint and resumes;
    the others reuse run1's finished fit."""
    work, _ = first_run
    run = work / f"run_killed_{stage}"
    args = [*TINY, "record=false", f"hydra.run.dir={run}"]  # splat_tiny checkpoints every 50 steps
    if stage == "fit":
        args.append(f"fit_cache_dir={work / 'cache_killed' / 'fits'}")
    code = ("import os, signal, sys; sys.argv = ['fruitsplat', *sys.argv[1:]]\n" + KILL_AT[stage]
            + "from fruitsplat.app import main\nmain()")
    killed = fruitsplat(*args, cwd=work, cache=work / "cache", code=code)
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert not (run / "metrics.json").exists()
    if stage == "fit":
        assert len(list((work / "cache_killed").rglob("model.partial.pt"))) == 1
    again = fruitsplat(*args, cwd=work, cache=work / "cache")
    assert again.returncode == 0, again.stderr[-3000:]
    done = json.loads((run / "metrics.json").read_text())
    reference = json.loads((work / "run1" / "metrics.json").read_text())
    assert done["status"] == "complete" and done["count"] == reference["count"] and done["f1"] == reference["f1"]
    assert (run / "fruits.csv").read_text() == (work / "run1" / "fruits.csv").read_text()


def test_backend_sweep_and_collect(first_run, tmp_path):
    """`fruitsplat -m backend=...` over both backends, collected into one table and one comparison recording."""
    from fruitsplat.collect import collect

    work, _ = first_run
    out = fruitsplat("-m", *TINY, "backend=nerf_tiny,splat_tiny", "record=false", f"hydra.sweep.dir={tmp_path}/sweep",
                     cwd=work, cache=work / "cache")
    assert out.returncode == 0, out.stderr[-3000:]
    rows = collect(tmp_path / "sweep", record=True)
    assert len(rows) == 2
    assert {"backend=nerf_tiny", "backend=splat_tiny"} <= {o for r in rows for o in r["overrides"].split()}
    from fruitsplat.evaluate import MISS_CAUSES

    for r in rows:  # the miss causes' columns add up to the misses
        assert sum(r[f"fn_{c}"] for c in MISS_CAUSES) == r["truth"] - round(r["recall"] * r["truth"])
    for name in ("collect.md", "collect.csv", "collect.png", "compare.rrd"):
        assert (tmp_path / "sweep" / name).is_file(), name
    from fruitsplat.record import entity_paths

    assert sum(p.endswith("/centres") for p in entity_paths(tmp_path / "sweep" / "compare.rrd")) == 2


def test_collect_grid_puts_each_run_in_its_cell_in_numeric_order():
    from fruitsplat.collect import grid

    def row(views, res, f1, count):
        return {"run": f"{views}-{res}", "overrides": f"cameras.n_views={views} +experiment=vr cameras.resolution={res}",
                "f1": f1, "count": count, "truth": 10}

    rows = [row(100, 256, 0.9, 9), row(5, 256, 0.5, 4), row(20, 128, 0.7, 7), row(5, 128, 0.4, 3)]
    lines = grid(rows, "cameras.n_views", "cameras.resolution", "t").splitlines()
    assert lines[4] == "| cameras.n_views | cameras.resolution=128 | cameras.resolution=256 |"
    assert lines[6:] == ["| 5 | 0.400 (3 / 10) | 0.500 (4 / 10) |", "| 20 | 0.700 (7 / 10) | – |",
                         "| 100 | – | 0.900 (9 / 10) |"]  # 5 < 20 < 100, not "100" < "20" < "5"
    with pytest.raises(SystemExit, match="no override backend "):
        grid(rows, "cameras.n_views", "backend", "t")


def test_unknown_backend_lists_the_valid_ones(tmp_path):
    out = fruitsplat("backend=nerfz", cwd=tmp_path, cache=tmp_path / "cache")
    assert out.returncode != 0
    assert all(name in out.stderr for name in ("nerf", "nerf_big", "splat", "splat_big", "backend"))


def test_segment_stage_from_the_command_line_caches_masks_and_scores_them(first_run):
    work, _ = first_run
    out = fruitsplat(*TINY, "segment=color", "stop_after=segment", cwd=work, cache=work / "cache")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "mask IoU     fruit_iou" in out.stdout
    cached = list((work / "cache" / "synthetic").glob("*/semantics_color_*/segmenter.json"))
    assert len(cached) == 1
    bad = fruitsplat(*TINY, "segment=colour", "stop_after=segment", cwd=work, cache=work / "cache")
    assert bad.returncode != 0
    assert all(name in bad.stderr for name in ("color", "unet", "grounded_sam", "files", "gt"))


def test_count_does_not_depend_on_the_frame_the_dataset_comes_in(first_run):
    """The tiny dataset with its poses, sparse points and truth moved by two random similarities (scale
    0.1x and 10x) and no scene.json (no ROI, no radius, no z-up metres), as SfM would hand it over: the
    canonical frame found from the data is the same for both, and so are the count and F1. Then
    fruitsplat-evaluate scores a run against the original folder, whose truth is in another frame."""
    from scipy.spatial.transform import Rotation

    from fruitsplat.align import align_and_evaluate
    from fruitsplat.frames import Similarity
    from fruitsplat.synth.moved import moved_dataset

    work, _ = first_run
    original = next((work / "cache" / "synthetic").glob("*/transforms.json")).parent
    runs = {}
    for name, scale, seed in (("small", 0.1, 1), ("large", 10.0, 2)):
        sim = Similarity(scale, Rotation.random(random_state=seed).as_matrix(), np.array([30.0, -7.0, 12.0]) * seed)
        data = moved_dataset(original, work / f"moved_{name}", sim)
        args = [a for a in TINY if not a.startswith(("scene.", "cameras.", "render."))]
        out = fruitsplat(*args, "data=folder", f"data.path={data}", "fruit=apple", "threads=1", "record=false",
                         f"hydra.run.dir=run_moved_{name}", cwd=work, cache=work / "cache")
        assert out.returncode == 0, out.stderr[-3000:]
        runs[name] = json.loads((work / f"run_moved_{name}" / "metrics.json").read_text())
    small, large = runs["small"], runs["large"]
    assert small["frame"]["working"] == "canonical" and small["fruit_size"]["source"] == "masks+depth"
    assert small["truth"] == 20 and small["count"] > 0
    # the two copies share one working frame, so they read the same radius from masks and depth (at 64 px an
    # apple is ~1 px wide and the reading itself is rough: tests/test_size.py checks it on resolvable fruit)
    assert small["fruit_size"]["radius"] == pytest.approx(large["fruit_size"]["radius"], rel=1e-6)
    assert small["count"] == large["count"] and abs(small["f1"] - large["f1"]) <= 0.01
    scored = align_and_evaluate(work / "run_moved_large", original)
    assert scored["alignment"]["rms_residual_relative"] < 1e-6
    assert scored["f1"] == pytest.approx(large["f1"], abs=0.01)
    # read back from the run's files in the original frame, the causes are the run's own
    assert scored["diagnosis"]["missed"] == large["diagnosis"]["missed"]
    assert scored["diagnosis"]["false"] == large["diagnosis"]["false"]


def test_a_warning_is_named_by_its_stage_once_and_one_that_names_its_source_keeps_it():
    """metrics.json keeps "count: roi: ..." as "roi: ...", and names an unlabelled warning by its stage."""
    from fruitsplat.pipeline import stage_warning

    assert stage_warning("count", "roi: moved zmax (2)") == "roi: moved zmax (2)"
    assert stage_warning("size", "fruit size: the masks give 0.01") == "fruit size: the masks give 0.01"
    assert stage_warning("export", "export: only 3 points") == "export: only 3 points"
    assert stage_warning("fit", "the masks hold no fruit") == "fit: the masks hold no fruit"
    assert stage_warning("data", "only 3 views: using all") == "data: only 3 views: using all"  # a phrase, no label
    assert stage_warning("data", "data.views.n=5 but the dataset has 3") == "data: data.views.n=5 but the dataset has 3"


def test_an_roi_found_from_the_views_grows_where_fruit_press_on_it_but_a_given_one_never():
    """roi_to_fruit: a face that counted fruit cross moves out to the NeRF's modelled box (1.2x sideways and up,
    half an ROI height down), never below the ground's clearance, and not down at all without a ground plane."""
    from dataclasses import replace
    from types import SimpleNamespace

    from fruitsplat.backends.nerf import NerfBackend
    from fruitsplat.capture import Source
    from fruitsplat.orient import FrameOptions
    from fruitsplat.pipeline import roi_to_fruit, warn_fruit_at_moved_faces
    from fruitsplat.size import FruitSize
    from scenes import small_capture

    found = replace(small_capture(), source=Source(frame={"roi_floor": -0.2}))  # ROI (-1, -1, 0) .. (1, 1, 1.5)
    conf = SimpleNamespace(data=SimpleNamespace(frame=FrameOptions()))
    backend = NerfBackend()
    count = SimpleNamespace(centres=np.array([[0.0, 0.0, 1.45], [0.2, 0.0, 0.05], [0.0, 0.0, 0.7]]))
    size = FruitSize(0.1, "fruit.radius")
    with pytest.warns(UserWarning, match=r"zmin \(1\), zmax \(1\)"):
        grown = roi_to_fruit(found, conf, backend, count, size)
    assert grown.roi.to_list() == pytest.approx([-1, -1, -0.2, 1, 1, 1.65])
    assert grown.source.roi_moved == {"zmin": 1, "zmax": 1}
    with pytest.warns(UserWarning, match=r"zmax \(1\).*set data.roi"):  # fruit at the modelled box's face too
        warn_fruit_at_moved_faces(grown, SimpleNamespace(centres=np.array([[0.0, 0.0, 1.6]])), size)
    with pytest.warns(UserWarning):
        no_ground = roi_to_fruit(replace(found, source=Source(frame={"roi_floor": None})), conf, backend, count, size)
    assert no_ground.roi.to_list() == pytest.approx([-1, -1, 0, 1, 1, 1.65])
    given = replace(found, source=Source(roi="scene.json"))
    assert roi_to_fruit(given, conf, backend, count, size) is given
    off = SimpleNamespace(data=SimpleNamespace(frame=FrameOptions(roi_follows_fruit=False)))
    assert roi_to_fruit(found, off, backend, count, size) is found
    inside = SimpleNamespace(centres=np.array([[0.0, 0.0, 0.7]]))
    assert roi_to_fruit(found, conf, backend, inside, size) is found
