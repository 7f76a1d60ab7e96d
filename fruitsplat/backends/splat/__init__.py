"""Semantic Gaussian splatting backend: Capture -> Gaussians with a fruit logit each, in pure PyTorch."""
