"""End-to-end benchmark: seconds per stage, peak memory and F1 of the whole job on the default scene, per backend.

    python experiments/bench_pipeline.py [--backends nerf ...] [--repeats 3] [--tag NAME] [overrides ...]
    python experiments/bench_pipeline.py --runs RUN_DIR ... [--tag NAME]   # summarise finished runs
    python experiments/bench_ab.py OLD_REF -- experiments/bench_pipeline.py --backends splat --repeats 1 --json --out DIR

Each repeat fits from scratch (reuse=false) in a fresh process, so peak memory is per run. Medians over
the repeats go to experiments/results/pipeline[_NAME].md and .json (e.g. --tag color segment=color). --json adds a
last stdout line of the medians as one flat JSON object (`<backend>_<figure>`), which bench_ab.py compares.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

STAGES = ["data", "segment", "fit", "export", "count", "evaluate"]


def one_run(backend: str, overrides: list[str], work: Path) -> dict:
    run_dir = work / f"{backend}-{len(list(work.iterdir()))}"
    cmd = [sys.executable, "-m", "fruitsplat", f"backend={backend}", "reuse=false", "threads=2",
           f"hydra.run.dir={run_dir}", *overrides]
    subprocess.run(cmd, check=True, env={**os.environ})
    return json.loads((run_dir / "metrics.json").read_text())


def summarise(runs: list[dict]) -> dict:
    """metrics.json of the repeats of one backend -> medians per stage, total, memory, F1, count."""
    med = lambda xs: statistics.median(xs) if xs else None  # noqa: E731
    return {
        "repeats": len(runs),
        "stage_s": {s: med([r["stages"][s]["seconds"] for r in runs if s in r["stages"]]) for s in STAGES},
        "total_s": med([r["seconds_total"] for r in runs]),
        "peak_rss_mb": med([r["peak_rss_mb"] for r in runs]),
        "f1": med([r["f1"] for r in runs]), "count": med([r["count"] for r in runs]), "truth": runs[0]["truth"],
        "heldout": runs[-1]["heldout"], "masks": runs[-1].get("segment", {}), "runs": runs,
    }


def write_tables(table: dict, out_dir: Path, stem: str, command: str) -> None:
    out = {"date": date.today().isoformat(), "command": command, "results": table}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# End-to-end runs on the default scene\n\nDate: {out['date']}  \nCommand: `{out['command']}`  \n"
             "Machine: 2 CPU cores (shared); medians over the repeats.\n",
             "| backend | repeats | " + " | ".join(f"{s} s" for s in STAGES) + " | total s | peak MB | count | truth | F1 | held-out | masks |",
             "|" + " --- |" * (len(STAGES) + 9)]
    for b, r in table.items():
        held = ", ".join(f"{k} {v:.3f}" for k, v in r["heldout"].items())
        masks = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else str(v) for k, v in r["masks"].items())
        stage = lambda s: "" if r["stage_s"][s] is None else f"{r['stage_s'][s]:.1f}"  # noqa: E731
        lines.append(f"| {b} | {r['repeats']} | " + " | ".join(stage(s) for s in STAGES) +
                     f" | {r['total_s']:.0f} | {r['peak_rss_mb']:.0f} | {r['count']} | {r['truth']} | {r['f1']:.3f} | {held} | {masks} |")
    (out_dir / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--backends", nargs="+", default=["nerf"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", nargs="+", type=Path, default=None,
                    help="summarise these finished run directories (their metrics.json) instead of running")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--json", action="store_true", help="end with one JSON line of the medians (for bench_ab.py)")
    args = ap.parse_args()
    command = "python " + " ".join(sys.argv)
    if args.runs:
        by_backend: dict[str, list[dict]] = {}
        for d in args.runs:
            m = json.loads((d / "metrics.json").read_text())
            by_backend.setdefault(m["backend"], []).append(m)
        table = {b: summarise(runs) for b, runs in by_backend.items()}
    else:
        with tempfile.TemporaryDirectory() as tmp:
            table = {b: summarise([one_run(b, args.overrides, Path(tmp)) for _ in range(args.repeats)])
                     for b in args.backends}
    write_tables(table, args.out, "pipeline" + (f"_{args.tag}" if args.tag else ""), command)
    if args.json:
        flat = {}
        for b, r in table.items():
            flat.update({f"{b}_{s}_s": v for s, v in r["stage_s"].items() if v is not None})
            flat.update({f"{b}_{k}": r[k] for k in ("total_s", "peak_rss_mb", "f1", "count")})
        print(json.dumps(flat))


if __name__ == "__main__":
    main()
