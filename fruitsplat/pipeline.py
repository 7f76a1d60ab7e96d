"""The whole job: a composed config -> capture, fitted backend, fruit cloud, count, metrics, and the run's files.

Each stage is a plain function of dataclasses, so a notebook can call them one by one (README, "From
Python"); `run_pipeline` chains them, times them, and writes every output atomically into one folder.
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
import re
import resource
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fruitsplat.capture import ROI, Capture
from fruitsplat.count import CountResult, count_fruit
from fruitsplat.errors import ConfigError
from fruitsplat.count.colours import cluster_colours
from fruitsplat.count.config import InstanceSource
from fruitsplat.count.instances import InstanceViews
from fruitsplat.evaluate import causes_line, evaluate, match_map
from fruitsplat.cloud import FruitCloud, save_points
from fruitsplat.export import ExportStats, export_fruit_cloud
from fruitsplat.frames import Similarity, opencv_to_opengl_c2w
from fruitsplat.io.images import plain, write_bytes_atomic, write_json
from fruitsplat.size import FruitSize

if TYPE_CHECKING:
    from fruitsplat.backends import Backend

CAMERAS = "cameras.json"
METRICS = "metrics.json"
# Every file a run writes into its folder. A rerun into the same folder removes them first (metrics.json
# before the rest) and writes metrics.json last, so a folder with a metrics.json holds one complete run and
# a folder without one holds no result of a run that failed or was killed.
RUN_FILES = (METRICS, "model.pt", "gaussians.ply", "fruit_points.ply", "clusters.ply", "fruits.csv", CAMERAS,
             "run.rrd", "evaluation.json")


@dataclass
class StageRecord:
    seconds: float
    peak_rss_mb: float  # peak resident memory of the process so far
    reused: bool = False


@dataclass
class RunResult:
    capture: Capture
    backend: Backend
    cloud: FruitCloud
    export_stats: ExportStats
    count: CountResult
    metrics: dict | None  # evaluate() output; None without ground truth
    stages: dict[str, StageRecord] = field(default_factory=dict)
    heldout: dict = field(default_factory=dict)  # PSNR / fruit IoU on held-out views
    out_dir: Path | None = None
    warnings: list[str] = field(default_factory=list)
    masks: dict = field(default_factory=dict)  # the segmenter's masks against the dataset's (when both exist)
    size: FruitSize | None = None  # the fruit radius used, in the capture's working frame
    diagnosis: dict | None = None  # causes of the misses and false positives (diagnose_stage); None without truth


def peak_rss_mb() -> float:
    """This process's peak resident memory in MB: Linux's VmHWM, which starts afresh at exec (ru_maxrss does not,
    so a job started by a process that ran SfM would report SfM's peak), else ru_maxrss."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def fit_key(conf, capture: Capture, eval_masks: np.ndarray | None = None) -> str:
    """The fit cache key: a digest of what the fit reads (the capture's content, and the masks that judge its
    held-out views), how it fits (backend config but its fit-neutral keys, seed, held-out split)
    and the code that does it (fruitsplat.backends and what it imports). Paths and dataset configs are not in it:
    the same data gives the same key from anywhere, changed data another one."""
    from fruitsplat.cache import capture_fingerprint, code_version, digest

    how = {k: plain(getattr(conf, k)) for k in ("backend", "seed", "holdout_every")}
    for key in conf.backend.fit_neutral:  # what changes how a fit runs but not the model it makes stays out
        how["backend"].pop(key, None)
    return digest(how, capture_fingerprint(capture, eval_masks), code_version("fruitsplat.backends"))[:16]


# --- stages ------------------------------------------------------------------------------------
def load_stage(conf) -> Capture:
    """The dataset as configured; with `row.tree` (a job of fruitsplat-row) only that tree of the row."""
    from fruitsplat.io import load_capture

    if conf.row.tree is not None:
        from fruitsplat.row.job import tree_capture

        return tree_capture(conf, mask_dir=external_mask_dir(conf))
    return load_capture(conf.data, conf.scene, conf.cameras, conf.render, mask_dir=external_mask_dir(conf))


def external_mask_dir(conf) -> Path | None:
    """segment=files segment.path=DIR: masks outside the dataset, which data.resolution=auto measures."""
    from fruitsplat.segment.stage import mask_folder

    path = getattr(conf.segment, "path", None) if conf.segment.name == "files" else None
    if not path or conf.data.kind == "synthetic":
        return None
    return mask_folder(path, Path(conf.data.path).expanduser())


def segment_stage(capture: Capture, conf, progress: bool = True) -> Capture:
    """The capture with the configured segmenter's masks (conf.segment; `files` keeps the dataset's)."""
    from fruitsplat.backends.base import resolve_device
    from fruitsplat.segment import UnetSegmentConfig, segment_capture
    from fruitsplat.segment.stage import folder_training_data, synthetic_training_data

    training = weights_cache = None
    seg = conf.segment
    if isinstance(seg, UnetSegmentConfig) and not seg.weights:
        if seg.train.source == "synthetic":
            seed = conf.scene.seed if conf.data.kind == "synthetic" else None
            cache_dir = str(Path(conf.cache_dir).expanduser() / "synthetic")
            training = synthetic_training_data(seg.train, conf.scene, conf.cameras, conf.render, cache_dir, seed)
        else:  # folder
            training = folder_training_data(seg.train.path)
        weights_cache = Path(conf.cache_dir).expanduser() / "segmenters" if conf.fit_cache_dir else None
    own = getattr(seg, "device", "auto")  # a segmenter may run elsewhere than the backend
    device = str(resolve_device(conf.device, "device") if own == "auto" else resolve_device(own, "segment.device"))
    return segment_capture(capture, seg, conf.fruit, device, training, weights_cache, progress)


def mask_agreement(pred: np.ndarray, truth: np.ndarray) -> dict:
    """The segmenter's masks against the dataset's (ground truth on synthetic scenes): mean per-image IoU and
    the paper's class-weighted IoU (fruit and background IoU weighted by their pixel shares)."""
    import torch

    from fruitsplat.backends.base import mask_iou

    # the same fruit IoU as the held-out views' (backends.base.mask_iou), image by image
    iou = np.array([mask_iou(torch.from_numpy(pi), torch.from_numpy(ti)) for pi, ti in zip(pred, truth)])
    p, t = pred > 0.5, truth > 0.5
    bg_inter, bg_union = (~p & ~t).sum((1, 2)), (~p | ~t).sum((1, 2))
    bg_iou = np.where(bg_union > 0, bg_inter / np.maximum(bg_union, 1), 1.0)
    share = t.mean((1, 2))
    weighted = share * iou + (1 - share) * bg_iou
    return {"fruit_iou": float(iou.mean()), "weighted_iou": float(weighted.mean())}


def segment_scores(dataset: Capture, segmented: Capture) -> dict:
    """mask_agreement of the segmenter's masks with the dataset's own, when the segmenter replaced them
    and the dataset has masks; {} otherwise."""
    if dataset.masks is None or segmented.masks is dataset.masks:
        return {}
    return mask_agreement(segmented.masks, dataset.masks)


def heldout_views(n: int, holdout_every: int) -> np.ndarray | None:
    """Indices of every `holdout_every`-th of n views, held out for PSNR / IoU; None: everything trains."""
    if holdout_every <= 0 or n < 2 * holdout_every:
        return None
    return np.arange(0, n, holdout_every)


def split_views(capture: Capture, holdout_every: int) -> tuple[Capture, Capture | None]:
    """Every `holdout_every`-th view held out for PSNR / IoU (0: none, everything trains)."""
    test = heldout_views(len(capture), holdout_every)
    if test is None:
        return capture, None
    return capture.subset(np.setdiff1d(np.arange(len(capture)), test)), capture.subset(test)


def fit_stage(capture: Capture, conf, cache_dir: Path | None, recorder=None, progress: bool = True,
              eval_masks: np.ndarray | None = None):
    """Fit the configured backend, or load it from the fit cache when this exact fit finished before;
    an interrupted fit resumes from its last checkpoint. Held-out views are judged against `eval_masks`
    (N, H, W) when given (the dataset's own masks, while training uses a segmenter's).
    Returns (backend, held-out metrics, reused)."""
    from fruitsplat.backends import make_backend

    backend = make_backend(conf.backend, conf.device)
    train, test = split_views(capture, conf.holdout_every)
    if test is not None and eval_masks is not None:
        test = replace(test, masks=eval_masks[heldout_views(len(capture), conf.holdout_every)])
    if cache_dir is None:
        return _fit(backend, train, test, recorder, progress, None, None, resume=False)
    from fruitsplat.cache import entry_lock

    # one job fits a key at a time; another that meets it waits, then reuses that fit
    with entry_lock(cache_dir / fit_key(conf, capture, eval_masks), "fit") as key_dir:
        done, partial = key_dir / "model.pt", key_dir / "model.partial.pt"
        if conf.reuse and done.is_file():
            backend.load(done)  # keeps this run's fit-neutral settings (the kernel switch)
            heldout = json.loads((key_dir / "heldout.json").read_text()) if (key_dir / "heldout.json").is_file() else {}
            return backend, heldout, True
        return _fit(backend, train, test, recorder, progress, done, partial, resume=conf.reuse and partial.is_file())


def _fit(backend, train: Capture, test: Capture | None, recorder, progress: bool, done: Path | None,
         partial: Path | None, resume: bool):
    """fit_stage's training: checkpoints to `partial`, the finished model to `done` (None: no cache)."""
    from fruitsplat.backends import fit

    report = fit(backend, train, recorder=recorder, eval_capture=test, resume=partial if resume else None,
                 progress=progress, checkpoint=partial)
    if recorder is not None:  # the final held-out figures close the eval curves
        for k, v in report.eval.items():
            recorder.scalar(f"eval/{k}", report.steps, v)
    if done is not None:
        write_json(done.parent / "heldout.json", report.eval)
        backend.save(done)  # last: a model.pt is only ever beside its own heldout.json
        partial.unlink(missing_ok=True)
    return backend, report.eval, False


def known_size(conf, capture: Capture) -> FruitSize | None:
    """The configured fruit radius (input-frame units), else the dataset's (synthetic scenes know it), else None."""
    r = conf.fruit.radius
    if r is not None:
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ConfigError(f"fruit.radius={r}: expected a length > 0 in the input frame's units, or null to measure it")
        return FruitSize(r / capture.to_input.scale, "fruit.radius")
    if capture.fruit is not None and capture.fruit.radius:
        return FruitSize(capture.fruit.radius, "dataset")
    return None


def measure_size(backend, capture: Capture, fruit) -> FruitSize:
    """The fruit radius (working units) from the capture's masks and the fitted model's depth at them."""
    from fruitsplat.size import measured_views, radius_from_masks

    if capture.masks is None:
        raise ConfigError("the fruit radius is unknown and the capture has no masks to measure it from; "
                          "set fruit.radius (input-frame units) or fruit.size_m")
    idx = measured_views(len(capture), fruit.estimate.views)
    cams = capture.cameras.transformed(capture.to_input)  # backends render input-frame cameras
    depths = np.stack([backend.render(cams, int(i))["depth"] for i in idx]) / capture.to_input.scale
    try:
        r, blobs, spread = radius_from_masks(capture.masks[idx], depths, capture.cameras.fx[idx], fruit.axes,
                                             fruit.estimate)
    except ValueError as e:
        raise ConfigError(f"fruit size: {e}") from None
    return FruitSize(r, "masks+depth", blobs, round(spread, 3))


def size_stage(backend, capture: Capture, conf) -> FruitSize:
    """The fruit radius the export and the counter use, in the capture's working frame."""
    size = known_size(conf, capture) or measure_size(backend, capture, conf.fruit)
    if conf.fruit.size_m is not None:
        if not conf.fruit.size_m > 0:
            raise ConfigError(f"fruit.size_m={conf.fruit.size_m}: expected the fruit's long diameter in metres (> 0)")
        size.metres_per_unit = conf.fruit.size_m / 2 / size.radius
    return size


def working_lengths(cfg, names: tuple[str, ...], to_input) -> object:
    """A config whose absolute lengths `names` (input-frame units, 0: derived) are converted to working units."""
    return replace(cfg, **{k: getattr(cfg, k) / to_input.scale for k in names if getattr(cfg, k)})


def export_config(conf, capture: Capture):
    """conf.export with its lengths in the capture's working units."""
    return working_lengths(conf.export, ("voxel_size",), capture.to_input)


def export_stage(backend, capture: Capture, conf, size: FruitSize) -> tuple[FruitCloud, ExportStats]:
    """The fruit cloud in the capture's working frame."""
    field_, roi, to_world = backend.field(capture)
    return export_fruit_cloud(field_, roi, export_config(conf, capture), fruit_radius=size.radius, to_world=to_world)


def count_stage(cloud: FruitCloud, capture: Capture, conf, size: FruitSize) -> CountResult:
    return count_fruit(cloud, conf.fruit, conf.count, radius=size.radius, views=instance_views(capture, conf.count))


def roi_to_fruit(capture: Capture, conf, backend, count: CountResult, size: FruitSize) -> Capture:
    """The capture with its ROI moved out to the box the fit modelled at each face that counted fruit press
    against (orient.grow_to_fruit), where the ROI was found from the views (no data.roi, no scene.json) and
    data.frame.roi_follows_fruit; the capture itself where no face moved. Faces go no lower than the ground's
    clearance, and not down at all without a ground plane."""
    from fruitsplat.orient import grow_to_fruit

    frame = getattr(conf.data, "frame", None)
    if capture.source.roi is not None or frame is None or not frame.roi_follows_fruit or not len(count.centres):
        return capture
    room = backend.modelled_roi(capture.roi)
    floor = (capture.source.frame or {}).get("roi_floor")
    bottom = capture.roi.lo[2] if floor is None else min(capture.roi.lo[2], max(room.lo[2], floor))
    room = ROI((room.lo[0], room.lo[1], bottom), room.hi)
    roi, moved = grow_to_fruit(capture.roi, count.centres, size.radius, room)
    if not moved:
        return capture
    faces = ", ".join(f"{face} ({n})" for face, n in moved.items())
    warnings.warn(f"roi: counted fruit press against faces of the ROI found from the views, so the crown goes on "
                  f"past them; moved them out to the box the fit modelled: {faces} (fruit pressing on each). "
                  "data.frame.roi_follows_fruit=false keeps the ROI as found", stacklevel=2)
    return replace(capture, roi=roi, source=replace(capture.source, roi_moved=moved))


def warn_fruit_at_moved_faces(capture: Capture, count: CountResult, size: FruitSize) -> None:
    """A warning where fruit still press against a face moved out by roi_to_fruit: the crown reaches past the box
    the fit modelled, which only a larger data.roi brings in."""
    from fruitsplat.orient import pressed_faces

    still = {f: n for f, n in pressed_faces(capture.roi, count.centres, size.radius).items()
             if f in capture.source.roi_moved}
    if still:
        faces = ", ".join(f"{face} ({n})" for face, n in still.items())
        warnings.warn(f"roi: counted fruit press against the faces of the box the fit modelled too: {faces}; the "
                      "crown reaches past what was fitted: set data.roi (input frame) around the whole tree",
                      stacklevel=2)


SOURCE_LABEL = re.compile(r"[a-z][a-z0-9_]*( [a-z0-9_]+)?: ")  # "roi: ", "fruit size: ": one or two words


def stage_warning(stage: str, message: str) -> str:
    """A warning as metrics.json keeps it: named by the stage that raised it, unless it already names its source
    (the count stage's ROI warnings read "roi: ...", not "count: roi: ...")."""
    return message if SOURCE_LABEL.match(message) else f"{stage}: {message}"


def _untimed(name: str, fn, *args):
    return fn(*args)


def export_and_count(backend, capture: Capture, conf, size: FruitSize, timed=_untimed
                     ) -> tuple[Capture, FruitCloud, ExportStats, CountResult]:
    """The export and count stages, made again over the grown ROI where roi_to_fruit moves a face; the capture
    comes back with the ROI they used. `timed(stage name, fn, *args)` runs each part (run_pipeline times them)."""
    cloud, stats = timed("export", export_stage, backend, capture, conf, size)
    count = timed("count", count_stage, cloud, capture, conf, size)
    grown = timed("count", roi_to_fruit, capture, conf, backend, count, size)
    if grown is not capture:  # the fruit the ROI cut are in the field: export and count them too
        capture = grown
        cloud, stats = timed("export", export_stage, backend, capture, conf, size)
        count = timed("count", count_stage, cloud, capture, conf, size)
        timed("count", warn_fruit_at_moved_faces, capture, count, size)
    return capture, cloud, stats, count


def instance_views(capture: Capture, count) -> InstanceViews | None:
    """The views' fruit instances the count reads (count.instances), in the capture's working frame like the cloud:
    the dataset's instance maps, or ids cut from the capture's fruit masks where it has none."""
    from fruitsplat.io.nerfstudio import read_instance_maps
    from fruitsplat.segment.instances import mask_instances

    source = InstanceSource(count.instances)
    if source == InstanceSource.none:
        return None
    labels = read_instance_maps(capture) if source != InstanceSource.masks else None
    if labels is not None:
        return InstanceViews(capture.cameras, labels)
    if source == InstanceSource.files:
        raise ConfigError(f"count.instances=files: {capture.source.path or 'the dataset'} names no "
                          "instance map (transforms.json frames' instance_path) for some view; expected one "
                          "16-bit PNG of fruit instance ids per image (0: no fruit), or count.instances=auto")
    if capture.masks is None:
        if source == InstanceSource.masks:
            raise ConfigError("count.instances=masks: the capture has no fruit masks to cut into instances; expected "
                              "a segmenter that makes them (segment=...), or count.instances=auto")
        return None
    return InstanceViews(capture.cameras, mask_instances(capture.masks, count.instance_core),
                         max_id_area=count.instance_max_id_area)


def cross_check_size(cloud: FruitCloud, conf, size: FruitSize, tolerance: float = 0.35) -> None:
    """The counter's own reading of the fruit radius from the cloud beside a measured one; a warning when
    they differ by more than `tolerance` (relative)."""
    from fruitsplat.count.cascade import cloud_fill, estimate_radius, sphere_fit_radius_ratio

    try:
        size.cloud_radius = (estimate_radius(cloud, conf.count)
                             / sphere_fit_radius_ratio(conf.fruit, cloud_fill(cloud, conf.fruit)))
    except ValueError:
        return
    ratio = size.cloud_radius / size.radius
    if size.source == "masks+depth" and abs(ratio - 1) > tolerance:
        warnings.warn(f"fruit size: the masks and depths give radius {size.radius:.4g}, the exported cloud "
                      f"{size.cloud_radius:.4g} ({ratio:.2f}x; working units); set fruit.radius or fruit.size_m "
                      "if the count looks off", stacklevel=2)


def evaluate_stage(result: CountResult, capture: Capture, conf) -> dict | None:
    """Metrics in the working frame; the match gate is the truth's fruit size, never the run's estimate."""
    from fruitsplat.evaluate import PAPER_GATE, truth_radius

    if capture.truth is None:
        return None
    radius = truth_radius(capture.truth, capture.fruit.radius if capture.fruit is not None else None)
    return evaluate(result.centres, capture.truth, radius, paper_gate=PAPER_GATE / capture.to_input.scale)


def diagnose_stage(result: CountResult, cloud: FruitCloud, capture: Capture, backend, conf, size: FruitSize,
                   metrics: dict | None) -> dict | None:
    """A cause for every missed truth fruit and false prediction (evaluate.explain); fruit with no exported point
    also get what the export's tests saw on their surfaces (export.probe_surfaces), so a field that never learned
    a fruit is told apart from a threshold that cut it."""
    from fruitsplat.evaluate import explain
    from fruitsplat.export import SURFACE_VERDICTS, probe_surfaces, surface_verdict

    if metrics is None:
        return None
    truth = capture.truth
    point_cluster = result.labels if result.labels is not None else np.full(len(cloud), -1)
    found = explain(result.centres, truth, metrics["hungarian"]["gate"], cloud.points, point_cluster,
                    [c.k for c in result.clusters], capture.roi.contains)
    empty = [m for m in found.missed if m["cause"] == "no_point"]
    if empty:
        rows = {int(k): j for j, k in enumerate(truth.ids)}
        pick = np.array([rows[m["id"]] for m in empty])
        field_, _, to_world = backend.field(capture)
        export = export_config(conf, capture)
        seen = probe_surfaces(field_, truth.centres[pick], truth.radii[pick].max(1), export, size.radius, to_world,
                              backend.device)
        for j, m in enumerate(empty):
            values = {k: round(float(v[j]), 4) for k, v in seen.items()}
            m["field"] = {**values, "verdict": surface_verdict(values["density"], values["fruit_prob_dense"], export)}
    counts = found.counts()
    verdicts = [m["field"]["verdict"] for m in empty]
    counts["no_point"] = {v: verdicts.count(v) for v in SURFACE_VERDICTS}
    return {**counts, "fruit": found.missed, "predictions": found.false}


def output_frame(capture: Capture, size: FruitSize) -> Similarity:
    """Working frame -> the frame of the run's files: the input frame, in metres when fruit.size_m was given."""
    if size.metres_per_unit is None:
        return capture.to_input
    return Similarity(size.metres_per_unit / capture.to_input.scale).compose(capture.to_input)


# --- outputs -----------------------------------------------------------------------------------
def write_clusters(path: Path, cloud: FruitCloud, result: CountResult, to_output: Similarity) -> None:
    """clusters.ply: the fruit cloud (output frame) coloured by cluster kind, with a per-point `cluster` index
    (-1: removed)."""
    labels, colours = cluster_colours(cloud, result)
    save_points(path, to_output.apply_points(cloud.points), colours, cluster=labels.astype(np.int32))


def cameras_record(capture: Capture, to_output: Similarity) -> dict:
    """cameras.json: every view's name and camera-to-world (OpenGL, as transforms.json) in the output frame,
    so a run made in any frame can be aligned to another set of cameras (fruitsplat-evaluate)."""
    c2w = opencv_to_opengl_c2w(capture.cameras.transformed(to_output).c2w)
    return {"convention": "opengl camera-to-world, the frame of fruits.csv",
            "frames": [{"name": n, "transform_matrix": m.tolist()} for n, m in zip(capture.names, c2w)]}


def fruits_table(result: CountResult, metrics: dict | None, capture: Capture, to_output: Similarity) -> list[dict]:
    """One row per counted fruit: centre (output frame), its cluster (the `cluster` index of clusters.ply) and
    that cluster's kind, and its truth match."""
    rows = []
    owners = [i for i, c in enumerate(result.clusters) for _ in range(c.k)]
    matched = {}
    if metrics is not None and capture.truth is not None:
        matched = match_map(result.centres, capture.truth, metrics["hungarian"]["gate"])
    for i, (x, y, z) in enumerate(to_output.apply_points(np.asarray(result.centres).reshape(-1, 3))):
        owner = owners[i] if i < len(owners) else None
        row = {"id": i, "x": float(x), "y": float(y), "z": float(z), "cluster": "" if owner is None else owner,
               "kind": "" if owner is None else result.clusters[owner].kind}
        if capture.truth is not None:
            row["truth_id"] = matched.get(i, "")
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict], header: list[str]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=header)
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())


