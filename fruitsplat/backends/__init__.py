"""Backends: a backend config (conf/backend/*.yaml) -> a Backend that fits a Capture and exposes a Field."""

from __future__ import annotations

import torch

from fruitsplat.backends.base import Field, NullRecorder, Recorder, resolve_device
from fruitsplat.errors import ConfigError


def make_backend(cfg, device: str | torch.device = "cpu"):
    """The backend a config describes, on `device` ('auto' picks CUDA when present)."""
    from fruitsplat.backends.nerf import NerfBackend, NerfConfig
    from fruitsplat.backends.splat import SplatBackend, SplatConfig

    dev = resolve_device(device) if isinstance(device, str) else device
    if isinstance(cfg, NerfConfig):
        return NerfBackend(cfg, device=dev)
    if isinstance(cfg, SplatConfig):
        return SplatBackend(cfg, device=dev)
    raise ConfigError(f"backend: no backend implements a config of type {type(cfg).__name__}")


__all__ = ["Field", "NullRecorder", "Recorder", "make_backend", "resolve_device"]
