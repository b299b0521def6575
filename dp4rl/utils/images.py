"""Image grids of what the Gaussian world model sees and renders."""

from __future__ import annotations

import os

import imageio.v3 as iio
import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["save_world_model_grid"]

_GAP = 2  # pixels of white between tiles (before upscaling)
_HEADER = 14  # pixels of the label band above the tiles: one line of PIL's default font, and a margin


@torch.no_grad()
def save_world_model_grid(
    path: str | os.PathLike,
    world_model_loss,
    batch: TensorDictBase,
    *,
    encoder: TensorDictModuleBase | None = None,
    max_rows: int = 4,
    upscale: int = 3,
    seed: int = 0,
    labels: bool = False,
) -> torch.Tensor:
    """Writes a PNG of observed vs rendered RGB and depth, one batch element per row.

    Columns: observed RGB, rendered RGB, observed depth, rendered depth of the last observed frame
    ``t``; then the same four for frame ``t + 1`` when the loss has a deformation net (its prediction
    is shown whatever the warm-up). Everything is at the loss's render size. Depth is grey, near
    bright, over the range of the observed depths shown; invalid observed depth is black. With
    ``labels``, a white band above the tiles names each column (``observed RGB t``, ``rendered depth
    t+1``, ...); the labels are legible from about 100-pixel columns (64-pixel renders at ``upscale=2``).

    Args:
        path (str or PathLike): the PNG to write.
        world_model_loss (GaussianWorldModelLoss): the (trained) world model.
        batch (TensorDictBase): a training batch ``[B]`` (see ``GaussianWorldModelLoss``). It must hold
            the encoder's ``feature_volume`` unless ``encoder`` is given.
        encoder (TensorDictModuleBase, optional): run on (a copy of) ``batch`` first, e.g. the
            ``encoder`` of a ``DP4Loss``.
        max_rows (int, optional): batch elements shown. Defaults to 4.
        upscale (int, optional): nearest-neighbour magnification. Defaults to 3.
        seed (int, optional): seeds the draw of Gaussian centres, so grids of two checkpoints compare.
        labels (bool, optional): name each column in a band above the tiles. Defaults to ``False``.

    Returns:
        The grid, uint8 ``[rows * h', cols * w', 3]`` (``14`` rows more with ``labels``).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from dp4rl.keys import VOXEL_GRID
        >>> from dp4rl.modules.gaussian import GaussianRasterizer, GaussianRegressor
        >>> from dp4rl.objectives import GaussianWorldModelLoss
        >>> loss = GaussianWorldModelLoss(
        ...     GaussianRegressor(4, ((-1, -1, 0), (1, 1, 2)), hidden_dim=16), None, GaussianRasterizer(16, 16),
        ...     num_gaussians=32, use_dynamics=False)
        >>> k = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]])
        >>> batch = TensorDict(
        ...     rgb=torch.zeros(2, 1, 16, 16, 3, dtype=torch.uint8), depth=torch.ones(2, 1, 16, 16, 1),
        ...     intrinsics=k.expand(2, 1, 3, 3), cam_to_world=torch.eye(4).expand(2, 1, 4, 4),
        ...     points=torch.rand(2, 1, 50, 3) * 0.2 + torch.tensor([0.0, 0.0, 1.0]),
        ...     point_mask=torch.ones(2, 1, 50, dtype=torch.bool), feature_volume=torch.randn(2, 1, 4, 8, 8, 8),
        ...     batch_size=[2])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     grid = save_world_model_grid(f"{tmp}/grid.png", loss, batch, upscale=1)
        >>> grid.shape, grid.dtype
        (torch.Size([34, 70, 3]), torch.uint8)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     grid = save_world_model_grid(f"{tmp}/grid.png", loss, batch, upscale=4, labels=True)
        >>> grid.shape  # a 14-pixel label band above the two rows of four 64-pixel tiles
        torch.Size([150, 280, 3])
    """
    if encoder is not None:
        batch = encoder(batch.copy())
    batch = batch[:max_rows]
    generator = torch.Generator(device=batch.device or "cpu").manual_seed(seed)
    gaussians, features = world_model_loss.reconstruct(batch, generator=generator)
    frames = [(gaussians, world_model_loss.targets(batch, next_frame=False))]
    if world_model_loss.deformation is not None:
        moved = world_model_loss.deformation(gaussians, features, world_model_loss.action(batch))
        frames.append((moved, world_model_loss.targets(batch, next_frame=True)))

    observed_depths = torch.cat([targets.depth[targets.depth_mask] for _, targets in frames])
    near, far = (observed_depths.min(), observed_depths.max()) if observed_depths.numel() else (0.0, 1.0)
    tiles, names = [], []
    for (g, targets), step in zip(frames, ("t", "t+1"), strict=False):
        names += [
            f"{kind} {step}" for kind in ("observed RGB", "rendered RGB", "observed depth", "rendered depth")
        ]
        rasterizer = world_model_loss.rasterizer
        rgb, depth, alpha = rasterizer(g, targets.intrinsics, targets.cam_to_world)
        observed = torch.where(targets.depth_mask, targets.depth, far + 1.0)
        depth = rasterizer.surface_depth(depth, alpha)  # drawn where the render is opaque
        tiles += [
            targets.rgb,
            rgb,
            _grey(observed, near, far),
            _grey(torch.where(alpha > 0.5, depth, far + 1.0), near, far),
        ]
    grid = _tile([[tile[row] for tile in tiles] for row in range(len(batch))])
    grid = (grid.clamp(0, 1) * 255).round().to(torch.uint8)
    grid = grid.repeat_interleave(upscale, 0).repeat_interleave(upscale, 1).cpu()
    if labels:
        column = (tiles[0].shape[-2] + _GAP) * upscale  # a tile's width and its gap, upscaled
        grid = _with_labels(grid, names, column)
    iio.imwrite(path, grid.numpy())
    return grid


def _with_labels(grid: torch.Tensor, names: list[str], column: int) -> torch.Tensor:
    """``grid`` under a white band naming each ``column``-pixel-wide column, in PIL's default font."""
    canvas = Image.new("RGB", (grid.shape[1], grid.shape[0] + _HEADER), "white")
    canvas.paste(Image.fromarray(grid.numpy()), (0, _HEADER))
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    for index, name in enumerate(names):
        draw.text((index * column + 1, 1), name, fill="black", font=font)
    return torch.from_numpy(np.asarray(canvas).copy())


def _grey(depth: torch.Tensor, near, far) -> torch.Tensor:
    """``[..., 1]`` depth -> ``[..., 3]`` grey, 1 at ``near``, 0.15 at ``far``, black beyond."""
    scaled = 1.0 - 0.85 * (depth - near) / max(float(far - near), 1e-6)
    return torch.where(depth > far, 0.0, scaled).expand(*depth.shape[:-1], 3)


def _tile(rows: list[list[torch.Tensor]]) -> torch.Tensor:
    """Lays ``[h, w, 3]`` images out on a white canvas with ``_GAP`` pixels between them."""
    height, width = rows[0][0].shape[:2]
    canvas = torch.ones(len(rows) * (height + _GAP) - _GAP, len(rows[0]) * (width + _GAP) - _GAP, 3)
    for i, row in enumerate(rows):
        for j, image in enumerate(row):
            top, left = i * (height + _GAP), j * (width + _GAP)
            canvas[top : top + height, left : left + width] = image.to(canvas.dtype).cpu()
    return canvas
