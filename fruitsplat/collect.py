"""A Hydra multirun directory -> one table (Markdown + CSV), a plot (PNG) and a side-by-side recording;
optionally a grid of F1 over two swept keys (the paper's views x resolution figure).

    fruitsplat-collect multirun/2026-12-14/10-00-00 [--out DIR] [--no-record] [--grid ROW_KEY COL_KEY]
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

import numpy as np

from fruitsplat.align import EVALUATION
from fruitsplat.evaluate import FALSE_CAUSES, MISS_CAUSES
from fruitsplat.io.images import write_bytes_atomic, write_image

CAUSE_COLUMNS = [f"fn_{c}" for c in MISS_CAUSES] + [f"fp_{c}" for c in FALSE_CAUSES]  # the diagnosis' counts
COLUMNS = ["run", "overrides", "backend", "count", "truth", "precision", "recall", "f1", "heldout_psnr",
           "heldout_fruit_iou", *CAUSE_COLUMNS, "fit_s", "export_s", "count_s", "total_s", "peak_rss_mb"]


def run_dirs(root: Path) -> list[Path]:
    """Every run under `root` that finished (has metrics.json), in Hydra's job order."""
    found = [p.parent for p in root.rglob("metrics.json")]
    return sorted(found, key=lambda p: (len(p.parts), int(p.name) if p.name.isdigit() else p.name))


def overrides_of(run: Path) -> str:
    path = run / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return ""
    lines = [ln[2:].strip() for ln in path.read_text().splitlines() if ln.startswith("- ")]
    return " ".join(lines)


def override_values(overrides: str) -> dict[str, str]:
    """"a.b=1 +experiment=x" -> {"a.b": "1", "experiment": "x"} (Hydra's +/++/~ prefixes dropped)."""
    out = {}
    for item in overrides.split():
        key, sep, value = item.partition("=")
        if sep:
            out[key.lstrip("+~")] = value
    return out


def row_of(run: Path, root: Path) -> dict:
    """One table row; a run without truth of its own (photos) is scored by its evaluation.json where
    fruitsplat-evaluate wrote one."""
    m = json.loads((run / "metrics.json").read_text())
    scored = run / EVALUATION
    if m.get("f1") is None and scored.is_file():
        m = {**m, **{k: v for k, v in json.loads(scored.read_text()).items()
                     if k in ("count", "truth", "precision", "recall", "f1", "diagnosis")}}
    stages = m.get("stages", {})
    heldout = m.get("heldout") or {}  # empty when the run held out no views
    return {"run": str(run.relative_to(root)), "overrides": overrides_of(run), "backend": m.get("backend"),
            "count": m.get("count"), "truth": m.get("truth"), "precision": m.get("precision"),
            "recall": m.get("recall"), "f1": m.get("f1"),
            "heldout_psnr": heldout.get("psnr"), "heldout_fruit_iou": heldout.get("fruit_iou"),
            "fit_s": stages.get("fit", {}).get("seconds"), "export_s": stages.get("export", {}).get("seconds"),
            "count_s": stages.get("count", {}).get("seconds"), "total_s": m.get("seconds_total"),
            "peak_rss_mb": m.get("peak_rss_mb"), **cause_counts(m.get("diagnosis"))}


def cause_counts(diagnosis: dict | None) -> dict:
    """fn_<cause> and fp_<cause> columns from metrics.json's diagnosis (None for runs without one)."""
    d = diagnosis or {}
    return {**{f"fn_{c}": d["missed"].get(c) if d else None for c in MISS_CAUSES},
            **{f"fp_{c}": d["false"].get(c) if d else None for c in FALSE_CAUSES}}


