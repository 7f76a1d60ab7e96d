"""Why a fitted NeRF's training step costs what it does: fitted runs -> the SfM points on the tree, the occupancy
grid's occupied share inside and outside the ROI, and the samples a training ray shades at each cull.

    python experiments/diagnose_nerf_samples.py RUN_DIR... [--rays 4096] [--out NAME]

A step's cost follows the samples that survive the field's culls (`NerfField.render`): those inside the box, those
in occupied cells, those in front of opaque matter (`min_transmittance`), and the "busy" ones whose weight passes
`weight_threshold`, where the colour and fruit heads run. Rays are drawn uniformly from the training pixels, as the
fit draws them, on the fitted model and its final occupancy grid. Prints a table; with --out also writes
experiments/results/NAME.md.
"""

from __future__ import annotations

import argparse
import sys
from datetime import date
from pathlib import Path

import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.backends.base import working_to_model
from fruitsplat.backends.nerf.field import sample_offsets
from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage
from saved_run import run_overrides

RESULTS = Path(__file__).parent / "results"
HEADER = ("| run | SfM points in the ROI / all | start | occupied cells: all / in the ROI / outside | samples a ray: "
          "in the box / occupied / unhidden / busy |\n| --- | --- | --- | --- | --- |")


def cell_centres_in(field, occupancy: torch.Tensor, lo, hi) -> torch.Tensor:
    """(R, R, R) bool: the occupancy cells whose centre lies in the model-frame box [lo, hi]."""
    r = occupancy.shape[0]
    axes = [field.box_lo[a] + (field.box_hi[a] - field.box_lo[a]) * (torch.arange(r) + 0.5) / r for a in range(3)]
    inside = [(x >= lo[a]) & (x <= hi[a]) for a, x in enumerate(axes)]
    return inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]


@torch.no_grad()
def samples_per_ray(backend, origins: torch.Tensor, dirs: torch.Tensor, generator: torch.Generator) -> list[float]:
    """The mean samples a ray keeps after each of render()'s culls: in the box, occupied, unhidden, busy."""
    f, cfg = backend.nerf, backend.cfg
    n = cfg.samples_per_ray
    near, far = f.ray_box(origins, dirs)
    hit = far > near
    span = (far - near).clamp_min(0)
    t = near[:, None] + span[:, None] * (torch.arange(n)[None] + sample_offsets(len(origins), n, True, generator,
                                                                               origins.device)) / n
    delta = (span / n)[:, None].expand(-1, n)
    x = f.normalise(origins[:, None] + dirs[:, None] * t[..., None])
    in_box = hit[:, None] & (x.abs() <= 1).all(-1)
    occupied = in_box & f.occupied(backend.occupancy, x)
    unhidden = occupied & (f._transmittance(f._scatter(occupied, f.sigma, x, t) * delta) > cfg.min_transmittance)
    optical = f._scatter(unhidden, f.sigma, x, t) * delta
    busy = (1 - torch.exp(-optical)) * f._transmittance(optical) > cfg.weight_threshold
    return [float(m.sum()) / len(origins) for m in (in_box, occupied, unhidden, busy)]


def row(run: Path, rays: int) -> str:
    conf = compose("config", [*run_overrides(run), "export.progress=false"])
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    capture = load_stage(conf)
    backend = make_backend(conf.backend, conf.device).load(run / "model.pt")
    if not hasattr(backend, "nerf"):
        raise SystemExit(f"{run}: a {conf.backend.name} run; this diagnostic reads a NeRF's samples")
    backend.prepare(capture)
    backend.occupancy = backend.nerf.occupancy_grid()
    points = capture.points
    on_tree = 0 if points is None else int(capture.roi.contains(points).sum())
    total = 0 if points is None else len(points)
    start = "fog" if backend.cfg.init_alpha == backend.cfg.init_alpha_unseeded else "SfM points"
    roi = capture.roi.transformed(working_to_model(backend.to_model, capture))
    in_roi = cell_centres_in(backend.nerf, backend.occupancy, torch.tensor(roi.lo), torch.tensor(roi.hi))
    occ = backend.occupancy
    generator = torch.Generator().manual_seed(0)
    idx = torch.randint(len(backend.origins), (rays,), generator=generator)
    counts = samples_per_ray(backend, backend.origins[idx], backend.dirs[idx], generator)
    return (f"| `{run.name}` | {on_tree:,} / {total:,} | {start} | {float(occ.float().mean()):.0%} / "
            f"{float(occ[in_roi].float().mean()):.0%} / {float(occ[~in_roi].float().mean()):.0%} | "
            + " / ".join(f"{c:.1f}" for c in counts) + " |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    rows = [row(run, args.rays) for run in args.runs]
    table = "\n".join([HEADER, *rows])
    print(table)
    if args.out:
        RESULTS.mkdir(exist_ok=True)
        path = RESULTS / f"{args.out}.md"
        path.write_text(f"# NeRF samples per ray: {args.out}\n\nDate: {date.today()}  \n"
                        f"Command: `python experiments/diagnose_nerf_samples.py {' '.join(sys.argv[1:])}`  \n"
                        f"{args.rays} training rays drawn uniformly, on each run's fitted model and final occupancy "
                        f"grid.\n\n{table}\n")
        print(f"-> {path}")


if __name__ == "__main__":
    main()
