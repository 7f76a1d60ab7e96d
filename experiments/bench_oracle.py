"""The pipeline's ceiling per preset: `backend=oracle` (the true surfaces >= 2 training views see) through the shared
exporter and counter, one run per scene preset.

    python experiments/bench_oracle.py [--scenes apple pear ...] [--seed 0] [overrides ...]

Writes experiments/results/oracle.md and .json: count, truth, precision, recall, F1, and why truth fruit are
missed (seen in fewer than 3 views, or seen but not counted).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_pipeline import one_run  # noqa: E402

SCENES = ["apple", "pear", "plum", "lemon", "peach", "mango"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--scenes", nargs="+", default=SCENES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for scene in args.scenes:
            m = one_run("oracle", [f"scene={scene}", f"scene.seed={args.seed}", "record=false", *args.overrides],
                        Path(tmp))
            h = m["metrics"]["hungarian"]
            rows[scene] = {"count": m["count"], "truth": m["truth"], "tp": h["tp"], "precision": h["precision"],
                           "recall": h["recall"], "f1": h["f1"], "visible": m["metrics"]["hungarian_visible"],
                           "export_s": m["stages"]["export"]["seconds"], "count_s": m["stages"]["count"]["seconds"],
                           "export_points": m["export_points"]}
            print(scene, rows[scene], flush=True)
    command = "python " + " ".join(sys.argv)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "oracle.json").write_text(json.dumps({"date": date.today().isoformat(), "command": command,
                                                      "results": rows}, indent=2) + "\n")
    lines = ["# The oracle backend per preset: the ceiling of any field trained on these views\n",
             f"Date: {date.today().isoformat()}  \nCommand: `{command}`  \nMachine: 2 CPU cores (shared); one run each.\n",
             "| preset | count | truth | TP | precision | recall | F1 | truth seen in >= 3 views | recall of those "
             "| export points | export s | count s |", "|" + " --- |" * 12]
    for scene, r in rows.items():
        v = r["visible"]
        lines.append(f"| {scene} | {r['count']} | {r['truth']} | {r['tp']} | {r['precision']:.3f} | {r['recall']:.3f} | "
                     f"**{r['f1']:.3f}** | {v['truth']} | {v['recall']:.3f} | {r['export_points']} | "
                     f"{r['export_s']:.1f} | {r['count_s']:.1f} |")
    (args.out / "oracle.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
