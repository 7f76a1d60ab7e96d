"""Benchmark of the splatting backend: training-step time vs number of Gaussians and resolution, and a full fit.

    python experiments/bench_splat.py steps [--checkpoint model.pt] [--sizes 5000 20000 40000] [--res 64 128 256]
                                            [--kernels torch c]
    python experiments/bench_splat.py fit [--repeats 3] [overrides for fruitsplat.config.compose ...]

`steps` times one training step (render + loss + backward + Adam) on views of the default scene, with the
Gaussians of a trained checkpoint randomly subsampled to each size (a sparser model is less opaque,
so the small sizes are pessimistic); without a checkpoint, the SfM initialisation is used. With several
`--kernels` (backend.kernel: torch = the pure-torch compositing, c = the compiled kernel) every view is
stepped with each in turn, so the ratio is measured side by side on the same views and Gaussians.
`fit` fits the default scene from scratch and reports fit seconds, held-out PSNR / fruit IoU, the
Gaussian count and peak memory (medians over the repeats). Both write splat_*.md / .json under
experiments/results/.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from datetime import date
from pathlib import Path

import torch
from kornia.metrics import ssim

import fruitsplat  # noqa: F401  (import-order guard)
from fruitsplat.backends import fit
from fruitsplat.backends.base import Kernel, working_to_model
from fruitsplat.backends.splat import SplatBackend
from fruitsplat.backends.splat.gaussians import Gaussians
from fruitsplat.backends.splat.trainer import view_camera
from fruitsplat.config import compose
from fruitsplat.io import load_capture
from fruitsplat.pipeline import split_views


def step_times(args, conf, capture) -> list[dict]:
    backend = SplatBackend(conf.backend)
    if args.checkpoint:
        backend.load(args.checkpoint)
    else:
        backend.build(capture, torch.Generator().manual_seed(0))
    full = {k: v.detach() for k, v in backend.gaussians.params.items()}
    model_cap = capture.transformed(working_to_model(backend.to_model, capture))
    rows = []
    for n in args.sizes:
        pick = torch.randperm(len(full["means"]), generator=torch.Generator().manual_seed(0))[:n]
        backend.gaussians = Gaussians({k: v[pick] for k, v in full.items()})
        backend.gaussians.make_optimizers(backend.cfg.lr, 1.0)
        for res in args.res:
            cap = model_cap.downscaled(max(1, capture.width // res))
            times = {k: [] for k in args.kernels}
            for i in range(args.views):
                cam = view_camera(cap.cameras, i, backend.device)
                target = torch.from_numpy(cap.image(i))
                for k in args.kernels:
                    backend.cfg.kernel = Kernel(k)
                    t0 = time.perf_counter()
                    rgb, fruit, _, _, proj = backend._render(cam, 0, torch.zeros(3))
                    loss = (rgb - target).abs().mean() + 1 - ssim(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], 11).mean()
                    backend.gaussians.zero_grad()
                    loss.backward()
                    backend.gaussians.step()
                    times[k].append(time.perf_counter() - t0)
            rows.append({"gaussians": len(backend.gaussians), "resolution": cap.width, "visible": len(proj.ids),
                         **{f"step_s_{k}": statistics.median(t) for k, t in times.items()}})
            print(rows[-1], flush=True)
    return rows


def fit_runs(args, conf, capture) -> list[dict]:
    train, test = split_views(capture, conf.holdout_every)
    runs = []
    for r in range(args.repeats):
        backend = SplatBackend(conf.backend)
        report = fit(backend, train, eval_capture=test, progress=True)
        runs.append({"fit_s": report.seconds, **report.eval, "gaussians": len(backend.gaussians),
                     "step_s": report.times,
                     "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})
        print(runs[-1], flush=True)
    return runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["steps", "fit"])
    ap.add_argument("overrides", nargs="*", default=[])
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 10000, 20000, 40000])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--kernels", nargs="+", default=["auto"], choices=["auto", "torch", "c"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    conf = compose("config", ["backend=splat", *args.overrides])
    capture = load_capture(conf.data, conf.scene, conf.cameras, conf.render)
    head = (f"Date: {date.today().isoformat()}  \nCommand: `python {' '.join(sys.argv)}`  \n"
            f"Machine: {args.threads} CPU threads (shared machine), device cpu.\n")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.mode == "steps":
        rows = step_times(args, conf, capture)
        lines = ["# Splatting: one training step vs Gaussians and resolution\n", head,
                 "Median over views of render + L1/SSIM loss + backward + Adam, per compositing kernel "
                 "(`backend.kernel`; with several, each view is stepped with each in turn).\n",
                 "| Gaussians | resolution | visible | " + " | ".join(f"s / step ({k})" for k in args.kernels)
                 + (f" | {args.kernels[0]} / {args.kernels[-1]} |" if len(args.kernels) > 1 else " |"),
                 "| --- | --- | --- | " + " | ".join("---" for _ in args.kernels) + (" | --- |" if len(args.kernels) > 1 else " |")]
        for r in rows:
            cells = [f"{r[f'step_s_{k}']:.3f}" for k in args.kernels]
            if len(args.kernels) > 1:
                cells.append(f"{r[f'step_s_{args.kernels[0]}'] / r[f'step_s_{args.kernels[-1]}']:.2f}")
            lines.append(f"| {r['gaussians']} | {r['resolution']}² | {r['visible']} | " + " | ".join(cells) + " |")
        name, payload = "splat_steps", rows
    else:
        runs = fit_runs(args, conf, capture)
        med = {k: statistics.median(r[k] for r in runs) for k in ("fit_s", "psnr", "fruit_iou", "gaussians", "peak_rss_mb")}
        lines = ["# Splatting: fit on the default scene (90 training views, 10 held out)\n", head,
                 f"Overrides: `{' '.join(args.overrides) or '(none)'}`; medians over {len(runs)} fits from scratch.\n",
                 "| fit s | held-out PSNR | fruit IoU | Gaussians | peak MB |", "| --- | --- | --- | --- | --- |",
                 f"| {med['fit_s']:.0f} | {med['psnr']:.2f} | {med['fruit_iou']:.3f} | {med['gaussians']:.0f} | {med['peak_rss_mb']:.0f} |"]
        name, payload = "splat_fit", {"median": med, "runs": runs}
    (args.out / f"{name}.json").write_text(json.dumps({"date": date.today().isoformat(), "command": " ".join(sys.argv),
                                                       "results": payload}, indent=2) + "\n")
    (args.out / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
