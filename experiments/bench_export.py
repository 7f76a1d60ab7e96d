"""Benchmark of the exporter's memory bound: a 512³ grid over an analytic field of 300 spheres.

    python experiments/bench_export.py [--side 512] [--chunk 262144] [--out experiments/results]

Prints seconds and peak RSS (the process's maximum resident memory, MB) and writes export.md/json.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.capture import ROI
from fruitsplat.export import ExportConfig, export_fruit_cloud


class Spheres:
    """density 1e4 inside any of K spheres, fruit_prob 1 there; a KD-free query: a coarse bucket grid."""

    def __init__(self, centres: np.ndarray, radius: float):
        self.c = torch.as_tensor(centres, dtype=torch.float32)
        self.r = radius

    def query(self, points):
        inside = (torch.cdist(points, self.c) <= self.r).any(1).float()
        return inside * 1e4, inside, inside[:, None].expand(-1, 3)

    def bounds(self):
        return ROI((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=512)
    ap.add_argument("--chunk", type=int, default=262144)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    radius = 0.02
    field = Spheres(rng.uniform(0.05, 0.95, (300, 3)), radius)
    voxel = 1.0 / args.side
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    cloud, stats = export_fruit_cloud(field, field.bounds(), ExportConfig(voxel_size=voxel, chunk_points=args.chunk,
                                                                          progress=False), radius)
    secs = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {"date": date.today().isoformat(), "command": "python " + " ".join(sys.argv), "grid": list(stats.grid_shape),
              "grid_points": stats.n_grid, "kept": stats.n_kept, "chunk": args.chunk, "seconds": secs,
              "peak_rss_mb": rss1, "rss_before_mb": rss0}
    print(json.dumps(result))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "export.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "export.md").write_text(
        f"# Exporter memory bound\n\nDate: {result['date']}  \nCommand: `{result['command']}`  \n"
        f"Machine: 2 CPU cores (shared), 2 torch threads.\n\n"
        f"| grid | grid points | kept points | chunk | seconds | peak RSS MB (before export) |\n| --- | --- | --- | --- | --- | --- |\n"
        f"| {'×'.join(map(str, stats.grid_shape))} | {stats.n_grid} | {stats.n_kept} | {args.chunk} | {secs:.1f} | "
        f"{rss1:.0f} ({rss0:.0f}) |\n")


if __name__ == "__main__":
    main()
