"""A finished run folder -> where its rendered fruit masks differ from the truth: fruit IoU at several thresholds
on the held-out (or training) views, and how many of the wrong pixels lie on a fruit's edge.

    python experiments/diagnose_fruit_iou.py RUN_DIR [--views heldout|train] [--every N] [--refit-epochs E]

The run's held-out fruit IoU (metrics.json: heldout.fruit_iou) is the IoU at 0.5 on the held-out views. This
tells a fruit channel that is too cautious (a better IoU at a lower threshold) from one too blurred to fit (no
threshold reaches the truth's own score at a lower resolution, results/ceiling.md), and, on the training views, a
field that cannot fit its own views from one that does not generalise. --refit-epochs (splat only) trains the fruit
logits alone on the training views at full resolution for E epochs, the geometry frozen, and scores again: if the
IoU does not move, the fit's geometry is what limits the masks. Prints only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from fruitsplat.backends import make_backend
from fruitsplat.backends.base import mask_iou
from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage, split_views
from saved_run import run_overrides  # this folder, first on the path of a script

THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def edge_pixels(truth: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels within one pixel of the truth mask's boundary (on either side)."""
    import cv2

    t = truth.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    return cv2.dilate(t, kernel) != cv2.erode(t, kernel)


def score(render, capture) -> dict:
    """IoU per threshold (mean over views; the held-out score's `mask_iou`) and the pixel tallies at 0.5 of
    `render(cameras, i)["fruit"]`."""
    cap = capture.transformed(capture.to_input)
    ious = {t: [] for t in THRESHOLDS}
    tally = np.zeros(5)
    for i in range(len(cap)):
        prob, truth = render(cap.cameras, i)["fruit"], cap.masks[i] > 0.5
        for t in THRESHOLDS:
            ious[t].append(mask_iou(torch.from_numpy(prob), torch.from_numpy(cap.masks[i]), t))
        p, edge = prob > 0.5, edge_pixels(truth)
        false, missed = p & ~truth, ~p & truth
        tally += [truth.sum(), false.sum(), (false & edge).sum(), missed.sum(), (missed & edge).sum()]
    return {"iou": {t: float(np.mean(v)) for t, v in ious.items()}, "tally": tally}


def refit_fruit(backend, capture, epochs: int, lr: float) -> None:
    """Train the splat's fruit logits alone, every training view at full resolution once per epoch, in a fixed
    order per epoch; means, shapes, opacities and colours stay as fitted."""
    import torch
    import torch.nn.functional as F

    from fruitsplat.backends.splat.trainer import PROB_EPS, view_camera

    g = backend.gaussians
    for p in g.params.values():
        p.requires_grad_(False)
    logits = g.params["fruit_logits"].requires_grad_(True)
    opt = torch.optim.Adam([logits], lr=lr)
    cams = capture.cameras.transformed(backend.to_model.compose(capture.to_input))
    masks = torch.from_numpy(np.asarray(capture.masks, np.float32))
    background = torch.tensor(backend.cfg.background, dtype=torch.float32, device=backend.device)
    for epoch in range(epochs):
        for i in np.random.default_rng(epoch).permutation(len(capture)):
            cam = view_camera(cams, int(i), backend.device)
            _, fruit, _, _, _ = backend._render(cam, backend._active_sh(backend.step), background, with_depth=False)
            loss = F.binary_cross_entropy(fruit.clamp(PROB_EPS, 1 - PROB_EPS), masks[i].to(backend.device))
            opt.zero_grad()
            loss.backward()
            opt.step()


def report(name: str, s: dict) -> str:
    ious = "  ".join(f"{t}: {v:.3f}" for t, v in s["iou"].items())
    truth, false, false_edge, missed, missed_edge = s["tally"]
    return (f"{name}: IoU at threshold {ious}\n    at 0.5: predicted {int(truth - missed + false)} px for {int(truth)} "
            f"truth px; false {int(false)} ({false_edge / max(false, 1):.0%} on an edge), missed {int(missed)} "
            f"({missed_edge / max(missed, 1):.0%} on an edge)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--views", choices=("heldout", "train"), default="heldout")
    ap.add_argument("--every", type=int, default=1, help="score every N-th of those views")
    ap.add_argument("--refit-epochs", type=int, default=0)
    ap.add_argument("--refit-lr", type=float, default=0.05)
    args = ap.parse_args()
    conf = compose("config", run_overrides(args.run))
    train, test = split_views(load_stage(conf), conf.holdout_every)
    if test is None and args.views == "heldout":
        raise SystemExit(f"{args.run}: the run held out no views (holdout_every={conf.holdout_every})")
    if train.masks is None:
        raise SystemExit(f"{args.run}: the dataset has no fruit masks to score against")
    backend = make_backend(conf.backend, conf.device).load(args.run / "model.pt")
    scored = (test if args.views == "heldout" else train)
    scored = scored.subset(np.arange(0, len(scored), max(args.every, 1)))
    print(report(f"{args.views} views ({len(scored)})", score(backend.render, scored)))
    if args.refit_epochs:
        if backend.name != "splat":
            raise SystemExit("--refit-epochs: only the splat's fruit logits can be re-fitted alone")
        refit_fruit(backend, train, args.refit_epochs, args.refit_lr)
        print(report(f"after {args.refit_epochs} epochs of fruit logits alone", score(backend.render, scored)))


if __name__ == "__main__":
    main()
