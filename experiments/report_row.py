"""A finished `fruitsplat-row` run folder -> a result file: the row's scores, every tree's, the layout and the times.

    python experiments/report_row.py ROW_RUN --name NAME --title "..." --command "the commands that made the run"

Writes experiments/results/<NAME>.md and .json.
"""

from __future__ import annotations

import argparse
import json
from datetime import date
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--name", required=True)
    ap.add_argument("--title", required=True)
    ap.add_argument("--command", required=True, help="what made the run, to reproduce it")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    m = json.loads((args.run / "metrics.json").read_text())
    layout = json.loads((args.run / "row.json").read_text())
    trees = sorted((args.run / "trees").glob("tree_*/metrics.json"))
    jobs = {int(p.parent.name.split("_")[1]): json.loads(p.read_text()) for p in trees}
    e = m.get("evaluation") or {}
    lines = [f"# {args.title}\n", f"Date: {date.today().isoformat()}  \nCommand: `{args.command}`  \n"
             "Machine: 2 CPU cores (shared); trees one after another (the default launcher); one run.\n"]
    if e:
        lines.append(f"Row: count {m['count']} of {m['truth']}, precision {m['precision']:.3f}, recall {m['recall']:.3f}, "
                     f"F1 **{m['f1']:.3f}**; true fruit counted in two cells: {e['duplicates_across_cells']} "
                     f"({100 * e['duplicates_share']:.1f} % of the count); worst tree's count off by "
                     f"{100 * (e['max_tree_count_error'] or 0):.1f} %; {m['removed_as_counted_twice']} fruit the merge "
                     f"dropped as counted by two jobs. Layout from {m['layout']}, {len(layout['trees'])} trees.\n")
    lines += ["| tree | views | count | truth | precision | recall | F1 | count error | fit s | job s | peak MB |",
              "|" + " --- |" * 11]
    for k, t in enumerate(layout["trees"]):
        s = e["trees"][k] if e else {}
        job = jobs.get(t["id"], {})
        fit = (job.get("stages") or {}).get("fit", {}).get("seconds")

        def num(v, f="{:.3f}"):
            return "" if v is None else f.format(v)

        lines.append(f"| {t['id']} | {len(t['views'])} | {s.get('count', '')} | {s.get('truth', '')} | "
                     f"{num(s.get('precision'))} | {num(s.get('recall'))} | {num(s.get('f1'))} | "
                     f"{num(s.get('count_error'), '{:+.1%}')} | {num(fit, '{:.0f}')} | "
                     f"{num(job.get('seconds_total'), '{:.0f}')} | {num(job.get('peak_rss_mb'), '{:.0f}')} |")
    lines.append(f"\nTotal {m['seconds_total']:.0f} s for the row command (layout, jobs, merge), SfM before it not "
                 "included when the photos were posed by an earlier run.")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    (args.out / f"{args.name}.json").write_text(json.dumps({"date": date.today().isoformat(), "command": args.command,
                                                             "metrics": m, "layout": layout}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
