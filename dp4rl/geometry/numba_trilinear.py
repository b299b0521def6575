"""Trilinear sampling of feature volumes compiled, forward and backward: the CPU path of
:func:`~dp4rl.geometry.trilinear_sample`.

It computes what ``F.grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)`` computes
on a 5D input, from continuous voxel coordinates (voxel ``i``'s centre at ``i``), in one numba loop
over the points. On a CPU PyTorch's 3D sampler runs a scalar loop whose backward also writes the
gradient of the sampling grid whether or not it is needed, and copies a channels-last volume (what the
3D UNet returns) to contiguous first: ~9 ms forward + backward for the point encoder's 16 x 512 points
in a 16 x 16^3 volume, most of the DP4-only cost of the point encoder. Here the kernels read the
volume channels-last (``[M, X, Y, Z, C]``, a view of what the UNet returns, a copy otherwise), so the
innermost loop, over channels, is contiguous, and the backward computes only the gradients autograd
asks for.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

__all__ = ["sample"]

#: Coordinates beyond this many voxels read zeros without being floored (the int cast would overflow).
_FAR = 1e6


@numba.njit(cache=True, nogil=True, inline="always")
def _corner(coord, size):
    """The lower corner of ``coord`` and the weight of the upper one; ``-size - 2`` when out of reach."""
    if not abs(coord) < _FAR:  # also false for NaN
        return -size - 2, 0.0
    lower = math.floor(coord)
    return int(lower), coord - lower


@numba.njit(cache=True, nogil=True, inline="always")
def _corners(volume, coords, m, n, cells, weights, slopes):
    """The corners of point ``(m, n)`` inside the volume: fills ``cells[k]`` (x, y, z), ``weights[k]``
    and ``slopes[k]`` (the weight's derivative along x, y, z) and returns how many there are (<= 8)."""
    sizes = volume.shape[1:4]
    count = 0
    x0, tx = _corner(coords[m, n, 0], sizes[0])
    y0, ty = _corner(coords[m, n, 1], sizes[1])
    z0, tz = _corner(coords[m, n, 2], sizes[2])
    for dx in range(2):
        xi = x0 + dx
        if xi < 0 or xi >= sizes[0]:
            continue
        wx, sx = (tx, 1.0) if dx else (1.0 - tx, -1.0)
        for dy in range(2):
            yi = y0 + dy
            if yi < 0 or yi >= sizes[1]:
                continue
            wy, sy = (ty, 1.0) if dy else (1.0 - ty, -1.0)
            for dz in range(2):
                zi = z0 + dz
                if zi < 0 or zi >= sizes[2]:
                    continue
                wz, sz = (tz, 1.0) if dz else (1.0 - tz, -1.0)
                cells[count, 0], cells[count, 1], cells[count, 2] = xi, yi, zi
                weights[count] = wx * wy * wz
                slopes[count, 0], slopes[count, 1], slopes[count, 2] = sx * wy * wz, wx * sy * wz, wx * wy * sz
                count += 1
    return count


@numba.njit(cache=True, nogil=True)
def _forward_kernel(volume, coords, out):
    """``out[m, n, c] = sum of the 8 corners' weight * volume[m, corner, c]`` (zero outside)."""
    cells, weights, slopes = np.empty((8, 3), np.int64), np.empty(8), np.empty((8, 3))
    for m in range(volume.shape[0]):
        for n in range(coords.shape[1]):
            for k in range(_corners(volume, coords, m, n, cells, weights, slopes)):
                xi, yi, zi, w = cells[k, 0], cells[k, 1], cells[k, 2], weights[k]
                for c in range(volume.shape[4]):
                    out[m, n, c] += w * volume[m, xi, yi, zi, c]


@numba.njit(cache=True, nogil=True)
def _backward_kernel(volume, coords, grad_out, grad_volume, grad_coords, need_volume, need_coords):
    """Accumulates ``grad_volume`` (the forward's weights scattered) and ``grad_coords`` (each corner's
    value times the derivative of its weight), each only when asked."""
    cells, weights, slopes = np.empty((8, 3), np.int64), np.empty(8), np.empty((8, 3))
    channels = volume.shape[4]
    for m in range(volume.shape[0]):
        for n in range(coords.shape[1]):
            gx = gy = gz = 0.0
            for k in range(_corners(volume, coords, m, n, cells, weights, slopes)):
                xi, yi, zi, w = cells[k, 0], cells[k, 1], cells[k, 2], weights[k]
                if need_volume:
                    for c in range(channels):
                        grad_volume[m, xi, yi, zi, c] += w * grad_out[m, n, c]
                if need_coords:
                    value = 0.0
                    for c in range(channels):
                        value += grad_out[m, n, c] * volume[m, xi, yi, zi, c]
                    gx += value * slopes[k, 0]
                    gy += value * slopes[k, 1]
                    gz += value * slopes[k, 2]
            if need_coords:
                grad_coords[m, n, 0] = gx
                grad_coords[m, n, 1] = gy
                grad_coords[m, n, 2] = gz


def _channels_last(volume: torch.Tensor) -> torch.Tensor:
    """``[M, C, X, Y, Z]`` as a contiguous ``[M, X, Y, Z, C]`` (a view when it is channels-last already)."""
    return volume.detach().permute(0, 2, 3, 4, 1).contiguous()


class _Sample(torch.autograd.Function):
    @staticmethod
    def forward(ctx, volume, coords):
        coords = coords.detach().contiguous()
        volume_cl = _channels_last(volume)
        out = volume.new_zeros(volume.shape[0], coords.shape[1], volume.shape[1])
        _forward_kernel(volume_cl.numpy(), coords.numpy(), out.numpy())
        ctx.save_for_backward(volume_cl, coords)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        volume_cl, coords = ctx.saved_tensors
        need_volume, need_coords = ctx.needs_input_grad
        grad_volume = torch.zeros_like(volume_cl) if need_volume else volume_cl.new_zeros((1,) * 5)
        grad_coords = torch.zeros_like(coords) if need_coords else coords.new_zeros(1, 1, 3)
        _backward_kernel(
            volume_cl.numpy(),
            coords.numpy(),
            grad_out.contiguous().numpy(),
            grad_volume.numpy(),
            grad_coords.numpy(),
            need_volume,
            need_coords,
        )
        # Back to [M, C, X, Y, Z], in the channels-last memory format the UNet's volume has.
        return (grad_volume.permute(0, 4, 1, 2, 3) if need_volume else None), (grad_coords if need_coords else None)


def sample(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Samples ``volume [M, C, X, Y, Z]`` at voxel coordinates ``coords [M, N, 3]`` -> ``[M, N, C]``.

    Coordinate ``(i, j, k)`` is the centre of voxel ``[i, j, k]``; corners outside the volume read zeros.
    Both inputs: CPU tensors of one floating dtype (float32 or float64); differentiable w.r.t. both.

    Examples:
        >>> volume = torch.arange(8.0).view(1, 1, 2, 2, 2)
        >>> sample(volume, torch.tensor([[[0.5, 0.5, 0.5], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]])).flatten()
        tensor([3.5000, 1.0000, 0.0000])
    """
    if volume.dim() != 5 or coords.dim() != 3 or coords.shape[-1] != 3 or coords.shape[0] != volume.shape[0]:
        raise ValueError(
            f"sample: expected volume [M, C, X, Y, Z] and coords [M, N, 3], got {list(volume.shape)} "
            f"and {list(coords.shape)}"
        )
    if volume.dtype not in (torch.float32, torch.float64) or coords.dtype != volume.dtype:
        raise TypeError(f"sample: float32 or float64 inputs of one dtype, got {volume.dtype} and {coords.dtype}")
    if volume.device.type != "cpu" or coords.device.type != "cpu":
        raise ValueError("sample: CPU tensors only (trilinear_sample uses grid_sample elsewhere)")
    return _Sample.apply(volume, coords)