def versions() -> dict:
    import torch

    import fruitsplat

    return {"fruitsplat": getattr(fruitsplat, "__version__", "dev"), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__}


def metrics_record(result: RunResult, conf) -> dict:
    h = (result.metrics or {}).get("hungarian")
    import torch

    return {
        "count": result.count.count,
        "truth": h["truth"] if h else None,
        "precision": h["precision"] if h else None,
        "recall": h["recall"] if h else None,
        "f1": h["f1"] if h else None,
        "metrics": result.metrics,
        "heldout": result.heldout,
        "segment": {"name": conf.segment.name, **result.masks},
        "kinds": result.count.kinds(),
        "count_params": plain(result.count.params),
        "export": plain(result.export_stats),
        "export_points": len(result.cloud),
        "stages": plain(result.stages),
        "seconds_total": sum(s.seconds for s in result.stages.values()),
        "peak_rss_mb": peak_rss_mb(),
        "backend": conf.backend.name,
        "preset": conf.backend.preset,
        "fit_steps": result.backend.cfg.steps,  # as planned for the views (Backend.plan)
        "device": str(result.backend.device),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "versions": versions(),
        "warnings": result.warnings,
        # metrics' lengths (gates, match distances) are in the working frame; `to_output` maps it to the files'
        "frame": {"working": "canonical" if result.capture.source.frame else "input",
                  "orientation": result.capture.source.frame,
                  "units": "metres" if result.size and result.size.metres_per_unit else "input",
                  "to_output": output_frame(result.capture, result.size).matrix().tolist() if result.size else None,
                  "roi": result.capture.roi.to_list()},  # working frame, [xmin, ymin, zmin, xmax, ymax, zmax]
        "fruit_size": result.size.summary() if result.size else None,
        "diagnosis": result.diagnosis,
    }


