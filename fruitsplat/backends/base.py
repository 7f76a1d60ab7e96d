"""The protocols every backend implements (`Field`: what the exporter samples), and what backends share: the model frame, image metrics."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from fruitsplat.capture import ROI
from fruitsplat.frames import Similarity


@runtime_checkable
class Field(Protocol):
    """A trained scene, queried at points of the frame it was trained in.

    `query` must be callable on any chunk of points and give the same values however the points are
    chunked. density is the volume density σ (1 / length unit of the training frame), fruit_prob is
    P(fruit | x) in [0, 1], rgb in [0, 1].

    A field may also offer `prefiltered(spacing) -> Field`: the field to sample on a grid of that spacing
    (training-frame units). The exporter uses it when present, so fields of discrete primitives
    (Gaussians thinner than a voxel) are not missed between grid points.

    A field may also offer `fruit_support(points, fruit_threshold, min_density) -> (M,) bool`: False only
    where fruit_prob < fruit_threshold or density < min_density for sure. The exporter then queries only
    the points it marks, so the test must never drop a point the exporter would keep.

    And `support_boxes(fruit_threshold, min_density) -> (lo, hi)`, (K, 3) each: boxes outside whose union
    no point passes both tests. The exporter then walks only the grid bricks the boxes meet.
    """

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (M, 3) -> density (M,), fruit_prob (M,), rgb (M, 3)."""
        ...

    def bounds(self) -> ROI:
        """Box (in the training frame) outside which the field is empty."""
        ...


class Recorder(Protocol):
    """Where training curves and images go (the rerun recorder lands with the pipeline issue)."""

    def scalar(self, name: str, step: int, value: float) -> None: ...


class NullRecorder:
    """Records nothing."""

    def scalar(self, name: str, step: int, value: float) -> None:
        return None


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; anything else is passed to torch."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class FitReport:
    """What a backend's fit() returns."""

    steps: int
    seconds: float
    final_loss: float
    times: object  # the backend's own per-part timing breakdown
    eval: dict = field(default_factory=dict)  # held-out metrics (psnr, fruit_iou) when an eval capture was given


def evaluate_views(render, capture, limit: int | None = None) -> dict[str, float]:
    """Mean PSNR and fruit-mask IoU of `render(cameras, i) -> {"rgb", "fruit", ...}` over (up to `limit`)
    views of a capture, compared in the input world frame."""
    cap = capture.transformed(capture.to_input)
    views = range(len(cap)) if limit is None else range(min(limit, len(cap)))
    ps, ious = [], []
    for i in views:
        r = render(cap.cameras, i)
        ps.append(psnr(torch.from_numpy(r["rgb"]), torch.from_numpy(cap.image(i))))
        if cap.masks is not None:
            ious.append(mask_iou(torch.from_numpy(r["fruit"]), torch.from_numpy(cap.masks[i])))
    out = {"psnr": float(np.mean(ps))}
    if ious:
        out["fruit_iou"] = float(np.mean(ious))
    return out


def modelled_box(roi: ROI, scale: float, below: float) -> tuple[np.ndarray, np.ndarray]:
    """The ROI grown by `scale` sideways and down by `below` ROI heights (the ground under the tree)."""
    half = roi.size / 2 * scale
    lo, hi = roi.centre - half, roi.centre + half
    lo[2] = min(lo[2], roi.lo[2] - below * roi.size[2])
    return lo, hi


def model_frame(roi: ROI) -> Similarity:
    """World -> model: ROI centre to the origin, largest ROI half-extent to 1."""
    scale = 2.0 / float(max(roi.size))
    return Similarity(scale, np.eye(3), -scale * roi.centre)


def model_frame_of(capture) -> Similarity:
    """Input frame -> model frame for a capture in its working frame: the model frame is centred and scaled on
    the capture's ROI, which is axis-aligned in the working frame (canonical or input, see fruitsplat.orient)."""
    return model_frame(capture.roi).compose(capture.to_input.inverse())


def working_to_model(to_model: Similarity, capture) -> Similarity:
    """The capture's working frame -> the model frame, for a backend whose `to_model` maps the input frame."""
    return to_model.compose(capture.to_input)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((pred - target) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def mask_iou(prob: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> float:
    p, t = prob > threshold, target > 0.5
    union = (p | t).sum()
    return float((p & t).sum() / union) if union > 0 else 1.0
