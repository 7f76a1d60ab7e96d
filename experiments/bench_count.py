"""Benchmark of the counter alone: clouds sampled from the ground-truth fruit surfaces of each synthetic preset.

    python experiments/bench_count.py [--seeds 0 1 2] [--cameras 40] [--outliers 0.1] [--out experiments/results]

For each preset and seed: the visible caps of the fruit (lattice points of the fruit surfaces that at
least one of the cameras sees past the leaves, ray cast in the scene), cropped to the ROI, plus
uniform outliers in the ROI; counted with the fruit radius known and with it estimated. F1 is
Hungarian matching (gate one fruit diameter) against all on-tree fruit in the ROI, and against the
fruit with a visible cap (>= 5% of its surface seen). Then the speed case: ~1M points of 300 fruit.
Writes count.md and count.json under --out.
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

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.count import CountConfig, FruitConfig, count_fruit
from fruitsplat.evaluate import match_hungarian
from fruitsplat.cloud import FruitCloud
from fruitsplat.synth.cameras import place_cameras
from fruitsplat.synth.clouds import cloud_from_fruit, uniform_outliers, visible_caps
from fruitsplat.synth.render import Renderer
from fruitsplat.synth.scene import MAIN_TREE, build_scene

sys.path.insert(0, str(Path(__file__).parent))
from bench_synth import PRESETS, configs  # noqa: E402

VISIBLE_FRACTION = 0.05


def crop(cloud: FruitCloud, roi) -> FruitCloud:
    keep = roi.contains(cloud.points)
    return FruitCloud(cloud.points[keep], cloud.colors[keep], cloud.fruit_prob[keep], cloud.voxel_size, cloud.fill)


def run_preset(preset: str, seed: int, n_cams: int, outliers: float) -> dict:
    scene_p, cam_p, render_p = configs(preset, f"scene.seed={seed}", f"cameras.n_views={n_cams}", f"cameras.seed={seed}")
    scene = build_scene(scene_p)
    cams = place_cameras(cam_p, scene.crown_centre, scene.crown_radii)
    fr = scene.fruit
    truth = fr.on_tree & (fr.tree == MAIN_TREE) & scene.roi.contains(fr.centres)
    r = scene_p.fruit.radius
    voxel = r / 8
    rc = Renderer(scene, render_p).rc
    cloud, seen_fraction = visible_caps(fr.centres, fr.radii, fr.rotations, scene_p.fruit.shape.value, voxel, rc,
                                        cams.centres, tolerance=1.5 * voxel)
    cloud = crop(uniform_outliers(cloud, outliers, np.random.default_rng(seed)), scene.roi)
    # visibility of the truth fruit only (the others were cropped away)
    caps = seen_fraction[truth] >= VISIBLE_FRACTION
    fruit = FruitConfig(name=preset, shape=scene_p.fruit.shape.value, axes=list(scene_p.fruit.axes))
    out = {"preset": preset, "seed": seed, "points": len(cloud), "truth": int(truth.sum()), "visible_truth": int(caps.sum())}
    for mode, radius in (("known_r", r), ("estimated_r", None)):
        t0 = time.perf_counter()
        res = count_fruit(cloud, fruit, CountConfig(), radius=radius)
        secs = time.perf_counter() - t0
        all_m = match_hungarian(res.centres, fr.centres[truth], gate=2 * r)
        vis_m = match_hungarian(res.centres, fr.centres[truth][caps], gate=2 * r)
        out[mode] = {"count": res.count, "f1": all_m.f1, "precision": all_m.precision, "recall": all_m.recall,
                     "f1_visible": vis_m.f1, "seconds": secs, "radius_used": res.params.radius, "kinds": res.kinds()}
    return out


def speed_case(seed: int = 0) -> dict:
    """300 apples in touching groups, full surfaces at r/16 voxels (~1M points), 10% outliers."""
    rng = np.random.default_rng(seed)
    r = 0.04
    sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
    from fruit_layouts import layout

    groups = list(rng.choice([1, 1, 1, 2, 2, 3], size=1000))
    total, chosen = 0, []
    for g in groups:
        if total + g > 300:
            break
        chosen.append(int(g))
        total += g
    chosen.append(300 - total) if total < 300 else None
    centres, semi = layout([g for g in chosen if g > 0], r, 0.1, rng)
    cloud = uniform_outliers(cloud_from_fruit(centres, semi, r / 16), 0.1, rng)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    res = count_fruit(cloud, FruitConfig(radius=r), CountConfig())
    secs = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    m = match_hungarian(res.centres, centres, gate=2 * r)
    return {"fruit": len(centres), "points": len(cloud), "seconds": secs, "count": res.count, "f1": m.f1,
            "peak_rss_mb": rss1 / 1024, "rss_growth_mb": (rss1 - rss0) / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=PRESETS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--cameras", type=int, default=40)
    ap.add_argument("--outliers", type=float, default=0.1)
    ap.add_argument("--speed-runs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        for seed in args.seeds:
            row = run_preset(preset, seed, args.cameras, args.outliers)
            rows.append(row)
            print(json.dumps(row))
    speed = [speed_case(s) for s in range(args.speed_runs)]
    for s in speed:
        print(json.dumps(s))
    command = "python " + " ".join(sys.argv)
    summary = {}
    for preset in args.presets:
        sel = [r for r in rows if r["preset"] == preset]
        summary[preset] = {m: {"f1": float(np.mean([r[m]["f1"] for r in sel])),
                               "f1_visible": float(np.mean([r[m]["f1_visible"] for r in sel]))}
                           for m in ("known_r", "estimated_r")}
    result = {"date": date.today().isoformat(), "command": command, "rows": rows, "summary": summary, "speed": speed}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "count.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Counter benchmark (ground-truth fruit surfaces)", "", f"Date: {result['date']}  ",
             f"Command: `{command}`  ", "Machine: 2 CPU cores (shared).", "",
             f"Visible caps seen from {args.cameras} hemisphere cameras past the leaves, lattice at r/8, "
             f"{int(100 * args.outliers)}% uniform outliers in the ROI. F1: Hungarian, gate one diameter; "
             f"'visible' = truth fruit with >= {int(100 * VISIBLE_FRACTION)}% of the surface seen. Mean over seeds "
             f"{args.seeds}.", "",
             "| preset | truth | visible | F1 (r known) | F1 visible (r known) | F1 (r estimated) | F1 visible (r estimated) | s (r known) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for preset in args.presets:
        sel = [r for r in rows if r["preset"] == preset]
        s = summary[preset]
        lines.append(f"| {preset} | {np.mean([r['truth'] for r in sel]):.0f} | {np.mean([r['visible_truth'] for r in sel]):.0f} | "
                     f"{s['known_r']['f1']:.3f} | {s['known_r']['f1_visible']:.3f} | {s['estimated_r']['f1']:.3f} | "
                     f"{s['estimated_r']['f1_visible']:.3f} | {np.median([r['known_r']['seconds'] for r in sel]):.1f} |")
    mean = lambda k, f: np.mean([summary[p][k][f] for p in args.presets])  # noqa: E731
    lines += ["", f"Average F1 over presets: r known {mean('known_r', 'f1'):.3f} (visible {mean('known_r', 'f1_visible'):.3f}); "
              f"r estimated {mean('estimated_r', 'f1'):.3f} (visible {mean('estimated_r', 'f1_visible'):.3f}).", "",
              "Speed: 300 apples (groups of 1-3 touching), full surfaces at r/16, 10% outliers:", "",
              "| points | seconds | count | F1 | peak RSS MB |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {s['points']} | {s['seconds']:.1f} | {s['count']} | {s['f1']:.3f} | {s['peak_rss_mb']:.0f} |" for s in speed]
    lines.append(f"\nMedian seconds: {np.median([s['seconds'] for s in speed]):.1f}")
    (args.out / "count.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'count.md'}")


if __name__ == "__main__":
    main()
