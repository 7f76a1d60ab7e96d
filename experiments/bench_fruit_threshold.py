"""Fitted runs -> F1 and miss causes at several export.fruit_threshold values, from each run's own model.

    python experiments/bench_fruit_threshold.py RUN_DIR [RUN_DIR ...] [--thresholds 0.5 0.7 0.9] [--out NAME]

Re-exports and re-counts every run at each threshold (no fitting) and writes a table to
experiments/results/NAME.md (default fruit_threshold.md) with the command and date.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from diagnose_run import rediagnose  # noqa: E402

from fruitsplat.evaluate import causes_line  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--thresholds", nargs="+", type=float, default=[0.5, 0.7, 0.9])
    ap.add_argument("--out", default="fruit_threshold")
    args = ap.parse_args()
    lines = ["# F1 by export.fruit_threshold, re-exported from each run's model", "",
             f"`python experiments/bench_fruit_threshold.py {' '.join(sys.argv[1:])}` on {datetime.date.today()}", "",
             "| run | backend | threshold | count / truth | P | R | F1 | missed | false |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for run in args.runs:
        for t in args.thresholds:
            r = rediagnose(run, [f"export.fruit_threshold={t}"])
            h, d = r.metrics["hungarian"], r.diagnosis
            row = (f"| {run.name} | {r.backend.name} | {t:g} | {h['count']} / {h['truth']} | {h['precision']:.3f} | "
                   f"{h['recall']:.3f} | **{h['f1']:.3f}** | {causes_line(d['missed'], d['no_point'])} | "
                   f"{causes_line(d['false'])} |")
            print(row, flush=True)
            lines.append(row)
    out = Path(__file__).parent / "results" / f"{args.out}.md"
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
