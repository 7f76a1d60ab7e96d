"""A finished run (any frame) + a dataset with ground truth -> the run's metrics against that truth.

A run made from photos through SfM lives in SfM's frame; the truth of a synthetic capture (or of a
surveyed real tree) lives in another. The two share their cameras: the run writes each view's pose
(`cameras.json`), the truth folder has the true poses, matched by image name. The similarity between the
frames is the least-squares fit of the camera centres (Umeyama); the run's fruit centres are mapped
through it and scored with the same metrics as a synthetic run (`fruitsplat.evaluate`).

    fruitsplat-evaluate RUN_DIR TRUTH_DIR     ->  RUN_DIR/evaluation.json

A row's run folder (row.json, from fruitsplat-row) is scored per tree and for the row (fruitsplat.row.evaluate).
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fruitsplat.capture import ROI
from fruitsplat.errors import DatasetError, FruitsplatError
from fruitsplat.evaluate import causes_line, evaluate, explain, truth_radius
from fruitsplat.frames import Similarity, opengl_to_opencv_c2w
from fruitsplat.io.images import write_json
from fruitsplat.io.nerfstudio import load_json, read_fruits

TRUE_CAMERAS = ("cameras_true.json", "transforms.json")  # first found: the truth folder's camera poses
TRUE_SCENES = ("scene_true.json", "scene.json")  # first found: its fruit radius
EVALUATION = "evaluation.json"


def _frames_json(path: Path, what: str) -> dict:
    """A transforms.json-like file: the loader's checks (exists, JSON, an object), then a 'frames' list."""
    data = load_json(path)
    if not isinstance(data.get("frames"), list):
        raise DatasetError(f"{path}: expected {what} with a list under 'frames'")
    return data


def camera_centres(meta: dict, path: Path) -> dict[str, np.ndarray]:
    """Image stem -> camera centre (3,), from a transforms.json-like {"frames": [...]} (file_path or name)."""
    out = {}
    for i, frame in enumerate(meta.get("frames") or []):
        name = frame.get("name") or frame.get("file_path")
        if name is None or "transform_matrix" not in frame:
            raise DatasetError(f"{path} frame {i}: needs 'file_path' (or 'name') and 'transform_matrix'")
        c2w = opengl_to_opencv_c2w(np.asarray(frame["transform_matrix"], dtype=np.float64))
        out[Path(name).stem] = c2w[:3, 3]
    return out


def read_truth(truth_dir: Path):
    """(Truth, fruit radius, true camera centres by image stem) of a dataset folder."""
    fruits_path = truth_dir / "fruits.json"
    truth = read_fruits(fruits_path)
    if not len(truth.ids):
        raise DatasetError(f"{fruits_path}: the list under 'fruits' is empty")
    scene_path = next((truth_dir / n for n in TRUE_SCENES if (truth_dir / n).is_file()), None)
    nominal = (load_json(scene_path).get("fruit") or {}).get("radius") if scene_path is not None else None
    radius = truth_radius(truth, nominal)
    cam_path = next((truth_dir / n for n in TRUE_CAMERAS if (truth_dir / n).is_file()), None)
    if cam_path is None:
        raise DatasetError(f"{truth_dir}: no true camera poses ({' or '.join(TRUE_CAMERAS)})")
    return truth, radius, camera_centres(_frames_json(cam_path, "camera frames"), cam_path)


def read_run(run_dir: Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """Fruit centres (K, 3) and their cluster indices (K,) (None where fruits.csv has no `cluster` column) from
    fruits.csv, and camera centres by image stem from cameras.json, both in the run's output frame."""
    csv_path = run_dir / "fruits.csv"
    if not csv_path.is_file():
        raise DatasetError(f"{csv_path}: file not found; expected a finished fruitsplat run folder")
    with csv_path.open() as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    try:
        centres = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows])
        # a run that counted nothing still has the column, and its misses still have causes
        has_clusters = "cluster" in (reader.fieldnames or ()) and all(r["cluster"] != "" for r in rows)
        clusters = np.array([int(r["cluster"]) for r in rows], np.int64) if has_clusters else None
    except (KeyError, ValueError) as e:
        raise DatasetError(f"{csv_path}: expected columns x, y, z (and cluster) with numbers ({e})") from None
    cam_path = run_dir / "cameras.json"
    return (centres.reshape(-1, 3), clusters,
            camera_centres(_frames_json(cam_path, "the run's cameras.json"), cam_path))


@dataclass
class CountedCloud:
    """The counter's view of a finished run, read back from its files."""

    points: np.ndarray  # (M, 3) the exported fruit cloud, the run's output frame
    point_cluster: np.ndarray  # (M,) each point's cluster index, -1: removed as an outlier or noise
    cluster_k: list[int]  # fruit each cluster counted (0: pruned)
    roi: ROI  # the run's ROI, in its working frame
    to_output: Similarity  # the run's working frame -> its output frame


