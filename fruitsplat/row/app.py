"""`fruitsplat-row`: a row's photos (or a synthetic row) -> row.json, one fitted run folder per tree, and the row's
count per tree (trees.csv, fruits.csv, metrics.json, counts.png, run.rrd).

The trees run as one Hydra multirun of `fruitsplat` jobs (`row.tree=0,1,...`), so whatever launcher the command
names runs them: one after another by default, in parallel on this machine with `hydra/launcher=joblib`, on a
cluster with `hydra/launcher=submitit_slurm`. A tree whose folder holds a finished run of the same job is not run
again; a tree that fails leaves failed.json and the others go on.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from fruitsplat.config import conf_dir, register_configs
from fruitsplat.row.layout import LAYOUT, RowLayout, find_layout, read_layout, write_layout
from fruitsplat.row.evaluate import TRUE_ROW
from fruitsplat.row.merge import TREES, RowCount, merge_trees, read_tree_run, tree_folder

LAYOUT_LONG_SIDE = 64  # pixels: the layout needs the cameras and points, not the photos; tiny images keep it cheap
JOB_RECORD = "row_job.json"  # in a tree's folder: the job it ran, so a rerun of the row can skip it
ROW_KEYS = ("row.layout", "row.tree")  # set per job by this command, never passed through
LAUNCHER = ("hydra/launcher", "hydra.launcher")  # overrides that say where the jobs run, not what they compute


def layout_capture(conf):
    """The whole dataset at a tiny working size in its own frame: the cameras, sparse points and truth."""
    from fruitsplat.io import load_capture
    from fruitsplat.row.job import in_own_frame

    data = replace(in_own_frame(conf.data), resolution=LAYOUT_LONG_SIDE, downscale=1)
    return load_capture(data, conf.scene, conf.cameras, conf.render)


def job_overrides(task: list[str], hydra_overrides: list[str]) -> list[str]:
    """The row command's overrides as each tree job gets them: its own config choices, and the launcher's."""
    own = [o for o in task if o.split("=", 1)[0].lstrip("+~") not in ROW_KEYS]
    launcher = [o for o in hydra_overrides if o.startswith(LAUNCHER)]
    return own + launcher


def job_key(overrides: list[str], layout: RowLayout, tree_id: int) -> str:
    """What a tree's job computes from: its config overrides (not the launcher, which only says where it runs) and
    its part of the layout."""
    from fruitsplat.cache import digest

    tree = layout.tree(tree_id)
    config = sorted(o for o in overrides if not o.startswith(LAUNCHER))
    return digest({"overrides": config, "tree": vars(tree), "to_row": layout.to_row.matrix().tolist()})


def finished(row_dir: Path, tree_id: int, key: str) -> bool:
    folder = tree_folder(row_dir, tree_id)
    try:
        record = json.loads((folder / JOB_RECORD).read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    return record.get("key") == key and metrics.get("status") == "complete"


def launch_trees(row_dir: Path, layout_path: Path, tree_ids: list[int], overrides: list[str]) -> int:
    """One multirun of `fruitsplat --config-name row` over the trees; returns its exit status."""
    cmd = [sys.executable, "-m", "fruitsplat", "--config-name", "row", "--multirun", *overrides,
           f"row.layout={layout_path}", f"row.tree={','.join(map(str, tree_ids))}",
           f"hydra.sweep.dir={row_dir / TREES}", "hydra.sweep.subdir=tree_${row.tree}"]
    print(f"trees        running {len(tree_ids)}: {' '.join(map(str, tree_ids))}", flush=True)
    return subprocess.run(cmd, check=False).returncode


def row_outputs(row_dir: Path, layout: RowLayout, merged: RowCount, runs, capture, seconds: float) -> dict:
    """cameras.json, trees.csv, fruits.csv, counts.png and metrics.json of the row (scored when the dataset has a
    row's truth); returns metrics.json's content."""
    from fruitsplat.frames import Similarity
    from fruitsplat.io.images import write_json
    from fruitsplat.pipeline import CAMERAS, cameras_record, write_csv
    from fruitsplat.row.plot import counts_plot

    to_input = layout.to_row.inverse()
    trunks_in = to_input.apply_points(np.array([t.trunk for t in layout.trees]))
    counts = [int((merged.tree == t.id).sum()) for t in layout.trees]
    write_json(row_dir / CAMERAS, cameras_record(capture, Similarity()))
    fruit_in = to_input.apply_points(merged.centres)
    write_csv(row_dir / "fruits.csv", [{"id": i, "x": p[0], "y": p[1], "z": p[2], "tree": int(t)}
                                       for i, (p, t) in enumerate(zip(fruit_in, merged.tree))],
              ["id", "x", "y", "z", "tree"])
    rows = [{"tree": t.id, "x": trunks_in[k, 0], "y": trunks_in[k, 1], "z": trunks_in[k, 2], "count": counts[k]}
            for k, t in enumerate(layout.trees)]
    write_csv(row_dir / "trees.csv", rows, ["tree", "x", "y", "z", "count"])
    truth_dir = Path(capture.source.path)
    scored = None
    if (truth_dir / TRUE_ROW).is_file():
        from fruitsplat.align import score_row_folder

        scored = score_row_folder(row_dir, truth_dir)
        for row, s in zip(rows, scored["evaluation"]["trees"]):
            row.update(truth=s["truth"], precision=s["precision"], recall=s["recall"], f1=s["f1"])
        write_csv(row_dir / "trees.csv", rows, ["tree", "x", "y", "z", "count", "truth", "precision", "recall", "f1"])
    counts_plot(row_dir / "counts.png", [t.id for t in layout.trees], counts,
                [s["truth"] for s in scored["evaluation"]["trees"]] if scored else None)
    failed = [{"tree": r.id, "status": r.status, "error": r.error} for r in runs if r.status != "complete"]
    record = {"status": "complete" if not failed else "partial", "count": len(merged.centres),
              "trees": len(layout.trees), "layout": layout.found_from, "failed": failed,
              "removed_as_counted_twice": merged.removed_twice, "fruit_radius": merged.radius,
              "tree_seconds": {r.id: r.seconds for r in runs}, "seconds_total": seconds,
              "truth": None, "precision": None, "recall": None, "f1": None}
    if scored is not None:
        record.update({k: scored[k] for k in ("truth", "precision", "recall", "f1")}, evaluation=scored["evaluation"],
                      alignment=scored["alignment"])
    write_json(row_dir / "metrics.json", record)
    return record


def run_row(cfg: DictConfig, row_dir: Path, task: list[str], hydra_overrides: list[str]) -> dict:
    from fruitsplat.cache import configure_locks
    from fruitsplat.io.images import write_json
    from fruitsplat.validate import validate_config

    start = time.perf_counter()
    conf = OmegaConf.to_object(cfg)
    validate_config(conf)
    configure_locks(conf.lock_wait_s)
    row_dir.mkdir(parents=True, exist_ok=True)
    (row_dir / "metrics.json").unlink(missing_ok=True)
    capture = layout_capture(conf)
    layout = read_layout(conf.row.layout) if conf.row.layout else find_layout(
        capture.cameras, capture.points, capture.names, conf.row)
    layout_path = row_dir / LAYOUT
    if not conf.row.layout or Path(conf.row.layout).resolve() != layout_path.resolve():
        write_layout(layout, layout_path)
    print(f"row          {len(layout.trees)} trees (from {layout.found_from}), {len(capture)} views; "
          f"{len(layout.dropped)} at the ends left out (too few views)", flush=True)
    overrides = job_overrides(task, hydra_overrides)
    keys = {t.id: job_key(overrides, layout, t.id) for t in layout.trees}
    todo = [t.id for t in layout.trees if not finished(row_dir, t.id, keys[t.id])]
    if todo:
        for t in todo:
            (tree_folder(row_dir, t) / "failed.json").unlink(missing_ok=True)
        launch_trees(row_dir, layout_path, todo, overrides)
    runs = [read_tree_run(row_dir, t.id) for t in layout.trees]
    for r in runs:
        if r.status == "complete":
            write_json(tree_folder(row_dir, r.id) / JOB_RECORD, {"key": keys[r.id]})
    merged = merge_trees(layout, runs)
    record = row_outputs(row_dir, layout, merged, runs, capture, time.perf_counter() - start)
    if conf.record:
        from fruitsplat.row.plot import record_row

        record_row(row_dir / "run.rrd", layout, merged, capture, runs, row_dir)
    print(row_summary(record, runs, row_dir))
    return record


def row_summary(record: dict, runs, row_dir: Path) -> str:
    lines = []
    if record.get("f1") is not None:
        e = record["evaluation"]
        lines.append(f"count        {record['count']} (truth {record['truth']}): precision {record['precision']:.3f}, "
                     f"recall {record['recall']:.3f}, F1 {record['f1']:.3f}; {e['duplicates_across_cells']} counted "
                     f"in two cells; worst tree count off by {100 * (e['max_tree_count_error'] or 0):.1f}%")
    else:
        lines.append(f"count        {record['count']} (no ground truth)")
    lines.append(f"trees        {record['trees']}, " + ", ".join(
        f"{r.id}: {'failed' if r.status != 'complete' else 'ok'}" for r in runs))
    for f in record["failed"]:
        lines.append(f"failed       tree {f['tree']}: {f['error']}")
    lines.append(f"outputs      {row_dir} (trees.csv, fruits.csv, counts.png, row.json, trees/)")
    return "\n".join(lines)


register_configs()


@hydra.main(version_base=None, config_path=str(conf_dir()), config_name="row")
def _hydra_row(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from fruitsplat.app import one_line_errors

    with one_line_errors():
        hc = HydraConfig.get()
        record = run_row(cfg, Path(hc.runtime.output_dir), list(hc.overrides.task), list(hc.overrides.hydra))
        if record["failed"]:
            sys.exit(3)


def main() -> None:
    """`fruitsplat-row`: count a row of trees, one job per tree (see conf/row.yaml)."""
    _hydra_row()
