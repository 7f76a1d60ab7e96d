"""The protocols every backend implements: `Field` (what the exporter samples) and `Backend` (fit, render, save/load)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from fruitsplat.capture import ROI


@runtime_checkable
class Field(Protocol):
    """A trained scene, queried at points of the frame it was trained in.

    `query` must be callable on any chunk of points and give the same values however the points are
    chunked. density is the volume density σ (1 / length unit of the training frame), fruit_prob is
    P(fruit | x) in [0, 1], rgb in [0, 1].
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
