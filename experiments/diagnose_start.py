"""A finished splat run folder -> what its fit started from near each truth fruit, by the fruit's miss cause: an
SfM point, a fruit-view seed (at the run's `backend.init.mask_init_share` and at other shares), and what the
fitted Gaussians hold there.

    python experiments/diagnose_start.py RUN_DIR [--shares 0.15 0.2 0.25]

The splat's Gaussians start at the capture's SfM points and at the grid points (one fruit radius apart) that a
share of their views see as fruit (`backends.relevance.fruit_seed_points`). A fruit no start is near is rarely
found by the densification, so this tells "never started" from "started and lost". For each share it also
prints the seeds a lower share would add, and the part of the ROI more than two radii from every fruit that
would be seeded (the cost of a lower share). Reads the run's metrics.json diagnosis and gaussians.ply; prints
only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from fruitsplat.backends.relevance import fruit_model_radius, fruit_seed_points, fruit_view_share
from fruitsplat.config import compose
from fruitsplat.deps import open3d as _open3d
from fruitsplat.pipeline import load_stage, split_views
from saved_run import run_overrides  # this folder, first on the path of a script

FAR_SAMPLES = 20000  # random ROI points for the far-from-fruit rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--shares", type=float, nargs="+", default=[0.15, 0.2, 0.25])
    args = ap.parse_args()
    conf = compose("config", run_overrides(args.run))
    if conf.backend.name != "splat":
        raise SystemExit(f"{args.run}: a {conf.backend.name} run; this reads a splat's gaussians.ply")
    capture = load_stage(conf)
    train, _ = split_views(capture, conf.holdout_every)
    metrics = json.loads((args.run / "metrics.json").read_text())
    if not metrics.get("diagnosis"):
        raise SystemExit(f"{args.run}: metrics.json has no diagnosis (the dataset had no truth)")
    cause = {m["id"]: m["cause"] if m["cause"] != "no_point" else f"no_point/{m['field']['verdict']}"
             for m in metrics["diagnosis"]["fruit"]}
    truth = capture.truth
    rows = np.flatnonzero(truth.on_tree & truth.in_roi)
    centres, radii = truth.centres[rows], truth.radii[rows].max(1)
    groups: dict[str, list[int]] = {}
    for j, fid in enumerate(truth.ids[rows]):
        groups.setdefault(cause.get(int(fid), "matched"), []).append(j)

    # the working frame is the input frame of a synthetic dataset, where the PLY's means are
    gaussians = _open3d().t.io.read_point_cloud(str(args.run / "gaussians.ply")).point
    means = gaussians.positions.numpy()
    logit, opacity = (gaussians[name].numpy().ravel() for name in ("fruit_logit", "opacity"))
    fruit_opaque = (1 / (1 + np.exp(-logit)) > 0.5) & (1 / (1 + np.exp(-opacity)) > 0.1)
    spacing = fruit_model_radius(train.cameras, train.masks, train.roi.centre)
    seeds = {s: fruit_seed_points(train.cameras, train.masks, train.roi, s, spacing) for s in args.shares}
    # distance to each share's nearest seed (inf where it seeds nothing)
    seed_trees = {s: cKDTree(p) if len(p) else None for s, p in seeds.items()}

    def to_seed(s: float, x: np.ndarray) -> np.ndarray:
        return seed_trees[s].query(x)[0] if seed_trees[s] is not None else np.full(len(x), np.inf)
    share_at_centre = fruit_view_share(train.cameras, train.masks, centres)
    sfm = cKDTree(capture.points)
    fitted = cKDTree(means[fruit_opaque])

    print(f"{args.run}: {len(rows)} fruit, {len(capture.points)} SfM points, {len(means)} Gaussians, seed grid "
          f"{spacing:.4f}; seeds per share: " + ", ".join(f"{s}: {len(p)}" for s, p in seeds.items()))
    head = ["cause", "fruit", "view share at centre (median)", "SfM point within 1.5 r",
            *[f"seed within 1 r at {s}" for s in args.shares], "fruit Gaussians within 1.2 r (median)"]
    print("| " + " | ".join(head) + " |\n|" + " --- |" * len(head))
    for name, idx in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        c, r = centres[idx], radii[idx]
        near_sfm = sfm.query(c)[0] < 1.5 * r
        seeded = [to_seed(s, c) < r for s in args.shares]
        held = [len(x) for x in fitted.query_ball_point(c, 1.2 * r)]
        print(f"| {name} | {len(idx)} | {np.median(share_at_centre[idx]):.2f} | {near_sfm.mean():.2f} | "
              + " | ".join(f"{s.mean():.2f}" for s in seeded) + f" | {np.median(held):.0f} |")
    rng = np.random.default_rng(0)
    pts = rng.uniform(train.roi.lo, train.roi.hi, size=(FAR_SAMPLES, 3))
    far = pts[cKDTree(centres).query(pts)[0] > 2 * radii.max()]
    print(f"ROI points more than 2 radii from every fruit ({len(far)}), within one grid step of a seed: "
          + ", ".join(f"{s}: {np.mean(to_seed(s, far) < spacing):.4f}" for s in args.shares))


if __name__ == "__main__":
    main()
