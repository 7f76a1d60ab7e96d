"""The export's support boxes and brick size on finished runs; for the NeRF, its density grid's own cells against
the occupancy grid's.

    python experiments/bench_export_support.py RUN_DIR [RUN_DIR ...] [--repeats 3] [--bricks 16 8] [--tag NAME]
        [--overrides KEY=VALUE ...]

The exporter walks only the grid bricks the field's support boxes meet and queries only the points its support
test keeps. The NeRF's boxes are the density grid's cells whose densest vertex reaches the export's density
(`NerfField.support_boxes`); before, they were the training occupancy grid's cells (64³, dilated by one cell),
which the `OccupancySupport` wrapper below rebuilds from the field's public methods (NeRF runs only). Every
run is also exported with its field's own support at each --bricks (`export.brick_voxels`). Per run and repeat each
variant exports once, alternating; prints one line per export; reports median seconds, grid points walked and
queried, the ratio to the occupancy variant, and whether the clouds agree. Writes
experiments/results/export_support[_NAME].md. Run from the folder the runs' data paths are relative to.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.backends.base import Field
from fruitsplat.backends.nerf import NerfField
from fruitsplat.config import compose
from fruitsplat.export import export_fruit_cloud
from fruitsplat.pipeline import export_config, load_stage, segment_stage, size_stage
from saved_run import run_overrides

RESULTS = Path(__file__).parent / "results"


class OccupancySupport(Field):
    """The NeRF field with its former support test: the occupancy grid's cells (where the occupancy threshold's
    density is below the export's), else the whole box."""

    def __init__(self, field):
        self.field, self.fill = field, field.fill
        self.occupancy = field.occupancy_grid()
        self.occupied_density = -np.log1p(-field.cfg.occupancy_threshold) / field.cell

    def query(self, points):
        return self.field.query(points)

    def fruit_support(self, points, threshold, min_density):
        pts = points.to(self.field.box_lo)
        x = self.field.normalise(pts)
        keep = self.field.inside(pts)
        if min_density > self.occupied_density:
            keep &= self.field.occupied(self.occupancy, x)
        idx = keep.nonzero()[:, 0]
        if len(idx):
            keep[idx] = self.field.sigma(x[idx]) >= min_density
        return keep

    def support_boxes(self, threshold, min_density):
        f = self.field
        if min_density <= self.occupied_density:
            return f.box_lo[None], f.box_hi[None]
        cell = (f.box_hi - f.box_lo) / self.occupancy.shape[0]
        lo = f.box_lo + torch.nonzero(self.occupancy).to(cell) * cell
        return lo, lo + cell


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bricks", type=int, nargs="+", default=[16])
    ap.add_argument("--tag", default="")
    ap.add_argument("--overrides", nargs="*", default=[])
    args = ap.parse_args()
    rows = []
    for run in args.runs:
        conf = compose("config", [*run_overrides(run), *args.overrides, "export.progress=false"])
        if conf.threads > 0:
            torch.set_num_threads(conf.threads)
        capture = segment_stage(load_stage(conf), conf, progress=False)
        backend = make_backend(conf.backend, conf.device).load(run / "model.pt")
        size = size_stage(backend, capture, conf)
        field, roi, to_world = backend.field(capture)
        export = export_config(conf, capture)
        nerf = isinstance(field, NerfField)
        variants = {"occupancy cells (before), bricks 16": (OccupancySupport(field), 16)} if nerf else {}
        variants.update({f"{'density cells' if nerf else 'own'}, bricks {b}": (field, b) for b in args.bricks})
        seconds = {k: [] for k in variants}
        result = {}
        for rep in range(args.repeats):
            for name, (f, bricks) in variants.items():
                t0 = time.perf_counter()
                cloud, stats = export_fruit_cloud(f, roi, dataclasses.replace(export, brick_voxels=bricks),
                                                  fruit_radius=size.radius, to_world=to_world)
                seconds[name].append(time.perf_counter() - t0)
                result[name] = (cloud, stats)
                print(f"{run.name} repeat {rep} {name}: {seconds[name][-1]:.1f} s, walked {stats.n_walked:.3g}, "
                      f"queried {stats.n_evaluated:.3g}, kept {len(cloud)}", flush=True)
        first = next(iter(variants))
        base = statistics.median(seconds[first])
        for name in variants:
            cloud, stats = result[name]
            same = np.array_equal(cloud.points, result[first][0].points)
            rows.append(f"| {run.name} | {conf.backend.name} | {stats.grid_shape} | {name} | {stats.n_walked:.3g} | "
                        f"{stats.n_evaluated:.3g} | {len(cloud)} | {statistics.median(seconds[name]):.1f} | "
                        f"{statistics.median(seconds[name]) / base:.2f} | {'yes' if same else 'NO'} |")
    lines = [f"# Export: support boxes and brick size{f': {args.tag}' if args.tag else ''}", "",
             f"Date: {date.today()}  ",
             f"Command: `python experiments/bench_export_support.py {' '.join(sys.argv[1:])}`  ",
             f"Machine: {torch.get_num_threads()} CPU threads; medians of {args.repeats} repeats, the variants "
             "alternating within each repeat. Walked: grid points in the bricks the support boxes meet; queried: "
             "those the support test kept; same cloud: as the first variant's.", "",
             "| run | backend | grid | support | walked | queried | kept | median s | ratio | same cloud |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", *rows]
    text = "\n".join(lines) + "\n"
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"export_support{f'_{args.tag}' if args.tag else ''}.md"
    path.write_text(text)
    print(text)
    print(f"-> {path}")


if __name__ == "__main__":
    main()
