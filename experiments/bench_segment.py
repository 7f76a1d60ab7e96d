"""Segmenter quality and speed against the synthetic ground truth, per fruit preset.

    python experiments/bench_segment.py [--presets apple pear ...] [--seeds 0 2] [--views 20] [--segmenters color unet]

For every preset and evaluated seed: mean per-image fruit IoU and the paper's class-weighted IoU
(fruit and background IoU weighted by their pixel shares) of each segmenter's masks, and seconds per
image. The U-Net trains on views of other seeds of the same preset (segment.train.seeds, never an
evaluated one); its training time is reported on its own. Writes experiments/results/segment.md and .json.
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

from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage, mask_agreement
from fruitsplat.segment import make_segmenter
from fruitsplat.segment.stage import compute_masks, synthetic_training_data

PRESETS = ["apple", "pear", "plum", "lemon", "peach", "mango"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=PRESETS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 2])
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--segmenters", nargs="+", default=["color", "unet"])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("overrides", nargs="*", default=[])
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        for name in args.segmenters:
            conf = compose("config", [f"scene={preset}", f"segment={name}", f"cameras.n_views={args.views}",
                                      "render.sparse_points=0", *args.overrides])
            train_s = 0.0
            t0 = time.perf_counter()
            training = None
            if name == "unet":
                clash = set(conf.segment.train.seeds) & set(args.seeds)
                if clash:
                    sys.exit(f"segment.train.seeds {conf.segment.train.seeds} overlap the evaluated seeds {args.seeds}")
                training = synthetic_training_data(conf.segment.train, conf.scene, conf.cameras, conf.render,
                                                   conf.data.cache_dir, None)
            segmenter = make_segmenter(conf.segment, conf.fruit, "cpu", training, None, progress=False)
            train_s = time.perf_counter() - t0
            for seed in args.seeds:
                cap = load_stage(replace(conf, scene=replace(conf.scene, seed=seed)))
                t1 = time.perf_counter()
                masks = compute_masks(segmenter, cap, progress=False)
                per_image = (time.perf_counter() - t1) / len(cap)
                scores = mask_agreement(masks, cap.masks)
                rows.append({"preset": preset, "seed": seed, "segmenter": name, **scores,
                             "s_per_image": per_image, "train_s": train_s, "views": len(cap),
                             "resolution": cap.width})
                print(json.dumps(rows[-1]), flush=True)
    out = {"date": date.today().isoformat(), "command": "python " + " ".join(sys.argv), "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "segment.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# Segmenters against the synthetic ground truth\n\nDate: {out['date']}  \nCommand: `{out['command']}`  \n"
             f"Machine: 2 CPU cores (shared). {args.views} views per scene at {rows[0]['resolution']}²; IoU is the mean "
             "over images; weighted IoU weighs fruit and background IoU by their pixel shares (the paper's measure).\n",
             "| preset | segmenter | seeds | fruit IoU | weighted IoU | s / image | training s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for preset in args.presets:
        for name in args.segmenters:
            sel = [r for r in rows if r["preset"] == preset and r["segmenter"] == name]
            lines.append(f"| {preset} | {name} | {' '.join(str(r['seed']) for r in sel)} | "
                         + " / ".join(f"{r['fruit_iou']:.3f}" for r in sel) + " | "
                         + " / ".join(f"{r['weighted_iou']:.3f}" for r in sel) + " | "
                         + f"{statistics.median(r['s_per_image'] for r in sel):.3f} | {sel[0]['train_s']:.0f} |")
    (args.out / "segment.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
