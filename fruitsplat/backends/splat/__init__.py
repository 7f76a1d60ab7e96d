"""Semantic Gaussian splatting backend: Capture (posed images + fruit masks) -> Gaussians with a fruit logit each, in pure PyTorch."""

from fruitsplat.backends.splat.config import SplatConfig
from fruitsplat.backends.splat.field import SplatField
from fruitsplat.backends.splat.trainer import SplatBackend

__all__ = ["SplatBackend", "SplatConfig", "SplatField"]
