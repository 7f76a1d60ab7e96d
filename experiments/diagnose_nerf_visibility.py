"""How many views a fitted NeRF's own depth lets see each truth fruit, by miss cause, and the fruit-view share
among those views (prints only).

    python experiments/diagnose_nerf_visibility.py RUN_DIR [--stride 4]

The NeRF's start seeds the grid points that a quarter of their views see as fruit (`backend.mask_init_share`), with
occlusion ignored. This asks whether the fitted geometry would tell the views that see a point from those that
do not: it renders every training view's depth and alpha at every `stride`-th pixel, and a view sees a point when
the point projects into it and is not more than a tolerance (one or two fruit radii) behind the rendered surface
there (alpha >= 0.5). Reported per miss cause of the run's diagnosis (and for random ROI points more than two radii
from any fruit): the truth's own count of views that see the fruit, the views the depth lets see its centre, and
the share of those whose mask shows fruit (median, and the fraction at or above 0.25).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.backends.base import working_to_model
from fruitsplat.backends.relevance import fruit_view_share
from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage, segment_stage
from saved_run import run_overrides, truth_by_cause

SHARE = 0.25  # the start's default backend.mask_init_share
FAR_POINTS = 15000


def depth_maps(backend, cameras, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, H/stride, W/stride) each: the rendered ray distance to the median opacity, and the ray's alpha."""
    vs, us = np.mgrid[0:cameras.height:stride, 0:cameras.width:stride]
    depth = np.zeros((len(cameras),) + vs.shape, np.float32)
    alpha = np.zeros_like(depth)
    with torch.no_grad():
        for i in range(len(cameras)):
            o, d = (torch.from_numpy(a).float() for a in cameras.rays_at(i, us + 0.5, vs + 0.5))
            parts = [backend.nerf.render(oc, dc, backend.occupancy, randomise=False)
                     for oc, dc in zip(o.split(backend.cfg.chunk_rays), d.split(backend.cfg.chunk_rays))]
            depth[i] = torch.cat([p["depth"] for p in parts]).numpy().reshape(vs.shape)
            alpha[i] = torch.cat([p["alpha"] for p in parts]).numpy().reshape(vs.shape)
    return depth, alpha


def visible_share(cameras, masks, depth, alpha, stride: int, points: np.ndarray, tolerance: float):
    """(P,) fruit share among the views that see each point, and (P,) how many views see it."""
    seen, fruit = np.zeros(len(points)), np.zeros(len(points))
    for i in range(len(cameras)):
        u, v, inside, _ = cameras.pixels(i, points)
        distance = np.linalg.norm(points - cameras.c2w[i, :3, 3], axis=1)
        row, col = v // stride, u // stride
        hidden = (alpha[i][row, col] >= 0.5) & (distance > depth[i][row, col] + tolerance)
        sees = inside & ~hidden
        seen += sees
        fruit += sees & (masks[i][v, u] >= 0.5)
    return fruit / np.maximum(seen, 1), seen


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--stride", type=int, default=4)
    args = ap.parse_args()
    conf = compose("config", run_overrides(args.run))
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    capture = segment_stage(load_stage(conf), conf, progress=False)
    backend = make_backend(conf.backend, conf.device).load(args.run / "model.pt")
    if not hasattr(backend, "nerf"):
        raise SystemExit(f"{args.run}: a {conf.backend.name} run; this diagnostic reads a NeRF's depth")
    model = capture.transformed(working_to_model(backend.to_model, capture))
    cams, truth = model.cameras, model.truth
    t0 = time.perf_counter()
    depth, alpha = depth_maps(backend, cams, args.stride)
    print(f"depth maps {depth.shape} in {time.perf_counter() - t0:.1f} s")
    radius = float(np.median(truth.radii.max(1)))
    groups = truth_by_cause(args.run, truth)
    lo, hi = np.asarray(model.roi.lo), np.asarray(model.roi.hi)
    rand = lo + (hi - lo) * np.random.default_rng(0).random((4 * FAR_POINTS, 3))
    far = rand[cKDTree(truth.centres).query(rand)[0] > 2 * radius][:FAR_POINTS]
    sets = {g: (truth.centres[idx], np.median(truth.n_views[idx])) for g, idx in groups.items()}
    sets["far (> 2 r)"] = (far, float("nan"))
    print(f"fruit radius {radius:.4f} model units, depth every {args.stride} px, {len(cams)} views\n")
    print(f"| points | n | views seeing it (truth) | share, occlusion ignored: median / >= {SHARE} | views the depth "
          f"lets see it (2 r) | share among them, 2 r: median / >= {SHARE} | 1 r: median / >= {SHARE} |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, (pts, truth_views) in sets.items():
        plain = fruit_view_share(cams, model.masks, pts)
        two, seen = visible_share(cams, model.masks, depth, alpha, args.stride, pts, 2 * radius)
        one, _ = visible_share(cams, model.masks, depth, alpha, args.stride, pts, radius)
        print(f"| {name} | {len(pts)} | {truth_views:.0f} | {np.median(plain):.2f} / {np.mean(plain >= SHARE):.2f} | "
              f"{np.median(seen):.0f} | {np.median(two):.2f} / {np.mean(two >= SHARE):.2f} | "
              f"{np.median(one):.2f} / {np.mean(one >= SHARE):.2f} |")


if __name__ == "__main__":
    main()