# --- the chain ---------------------------------------------------------------------------------
def clear_run_folder(out_dir: Path, keep: tuple[str, ...] = ()) -> None:
    """Remove an earlier run's outputs from `out_dir` (see RUN_FILES but `keep`), its metrics.json first."""
    for name in RUN_FILES:
        if name not in keep:
            (Path(out_dir) / name).unlink(missing_ok=True)


def run_pipeline(conf, out_dir: Path, recorder=None, progress: bool = True) -> RunResult:
    """Every stage in order; outputs land in `out_dir` (the Hydra run directory)."""
    import torch

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    clear_run_folder(out_dir, keep=("run.rrd",) if recorder is not None else ())  # the recorder is writing it
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    torch.manual_seed(conf.seed)
    stages: dict[str, StageRecord] = {}
    caught: list[str] = []

    def timed(name, fn, *args, **kwargs):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            value = fn(*args, **kwargs)
        for w in seen:  # shown to the user and kept in metrics.json
            caught.append(stage_warning(name, str(w.message)))
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
        before = stages[name].seconds if name in stages else 0.0  # a stage may run in two parts
        stages[name] = StageRecord(before + time.perf_counter() - t0, peak_rss_mb())
        return value

    dataset = timed("data", load_stage, conf)
    capture = timed("segment", segment_stage, dataset, conf, progress)
    segmented = capture.masks is not dataset.masks
    mask_scores = segment_scores(dataset, capture)
    if recorder is not None:
        recorder.capture(capture)
    cache = Path(conf.fit_cache_dir).expanduser() if conf.fit_cache_dir else None
    backend, heldout, reused = timed("fit", fit_stage, capture, conf, cache, recorder, progress,
                                     dataset.masks if segmented else None)
    stages["fit"].reused = reused
    backend.save(out_dir / "model.pt")
    backend.write_extras(out_dir)  # e.g. the splat's Gaussians for any 3DGS viewer
    size = timed("size", size_stage, backend, capture, conf)
    capture, cloud, stats, count = export_and_count(backend, capture, conf, size, timed)
    if size.source == "masks+depth":
        timed("size", cross_check_size, cloud, conf, size)
    metrics = timed("evaluate", evaluate_stage, count, capture, conf)
    diagnosis = timed("evaluate", diagnose_stage, count, cloud, capture, backend, conf, size, metrics)
    result = RunResult(capture, backend, cloud, stats, count, metrics, stages, heldout, out_dir, caught, mask_scores,
                       size, diagnosis)

    to_output = output_frame(capture, size)
    save_points(out_dir / "fruit_points.ply", to_output.apply_points(cloud.points), cloud.colors,
                fruit_prob=cloud.fruit_prob)
    write_clusters(out_dir / "clusters.ply", cloud, count, to_output)
    rows = fruits_table(count, metrics, capture, to_output)
    header = ["id", "x", "y", "z", "cluster", "kind"] + (["truth_id"] if capture.truth is not None else [])
    write_csv(out_dir / "fruits.csv", rows, header)
    write_json(out_dir / CAMERAS, cameras_record(capture, to_output))
    record = metrics_record(result, conf)
    if recorder is not None:
        recorder.result(result, record)
        recorder.close()  # run.rrd whole before metrics.json says the run is
    write_json(out_dir / METRICS, {"status": "complete", **record})  # last: see RUN_FILES
    return result