def _fmt(v) -> str:
    if v is None:
        return "–"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def markdown(rows: list[dict], title: str) -> str:
    out = [f"# {title}", "", "| " + " | ".join(COLUMNS) + " |", "|" + " --- |" * len(COLUMNS)]
    out += ["| " + " | ".join(_fmt(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _sort_key(value: str):
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def grid(rows: list[dict], row_key: str, col_key: str, title: str) -> str:
    """Markdown table of F1 (count / truth) with one row per value of the override `row_key` and one column
    per value of `col_key`; runs that differ in other overrides share a cell, one line each."""
    cells: dict[tuple[str, str], list[str]] = {}
    for r in rows:
        values = override_values(r["overrides"])
        missing = [k for k in (row_key, col_key) if k not in values]
        if missing:
            raise SystemExit(f"fruitsplat-collect --grid: run {r['run']} has no override {' or '.join(missing)} "
                             f"(its overrides: {r['overrides'] or 'none'})")
        text = "–" if r["f1"] is None else f"{r['f1']:.3f} ({r['count']} / {r['truth']})"
        cells.setdefault((values[row_key], values[col_key]), []).append(text)
    row_vals = sorted({k[0] for k in cells}, key=_sort_key)
    col_vals = sorted({k[1] for k in cells}, key=_sort_key)
    out = [f"# {title}", "", f"F1 (count / truth) by {row_key} (rows) and {col_key} (columns).", "",
           f"| {row_key} | " + " | ".join(f"{col_key}={c}" for c in col_vals) + " |", "|" + " --- |" * (len(col_vals) + 1)]
    for rv in row_vals:
        out.append(f"| {rv} | " + " | ".join("<br>".join(cells.get((rv, c), ["–"])) for c in col_vals) + " |")
    return "\n".join(out) + "\n"


def plot(rows: list[dict], path: Path, width: int = 900, bar_h: int = 28) -> None:
    """Horizontal bars: F1 (green) and precision/recall ticks per run, labelled by its overrides."""
    import cv2

    h = 40 + bar_h * len(rows)
    img = np.full((h, width, 3), 255, np.uint8)
    left, right = 360, width - 20
    cv2.putText(img, "F1 (bar), precision (|), recall (o)", (left, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    for i, r in enumerate(rows):
        y = 40 + i * bar_h
        label = (r["overrides"] or r["run"])[:48]
        cv2.putText(img, label, (8, y + bar_h // 2 + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.rectangle(img, (left, y + 4), (right, y + bar_h - 4), (230, 230, 230), -1)
        if r["f1"] is not None:
            x = int(left + r["f1"] * (right - left))
            cv2.rectangle(img, (left, y + 4), (x, y + bar_h - 4), (60, 180, 60), -1)
            px = int(left + r["precision"] * (right - left))
            rx = int(left + r["recall"] * (right - left))
            cv2.line(img, (px, y + 2), (px, y + bar_h - 2), (200, 40, 40), 2)
            cv2.circle(img, (rx, y + bar_h // 2), 4, (40, 40, 200), -1)
            cv2.putText(img, f"{r['f1']:.2f}", (min(x + 4, right - 40), y + bar_h // 2 + 4),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    write_image(path, img.astype(np.float32) / 255.0)


def collect(root: Path, out: Path | None = None, record: bool = True,
            grid_keys: tuple[str, str] | None = None) -> list[dict]:
    root = Path(root)
    out = Path(out) if out else root
    runs = run_dirs(root)
    if not runs:
        raise SystemExit(f"fruitsplat-collect: no finished runs (metrics.json) under {root}")
    rows = [row_of(r, root) for r in runs]
    write_bytes_atomic(out / "collect.md", markdown(rows, f"Runs under {root}").encode())
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(out / "collect.csv", buf.getvalue().encode())
    plot(rows, out / "collect.png")
    if grid_keys is not None:
        write_bytes_atomic(out / "collect_grid.md", grid(rows, *grid_keys, f"Runs under {root}").encode())
    if record:
        from fruitsplat.record import write_comparison

        write_comparison({(r["overrides"] or r["run"]): run for r, run in zip(rows, runs)}, out / "compare.rrd")
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="a multirun directory (or any folder holding run directories)")
    ap.add_argument("--out", type=Path, default=None, help="where the table, plot and recording go (default: root)")
    ap.add_argument("--no-record", action="store_true", help="skip the side-by-side rerun recording")
    ap.add_argument("--grid", nargs=2, metavar=("ROW_KEY", "COL_KEY"), default=None,
                    help="also write collect_grid.md: F1 over two swept keys, e.g. cameras.n_views cameras.resolution")
    args = ap.parse_args(argv)
    rows = collect(args.root, args.out, record=not args.no_record, grid_keys=tuple(args.grid) if args.grid else None)
    sys.stdout.write(markdown(rows, f"Runs under {args.root}"))


if __name__ == "__main__":
    main()
