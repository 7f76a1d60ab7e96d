"""Benchmark of the NeRF backend on the default synthetic apple scene: fit, held-out PSNR/IoU, export, count, F1.

    python experiments/bench_nerf.py [--steps N] [overrides for fruitsplat.config.compose ...]

Every 10th view is held out. Prints and writes nerf.md / nerf.json under experiments/results/.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from dataclasses import asdict
from datetime import date
from pathlib import Path

import numpy as np
import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import fit
from fruitsplat.backends.nerf import NerfBackend
from fruitsplat.config import compose
from fruitsplat.count import count_fruit
from fruitsplat.evaluate import evaluate
from fruitsplat.export import export_fruit_cloud
from fruitsplat.io import load_capture


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    conf = compose("config", ["backend=nerf", *args.overrides])
    torch.set_num_threads(2)
    capture = load_capture(conf.data, conf.scene, conf.cameras, conf.render)
    test_idx = np.arange(0, len(capture), 10)
    train = capture.subset(np.setdiff1d(np.arange(len(capture)), test_idx))
    test = capture.subset(test_idx)
    backend = NerfBackend(conf.backend)
    report = fit(backend, train, eval_capture=test)
    field, roi, to_world = backend.field(capture)
    radius = capture.fruit.radius
    t0 = time.perf_counter()
    cloud, stats = export_fruit_cloud(field, roi, conf.export, fruit_radius=radius, to_world=to_world)
    export_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = count_fruit(cloud, conf.fruit, conf.count, radius=radius)
    count_s = time.perf_counter() - t0
    metrics = evaluate(result.centres, capture.truth, radius)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"date": date.today().isoformat(), "command": "python " + " ".join(sys.argv), "machine": platform.machine(),
           "threads": torch.get_num_threads(), "fit_s": report.seconds, "steps": report.steps,
           "step_s": report.times, "heldout": report.eval, "export_s": export_s,
           "export_points": len(cloud), "export_stats": asdict(stats), "count_s": count_s, "count": result.count,
           "kinds": result.kinds(), "metrics": metrics, "peak_rss_mb": peak_mb}
    print(json.dumps(out, indent=1, default=str))
    args.out.mkdir(parents=True, exist_ok=True)
    tag = f"_{args.tag}" if args.tag else ""
    (args.out / f"nerf{tag}.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
    h = metrics["hungarian"]
    (args.out / f"nerf{tag}.md").write_text(
        f"# NeRF backend on the default apple scene\n\nDate: {out['date']}  \nCommand: `{out['command']}`  \n"
        f"Machine: 2 CPU cores (shared), {out['threads']} torch threads; one run.\n\n"
        f"| fit s | steps | s/step (sampling / forward / backward) | held-out PSNR | held-out fruit IoU | "
        f"export s | points | count | truth | P | R | F1 | peak RSS MB |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
        f"| {out['fit_s']:.0f} | {out['steps']} | {out['step_s']['step']:.3f} ({out['step_s']['sampling']:.3f} / "
        f"{out['step_s']['forward']:.3f} / {out['step_s']['backward']:.3f}) | {report.eval.get('psnr', float('nan')):.2f} | "
        f"{report.eval.get('fruit_iou', float('nan')):.3f} | {export_s:.0f} | {len(cloud)} | {result.count} | {h['truth']} | "
        f"{h['precision']:.3f} | {h['recall']:.3f} | {h['f1']:.3f} | {peak_mb:.0f} |\n")


if __name__ == "__main__":
    main()
