"""What held-out PSNR and fruit IoU a reconstruction can reach at a given level of detail, per scene.

    python experiments/bench_ceiling.py [--scenes apple pear ...] [--leaves 14000 7000 3000]
                                        [--factors 1.25 1.5 2 3 4] [--shifts 0.5 1] [--out experiments/results]

For the held-out views of each scene (every `holdout_every`-th view, as in a run), it scores stand-ins for a
reconstruction against the ground truth with the same metrics a backend's fit reports:
  - the true image and mask at 1/f of the resolution (area-averaged, bilinear back up): a model that gets
    everything right down to f pixels and nothing finer;
  - the true image and mask shifted by a fraction of a pixel (bilinear): a model that is exact but whose
    geometry or poses are off by that much.
The fruit mask is thresholded at 0.5, as in `fruitsplat.backends.base.mask_iou`. This tells whether a target
(e.g. PSNR 25 dB, fruit IoU 0.85) is a question of capacity or one of pixel-exact detail.
Writes ceiling.md and ceiling.json under --out.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends.base import mask_iou, psnr
from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage, split_views


def coarse(x: np.ndarray, factor: float) -> np.ndarray:
    """(H, W[, C]) float image kept only down to `factor` pixels: area-downsampled, bilinear back up."""
    h, w = x.shape[:2]
    small = cv2.resize(x, (max(1, round(w / factor)), max(1, round(h / factor))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def shifted(x: np.ndarray, pixels: float) -> np.ndarray:
    """(H, W[, C]) image moved by `pixels` along both axes (bilinear, edges replicated)."""
    h, w = x.shape[:2]
    move = np.float32([[1, 0, pixels / np.sqrt(2)], [0, 1, pixels / np.sqrt(2)]])
    return cv2.warpAffine(x, move, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def score(images: np.ndarray, masks: np.ndarray, degrade) -> dict:
    """Mean PSNR (dB) and fruit IoU of `degrade(x)` against x over views; images (N, H, W, 3), masks (N, H, W)."""
    ps, ious = [], []
    for image, mask in zip(images, masks):
        mask = mask.astype(np.float32)
        ps.append(psnr(torch.from_numpy(degrade(image)), torch.from_numpy(image)))
        ious.append(mask_iou(torch.from_numpy(degrade(mask)), torch.from_numpy(mask)))
    return {"psnr": float(np.mean(ps)), "fruit_iou": float(np.mean(ious))}


def scene_rows(scene: str, leaves: int | None, factors: list[float], shifts: list[float]) -> dict:
    overrides = [f"scene={scene}"] + ([f"scene.leaves.count={leaves}"] if leaves is not None else [])
    conf = compose("config", overrides)
    _, test = split_views(load_stage(conf), conf.holdout_every)
    if test is None or test.masks is None:
        raise SystemExit(f"{scene}: needs held-out views with masks (holdout_every={conf.holdout_every})")
    rows = [{"stand_in": f"1/{f:g} resolution", **score(test.images, test.masks, lambda x, f=f: coarse(x, f))}
            for f in factors]
    rows += [{"stand_in": f"{s:g} px shift", **score(test.images, test.masks, lambda x, s=s: shifted(x, s))}
             for s in shifts]
    return {"scene": scene, "leaves": int(conf.scene.leaves.count), "views": len(test),
            "fruit_share": float(test.masks.mean()), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["apple"])
    ap.add_argument("--leaves", nargs="*", type=int, default=[],
                    help="leaf counts to try on every scene besides the preset's own")
    ap.add_argument("--factors", nargs="+", type=float, default=[1.25, 1.5, 2, 3, 4])
    ap.add_argument("--shifts", nargs="+", type=float, default=[0.5, 1.0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    results = []
    for scene in args.scenes:
        for leaves in [None, *args.leaves]:
            r = scene_rows(scene, leaves, args.factors, args.shifts)
            results.append(r)
            for row in r["rows"]:
                print(f"{scene} ({r['leaves']} leaves) {row['stand_in']}: psnr {row['psnr']:.2f} iou {row['fruit_iou']:.3f}")
    command = "python " + " ".join(sys.argv)
    out = {"date": date.today().isoformat(), "command": command, "machine": platform.machine(), "scenes": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ceiling.json").write_text(json.dumps(out, indent=2) + "\n")
    stand_ins = [row["stand_in"] for row in results[0]["rows"]]
    lines = ["# What held-out PSNR / fruit IoU a reconstruction can reach at a given level of detail", "",
             f"Date: {out['date']}  ", f"Command: `{command}`  ",
             "Held-out views (every `holdout_every`-th) of each scene at 256²; each stand-in is the ground truth "
             "degraded (lower resolution: area down, bilinear up; or a sub-pixel shift) and scored with the "
             "backends' own PSNR and IoU (mask > 0.5).", "",
             "| scene | leaves | fruit share | " + " | ".join(stand_ins) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in stand_ins) + " |"]
    for r in results:
        cells = [f"{row['psnr']:.1f} dB / {row['fruit_iou']:.2f}" for row in r["rows"]]
        lines.append(f"| {r['scene']} | {r['leaves']} | {100 * r['fruit_share']:.1f}% | " + " | ".join(cells) + " |")
    (args.out / "ceiling.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'ceiling.md'}")


if __name__ == "__main__":
    main()
