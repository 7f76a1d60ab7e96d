"""Real spherical harmonics up to degree 3: (N, K, 3) coefficients + (N, 3) view directions -> (N, 3) colour."""

from __future__ import annotations

import math

import torch

# Normalisation constants of the real SH basis Y_l^m (the usual graphics ordering of 3DGS files).
_C0 = 0.5 / math.sqrt(math.pi)
_C1 = math.sqrt(3.0 / (4 * math.pi))
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def n_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """Colour in [0, 1] -> the degree-0 coefficient that reproduces it."""
    return (rgb - 0.5) / _C0


def sh_to_rgb(coeffs: torch.Tensor, dirs: torch.Tensor | None, degree: int) -> torch.Tensor:
    """coeffs (N, K >= (degree+1)², 3), unit dirs (N, 3) from camera to Gaussian -> colour (N, 3) clamped >= 0."""
    out = _C0 * coeffs[:, 0]
    if degree > 0:
        x, y, z = (dirs[:, i : i + 1] for i in range(3))
        out = out - _C1 * y * coeffs[:, 1] + _C1 * z * coeffs[:, 2] - _C1 * x * coeffs[:, 3]
        if degree > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            out = (out + _C2[0] * xy * coeffs[:, 4] + _C2[1] * yz * coeffs[:, 5]
                   + _C2[2] * (2 * zz - xx - yy) * coeffs[:, 6] + _C2[3] * xz * coeffs[:, 7]
                   + _C2[4] * (xx - yy) * coeffs[:, 8])
            if degree > 2:
                out = (out + _C3[0] * y * (3 * xx - yy) * coeffs[:, 9] + _C3[1] * xy * z * coeffs[:, 10]
                       + _C3[2] * y * (4 * zz - xx - yy) * coeffs[:, 11]
                       + _C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[:, 12]
                       + _C3[4] * x * (4 * zz - xx - yy) * coeffs[:, 13] + _C3[5] * z * (xx - yy) * coeffs[:, 14]
                       + _C3[6] * x * (xx - 3 * yy) * coeffs[:, 15])
    return (out + 0.5).clamp_min(0.0)
