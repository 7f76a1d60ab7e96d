"""Fruit-size benchmark: the radius `size.radius_from_masks` reads from a synthetic dataset's exact masks and true
depth maps, against the true radius, per dataset (the resolution and preset are the dataset's).

    python experiments/bench_size.py DATASET ... [--tag NAME]

DATASET: folders written by fruitsplat-synth (transforms.json, semantics/, depths/, scene.json). Prints one line
per dataset and writes experiments/results/size[_NAME].md and .json.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from fruitsplat.io.images import read_mask
from fruitsplat.size import SizeOptions, radius_from_masks

RESULTS = Path(__file__).parent / "results"


def measure(root: Path, opts: SizeOptions) -> dict:
    meta = json.loads((root / "transforms.json").read_text())
    fruit = json.loads((root / "scene.json").read_text())["scene"]["fruit"]
    scale = meta.get("depth_unit_scale_factor", 1e-3)
    masks, depths, focal = [], [], []
    for frame in meta["frames"]:
        stem = Path(frame["file_path"]).stem
        masks.append(read_mask(root / "semantics" / f"{stem}.png"))
        depths.append(cv2.imread(str(root / "depths" / f"{stem}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * scale)
        focal.append(frame.get("fl_x", meta.get("fl_x")))
    radius, blobs, spread = radius_from_masks(np.stack(masks), np.stack(depths), np.asarray(focal, float),
                                              fruit["axes"], opts)
    return {"dataset": root.name, "fruit": fruit["name"], "size_px": list(masks[0].shape[::-1]),
            "true_radius": fruit["radius"], "radius": radius, "ratio": radius / fruit["radius"], "blobs": blobs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="+", type=Path)
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    rows = []
    for root in args.datasets:
        rows.append(measure(root, SizeOptions()))
        print(json.dumps(rows[-1]))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = " ".join(["python", "experiments/bench_size.py", *sys.argv[1:]])
    stem = "size" + (f"_{args.tag}" if args.tag else "")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps({"command": command, "date": stamp, "rows": rows}, indent=2) + "\n")
    lines = ["# Fruit radius from exact masks and true depths", "", f"Measured {stamp}.", "", "```bash", command, "```",
             "", "| dataset | fruit | image | blobs | read / true radius |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['dataset']} | {r['fruit']} | {r['size_px'][0]}x{r['size_px'][1]} | {r['blobs']} | {r['ratio']:.2f}× |"
              for r in rows]
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
