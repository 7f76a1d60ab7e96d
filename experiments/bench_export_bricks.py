"""Benchmark of the exporter's brick walk on trained fits: export seconds with and without skipping bricks.

    python experiments/bench_export_bricks.py RUN_DIR [RUN_DIR ...] [--bricks 0 16] [--repeats 3]
                                              [--out experiments/results]

Each RUN_DIR is a finished `fruitsplat` run (its config.yaml and model.pt). The run's scene is loaded,
its field exported with every `export.brick_voxels` in --bricks (0: walk every grid point), in turn within
each repeat, and the clouds checked to be identical. Writes export_bricks.md / .json under --out.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.config import compose
from fruitsplat.pipeline import export_stage, known_size, load_stage


def run_conf(run_dir: Path):
    """The run's typed config: its scene preset and backend recomposed, checked against what it saved."""
    saved = OmegaConf.load(run_dir / "config.yaml")
    conf = compose("config", [f"scene={saved.scene.fruit.name}", f"backend={saved.backend.name}",
                              f"data.cache_dir={saved.data.cache_dir}"])
    for key in ("scene", "cameras", "render", "backend", "export"):
        ours = OmegaConf.to_container(OmegaConf.structured(getattr(conf, key)), resolve=True)
        theirs = OmegaConf.to_container(saved[key], resolve=True)
        differ = [k for k in theirs if ours.get(k) != theirs[k]]  # keys added since the run keep their defaults
        if differ:
            raise SystemExit(f"{run_dir}: its {key}.{differ} differ from the preset's; this benchmark recomposes presets only")
    return conf


def bench(run_dir: Path, bricks: list[int], repeats: int) -> dict:
    conf = run_conf(run_dir)
    capture = load_stage(conf)
    backend = make_backend(conf.backend, "cpu").load(run_dir / "model.pt")
    size = known_size(conf, capture)  # the synthetic scenes know their fruit radius
    seconds = {b: [] for b in bricks}
    clouds, stats = {}, {}
    for _ in range(repeats):
        for b in bricks:
            c = replace(conf, export=replace(conf.export, brick_voxels=b, progress=False))
            t0 = time.perf_counter()
            clouds[b], stats[b] = export_stage(backend, capture, c, size)
            seconds[b].append(time.perf_counter() - t0)
    ref = clouds[bricks[0]]
    same = all(np.array_equal(clouds[b].points, ref.points) and np.array_equal(clouds[b].fruit_prob, ref.fruit_prob)
               for b in bricks)
    return {"run": str(run_dir), "scene": conf.scene.fruit.name, "backend": conf.backend.name,
            "grid_points": stats[bricks[0]].n_grid, "kept": len(ref), "identical": same,
            "rows": [{"brick_voxels": b, "median_s": statistics.median(seconds[b]), "seconds": seconds[b],
                      "walked": stats[b].n_walked, "evaluated": stats[b].n_evaluated} for b in bricks]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--bricks", nargs="+", type=int, default=[0, 16])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for run in args.runs:
        r = bench(run, args.bricks, args.repeats)
        results.append(r)
        print(json.dumps(r))
    command = "python " + " ".join(sys.argv)
    out = {"date": date.today().isoformat(), "command": command, "threads": args.threads, "results": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "export_bricks.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["# Exporter: walking only the bricks where fruit can be", "", f"Date: {out['date']}  ",
             f"Command: `{command}`  ", f"Machine: 2 CPU cores (shared), {args.threads} torch threads; medians of "
             f"{args.repeats} repeats, the settings alternating within each repeat. brick_voxels 0 walks every grid point.", "",
             "| scene | backend | grid points | kept | brick_voxels | walked | queried | median s | ratio to 0 | same cloud |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        base = r["rows"][0]["median_s"]
        for row in r["rows"]:
            walked = r["grid_points"] if row["walked"] < 0 else row["walked"]
            lines.append(f"| {r['scene']} | {r['backend']} | {r['grid_points'] / 1e6:.0f} M | {r['kept'] / 1e6:.2f} M | "
                         f"{row['brick_voxels']} | {walked / 1e6:.0f} M | {row['evaluated'] / 1e6:.0f} M | "
                         f"{row['median_s']:.1f} | {row['median_s'] / base:.2f} | {'yes' if r['identical'] else 'NO'} |")
    (args.out / "export_bricks.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'export_bricks.md'}")


if __name__ == "__main__":
    main()