def read_counted_cloud(run_dir: Path, fruit_cluster: np.ndarray | None) -> CountedCloud:
    """clusters.ply, the counted fruit's clusters (fruits.csv) and the ROI and frame of metrics.json; a
    DatasetError names what is missing (runs written before these files held it have no causes)."""
    from fruitsplat.deps import open3d

    ply, metrics_path = run_dir / "clusters.ply", run_dir / "metrics.json"
    if fruit_cluster is None:
        raise DatasetError(f"{run_dir / 'fruits.csv'}: no 'cluster' column")
    if not ply.is_file():
        raise DatasetError(f"{ply}: file not found")
    frame = load_json(metrics_path).get("frame") or {}
    if frame.get("roi") is None or frame.get("to_output") is None:
        raise DatasetError(f"{metrics_path}: no 'frame' with 'roi' and 'to_output'")
    pc = open3d().t.io.read_point_cloud(str(ply))
    if "cluster" not in pc.point:
        raise DatasetError(f"{ply}: no per-point 'cluster' property")
    points = pc.point.positions.numpy().astype(np.float64).reshape(-1, 3)
    labels = pc.point.cluster.numpy().astype(np.int64).ravel()
    n_clusters = max(int(labels.max(initial=-1)), int(fruit_cluster.max(initial=-1))) + 1
    if len(fruit_cluster) and np.any(np.diff(fruit_cluster) < 0):
        raise DatasetError(f"{run_dir / 'fruits.csv'}: rows are not in the order of their clusters")
    try:
        roi = ROI.from_list(frame["roi"])
        to_output = Similarity.from_matrix(np.asarray(frame["to_output"], np.float64))
    except ValueError as e:
        raise DatasetError(f"{metrics_path}: frame: {e}") from None
    return CountedCloud(points, labels, np.bincount(fruit_cluster, minlength=n_clusters).tolist(), roi, to_output)


def explain_aligned(run: CountedCloud, to_truth: Similarity, centres: np.ndarray, truth, gate: float) -> dict:
    """A cause for every missed truth fruit and false prediction (evaluate.explain), in the truth's frame.
    Fruit with no exported point near them are not probed further: that needs the run's field and data."""
    to_working = run.to_output.inverse().compose(to_truth.inverse())  # truth frame -> the run's working frame
    found = explain(centres, truth, gate, to_truth.apply_points(run.points), run.point_cluster, run.cluster_k,
                    lambda p: run.roi.contains(to_working.apply_points(p)))
    return {**found.counts(), "fruit": found.missed, "predictions": found.false}


def fit_to_truth(run_cams: dict, true_cams: dict, run_dir: Path, truth_dir: Path) -> tuple[Similarity, dict]:
    """The similarity taking the run's camera centres onto the true ones (matched by image stem), and how well."""
    names = sorted(set(run_cams) & set(true_cams))
    if len(names) < 3:
        raise DatasetError(f"{run_dir}: only {len(names)} of the run's {len(run_cams)} views match a true camera "
                           f"by image name in {truth_dir}; need at least 3")
    src = np.stack([run_cams[n] for n in names])
    dst = np.stack([true_cams[n] for n in names])
    try:
        sim = Similarity.fit(src, dst)
    except ValueError as e:
        raise DatasetError(f"{run_dir}: cannot align the run's cameras to the truth's: {e}") from None
    residual = np.linalg.norm(sim.apply_points(src) - dst, axis=1)
    spread = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
    rms = float(np.sqrt((residual**2).mean()))
    return sim, {"views": len(names), "run_views": len(run_cams), "scale": sim.scale, "to_truth": sim.matrix().tolist(),
                 "rms_residual": rms, "max_residual": float(residual.max()), "rms_residual_relative": rms / spread}


def align_and_evaluate(run_dir: str | Path, truth_dir: str | Path) -> dict:
    """The run's metrics against the truth folder's fruit, after aligning the run's cameras to the true ones;
    written to RUN_DIR/evaluation.json and returned."""
    run_dir, truth_dir = Path(run_dir), Path(truth_dir)
    truth, radius, true_cams = read_truth(truth_dir)
    centres, fruit_cluster, run_cams = read_run(run_dir)
    sim, alignment = fit_to_truth(run_cams, true_cams, run_dir, truth_dir)
    metrics = evaluate(sim.apply_points(centres), truth, radius)
    h = metrics["hungarian"]
    try:
        diagnosis = explain_aligned(read_counted_cloud(run_dir, fruit_cluster), sim, sim.apply_points(centres),
                                    truth, h["gate"])
        unexplained = None
    except DatasetError as e:
        diagnosis, unexplained = None, str(e)
    out = {"count": h["count"], "truth": h["truth"], "precision": h["precision"], "recall": h["recall"],
           "f1": h["f1"], "metrics": metrics, "diagnosis": diagnosis, "diagnosis_unavailable": unexplained,
           "alignment": alignment, "truth_dir": str(truth_dir.resolve()), "fruit_radius": radius}
    write_json(run_dir / EVALUATION, out)
    return out


