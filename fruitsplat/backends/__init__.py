"""Radiance-field backends (semantic NeRF, semantic Gaussian splatting) behind the protocols in `base`."""
