"""The ``"numba"`` rasterizer's whole render as one ``torch.autograd.Function``, forward and backward.

The same compiled kernels as :func:`~dp4rl.modules.gaussian.numba_projection.project`,
:func:`~dp4rl.modules.gaussian.numba_compositing.footprints` and
:func:`~dp4rl.modules.gaussian.numba_compositing.composite`, called one after the other on NumPy views,
with the outputs assembled (background, expected depth) in the same Function. Chained as three
Functions with torch's glue between them, a 64x64 render of 512 Gaussians spent more time in ~400
small tensor operations and their autograd than in the kernels (``benchmarks/rasterizer.py``); here
the tensors the kernels exchange never leave NumPy. The composite's gradients reach the projection's
backward in float64 (the chained path rounded them to the input dtype first).
"""

from __future__ import annotations

import numpy as np
import torch

from dp4rl.modules.gaussian import numba_compositing, numba_projection

__all__ = ["render"]


class _Render(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, world_to_cam, intrinsics, background, limit, config):
        width, height, near, eps2d, alpha_max, expected, eps = config
        ctx.save_for_backward(means, quats, scales, opacities, colors)  # for autograd's in-place checks
        flat = numba_projection._flat_inputs(means, quats, scales, world_to_cam, intrinsics)
        means2d, conics, radii, depths, visible = numba_projection._project_arrays(flat, width, height, near, eps2d)
        limit = limit.detach().contiguous().numpy()
        boxes = numba_compositing._footprint_arrays(means2d, radii, visible, depths, limit, width, height)
        opacities, colors = (t.detach().to(means.dtype).contiguous().numpy() for t in (opacities, colors))
        args = numba_compositing._array_arguments(*boxes, limit, means2d, conics, opacities, depths, colors, width,
                                                  height, alpha_max)  # fmt: skip
        state, _ = numba_compositing._run_forward(args, height)
        background = background.detach().double().numpy()
        ctx.flat, ctx.args, ctx.state, ctx.config, ctx.background = flat, args, state, config, background
        sums, acc = state[..., :4], state[..., 4:5]
        rgb = sums[..., :3] + (1.0 - acc) * background
        depth = sums[..., 3:4] / np.maximum(acc, eps) if expected else sums[..., 3:4]
        return tuple(torch.from_numpy(np.ascontiguousarray(out)).to(means.dtype) for out in (rgb, depth, acc))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_rgb, grad_depth, grad_acc):
        means = ctx.saved_tensors[0]  # unpacking checks that no saved input was changed in place
        width, height, near, eps2d, _, expected, eps = ctx.config
        state = ctx.state
        grad_rgb, grad_depth, grad_acc = (
            grad.detach().double().reshape(*state.shape[:2], -1).numpy() for grad in (grad_rgb, grad_depth, grad_acc)
        )
        # The sums' gradient: rgb = S_rgb + (1 - A) background, depth = S_z (or S_z / max(A, eps)), alpha = A.
        acc = state[..., 4:5]
        grad_sums = np.empty((*state.shape[:2], 5))
        grad_sums[..., :3] = grad_rgb
        grad_sums[..., 4:5] = grad_acc - (grad_rgb * ctx.background).sum(-1, keepdims=True)
        if expected:
            floor = np.maximum(acc, eps)
            grad_sums[..., 3:4] = grad_depth / floor
            grad_sums[..., 4:5] -= np.where(acc >= eps, grad_depth * state[..., 3:4] / (floor * floor), 0.0)
        else:
            grad_sums[..., 3:4] = grad_depth
        grads = numba_compositing._run_backward(ctx.args, state, grad_sums)
        upstream = [np.ascontiguousarray(grads[..., part]) for part in (slice(0, 2), slice(2, 5), 6)]
        outputs = numba_projection._project_backward_arrays(ctx.flat, upstream, width, height, near, eps2d)
        batch_shape, num = means.shape[:-2], means.shape[-2]

        def as_input(array: np.ndarray, *trailing: int) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(array)).to(means.dtype).reshape(*batch_shape, num, *trailing)

        grad_means, grad_quats, grad_scales = (as_input(out, -1) for out in outputs)
        return (grad_means, grad_quats, grad_scales, as_input(grads[..., 5]), as_input(grads[..., 7:10], 3),
                None, None, None, None, None)  # fmt: skip


def render(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    world_to_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    background: torch.Tensor,
    limit: torch.Tensor,
    *,
    width: int,
    height: int,
    near: float,
    eps2d: float,
    alpha_max: float,
    expected_depth: bool,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rgb [B, H * W, 3], depth [B, H * W, 1], alpha [B, H * W, 1])`` of a flat batch ``[B, G]``.

    The :class:`~dp4rl.modules.gaussian.GaussianRasterizer` ``"numba"`` render (the same values as its
    three compiled steps chained, to rounding); ``opacities [B, G]``, ``limit [B, G]`` the rasterizer's
    sigma limits, cameras ``[B, 4, 4]`` and ``[B, 3, 3]`` without gradient. CPU tensors, float32 or
    float64; differentiable w.r.t. means, quats, scales, opacities and colors.

    Examples:
        >>> import torch
        >>> from dp4rl.modules.gaussian import Gaussians, GaussianRasterizer
        >>> g = Gaussians(means=torch.tensor([[[0.0, 0.0, 1.0]]]), colors=torch.ones(1, 1, 3),
        ...               quats=torch.tensor([[[1.0, 0.0, 0.0, 0.0]]]), scales=torch.full((1, 1, 3), 0.05),
        ...               opacities=torch.full((1, 1, 1), 0.9), batch_size=[1, 1])
        >>> k = torch.tensor([[[32.0, 0.0, 15.0], [0.0, 32.0, 15.0], [0.0, 0.0, 1.0]]])
        >>> rgb, depth, alpha = render(g.means, g.quats, g.scales, g.opacities[..., 0], g.colors, torch.eye(4)[None],
        ...     k, torch.zeros(3), torch.full((1, 1), 4.5), width=32, height=32, near=0.01, eps2d=0.3,
        ...     alpha_max=0.99, expected_depth=False, eps=1e-6)
        >>> round(alpha[0, 15 * 32 + 15, 0].item(), 3), round(depth[0, 15 * 32 + 15, 0].item(), 3)
        (0.9, 0.9)
    """
    if world_to_cam.requires_grad or intrinsics.requires_grad:
        raise ValueError("render: the cameras get no gradient here; the rasterizer uses torch's projection then")
    config = (int(width), int(height), float(near), float(eps2d), float(alpha_max), bool(expected_depth), float(eps))
    return _Render.apply(means, quats, scales, opacities, colors, world_to_cam, intrinsics, background, limit, config)
