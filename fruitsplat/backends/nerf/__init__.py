"""Semantic NeRF backend: Capture (posed images + fruit masks) -> NerfField (density, colour, fruit) in pure PyTorch."""

from fruitsplat.backends.nerf.config import NerfConfig
from fruitsplat.backends.nerf.field import NerfField
from fruitsplat.backends.nerf.trainer import NerfBackend

__all__ = ["NerfBackend", "NerfConfig", "NerfField"]