def summary(result: RunResult) -> str:
    """What a user reads at the end of a run."""
    lines = []
    m = (result.metrics or {}).get("hungarian")
    if m:
        lines.append(f"count        {result.count.count} (truth {m['truth']}): precision {m['precision']:.3f}, "
                     f"recall {m['recall']:.3f}, F1 {m['f1']:.3f}")
    else:
        lines.append(f"count        {result.count.count} (no ground truth)")
    if result.diagnosis:
        lines.append("missed       " + causes_line(result.diagnosis["missed"], result.diagnosis["no_point"]))
        lines.append("false        " + causes_line(result.diagnosis["false"]))
    params = result.count.params
    if params is not None and params.instance_views:
        lines.append(f"splits       {params.split_by_views} of {result.count.splits_tried()} chosen by the fruit "
                     f"instances of {params.instance_views} views (count.instances: {params.instance_source}); "
                     f"{params.kept_by_views} "
                     "clusters under the prune volume kept as one fruit the views see (count.keep_seen_share_*)")
    if result.masks:
        lines.append("masks        " + ", ".join(f"{k} {v:.3f}" for k, v in result.masks.items())
                     + " (segmenter vs the dataset's masks)")
    if result.size is not None:
        sz = result.size
        scale = result.capture.to_input.scale
        line = f"fruit size   radius {sz.radius * scale:.4g} input units ({sz.source}"
        if sz.blobs:
            line += f", {sz.blobs} mask blobs"
        if sz.cloud_radius is not None:
            line += f"; the cloud reads {sz.cloud_radius * scale:.4g}"
        lines.append(line + ")" + ("; outputs in metres" if sz.metres_per_unit else ""))
    if result.heldout:
        lines.append("held-out     " + ", ".join(f"{k} {v:.3f}" for k, v in result.heldout.items()))
    lines.append("stages       " + ", ".join(f"{k} {v.seconds:.1f} s" + (" (reused)" if v.reused else "")
                                             for k, v in result.stages.items()))
    lines.append(f"peak memory  {peak_rss_mb():.0f} MB")
    if result.out_dir is not None:
        lines.append(f"outputs      {result.out_dir}")
    return "\n".join(lines)
