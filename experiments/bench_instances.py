"""Finished runs' exported clouds counted with and without the views' fruit instances (count.instances).

    python experiments/bench_instances.py RUN_DIR [RUN_DIR ...] [--sources none auto] [--out instances]

Each run's capture and fruit_points.ply are loaded once (RUN_DIR/.hydra/overrides.yaml) and counted with each
`count.instances` source in turn; prints one line per count (F1, misses and false positives by cause, seconds)
and writes the table to results/<out>.md with the command and date. Nothing is fitted or exported again.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from datetime import date
from pathlib import Path

from fruitsplat.config import compose
from fruitsplat.evaluate import explain
from fruitsplat.pipeline import count_stage, evaluate_stage, known_size, load_stage
from saved_run import run_overrides, saved_cloud  # this folder, first on the path of a script

RESULTS = Path(__file__).parent / "results"


def causes(records: list[dict]) -> str:
    return ", ".join(f"{k} {v}" for k, v in Counter(r["cause"] for r in records).most_common())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--sources", nargs="+", default=["none", "auto"])
    parser.add_argument("--out", default="instances")
    args = parser.parse_args()
    rows = ["| run | scene | backend | instances | count / truth | P | R | F1 | missed | false | split by views | count s |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for run in args.runs:
        saved = run_overrides(run)
        capture = load_stage(compose("config", saved))  # count.instances does not change what is loaded
        cloud = saved_cloud(run, capture)
        for source in args.sources:
            conf = compose("config", [*saved, f"count.instances={source}"])
            start = time.perf_counter()
            result = count_stage(cloud, capture, conf, known_size(conf, capture))
            seconds = time.perf_counter() - start
            m = evaluate_stage(result, capture, conf)["hungarian"]
            found = explain(result.centres, capture.truth, m["gate"], cloud.points, result.labels,
                            [c.k for c in result.clusters], capture.roi.contains)
            p = result.params
            row = (f"| {run.name} | {conf.fruit.name} | {conf.backend.name} | {source} | {m['count']} / {m['truth']} "
                   f"| {m['precision']:.3f} | {m['recall']:.3f} | **{m['f1']:.3f}** | {causes(found.missed)} "
                   f"| {causes(found.false)} | {p.split_by_views} of {result.splits_tried()} "
                   f"| {seconds:.1f} |")
            print(row, flush=True)
            rows.append(row)
    RESULTS.mkdir(exist_ok=True)
    text = (f"# Counts with and without the views' fruit instances\n\n`python experiments/bench_instances.py "
            f"{' '.join(sys.argv[1:])}` on {date.today()}\n\n" + "\n".join(rows) + "\n")
    (RESULTS / f"{args.out}.md").write_text(text)


if __name__ == "__main__":
    main()
