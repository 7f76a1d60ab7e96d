"""Finished runs' fruit clouds counted with each source of the views' fruit instances (count.instances).

    python experiments/bench_instances.py RUN_DIR [RUN_DIR ...] [--sources none auto] [--export]
        [--set KEY=VALUE ...] [--out instances]

Each run's capture is loaded once (RUN_DIR/.hydra/overrides.yaml) and its cloud counted with each source in turn;
a source may carry count overrides after colons (`masks:instance_core=0.85`). The cloud is the run's
fruit_points.ply, or with --export the run's model.pt exported again with today's code (what the count of a run
made today would read). `--set` overrides apply to every run, in place of the run's own for the same key. A
synthetic run is scored against its dataset's truth; a run on photos (RUN_DIR/evaluation.json from
`fruitsplat-evaluate`) against its truth folder through that file's alignment. Prints one line per count (F1,
misses and false positives by cause, seconds) and writes the table to
results/<out>.md with the command and date.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from datetime import date
from pathlib import Path

import numpy as np

from fruitsplat.align import read_truth
from fruitsplat.backends import make_backend
from fruitsplat.config import compose
from fruitsplat.errors import ConfigError
from fruitsplat.evaluate import evaluate, explain, truth_radius
from fruitsplat.frames import Similarity
from fruitsplat.pipeline import count_stage, export_stage, known_size, load_stage, segment_stage, size_stage
from saved_run import run_overrides, saved_cloud  # this folder, first on the path of a script

RESULTS = Path(__file__).parent / "results"


def causes(records: list[dict]) -> str:
    return ", ".join(f"{k} {v}" for k, v in Counter(r["cause"] for r in records).most_common())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--sources", nargs="+", default=["none", "auto"])
    parser.add_argument("--export", action="store_true", help="export the run's model.pt again with today's code")
    parser.add_argument("--set", nargs="*", default=[], help="overrides of every count (and of the export)")
    parser.add_argument("--out", default="instances")
    args = parser.parse_args()
    rows = ["| run | scene | backend | instances | count / truth | P | R | F1 | missed | false | split by views | count s |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for run in args.runs:
        keys = {o.split("=")[0].lstrip("+~") for o in args.set}
        saved = [*(o for o in run_overrides(run) if o.split("=")[0].lstrip("+~") not in keys), *args.set]
        conf = compose("config", saved)
        capture = segment_stage(load_stage(conf), conf, progress=False)  # the masks are what `masks` cuts
        if args.export:
            backend = make_backend(conf.backend, conf.device).load(run / "model.pt")
            size = size_stage(backend, capture, conf)
            cloud, _ = export_stage(backend, capture, conf, size)
        else:
            cloud, size = saved_cloud(run, capture), known_size(conf, capture)
        photo = json.loads((run / "evaluation.json").read_text()) if (run / "evaluation.json").is_file() else None
        if photo is not None:  # centres into the truth's frame, where the truth's own gate applies
            to_truth = Similarity.from_matrix(np.asarray(photo["alignment"]["to_truth"])).compose(capture.to_input)
            truth, radius, _ = read_truth(Path(photo["truth_dir"]))
        elif capture.truth is None:
            print(f"{run.name}: no truth to score against (a synthetic dataset's, or RUN_DIR/evaluation.json)")
            continue
        else:
            to_truth, truth = Similarity(), capture.truth
            radius = capture.fruit.radius if capture.fruit is not None else None
        for source in args.sources:
            name, *extra = source.split(":")
            conf = compose("config", [*saved, f"count.instances={name}", *(f"count.{e}" for e in extra)])
            start = time.perf_counter()
            try:
                result = count_stage(cloud, capture, conf, size)
            except ConfigError as e:  # a source this dataset has not (instance maps of photos)
                print(f"{run.name} {source}: {e}", flush=True)
                continue
            seconds = time.perf_counter() - start
            centres = to_truth.apply_points(np.asarray(result.centres).reshape(-1, 3))
            m = evaluate(centres, truth, truth_radius(truth, radius))["hungarian"]
            found = explain(centres, truth, m["gate"], to_truth.apply_points(cloud.points), result.labels,
                            [c.k for c in result.clusters],
                            lambda p: capture.roi.contains(to_truth.inverse().apply_points(p)))
            p = result.params
            row = (f"| {run.name} | {conf.fruit.name} | {conf.backend.name} | {source} | {m['count']} / {m['truth']} "
                   f"| {m['precision']:.3f} | {m['recall']:.3f} | **{m['f1']:.3f}** | {causes(found.missed)} "
                   f"| {causes(found.false)} | {p.split_by_views} of {result.splits_tried()} "
                   f"| {seconds:.1f} |")
            print(row, flush=True)
            rows.append(row)
    RESULTS.mkdir(exist_ok=True)
    text = (f"# Counts with each source of the views' fruit instances\n\n`python experiments/bench_instances.py "
            f"{' '.join(sys.argv[1:])}` on {date.today()}\n\n" + "\n".join(rows) + "\n")
    (RESULTS / f"{args.out}.md").write_text(text)


if __name__ == "__main__":
    main()
