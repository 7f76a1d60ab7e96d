"""A finished NeRF run on synthetic data -> where its rays over each truth fruit's pixels stop, against the true
scene, by the fruit's miss cause (prints only).

    python experiments/diagnose_nerf_stops.py RUN_DIR [--fruit 60] [--rays 200]

For up to `--fruit` truth fruit of each miss cause (the run's metrics.json diagnosis; "matched" for the rest), up
to `--rays` of the pixels whose instance id is that fruit's (so the true ray meets the fruit first) are rendered by
the fitted NeRF. Each ray's stop is the point where it has met half its opacity (the field's rendered depth). It
prints, per cause (medians over the fruit of each fruit's median):
- how far the stop lies in front of the fruit's surface along the ray, in fruit radii (0: on the fruit);
- the share of its rays that stop within one radius of the fruit's surface (the rays that reach it);
- the stop's distance to the nearest triangle of the true scene, in radii, and that triangle's label.
A stop in front of a fruit the pixel sees, next to a true leaf, is that leaf grown fat enough in the field to close
the gap the fruit is seen through. Needs the dataset's instance maps and the scene's mesh (synthetic data only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import make_backend
from fruitsplat.backends.base import working_to_model
from fruitsplat.config import compose
from fruitsplat.deps import open3d as _open3d
from fruitsplat.io.nerfstudio import read_instance_maps
from fruitsplat.pipeline import load_stage
from fruitsplat.synth.render import Renderer
from fruitsplat.synth.scene import FRUIT, GROUND, LEAF, WOOD, build_scene
from saved_run import run_overrides, truth_by_cause  # this folder, first on the path of a script

LABELS = {LEAF: "leaf", FRUIT: "fruit", WOOD: "wood", GROUND: "ground"}  # in the order printed


def fruit_pixels(instances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W) instance maps (fruit id + 1, 0 elsewhere) -> flat pixel indices sorted by id, and the ids."""
    flat = instances.reshape(-1)
    order = np.argsort(flat, kind="stable")
    return order, flat[order]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--fruit", type=int, default=60, help="fruit per miss cause")
    ap.add_argument("--rays", type=int, default=200, help="pixels per fruit")
    args = ap.parse_args()
    conf = compose("config", run_overrides(args.run))
    if conf.backend.name != "nerf" or conf.data.kind != "synthetic":
        raise SystemExit(f"{args.run}: a {conf.backend.name} run on {conf.data.kind} data; this reads a NeRF's "
                         "depth against a synthetic scene's mesh")
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    capture = load_stage(conf)
    instances = read_instance_maps(capture)
    if instances is None:
        raise SystemExit(f"{args.run}: its dataset has no instance maps")
    scene = build_scene(conf.scene)  # what the dataset was rendered from (the reader hands it the same)
    renderer = Renderer(scene, conf.render)  # its ray-casting structure answers the nearest-triangle queries

    backend = make_backend(conf.backend, conf.device).load(args.run / "model.pt")
    to_model = working_to_model(backend.to_model, capture)
    model_cams, truth = capture.transformed(to_model).cameras, capture.truth

    def world(points: np.ndarray) -> np.ndarray:
        return capture.to_input.apply_points(to_model.inverse().apply_points(points.astype(np.float64)))

    groups = truth_by_cause(args.run, truth)
    order, sorted_ids = fruit_pixels(instances)
    n, h, w = instances.shape
    rng = np.random.default_rng(0)
    print(f"{args.run}: {len(truth.ids)} truth fruit, {n} views at {w}x{h}; per cause, medians over fruit\n")
    print("| cause | fruit | stop in front of the surface, radii (q25 / median / q75) | rays stopping within 1 r "
          f"of it | stop to the nearest true triangle, radii | nearest triangle: {' / '.join(LABELS.values())} |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, members in sorted(groups.items(), key=lambda g: -len(g[1])):
        front, reach, gap, labels = [], [], [], []
        for k in rng.choice(members, min(args.fruit, len(members)), replace=False):
            fid = int(truth.ids[k])
            lo, hi = np.searchsorted(sorted_ids, [fid + 1, fid + 2])
            if hi == lo:
                continue
            pix = np.sort(rng.choice(order[lo:hi], min(args.rays, hi - lo), replace=False))  # grouped by view
            view, rest = np.divmod(pix, h * w)
            v, u = np.divmod(rest, w)
            rays = [model_cams.rays_at(int(i), u[view == i] + 0.5, v[view == i] + 0.5) for i in np.unique(view)]
            o = torch.from_numpy(np.concatenate([r[0] for r in rays])).float()
            d = torch.from_numpy(np.concatenate([r[1] for r in rays])).float()
            with torch.no_grad():
                depth = backend.nerf.render(o, d, backend.occupancy, randomise=False)["depth"]
            stop = world((o + d * depth[:, None]).numpy())
            cam = world(model_cams.c2w[view, :3, 3])
            radius = float(truth.radii[k].max()) * capture.to_input.scale  # the truth is in the working frame
            surface = np.linalg.norm(capture.to_input.apply_points(truth.centres[k][None]) - cam, axis=1) - radius
            ahead = (surface - np.linalg.norm(stop - cam, axis=1)) / radius
            closest = renderer.rc.compute_closest_points(_open3d().core.Tensor(stop.astype(np.float32)))
            nearest = closest["points"].numpy()
            front.append(np.median(ahead))
            reach.append(np.mean(np.abs(ahead) <= 1))
            gap.append(np.median(np.linalg.norm(nearest - stop, axis=1)) / radius)
            labels.append(np.bincount(scene.mesh.label[closest["primitive_ids"].numpy()], minlength=4) / len(pix))
        if not front:
            continue
        share = np.mean(labels, 0)
        print(f"| {name} | {len(front)} | {np.quantile(front, 0.25):.1f} / {np.median(front):.1f} / "
              f"{np.quantile(front, 0.75):.1f} | {np.median(reach):.2f} | {np.median(gap):.2f} | "
              + " / ".join(f"{share[i]:.2f}" for i in LABELS) + " |")


if __name__ == "__main__":
    main()
