"""Backends: a backend config (conf/backend/*.yaml) -> a registered Backend that the fit loop trains on a Capture."""

from __future__ import annotations

import torch

from fruitsplat.backends.base import BACKENDS, Backend, Field, NullRecorder, Recorder, register_backend, resolve_device
from fruitsplat.backends.loop import fit
from fruitsplat.errors import ConfigError


def registered() -> dict[str, type[Backend]]:
    """name -> Backend class of every backend; a new one is one package + one YAML + its import here."""
    import fruitsplat.backends.nerf  # noqa: F401  (each registers itself with @register_backend)
    import fruitsplat.backends.oracle  # noqa: F401
    import fruitsplat.backends.splat  # noqa: F401

    return dict(BACKENDS)


def make_backend(cfg, device: str | torch.device = "cpu") -> Backend:
    """The registered backend that a config names (`cfg.name`), on `device` ('auto' picks CUDA when present)."""
    cls = registered().get(getattr(cfg, "name", None))
    if cls is None:
        raise ConfigError(f"backend.name={getattr(cfg, 'name', None)!r}: no such backend; registered: {sorted(BACKENDS)}")
    if not isinstance(cfg, cls.config_type):
        raise ConfigError(f"backend.name={cfg.name}: expects a {cls.config_type.__name__}, got {type(cfg).__name__}")
    dev = resolve_device(device) if isinstance(device, str) else device
    return cls(cfg, device=dev)


__all__ = ["Backend", "Field", "NullRecorder", "Recorder", "fit", "make_backend", "register_backend", "registered",
           "resolve_device"]
