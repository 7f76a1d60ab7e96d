"""Dense voxel grids with trilinear interpolation by an 8-corner gather: points (M, 3) in [-1, 1]³ -> features (M, C).

`index_select` on a flattened (cells, C) table and a weighted sum is faster on CPU than 3D
`grid_sample` (0.65 vs 1.0 s per step when measured) and its backward is a plain index_add. On float32 CPU
tensors the same lookup runs in a compiled kernel (kernels/grid.c) where a C compiler builds it: the weights, the
gather and the sum in one pass, and a backward that adds into the table without (M, 8) temporaries.
"""

from __future__ import annotations

import torch
from torch import nn

from fruitsplat.backends import kernels
from fruitsplat.backends.kernels import c_int, i64, ptr

GRID_SIGNATURES = (  # grid.c's functions, as ctypes declares them
    ("fs_grid_forward", (i64, i64, i64, ptr, ptr, ptr, c_int), None),
    ("fs_grid_backward", (i64, i64, i64, ptr, ptr, ptr), None),
)


class _KernelLookup(torch.autograd.Function):
    """table (res³, C), points (M, 3) float32 -> (M, C); gradients to the table only."""

    @staticmethod
    def forward(ctx, table, points, res: int, lib):
        out = torch.empty(len(points), table.shape[1], dtype=table.dtype)
        lib.fs_grid_forward(len(points), res, table.shape[1], points.data_ptr(), table.data_ptr(), out.data_ptr(),
                            torch.get_num_threads())
        ctx.save_for_backward(points)
        ctx.args = (res, lib, table.shape)
        return out

    @staticmethod
    def backward(ctx, g_out):
        (points,) = ctx.saved_tensors
        res, lib, shape = ctx.args
        g_out = g_out.contiguous()  # bound to a name: a temporary's memory would be freed before the call reads it
        g_table = torch.zeros(shape, dtype=g_out.dtype)
        lib.fs_grid_backward(len(points), res, shape[1], points.data_ptr(), g_out.data_ptr(), g_table.data_ptr())
        return g_table, None, None, None


class DenseGrid(nn.Module):
    def __init__(self, res: int, channels: int, init: float = 0.0, kernel: str = "auto"):
        """kernel (backend.kernel): "auto" = the compiled lookup on float32 CPU tensors where a compiler builds
        it, "torch" = always the gather below (the reference), "c" = the compiled lookup or an error."""
        super().__init__()
        self.res, self.channels, self.kernel = res, channels, kernel
        self.table = nn.Parameter(torch.full((res**3, channels), float(init)))

    def _lib(self, points: torch.Tensor):
        usable = (self.table.device.type == "cpu" and self.table.dtype == torch.float32
                  and points.dtype == torch.float32 and not points.requires_grad)
        return kernels.pick(self.kernel, usable, "grid", GRID_SIGNATURES, "backend.kernel")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (M, 3) in [-1, 1] (grid corners at ±1) -> (M, C)."""
        lib = self._lib(points)
        if lib is not None:
            return _KernelLookup.apply(self.table, points.contiguous(), self.res, lib)
        r = self.res
        x = (points.clamp(-1, 1) + 1) * 0.5 * (r - 1)
        base = x.floor().clamp(0, r - 2)
        f = x - base
        b = base.long()
        corner = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], device=points.device)
        c = b[:, None] + corner[None]  # (M, 8, 3)
        idx = (c[..., 0] * r + c[..., 1]) * r + c[..., 2]
        w = torch.where(corner[None].bool(), f[:, None], 1 - f[:, None]).prod(-1)  # (M, 8)
        # one gather for all corners: its backward is a single index_add into the table
        values = self.table.index_select(0, idx.reshape(-1)).view(len(points), 8, self.channels)
        return (values * w[..., None]).sum(1)

    def as_volume(self) -> torch.Tensor:
        """(C, R, R, R) view of the table."""
        return self.table.view(self.res, self.res, self.res, self.channels).permute(3, 0, 1, 2)

    def total_variation(self) -> torch.Tensor:
        v = self.as_volume()
        return ((v[:, 1:] - v[:, :-1]) ** 2).mean() + ((v[:, :, 1:] - v[:, :, :-1]) ** 2).mean() + \
            ((v[:, :, :, 1:] - v[:, :, :, :-1]) ** 2).mean()
