"""Voxel grids over an axis-aligned workspace box, and trilinear sampling of feature volumes.

A volume ``[..., C, V, V, V]`` is indexed ``[c, ix, iy, iz]`` along world x, y, z. Voxel ``i`` covers
``[lo + i s, lo + (i + 1) s)`` with ``s = (hi - lo) / V``, so its centre is ``lo + (i + 0.5) s``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from dp4rl.geometry import numba_trilinear

__all__ = ["VOXEL_CHANNELS", "VOXEL_INDEX_CHANNELS", "as_bounds", "normalize_to_bounds", "trilinear_sample", "voxelize"]

#: mean xyz normalized to [-1, 1] over the box (3), mean rgb (3), voxel index / (V - 1) (3), occupancy (1).
VOXEL_CHANNELS = 10
#: The voxel-index channels: the same in every grid of one resolution.
VOXEL_INDEX_CHANNELS = slice(6, 9)


def as_bounds(
    bounds: torch.Tensor | Sequence[Sequence[float]],
    *,
    device: torch.device | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Returns a workspace box as a ``[2, 3]`` tensor ``(lo, hi)``, checking that ``lo < hi``."""
    out = torch.as_tensor(bounds, device=device, dtype=dtype)
    if out.shape != (2, 3):
        raise ValueError(
            f"bounds: expected ((xmin, ymin, zmin), (xmax, ymax, zmax)), got shape {list(out.shape)}"
        )
    if not bool((out[0] < out[1]).all()):
        raise ValueError(f"bounds: every min must be below its max, got {out.tolist()}")
    return out


