"""Pinhole camera geometry in the OpenCV convention (x right, y down, z forward).

Pixel ``(u, v)`` is column ``u``, row ``v`` of the image, and its centre sits at the integer
coordinate: ``x = (u - cx) / fx * z``. All functions broadcast over leading batch dims.
"""

from __future__ import annotations

import torch

__all__ = [
    "invert_rigid",
    "pixel_grid",
    "project_points",
    "transform_points",
    "unproject_depth",
    "zbuffer_to_metric",
]


def pixel_grid(
    height: int, width: int, *, device: torch.device | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Returns the ``[H, W, 2]`` grid of ``(u, v)`` pixel coordinates."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack((u, v), dim=-1)


def unproject_depth(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Lifts a metric depth map ``[..., H, W]`` to camera-frame points ``[..., H, W, 3]``.

    ``depth`` holds the camera z (not the ray length), as RGB-D sensors and MuJoCo report it.
    ``intrinsics`` is ``[..., 3, 3]`` and broadcasts against the batch dims of ``depth``.
    """
    height, width = depth.shape[-2:]
    uv = pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    k = intrinsics.to(depth.dtype)[..., None, None, :, :]
    fx, fy = k[..., 0, 0], k[..., 1, 1]
    cx, cy = k[..., 0, 2], k[..., 1, 2]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack((x, y, depth), dim=-1)


def project_points(points: torch.Tensor, intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Projects camera-frame points ``[..., N, 3]`` to pixels.

    Returns:
        ``(uv, z)``: pixel coordinates ``[..., N, 2]`` and camera depth ``[..., N]``. Points with
        ``z <= 0`` get non-finite or mirrored ``uv``; mask them with ``z``.
    """
    k = intrinsics.to(points.dtype)[..., None, :, :]
    z = points[..., 2]
    u = k[..., 0, 0] * points[..., 0] / z + k[..., 0, 2]
    v = k[..., 1, 1] * points[..., 1] / z + k[..., 1, 2]
    return torch.stack((u, v), dim=-1), z


def transform_points(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """Applies a rigid ``[..., 4, 4]`` transform to points ``[..., N, 3]``."""
    transform = transform.to(points.dtype)
    # points @ R^T is one batched GEMM; R @ p[..., None] would be P tiny matmuls.
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]


def invert_rigid(transform: torch.Tensor) -> torch.Tensor:
    """Inverts a rigid ``[..., 4, 4]`` transform without a general matrix inverse."""
    rotation_t = transform[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -(rotation_t @ transform[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1
    return out


def zbuffer_to_metric(zbuffer: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """Converts an OpenGL depth buffer in ``[0, 1]`` to metric camera z.

    Uses the standard perspective inverse ``near / (1 - z (1 - near / far))``, which is what MuJoCo's
    and robosuite's renderers need (``near``/``far`` are the model's clip planes in metres).
    """
    return near / (1.0 - zbuffer * (1.0 - near / far))