def score_row_folder(row_dir: str | Path, truth_dir: str | Path) -> dict:
    """A finished row (any frame) against a truth folder: its cameras aligned to the true ones by image name, then
    scored per tree and for the row."""
    from fruitsplat.row.evaluate import evaluate_row, read_row_run

    row_dir, truth_dir = Path(row_dir), Path(truth_dir)
    _, radius, true_cams = read_truth(truth_dir)
    cam_path = row_dir / "cameras.json"
    run_cams = camera_centres(_frames_json(cam_path, "the row's cameras.json"), cam_path)
    sim, alignment = fit_to_truth(run_cams, true_cams, row_dir, truth_dir)
    centres, tree_index, trunks = read_row_run(row_dir)
    scores = evaluate_row(sim.apply_points(centres), tree_index, sim.apply_points(trunks), truth_dir, radius)
    return {**{k: scores[k] for k in ("count", "truth", "precision", "recall", "f1")}, "evaluation": scores,
            "alignment": alignment, "truth_dir": str(truth_dir.resolve()), "fruit_radius": radius}


def evaluate_row_folder(row_dir: str | Path, truth_dir: str | Path) -> dict:
    """`fruitsplat-evaluate ROW_DIR TRUTH_DIR`: score_row_folder, written to ROW_DIR/evaluation.json."""
    out = score_row_folder(row_dir, truth_dir)
    write_json(Path(row_dir) / EVALUATION, out)
    return out


def per_tree_table(record: dict) -> str:
    """What fruitsplat-evaluate prints for a row: a line per tree and the row's totals."""
    e = record["evaluation"]
    lines = ["tree  count  truth  precision  recall     F1   count error"]
    for t in e["trees"]:
        err = "" if t["count_error"] is None else f"{100 * t['count_error']:+.1f}%"
        f1 = "" if t["f1"] is None else f"{t['f1']:.3f}"
        p = "" if t["precision"] is None else f"{t['precision']:.3f}"
        r = "" if t["recall"] is None else f"{t['recall']:.3f}"
        lines.append(f"{t['tree']:>4}  {t['count']:>5}  {t['truth']:>5}  {p:>9}  {r:>6}  {f1:>5}  {err:>11}")
    lines.append(f"row   {e['count']:>5}  {e['truth']:>5}  {e['precision']:.3f}      {e['recall']:.3f}   {e['f1']:.3f}"
                 f"   ({e['duplicates_across_cells']} counted in two cells)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Score a fruitsplat run made in any frame against a dataset with "
                                 "ground truth (fruits.json + true cameras), aligning the cameras by image name.")
    ap.add_argument("run_dir", type=Path, help="a finished run folder (fruits.csv, cameras.json), or a row's")
    ap.add_argument("truth_dir", type=Path, help="a dataset folder with fruits.json and the true cameras")
    args = ap.parse_args(argv)
    if (args.run_dir / "row.json").is_file():
        try:
            r = evaluate_row_folder(args.run_dir, args.truth_dir)
        except FruitsplatError as e:
            print(f"fruitsplat-evaluate: error: {e}", file=sys.stderr)
            sys.exit(2)
        print(per_tree_table(r))
        print(f"written      {args.run_dir / EVALUATION}")
        return
    try:
        r = align_and_evaluate(args.run_dir, args.truth_dir)
    except FruitsplatError as e:
        print(f"fruitsplat-evaluate: error: {e}", file=sys.stderr)
        sys.exit(2)
    a = r["alignment"]
    print(f"count        {r['count']} (truth {r['truth']}): precision {r['precision']:.3f}, recall {r['recall']:.3f}, "
          f"F1 {r['f1']:.3f}")
    d = r["diagnosis"]
    if d is not None:
        print("missed       " + causes_line(d["missed"]))
        print("false        " + causes_line(d["false"]))
    else:
        print(f"causes       not available: {r['diagnosis_unavailable']}")
    print(f"alignment    {a['views']} views, scale {a['scale']:.4g}, camera residual rms {a['rms_residual']:.3g} "
          f"({100 * a['rms_residual_relative']:.2f}% of the cameras' spread), max {a['max_residual']:.3g}")
    print(f"written      {args.run_dir / EVALUATION}")


if __name__ == "__main__":
    main()
