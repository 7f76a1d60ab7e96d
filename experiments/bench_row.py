"""Orchard rows end to end: `fruitsplat-row` on synthetic hedgerows, per backend and seed; row F1, the worst tree's
count error, fruit counted in two cells, time per tree and in all, peak memory of a tree's job.

    python experiments/bench_row.py [--backends splat oracle] [--seeds 1] [--trees 6] [--name row] [overrides ...]

Writes experiments/results/<name>.md and .json. Overrides go to every run. With several --trees, the table ends
with the least-squares slope and intercept of the total time against the number of trees (is it linear?).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path


def one_row(backend: str, seed: int, trees: int, overrides: list[str], out: Path) -> dict:
    run_dir = out / f"{backend}-seed{seed}-trees{trees}"
    cmd = ["fruitsplat-row", f"backend={backend}", f"scene.seed={seed}", f"scene.row.trees={trees}", "record=false",
           f"hydra.run.dir={run_dir}", *overrides]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    m = json.loads((run_dir / "metrics.json").read_text())
    peaks = [json.loads(p.read_text()).get("peak_rss_mb") for p in sorted((run_dir / "trees").glob("*/metrics.json"))]
    e = m.get("evaluation") or {}
    return {"count": m["count"], "truth": m["truth"], "precision": m["precision"], "recall": m["recall"], "f1": m["f1"],
            "trees": m["trees"], "failed": len(m["failed"]), "layout": m["layout"],
            "max_tree_count_error": e.get("max_tree_count_error"),
            "duplicates_across_cells": e.get("duplicates_across_cells"), "duplicates_share": e.get("duplicates_share"),
            "per_tree": [(t["count"], t["truth"]) for t in e.get("trees", [])],
            "tree_seconds": list(m["tree_seconds"].values()), "wall_s": wall,
            "peak_rss_mb_per_job": max(p for p in peaks if p is not None) if peaks else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--backends", nargs="+", default=["splat", "oracle"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1])
    ap.add_argument("--trees", nargs="+", type=int, default=[6])
    ap.add_argument("--name", default="row")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends:
            for seed in args.seeds:
                for trees in args.trees:
                    r = one_row(backend, seed, trees, args.overrides, Path(tmp))
                    rows[f"{backend} seed {seed}, {trees} trees"] = {**r, "n_trees": trees}
                    print(backend, seed, trees, r, flush=True)
                write(rows, args)  # after every row, so a long benchmark keeps what it measured


def write(rows: dict, args) -> None:
    command = "python " + " ".join(sys.argv)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps({"date": date.today().isoformat(), "command": command,
                                                            "results": rows}, indent=2) + "\n")
    lines = ["# fruitsplat-row on synthetic hedgerows (scene=row_apple, cameras=row_walk)\n",
             f"Date: {date.today().isoformat()}  \nCommand: `{command}`  \nMachine: 2 CPU cores (shared); trees run "
             "one after another (the default launcher); one run each.\n",
             "| run | count | truth | precision | recall | F1 | worst tree count error | counted in two cells | "
             "per tree (count/truth) | s per tree (median) | total s | peak MB of a job |", "|" + " --- |" * 12]
    for name, r in rows.items():
        secs = sorted(s for s in r["tree_seconds"] if s is not None)
        median = secs[len(secs) // 2] if secs else float("nan")
        per_tree = ", ".join(f"{c}/{t}" for c, t in r["per_tree"])
        lines.append(f"| {name} | {r['count']} | {r['truth']} | {r['precision']:.3f} | {r['recall']:.3f} | "
                     f"{r['f1']:.3f} | {100 * (r['max_tree_count_error'] or 0):.1f}% | {r['duplicates_across_cells']} | "
                     f"{per_tree} | {median:.0f} | {r['wall_s']:.0f} | {r['peak_rss_mb_per_job']:.0f} |"
                     + (f" {r['failed']} trees failed" if r["failed"] else ""))
    if len(args.trees) > 1:
        import numpy as np

        for backend in args.backends:
            mine = [r for name, r in rows.items() if name.startswith(backend + " ")]
            if len(mine) >= 2:
                slope, intercept = np.polyfit([r["n_trees"] for r in mine], [r["wall_s"] for r in mine], 1)
                lines.append(f"\n{backend}: total time = {intercept:.0f} s + {slope:.1f} s per tree (least squares "
                             f"over {len(mine)} rows)")
    (args.out / f"{args.name}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
