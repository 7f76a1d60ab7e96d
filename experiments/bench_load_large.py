"""Loading benchmark: N large JPEG photos (FruitNeRF's real trees: 350 of 6000×4000) with fruit masks, posed in a
transforms.json, read at `data.resolution=auto`; prints and records seconds and peak memory of the load alone.

    python experiments/bench_load_large.py [--n 350] [--width 6000] [--height 4000] [--fruit-radius-px 60]
                                           [--repeats 3] [--keep DIR]

The photos are not renders (rendering 350 of them would take hours): smooth noise with fruit-coloured disks and
matching masks, which is all the loader sees. Each load runs in a fresh process so its peak RSS is its own.
Results go to experiments/results/load_large.md and .json.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

RESULTS = Path(__file__).parent / "results"


def make_photos(root: Path, n: int, width: int, height: int, fruit_radius_px: float, seed: int = 0) -> None:
    """n JPEG photos and PNG masks of whole fruit of `fruit_radius_px`, on cameras in a ring around the origin."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "semantics").mkdir(parents=True, exist_ok=True)
    frames = []
    base = cv2.resize(rng.integers(0, 255, (height // 16, width // 16, 3), dtype=np.uint8), (width, height),
                      interpolation=cv2.INTER_LINEAR)  # leaf-like texture, JPEG-compressible like a photo
    for i in range(n):
        image = np.roll(base, 37 * i, axis=1)
        mask = np.zeros((height, width), np.uint8)
        for _ in range(40):
            x, y = int(rng.uniform(0, width)), int(rng.uniform(0, height))
            cv2.circle(image, (x, y), int(fruit_radius_px), (40, 60, 230), -1)  # BGR: a red fruit
            cv2.circle(mask, (x, y), int(fruit_radius_px), 255, -1)
        name = f"photo_{i:04d}"
        cv2.imwrite(str(root / "images" / f"{name}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        cv2.imwrite(str(root / "semantics" / f"{name}.png"), mask)
        angle = 2 * np.pi * i / n
        eye = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.5])
        forward = -eye / np.linalg.norm(eye)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        c2w_gl = np.eye(4)
        c2w_gl[:3, :3] = np.stack([right, up, -forward], 1)
        c2w_gl[:3, 3] = eye
        frames.append({"file_path": f"images/{name}.jpg", "transform_matrix": c2w_gl.tolist()})
    meta = {"camera_model": "OPENCV", "w": width, "h": height, "fl_x": 0.9 * width, "fl_y": 0.9 * width,
            "cx": width / 2, "cy": height / 2, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))


def load_once(root: Path) -> dict:
    """Child process: read the folder at data.resolution=auto; seconds, peak RSS and the working image size."""
    from fruitsplat.io import LoadOptions, read_nerfstudio

    start = time.perf_counter()
    cap = read_nerfstudio(root, LoadOptions(resolution="auto"))
    seconds = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"seconds": seconds, "peak_rss_mb": peak_mb, "views": len(cap), "size": [cap.width, cap.height],
            "images_mb": cap.images.nbytes / 2**20, "masks_mb": cap.masks.nbytes / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=350)
    ap.add_argument("--width", type=int, default=6000)
    ap.add_argument("--height", type=int, default=4000)
    ap.add_argument("--fruit-radius-px", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, help="write the photos here (and reuse them if present)")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(load_once(args.child)))
        return

    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp) / "photos"
        if not (root / "transforms.json").is_file():
            start = time.perf_counter()
            make_photos(root, args.n, args.width, args.height, args.fruit_radius_px)
            print(f"wrote {args.n} photos of {args.width}x{args.height} in {time.perf_counter() - start:.0f} s")
        disk_mb = sum(p.stat().st_size for p in (root / "images").iterdir()) / 2**20
        runs = []
        for r in range(args.repeats):
            out = subprocess.run([sys.executable, __file__, "--child", str(root)], check=True, capture_output=True,
                                 text=True).stdout
            runs.append(json.loads(out.strip().splitlines()[-1]))
            print(f"load {r + 1}/{args.repeats}: {runs[-1]}")
    summary = {
        "command": " ".join(["python", "experiments/bench_load_large.py", *sys.argv[1:]]),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "photos": {"n": args.n, "width": args.width, "height": args.height, "jpeg_mb": round(disk_mb, 1),
                   "fruit_radius_px": args.fruit_radius_px},
        "working_size": runs[0]["size"],
        "median_seconds": round(statistics.median(r["seconds"] for r in runs), 1),
        "median_peak_rss_mb": round(statistics.median(r["peak_rss_mb"] for r in runs)),
        "images_mb": round(runs[0]["images_mb"]), "masks_mb": round(runs[0]["masks_mb"]),
        "runs": runs,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "load_large.json").write_text(json.dumps(summary, indent=2) + "\n")
    full_float_gb = args.n * args.width * args.height * 4 * 4 / 2**30
    (RESULTS / "load_large.md").write_text(
        f"# Loading {args.n} photos of {args.width}x{args.height} at data.resolution=auto\n\n"
        f"Measured {summary['date']} on the 2-core CPU machine, medians of {len(runs)} loads, each in a fresh process.\n\n"
        f"```bash\n{summary['command']}\n```\n\n"
        f"| photos on disk | working size | seconds | peak RSS | images in memory (uint8) | masks (float32) |\n"
        f"| --- | --- | --- | --- | --- | --- |\n"
        f"| {disk_mb / 1024:.1f} GB JPEG | {runs[0]['size'][0]}x{runs[0]['size'][1]} | {summary['median_seconds']} "
        f"| {summary['median_peak_rss_mb'] / 1024:.2f} GB | {summary['images_mb']} MB | {summary['masks_mb']} MB |\n\n"
        f"Held at full size as float32 images and masks these photos would need {full_float_gb:.0f} GB. Each photo is "
        f"resized to the working size as it is read (fruit of {args.fruit_radius_px:g} px radius -> "
        f"`data.resolution_auto.fruit_radius_px`), so one photo at a time is in memory at full size.\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