def normalize_to_bounds(points: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Maps world points ``[..., 3]`` to ``[-1, 1]`` per axis over a ``[2, 3]`` box (see :func:`as_bounds`).

    Examples:
        >>> normalize_to_bounds(torch.tensor([[0.5, 0.0, 2.0]]), torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 2.0]]))
        tensor([[ 0., -1.,  1.]])
    """
    lo, hi = bounds.to(points)
    return 2 * (points - lo) / (hi - lo) - 1


def voxelize(
    points: torch.Tensor,
    colors: torch.Tensor,
    mask: torch.Tensor | None,
    bounds: torch.Tensor | Sequence[Sequence[float]],
    resolution: int,
) -> torch.Tensor:
    """Scatters a point cloud into a ``[..., 10, V, V, V]`` grid.

    Per voxel: the mean xyz of the points that fall in it, mapped to ``[-1, 1]`` over ``bounds`` (raw
    world coordinates put a constant ~0.8 m of table height into every occupied voxel, next to the
    index channels' ``[0, 1]``), their mean rgb (both zero when empty), the voxel's index divided by
    ``V - 1`` (so every voxel knows where it is), and its occupancy. Points outside
    ``bounds`` or with ``mask`` false are ignored. One ``index_add_`` over all points of the batch; no
    Python loop over points or frames.

    Args:
        points (Tensor): ``[..., P, 3]`` world coordinates.
        colors (Tensor): ``[..., P, 3]`` colours in ``[0, 1]``.
        mask (Tensor or None): ``[..., P]`` bool, the points to keep.
        bounds: the workspace box ``((xmin, ymin, zmin), (xmax, ymax, zmax))``.
        resolution (int): ``V``, the number of voxels per side.
    """
    batch_shape, num_points = points.shape[:-2], points.shape[-2]
    box = as_bounds(bounds, device=points.device, dtype=points.dtype)
    flat_points = points.reshape(-1, num_points, 3)
    batch, cells = flat_points.shape[0], resolution**3
    scaled = (flat_points - box[0]) * (resolution / (box[1] - box[0]))
    inside = (scaled >= 0) & (scaled < resolution)
    # Reductions over a size-3 last dim are slow in torch; combine the three axes by hand.
    keep = inside[..., 0] & inside[..., 1] & inside[..., 2]
    if mask is not None:
        keep &= mask.reshape(batch, num_points)
    ix, iy, iz = scaled.long().unbind(-1)
    # Dropped points scatter zeros into voxel 0 instead of being filtered out: boolean indexing of
    # every input costs more than the extra additions.
    linear = torch.where(keep, (ix * resolution + iy) * resolution + iz, 0)
    features = (
        torch.cat(
            (
                normalize_to_bounds(flat_points, box),
                colors.reshape(batch, num_points, 3).to(points.dtype),
                torch.ones_like(flat_points[..., :1]),
            ),
            dim=-1,
        )
        * keep[..., None]
    )
    # Accumulate straight into the channel-major output (sums in channels 0-5, counts in 9), then
    # divide only the occupied voxels: at V = 100 a full-grid pass costs more than the scatter.
    grid = points.new_zeros(batch, VOXEL_CHANNELS, cells)
    frame = torch.arange(batch, device=points.device)[:, None, None]
    channels = torch.tensor([0, 1, 2, 3, 4, 5, 9], device=points.device)
    target = (frame * VOXEL_CHANNELS + channels) * cells + linear[..., None]
    grid.view(-1).index_add_(0, target.flatten(), features.flatten())
    frame, linear = torch.nonzero(grid[:, 9], as_tuple=True)
    count = grid[frame, 9, linear]
    grid[frame[:, None], channels[:6], linear[:, None]] /= count[:, None]
    grid[frame, 9, linear] = 1.0
    grid[:, 6:9] = _index_channels(resolution, points.device, points.dtype)
    return grid.reshape(*batch_shape, VOXEL_CHANNELS, resolution, resolution, resolution)


@functools.lru_cache(maxsize=8)
def _index_channels(resolution: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    axis = torch.arange(resolution, device=device, dtype=dtype) / max(resolution - 1, 1)
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij")).reshape(3, -1)


def trilinear_sample(
    volume: torch.Tensor,
    points: torch.Tensor,
    bounds: torch.Tensor | Sequence[Sequence[float]],
) -> torch.Tensor:
    """Samples a ``[..., C, V, V, V]`` volume at world points ``[..., N, 3]`` -> ``[..., N, C]``.

    Values are interpolated between voxel centres; points outside ``bounds`` read zeros. The batch
    dims of ``volume`` and ``points`` must match, except that trailing batch dims of ``volume`` may be
    1: one volume is then read by all those point sets (``[B, 1, C, V, V, V]`` by ``[B, To, N, 3]``)
    without being copied. Differentiable w.r.t. both.
    """
    volume_batch, point_batch = volume.shape[:-4], points.shape[:-2]
    channels, num_points = volume.shape[-4], points.shape[-2]
    if volume_batch != point_batch:
        leading = next(
            (i for i, (v, p) in enumerate(zip(volume_batch, point_batch, strict=False)) if v != p),
            len(volume_batch),
        )
        if len(volume_batch) != len(point_batch) or any(size != 1 for size in volume_batch[leading:]):
            raise ValueError(
                f"trilinear_sample: the volume's batch dims {list(volume_batch)} must equal the points' "
                f"{list(point_batch)} or be 1 in trailing dims"
            )
        # The point sets sharing a volume become one longer set.
        sampled = trilinear_sample(volume, points.reshape(*volume_batch, -1, 3), bounds)
        return sampled.reshape(*point_batch, num_points, channels)
    # A tensor box was checked where it was made; checking it again would sync a GPU on every call.
    box = (
        bounds
        if isinstance(bounds, torch.Tensor)
        else as_bounds(bounds, device=points.device, dtype=points.dtype)
    )
    if _compiled_applies(volume, points):
        lo, hi = box.to(points)
        size = points.new_tensor(volume.shape[-3:])
        # Voxel i's centre is lo + (i + 0.5) s: coordinate i.
        coords = (points - lo) / (hi - lo) * size - 0.5
        return numba_trilinear.sample(
            volume.reshape(-1, channels, *volume.shape[-3:]), coords.to(volume.dtype).reshape(-1, num_points, 3)
        ).reshape(*volume_batch, num_points, channels)
    normalized = normalize_to_bounds(points, box)
    # grid_sample reads (x, y, z) as (W, H, D) = (iz, iy, ix): reverse the axes.
    grid = normalized.flip(-1).reshape(-1, 1, 1, num_points, 3)
    sampled = F.grid_sample(
        volume.reshape(-1, channels, *volume.shape[-3:]),
        grid.to(volume.dtype),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )
    return sampled.reshape(*volume_batch, channels, num_points).transpose(-1, -2)


def _compiled_applies(volume: torch.Tensor, points: torch.Tensor) -> bool:
    """Whether :mod:`~dp4rl.geometry.numba_trilinear` samples: CPU float32/float64 (else grid_sample)."""
    return (
        volume.device.type == "cpu"
        and points.device.type == "cpu"
        and volume.dtype in (torch.float32, torch.float64)
    )
