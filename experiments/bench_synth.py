"""Benchmark of the synthetic scenes: render time per view, and per preset fruit count, size and visibility.

    python experiments/bench_synth.py [--views 100] [--timing-views 15] [--out experiments/results]

Writes synth.md and synth.json under --out. Times are medians over views (the machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.config import compose
from fruitsplat.synth.cameras import place_cameras
from fruitsplat.synth.dataset import generate
from fruitsplat.synth.render import Renderer
from fruitsplat.synth.scene import MAIN_TREE, build_scene

PRESETS = ["apple", "pear", "plum", "lemon", "peach", "mango"]


def configs(preset: str, *overrides: str):
    conf = compose("synth", [f"scene={preset}", "out=unused", *overrides])
    return conf.scene, conf.cameras, conf.render


def render_timing(resolution: int, n: int) -> dict:
    scene_p, cam_p, render_p = configs("apple", f"cameras.resolution={resolution}", f"cameras.n_views={n}")
    scene = build_scene(scene_p)
    cams = place_cameras(cam_p, scene.crown_centre, scene.crown_radii)
    renderer = Renderer(scene, render_p)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        renderer.render(cams, i)
        times.append(time.perf_counter() - t0)
    return {"resolution": resolution, "views": n, "median_s": float(np.median(times)),
            "min_s": float(np.min(times)), "triangles": int(len(scene.mesh.triangles))}


def preset_stats(preset: str, views: int, workdir: Path) -> dict:
    scene_p, cam_p, render_p = configs(preset, f"cameras.n_views={views}", "cameras.resolution=256")
    report = generate(scene_p, cam_p, render_p, workdir / preset, progress=False)
    fruits = json.loads((workdir / preset / "fruits.json").read_text())["fruits"]
    truth = [f for f in fruits if f["on_tree"] and f["in_roi"]]
    scene = build_scene(scene_p)
    cams = place_cameras(cam_p, scene.crown_centre, scene.crown_radii)
    main = scene.fruit.on_tree & (scene.fruit.tree == MAIN_TREE)
    # projected diameter (pixels) of each truth fruit in each view, from its mean semi-axis and depth
    diam = []
    for i in range(len(cams)):
        _, z = cams.project(i, scene.fruit.centres[main])
        diam.append(2 * scene.fruit.radii[main].mean(1) * cams.fx[i] / z)
    return {"preset": preset, "truth": len(truth), "distractors": report.n_distractors,
            "projected_diameter_px": float(np.median(np.concatenate(diam))),
            "visible_px_per_seen_view": report.mean_fruit_px,
            "seen_in_3plus_views": report.visible_3plus,
            "seen_in_0_views": float(np.mean([f["n_views"] == 0 for f in truth])),
            "generate_s": report.render_seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--timing-views", type=int, default=15)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    timing = [render_timing(r, args.timing_views) for r in (256, 512)]
    for t in timing:
        print(f"render {t['resolution']}^2: median {t['median_s']:.3f} s/view ({t['triangles']} triangles)")
    with tempfile.TemporaryDirectory() as tmp:
        scene_p, cam_p, render_p = configs("apple", f"cameras.n_views={args.views}", "cameras.resolution=512")
        t0 = time.perf_counter()
        generate(scene_p, cam_p, render_p, Path(tmp) / "apple512", progress=False)
        full_512 = time.perf_counter() - t0
        print(f"generate apple, {args.views} views at 512^2 (render + write): {full_512:.1f} s")
        stats = []
        for preset in PRESETS:
            s = preset_stats(preset, args.views, Path(tmp))
            stats.append(s)
            print(json.dumps(s))
    command = "python " + " ".join(sys.argv)
    result = {"date": date.today().isoformat(), "command": command, "machine": platform.processor() or platform.machine(),
              "render": timing, "generate_apple_512_s": full_512, "views": args.views, "presets": stats}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "synth.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Synthetic scenes benchmark", "", f"Date: {result['date']}  ", f"Command: `{command}`  ",
             "Machine: 2 CPU cores (shared), open3d RaycastingScene, shadows on, supersample 2.", "",
             "| resolution | median s/view | triangles |", "| --- | --- | --- |"]
    lines += [f"| {t['resolution']}² | {t['median_s']:.3f} | {t['triangles']} |" for t in timing]
    lines += ["", f"Generating the apple dataset, {args.views} views at 512² (render + PNG writes): {full_512:.1f} s", "",
              f"Per preset, {args.views} views at 256² (hemisphere):", "",
              "| preset | truth fruit | distractors | projected diameter px (median) | visible px per seen view | "
              "seen in ≥3 views | seen in 0 views | generate s |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {s['preset']} | {s['truth']} | {s['distractors']} | {s['projected_diameter_px']:.1f} | "
              f"{s['visible_px_per_seen_view']:.1f} | {100 * s['seen_in_3plus_views']:.1f}% | "
              f"{100 * s['seen_in_0_views']:.1f}% | {s['generate_s']:.1f} |" for s in stats]
    (args.out / "synth.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'synth.md'}")


if __name__ == "__main__":
    main()
