"""End-to-end benchmark: seconds per stage, peak memory and F1 of the whole job on the default scene, per backend.

    python experiments/bench_pipeline.py [--backends nerf ...] [--repeats 3] [--tag NAME] [overrides ...]

Each repeat fits from scratch (reuse=false) in a fresh process, so peak memory is per run. Medians over
the repeats go to experiments/results/pipeline[_NAME].md and .json (e.g. --tag color segment=color).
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--backends", nargs="+", default=["nerf"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    args = ap.parse_args()
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends:
            runs = [one_run(backend, args.overrides, Path(tmp)) for _ in range(args.repeats)]
            med = lambda xs: statistics.median(xs) if xs else None  # noqa: E731
            table[backend] = {
                "repeats": len(runs),
                "stage_s": {s: med([r["stages"][s]["seconds"] for r in runs if s in r["stages"]]) for s in STAGES},
                "total_s": med([r["seconds_total"] for r in runs]),
                "peak_rss_mb": med([r["peak_rss_mb"] for r in runs]),
                "f1": med([r["f1"] for r in runs]), "count": med([r["count"] for r in runs]), "truth": runs[0]["truth"],
                "heldout": runs[-1]["heldout"], "masks": runs[-1].get("segment", {}), "runs": runs,
            }
    out = {"date": date.today().isoformat(), "command": "python " + " ".join(sys.argv), "results": table}
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "pipeline" + (f"_{args.tag}" if args.tag else "")
    (args.out / f"{stem}.json").write_text(json.dumps(out, indent=2) + "\n")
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
    (args.out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
