"""GroupNorm followed by ReLU compiled, forward and backward: the CPU path of
:class:`~dp4rl.modules.encoders.group_norm.GroupNormReLU` on the 3D UNet's channels-last volumes.

PyTorch's CPU GroupNorm on a channels-last 5D tensor with few channels (the UNet's 8 and 16 at its
16^3 and 8^3 stages) runs its backward at ~13 ns an element: one GroupNorm + ReLU forward and backward
at ``[16, 8, 16, 16, 16]`` took 6.2 ms, most of the DP4-only normalization cost of an update. Here the
kernels read the volume as ``[N, S, C]`` (a view of channels-last memory), fold the per-channel affine
and the group statistics into one multiply-add per element, recompute the normalized value in the
backward instead of storing it, and fuse the ReLU. Voxels are laid side by side (``[N, S / k, k C]``)
when a row of channels is shorter than a vector, so the innermost loop vectorizes: 2.5 ms at the shape
above (``benchmarks/group_norm.py``). Statistics and gradient sums accumulate in float64.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

__all__ = ["group_norm_relu"]

#: Rows of at least this many values keep the innermost loop vectorized (16 float32, two AVX2 vectors).
_ROW = 16


@numba.njit(cache=True, nogil=True)
def _forward_kernel(x, channels, gamma, beta, groups, eps, out, mean, rstd):
    """``out = relu(group_norm(x))`` for ``x [N, S, W]`` (``W = k * channels``: k voxels per row);
    fills ``mean`` and ``rstd [N, groups]``."""
    batch, rows, width = x.shape
    per_group = channels // groups
    count = rows * (width // channels) * per_group
    scale = np.empty(width, x.dtype)
    shift = np.empty(width, x.dtype)
    centre = np.empty(width)
    for n in range(batch):
        sums = np.zeros(width)
        for s in range(rows):
            for c in range(width):
                sums[c] += x[n, s, c]
        for g in range(groups):
            total = 0.0
            for c in range(width):
                if (c % channels) // per_group == g:
                    total += sums[c]
            mean[n, g] = total / count
        for c in range(width):
            centre[c] = mean[n, (c % channels) // per_group]
        # The variance from deviations (a second pass), not from the sum of squares: no cancellation.
        squares = np.zeros(width)
        for s in range(rows):
            for c in range(width):
                d = x[n, s, c] - centre[c]
                squares[c] += d * d
        for g in range(groups):
            total = 0.0
            for c in range(width):
                if (c % channels) // per_group == g:
                    total += squares[c]
            rstd[n, g] = 1.0 / np.sqrt(total / count + eps)
        for c in range(width):
            scale[c] = rstd[n, (c % channels) // per_group] * gamma[c % channels]
            shift[c] = beta[c % channels] - centre[c] * scale[c]
        for s in range(rows):
            for c in range(width):
                z = x[n, s, c] * scale[c] + shift[c]
                out[n, s, c] = z * (z > 0)  # a multiply, not a branch: the loop stays vectorized


@numba.njit(cache=True, nogil=True)
def _backward_kernel(grad_out, x, channels, gamma, beta, mean, rstd, groups, grad_x, grad_gamma, grad_beta):
    """Gradients of ``relu(group_norm(x))`` w.r.t. ``x``, ``gamma`` and ``beta``, the layouts of the forward."""
    batch, rows, width = x.shape
    per_group = channels // groups
    count = rows * (width // channels) * per_group
    scale = np.empty(width, x.dtype)
    shift = np.empty(width, x.dtype)
    slope = np.empty(width, x.dtype)
    offset = np.empty(width, x.dtype)
    d_gamma = np.zeros(channels)
    d_beta = np.zeros(channels)
    dz_channel = np.empty(channels)
    dzx_channel = np.empty(channels)
    for n in range(batch):
        for c in range(width):
            g = (c % channels) // per_group
            scale[c] = rstd[n, g] * gamma[c % channels]
            shift[c] = beta[c % channels] - mean[n, g] * scale[c]
        dz_sum = np.zeros(width)
        dzx_sum = np.zeros(width)
        for s in range(rows):
            for c in range(width):
                value = x[n, s, c]
                dz = grad_out[n, s, c] * (value * scale[c] + shift[c] > 0)
                dz_sum[c] += dz
                dzx_sum[c] += dz * value
        dz_channel[:] = 0.0
        dzx_channel[:] = 0.0
        for c in range(width):
            dz_channel[c % channels] += dz_sum[c]
            dzx_channel[c % channels] += dzx_sum[c]
        for g in range(groups):
            mu = mean[n, g]
            r = rstd[n, g]
            sum_dz = 0.0  # over the group: dz * gamma, and dz * gamma * x_hat
            sum_dz_xhat = 0.0
            for c in range(g * per_group, (g + 1) * per_group):
                dz_xhat = r * (dzx_channel[c] - mu * dz_channel[c])
                d_beta[c] += dz_channel[c]
                d_gamma[c] += dz_xhat
                sum_dz += gamma[c] * dz_channel[c]
                sum_dz_xhat += gamma[c] * dz_xhat
            # grad_x = r (dz gamma - sum_dz / count - x_hat sum_dz_xhat / count), x_hat = r (x - mu):
            # one multiply-add in dz and one in x per element.
            for c in range(width):
                if (c % channels) // per_group == g:
                    slope[c] = -r * r * sum_dz_xhat / count
                    offset[c] = r * (mu * r * sum_dz_xhat - sum_dz) / count
        for s in range(rows):
            for c in range(width):
                value = x[n, s, c]
                dz = grad_out[n, s, c] * (value * scale[c] + shift[c] > 0)
                grad_x[n, s, c] = dz * scale[c] + value * slope[c] + offset[c]
    for c in range(channels):
        grad_gamma[c] = d_gamma[c]
        grad_beta[c] = d_beta[c]


def _rows(volume: torch.Tensor) -> np.ndarray:
    """A channels-last contiguous ``[N, C, *spatial]`` as the kernels' ``[N, S / k, k C]`` (a view)."""
    batch, channels = volume.shape[:2]
    voxels = volume[0, 0].numel()
    k = max(1, _ROW // channels)
    while voxels % k:
        k //= 2
    return volume.detach().permute(0, 2, 3, 4, 1).reshape(batch, voxels // k, k * channels).numpy()


class _GroupNormReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, groups, eps):
        x = x.contiguous(memory_format=torch.channels_last_3d)
        out = torch.empty_like(x)
        mean = x.new_empty(x.shape[0], groups)
        rstd = x.new_empty(x.shape[0], groups)
        channels = x.shape[1]
        _forward_kernel(
            _rows(x), channels, weight.detach().numpy(), bias.detach().numpy(), groups, eps, _rows(out),
            mean.numpy(), rstd.numpy(),
        )  # fmt: skip
        ctx.save_for_backward(x, weight, bias, mean, rstd)
        ctx.groups = groups
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, weight, bias, mean, rstd = ctx.saved_tensors
        grad_out = grad_out.contiguous(memory_format=torch.channels_last_3d)
        grad_x = torch.empty_like(x)
        grad_weight = torch.empty_like(weight)
        grad_bias = torch.empty_like(bias)
        _backward_kernel(
            _rows(grad_out), _rows(x), x.shape[1], weight.detach().numpy(), bias.detach().numpy(), mean.numpy(),
            rstd.numpy(), ctx.groups, _rows(grad_x), grad_weight.numpy(), grad_bias.numpy(),
        )  # fmt: skip
        return grad_x, grad_weight, grad_bias, None, None


def group_norm_relu(
    x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5
) -> torch.Tensor:
    """``relu(group_norm(x, groups, weight, bias, eps))`` for a CPU ``x [N, C, X, Y, Z]``, channels-last out.

    ``x``, ``weight`` and ``bias``: CPU tensors of one floating dtype (float32 or float64), ``C``
    divisible by ``groups``; differentiable w.r.t. all three.

    Examples:
        >>> x = torch.arange(16.0).view(1, 2, 2, 2, 2)
        >>> out = group_norm_relu(x, 1, torch.ones(2), torch.zeros(2))
        >>> torch.allclose(out, torch.relu(torch.nn.functional.group_norm(x, 1, eps=1e-5)), atol=1e-6)
        True
    """
    if x.dim() != 5 or x.shape[1] % groups or weight.shape != (x.shape[1],) or bias.shape != (x.shape[1],):
        raise ValueError(
            f"group_norm_relu: expected x [N, C, X, Y, Z] with C divisible by groups ({groups}) and weight, bias "
            f"[C], got {list(x.shape)}, {list(weight.shape)}, {list(bias.shape)}"
        )
    if x.dtype not in (torch.float32, torch.float64) or weight.dtype != x.dtype or bias.dtype != x.dtype:
        raise TypeError(
            f"group_norm_relu: float32 or float64 tensors of one dtype, got {x.dtype}, {weight.dtype}, {bias.dtype}"
        )
    if any(t.device.type != "cpu" for t in (x, weight, bias)):
        raise ValueError("group_norm_relu: CPU tensors only (GroupNormReLU runs torch's ops elsewhere)")
    return _GroupNormReLU.apply(x, weight, bias, groups, eps)
