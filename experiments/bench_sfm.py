"""SfM benchmark: unposed photos -> features, matches and incremental mapping as `data=colmap` runs them; prints and
records seconds per step, images registered and, with the true cameras, the pose error after a similarity fit.

    python experiments/bench_sfm.py PHOTOS [--truth cameras_true.json] [--work DIR] [--tag NAME]
                                    [--mapper KEY=VALUE ...] [sfm overrides: max_num_features=4096 ...]

PHOTOS holds images/. Features and matches go to --work (kept, and reused when present with the same settings),
so mapper variants (`--mapper mapper.abs_pose_min_num_inliers=15`, several allowed, each one run) are cheap to
compare. Results go to experiments/results/sfm[_NAME].md and .json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

import fruitsplat  # noqa: F401  (numpy before pycolmap)
from fruitsplat.frames import Similarity
from fruitsplat.io import sfm
from fruitsplat.io.images import write_json

RESULTS = Path(__file__).parent / "results"


def true_centres(path: Path) -> dict[str, np.ndarray]:
    meta = json.loads(path.read_text())
    return {Path(f["file_path"]).name: np.asarray(f["transform_matrix"], dtype=np.float64)[:3, 3] for f in meta["frames"]}


def pose_error(rec, truth: dict[str, np.ndarray]) -> dict:
    """Camera centres of a reconstruction against the truth, after the best similarity: rms and max, in
    the truth's units and as a fraction of the cameras' spread."""
    est = {rec.image(i).name: rec.image(i).projection_center() for i in rec.reg_image_ids()}
    names = sorted(set(est) & set(truth))
    a, b = np.stack([est[n] for n in names]), np.stack([truth[n] for n in names])
    residual = np.linalg.norm(Similarity.fit(a, b).apply_points(a) - b, axis=1)
    spread = float(np.sqrt(((b - b.mean(0)) ** 2).sum(1).mean()))
    rms = float(np.sqrt((residual ** 2).mean()))
    return {"rms": rms, "max": float(residual.max()), "rms_of_spread": rms / spread}


def set_option(options, key: str, value: str) -> None:
    target = options
    *path, name = key.split(".")
    for part in path:
        target = getattr(target, part)
    current = getattr(target, name)
    setattr(target, name, type(current)(json.loads(value) if not isinstance(current, str) else value))


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("photos", type=Path)
    ap.add_argument("--truth", type=Path)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--tag", default="")
    ap.add_argument("--mapper", action="append", default=[], help="KEY=VALUE[,KEY=VALUE] of a mapping variant")
    ap.add_argument("overrides", nargs="*", help="SfMOptions fields, e.g. max_num_features=4096 matcher=sequential")
    args = ap.parse_intermixed_args()

    opts = sfm.SfMOptions()
    for item in args.overrides:
        key, value = item.split("=", 1)
        set_option(opts, key, value)
    image_dir = args.photos / "images"
    names = sfm.list_images(image_dir)
    work = args.work or args.photos / ".bench_sfm"
    key = sfm.matching_key(image_dir, names, opts)
    timings = {}
    copies = sfm.matched_before(work, key)
    if copies is None:
        work.mkdir(parents=True, exist_ok=True)
        (work / "database.db").unlink(missing_ok=True)
        start = time.perf_counter()
        copies = sfm.prepare_images(image_dir, names, work / "images", opts.max_image_size)
        timings["copies_s"] = time.perf_counter() - start
        start = time.perf_counter()
        sfm._extract_and_match(work / "database.db", copies, names, opts)
        timings["features_and_matches_s"] = time.perf_counter() - start
        write_json(work / sfm.MATCHED, {"key": key, "full_sizes": copies.full_sizes, "focal_px": copies.focal_px})
    truth = true_centres(args.truth) if args.truth else None
    variants = []
    for spec in [""] + args.mapper:  # "": the settings as data=colmap runs them
        mapping = sfm.mapping_options(opts)
        for item in filter(None, spec.split(",")):
            k, v = item.split("=", 1)
            set_option(mapping, k, v)
        out = work / f"sparse_{len(variants)}"
        out.mkdir(exist_ok=True)
        start = time.perf_counter()
        models = pycolmap.incremental_mapping(work / "database.db", copies.folder, out, options=mapping)
        seconds = time.perf_counter() - start
        rec = max(models.values(), key=lambda m: m.num_reg_images()) if models else None
        row = {"mapper": spec or "as data.sfm sets it", "mapping_s": round(seconds, 1), "models": len(models),
               "registered": rec.num_reg_images() if rec else 0, "of": len(names)}
        if rec is not None and truth:
            row.update({k: round(v, 5) for k, v in pose_error(rec, truth).items()})
        variants.append(row)
        print(json.dumps(row))
    summary = {"command": " ".join(["python", "experiments/bench_sfm.py", *sys.argv[1:]]),
               "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
               "options": {k: str(v) for k, v in opts.__dict__.items()},
               "timings_s": {k: round(v, 1) for k, v in timings.items()}, "variants": variants}
    RESULTS.mkdir(exist_ok=True)
    stem = "sfm" + (f"_{args.tag}" if args.tag else "")
    (RESULTS / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [f"# SfM on {len(names)} photos ({args.photos.name})", "",
             f"Measured {summary['date']} on the 2-core CPU machine.", "", "```bash", summary["command"], "```", "",
             f"Features and matches: {summary['timings_s'] or 'reused from an earlier run of the same settings'}", "",
             "| mapper | registered | models | mapping s | pose rms (of spread) | max |", "| --- | --- | --- | --- | --- | --- |"]
    for r in variants:
        err = f"{r['rms']:.4f} ({100 * r['rms_of_spread']:.2f} %) | {r['max']:.4f}" if "rms" in r else "– | –"
        lines.append(f"| {r['mapper']} | {r['registered']}/{r['of']} | {r['models']} | {r['mapping_s']} | {err} |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
