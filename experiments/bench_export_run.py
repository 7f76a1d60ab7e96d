"""Export + count seconds on a finished run's fitted model, with each given splat query kernel in turn.

    python experiments/bench_export_run.py RUN_DIR [--kernels torch c] [--repeats 3] [--tag NAME] [overrides ...]

Loads RUN_DIR/model.pt with the run's own overrides (RUN_DIR/.hydra/overrides.yaml), then per repeat runs the
export and the count once per kernel (`backend.kernel`, alternating, so drifting load hits both alike) and
prints one line per run. Reports the medians, the new/old ratio, and whether the kernels' clouds and counts agree.
Writes experiments/results/export_count[_NAME].md. The NeRF has no query kernel: give `--kernels auto`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.config import compose
from fruitsplat.pipeline import count_stage, evaluate_stage, export_stage, load_stage, segment_stage, size_stage

RESULTS = Path(__file__).parent / "results"


def one_run(run: Path, conf, capture, size):
    backend = make_backend(conf.backend, conf.device).load(run / "model.pt")  # with conf's query settings
    t0 = time.perf_counter()
    cloud, _ = export_stage(backend, capture, conf, size)
    t1 = time.perf_counter()
    result = count_stage(cloud, capture, conf, size)
    t2 = time.perf_counter()
    f1 = (evaluate_stage(result, capture, conf) or {}).get("hungarian", {}).get("f1")
    return {"export_s": t1 - t0, "count_s": t2 - t1, "total_s": t2 - t0, "points": len(cloud), "count": result.count,
            "f1": f1, "cloud": cloud.points}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--kernels", nargs="+", default=["torch", "c"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default="")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    saved = [o for o in OmegaConf.load(args.run / ".hydra" / "overrides.yaml") if not o.startswith("hydra.")]
    base = [*saved, *args.overrides, "export.progress=false"]
    conf = compose("config", base)
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    capture = segment_stage(load_stage(conf), conf, progress=False)
    size = size_stage(make_backend(conf.backend, conf.device).load(args.run / "model.pt"), capture, conf)
    confs = {k: conf if k == "auto" else compose("config", [*base, f"backend.kernel={k}"]) for k in args.kernels}
    runs: dict[str, list[dict]] = {k: [] for k in args.kernels}
    for rep in range(args.repeats):
        for k in args.kernels:
            r = one_run(args.run, confs[k], capture, size)
            runs[k].append(r)
            print(f"repeat {rep} kernel {k}: export {r['export_s']:.1f} s, count {r['count_s']:.1f} s, total "
                  f"{r['total_s']:.1f} s, {r['points']} points, count {r['count']}, F1 {r['f1']:.4f}", flush=True)
    med = {k: {m: statistics.median(r[m] for r in runs[k]) for m in ("export_s", "count_s", "total_s")}
           for k in args.kernels}
    first, last = args.kernels[0], args.kernels[-1]
    same_cloud = all(np.array_equal(runs[first][0]["cloud"], runs[k][0]["cloud"]) for k in args.kernels)
    n_diff = {k: int(len(np.setxor1d(runs[first][0]["cloud"].view("f8,f8,f8").ravel(),
                                      runs[k][0]["cloud"].view("f8,f8,f8").ravel()))) for k in args.kernels}
    lines = [f"# Export + count by splat query kernel{f': {args.tag}' if args.tag else ''}", "",
             f"Date: {date.today()}  ",
             f"Command: `python experiments/bench_export_run.py {' '.join(sys.argv[1:])}`  ",
             f"Machine: {torch.get_num_threads()} CPU threads. Model: `{args.run}` ({conf.backend.name}, fruit "
             f"{conf.fruit.name}); {args.repeats} repeats, kernels alternating.", "",
             "| kernel | export s | count s | export + count s | cloud points | count | F1 |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {k} | {med[k]['export_s']:.1f} | {med[k]['count_s']:.1f} | {med[k]['total_s']:.1f} | "
              f"{runs[k][0]['points']} | {runs[k][0]['count']} | {runs[k][0]['f1']:.4f} |" for k in args.kernels]
    lines += ["", "Medians of the repeats. Per repeat (export + count, s): "
              + "; ".join(f"{k}: " + ", ".join(f"{r['total_s']:.1f}" for r in runs[k]) for k in args.kernels) + "."]
    if len(args.kernels) > 1:
        lines += [f"Export {last} / {first}: **{med[last]['export_s'] / med[first]['export_s']:.2f}**; export + count "
                  f"{last} / {first}: {med[last]['total_s'] / med[first]['total_s']:.2f}.",
                  f"Clouds identical: {same_cloud}; points in one cloud but not the other: "
                  + ", ".join(f"{k} {n_diff[k]}" for k in args.kernels[1:]) + "."]
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"export_count{f'_{args.tag}' if args.tag else ''}.md"
    path.write_text(text)
    print(text)
    print(f"-> {path}")


if __name__ == "__main__":
    main()
