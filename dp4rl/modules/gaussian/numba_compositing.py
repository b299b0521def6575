"""Front-to-back alpha compositing of projected Gaussians on the CPU, forward and backward, compiled with numba.

The ``"numba"`` backend of :class:`~dp4rl.modules.gaussian.GaussianRasterizer`: the rasterizer
projects the Gaussians and computes each one's sigma limit; :func:`footprints` decides each one's
pixel box and depth rank (the torch backend's rule, compiled), and :func:`composite` turns those into
the per-pixel sums ``sum w_i c_i``, ``sum w_i z_i`` and ``sum w_i`` in one ``torch.autograd.Function``.
(:mod:`~dp4rl.modules.gaussian.numba_render` runs the same kernels, with the projection's, as one
Function.)

The kernels are Gaussian-major. Each image keeps a per-pixel state (transmittance and running sums,
float64 whatever the input dtype), and its Gaussians are visited once, front to back, each over the
rows of its box: a pixel meets its Gaussians in depth order without a pair list or a sort, and a
Gaussian's gradient sums stay in registers while it is drawn. A box row is done in short loops that
LLVM vectorizes: the pairs' alphas (the footprint test, a polynomial ``exp``), the pixels' state
update, and in the backward pass the gradient sums.

The backward pass walks the same order front to back again, recomputing each pair's alpha and
transmittance. The one term it needs from behind a pair, ``R_i = sum_{j>i} w_j q_j`` with
``q_j = sum_k g_k f_jk`` (``g`` the upstream gradient of the sums, ``f`` a Gaussian's features), is
the pixel's total ``sum_k g_k S_k`` over the forward sums ``S`` less the pairs met so far. So
nothing per pair is stored (memory is ``O(pixels + Gaussians)``), and no transmittance is recovered
by dividing by ``1 - alpha``: that underflows to zero behind a few opaque layers and would then
zero the gradient of every Gaussian in front of them.

The footprint test is computed in the input dtype with the operations, in the order, of the torch
backend's pair builder, so both backends draw exactly the same pairs.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

__all__ = ["composite", "composite_forward", "footprints"]

# Reassociation vectorizes the per-Gaussian gradient sums and contraction fuses multiply-adds; LLVM keeps
# the flags per instruction, so the strict footprint test in _sigma (a function of its own) is untouched.
# The kernels also use error_model="numpy": python's checks for a zero divisor keep loops from vectorizing,
# and the one divisor, 1 - alpha, is at least 1 - alpha_max > 0.
_FASTMATH = {"contract", "reassoc"}


# fastmath=False said explicitly: numba hands a caller's fastmath flags to callees that leave them unset.
@numba.njit(cache=True, nogil=True, fastmath=False)
def _sigma(du, dv, conic_a, conic_b, conic_c, half):
    # Strict IEEE and the torch pair builder's operation order: both backends keep the same pairs.
    return half * (conic_a * du * du + conic_c * dv * dv) + conic_b * du * dv


@numba.njit(cache=True, nogil=True, inline="always")
def _exp_neg(s):
    # exp(-s) for s in [-1, 4.5], branch-free so the row loop vectorizes (numba has no vector exp without
    # Intel's SVML): the degree-11 Taylor polynomial of exp(-s / 16), squared four times; relative error
    # below 2e-14.
    y = s * -0.0625
    p = 1.0 + y * (1.0 + y * (1 / 2 + y * (1 / 6 + y * (1 / 24 + y * (1 / 120 + y * (
        1 / 720 + y * (1 / 5040 + y * (1 / 40320 + y * (1 / 362880 + y * (1 / 3628800 + y * (1 / 39916800)))))))))))
    p *= p
    p *= p
    p *= p
    return p * p


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _falloff(u, mu, dv, ca, cb, cc, sigma_max, half):
    """Whether pixel column ``u`` is in the footprint, and ``exp(-sigma)`` there."""
    sigma = _sigma(u - mu, dv, ca, cb, cc, half)
    # Clamped into the polynomial's range; outside the footprint the value is selected away, never scaled.
    return sigma <= sigma_max, _exp_neg(min(np.float64(sigma), np.float64(sigma_max)))


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _forward_kernel(order, lo, extent, limit, means2d, conics, opacities, depths, colors, coords, half,
                    alpha_max, width, sums):
    batch, num = order.shape
    alphas = np.empty(coords.shape[0])
    pairs = 0
    for b in range(batch):
        # Per pixel: the sums of w * (r, g, b, z, 1), then the transmittance; 8 wide, a cache line.
        state = sums[b]
        state[:, :5] = 0.0
        state[:, 5] = 1.0
        for j in range(num):
            g = order[b, j]
            box_u, box_v = extent[b, g, 0], extent[b, g, 1]
            if box_u == 0 or box_v == 0:
                continue
            lo_u, lo_v = lo[b, g, 0], lo[b, g, 1]
            # Box-relative centre, as the torch pair builder rounds it.
            mu, mv = means2d[b, g, 0] - coords[lo_u], means2d[b, g, 1] - coords[lo_v]
            ca, cb, cc, sigma_max = conics[b, g, 0], conics[b, g, 1], conics[b, g, 2], limit[b, g]
            opacity, z = np.float64(opacities[b, g]), np.float64(depths[b, g])
            c0, c1, c2 = np.float64(colors[b, g, 0]), np.float64(colors[b, g, 1]), np.float64(colors[b, g, 2])
            for row in range(box_v):
                dv = coords[row] - mv
                for col in range(box_u):
                    inside, falloff = _falloff(coords[col], mu, dv, ca, cb, cc, sigma_max, half)
                    alphas[col] = min(opacity * falloff, alpha_max) if inside else 0.0
                    pairs += inside
                pixel = (lo_v + row) * width + lo_u
                for col in range(box_u):
                    s = state[pixel + col]
                    t = s[5]
                    w = alphas[col] * t
                    s[0] += w * c0
                    s[1] += w * c1
                    s[2] += w * c2
                    s[3] += w * z
                    s[4] += w
                    s[5] = t - w
    return pairs


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")
def _backward_kernel(order, lo, extent, limit, means2d, conics, opacities, depths, colors, coords, half,
                     alpha_max, width, sums, grad_sums, grads):
    # sums: the forward kernel's state, [B, P, 8] with the 5 sums first.
    batch, num = order.shape
    pixels = sums.shape[1]
    # Per pixel: transmittance, what is still to come of sum_j w_j q_j, the upstream gradients of the 5 sums.
    state = np.empty((pixels, 8))
    # Row buffers, each an array of its own (views of one 2D array would lose the contiguous layout).
    alphas, falloffs, slopes = np.empty(coords.shape[0]), np.empty(coords.shape[0]), np.empty(coords.shape[0])
    in_front, behind = np.empty(coords.shape[0]), np.empty(coords.shape[0])
    for b in range(batch):
        for p in range(pixels):
            total = 0.0
            for k in range(5):
                state[p, 2 + k] = grad_sums[b, p, k]
                total += grad_sums[b, p, k] * sums[b, p, k]
            state[p, 0], state[p, 1] = 1.0, total
        for j in range(num):
            g = order[b, j]
            box_u, box_v = extent[b, g, 0], extent[b, g, 1]
            if box_u == 0 or box_v == 0:
                continue
            lo_u, lo_v = lo[b, g, 0], lo[b, g, 1]
            mu, mv = means2d[b, g, 0] - coords[lo_u], means2d[b, g, 1] - coords[lo_v]
            ca, cb, cc, sigma_max = conics[b, g, 0], conics[b, g, 1], conics[b, g, 2], limit[b, g]
            ca64, cb64, cc64 = np.float64(ca), np.float64(cb), np.float64(cc)
            opacity, z = np.float64(opacities[b, g]), np.float64(depths[b, g])
            c0, c1, c2 = np.float64(colors[b, g, 0]), np.float64(colors[b, g, 1]), np.float64(colors[b, g, 2])
            d_u = d_v = d_a = d_b = d_c = d_opacity = d_z = d_c0 = d_c1 = d_c2 = 0.0
            for row in range(box_v):
                dv = coords[row] - mv
                for col in range(box_u):
                    inside, falloff = _falloff(coords[col], mu, dv, ca, cb, cc, sigma_max, half)
                    raw = opacity * falloff
                    alphas[col] = min(raw, alpha_max) if inside else 0.0
                    # d alpha / d(-sigma); 0 where the footprint or the clamp passes no gradient.
                    passes = inside and raw <= alpha_max
                    slopes[col] = raw if passes else 0.0
                    falloffs[col] = falloff if passes else 0.0
                # The pixels' running state in one loop, the gradient sums in another: alone, that one
                # reads only row buffers and vectorizes.
                pixel = (lo_v + row) * width + lo_u
                for col in range(box_u):
                    s = state[pixel + col]
                    t = s[0]
                    w = alphas[col] * t
                    q = s[2] * c0 + s[3] * c1 + s[4] * c2 + s[5] * z + s[6]
                    s[0] = t - w
                    s[1] -= w * q
                    d_c0 += w * s[2]
                    d_c1 += w * s[3]
                    d_c2 += w * s[4]
                    d_z += w * s[5]
                    in_front[col] = t * q
                    behind[col] = s[1]
                dv64 = np.float64(dv)
                for col in range(box_u):
                    # d alpha = T q - R / (1 - alpha); alpha = o exp(-sigma) moves with o and sigma.
                    d_alpha = in_front[col] - behind[col] / (1.0 - alphas[col])
                    d_opacity += d_alpha * falloffs[col]
                    d_sigma = -d_alpha * slopes[col]
                    du64 = np.float64(coords[col] - mu)
                    d_a += d_sigma * 0.5 * du64 * du64
                    d_b += d_sigma * du64 * dv64
                    d_c += d_sigma * 0.5 * dv64 * dv64
                    # du = u - mean_u: the centre moves against the pixel offset.
                    d_u -= d_sigma * (ca64 * du64 + cb64 * dv64)
                    d_v -= d_sigma * (cb64 * du64 + cc64 * dv64)
            grads[b, g, 0], grads[b, g, 1], grads[b, g, 2], grads[b, g, 3], grads[b, g, 4] = d_u, d_v, d_a, d_b, d_c
            grads[b, g, 5], grads[b, g, 6], grads[b, g, 7], grads[b, g, 8], grads[b, g, 9] = (
                d_opacity, d_z, d_c0, d_c1, d_c2)


@numba.njit(cache=True, nogil=True)
def _footprints_kernel(means2d, radii, visible, depths, limit, zero, one, two, three, width, height, order, lo,
                       extent):
    # The torch rule's operations, one by one in the input dtype (each correctly rounded: no log), and its
    # NaN handling: a comparison with NaN is false, so a NaN box is not drawn.
    batch, num = depths.shape
    keys = np.empty(num, dtype=depths.dtype)
    size, last = (width, height), (width - one, height - one)
    for b in range(batch):
        for g in range(num):
            drawn = visible[b, g] and limit[b, g] >= zero
            reach = np.sqrt(two * max(limit[b, g], zero))
            for axis in range(2):
                half = radii[b, g, axis] / three * reach
                first = np.ceil(means2d[b, g, axis] - half)
                first = zero if first < zero else first
                first = size[axis] if first > size[axis] else first
                end = np.floor(means2d[b, g, axis] + half)
                end = last[axis] if end > last[axis] else end
                box = end - first + one
                drawn &= box > zero
                lo[b, g, axis], extent[b, g, axis] = (int(first), int(box)) if box > zero else (0, 0)
            if not drawn:
                lo[b, g, 0] = lo[b, g, 1] = extent[b, g, 0] = extent[b, g, 1] = 0
            keys[g] = depths[b, g] if drawn else np.inf
        order[b] = np.argsort(keys, kind="mergesort")


@numba.njit(cache=True, nogil=True)
def _valid_order_and_boxes(order, lo, extent, width, height):
    """``(order in [0, G), every box inside the image)``: one pass, no temporaries."""
    batch, num = order.shape
    ids_ok = boxes_ok = True
    for b in range(batch):
        for g in range(num):
            ids_ok &= 0 <= order[b, g] < num
            boxes_ok &= (0 <= lo[b, g, 0] and 0 <= lo[b, g, 1] and 0 <= extent[b, g, 0] and 0 <= extent[b, g, 1]
                         and lo[b, g, 0] + extent[b, g, 0] <= width and lo[b, g, 1] + extent[b, g, 1] <= height)
    return ids_ok, boxes_ok


def _check(order, lo, extent, colors, width, height) -> None:
    """Raises on what the kernels cannot take; ``order``, ``lo``, ``extent`` as :func:`_arguments` gives them."""
    if colors.shape[-1] != 3:
        raise ValueError(f"composite: colors must be RGB [B, G, 3], got {list(colors.shape)}")
    # The kernels index without bounds checks: a box outside the image would write outside the sums.
    ids_ok, boxes_ok = _valid_order_and_boxes(order, lo, extent, width, height)
    if not boxes_ok:
        raise ValueError(f"composite: every box must lie inside the {width}x{height} image")
    if not ids_ok:
        raise ValueError("composite: order must hold Gaussian ids in [0, G)")


def _arguments(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height, alpha_max):
    """The kernels' leading arguments: contiguous NumPy views; pixel coordinates and 1/2 in the input dtype."""
    arrays = [t.detach().contiguous().numpy() for t in (order, lo, extent, limit, means2d, conics, opacities,
                                                         depths, colors)]
    return _array_arguments(*arrays, width, height, alpha_max)


def _array_arguments(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height, alpha_max):
    """:func:`_arguments` from contiguous NumPy arrays."""
    dtype = means2d.dtype
    coords = np.arange(max(width, height) + 1, dtype=dtype)
    return (order, lo, extent, limit, means2d, conics, opacities, depths, colors, coords, dtype.type(0.5),
            float(alpha_max), int(width))


def _run_forward(args, height: int) -> tuple[np.ndarray, int]:
    """The forward kernel on :func:`_arguments`: the per-pixel state ``[B, H * W, 8]`` and the pair count."""
    order, lo, extent, colors, width = args[0], args[1], args[2], args[8], args[-1]
    _check(order, lo, extent, colors, width, height)
    state = np.empty((order.shape[0], height * width, 8))
    pairs = _forward_kernel(*args, state)
    return state, int(pairs)


def _run_backward(args, state: np.ndarray, grad_sums: np.ndarray) -> np.ndarray:
    """Per Gaussian ``[B, G, 10]``: d means2d (2), d conics (3), d opacity, d depth, d colors (3)."""
    grads = np.zeros((*args[0].shape, 10))
    _backward_kernel(*args, state, grad_sums, grads)
    return grads


def _forward(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height, alpha_max):
    """The forward kernel's per-pixel state ``[B, H * W, 8]`` (the 5 sums first) and its pair count."""
    args = _arguments(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height,
                      alpha_max)
    state, pairs = _run_forward(args, height)
    return torch.from_numpy(state), pairs


def _footprint_arrays(means2d, radii, visible, depths, limit, width: int, height: int) -> tuple[np.ndarray, ...]:
    """:func:`footprints` on contiguous NumPy arrays: ``(order, lo, extent)``."""
    dtype = means2d.dtype.type
    shape = depths.shape
    order, lo, extent = np.empty(shape, np.int64), np.empty((*shape, 2), np.int64), np.empty((*shape, 2), np.int64)
    _footprints_kernel(means2d, radii, visible, depths, limit, dtype(0), dtype(1), dtype(2), dtype(3), dtype(width),
                       dtype(height), order, lo, extent)
    return order, lo, extent


def footprints(proj, limit: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, ...]:
    """The rasterizer's footprints ``(order, lo, extent, limit)`` in one compiled pass: the torch rule's exact values.

    ``proj`` is a flat batch ``[B, G]`` of
    :class:`~dp4rl.modules.gaussian.projection.ProjectedGaussians` and ``limit [B, G]`` each
    Gaussian's largest ``sigma``; the outputs are ``dp4rl.modules.gaussian.rasterizer._Footprints``'
    fields. The torch rule is a dozen small tensor operations and a sort, whose per-call cost is most
    of it at a few hundred Gaussians.
    """
    arrays = [t.detach().contiguous().numpy() for t in (proj.means2d, proj.radii, proj.visible, proj.depths, limit)]
    order, lo, extent = _footprint_arrays(*arrays, width, height)
    return torch.from_numpy(order), torch.from_numpy(lo), torch.from_numpy(extent), limit


def composite_forward(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    depths: torch.Tensor,
    colors: torch.Tensor,
    order: torch.Tensor,
    lo: torch.Tensor,
    extent: torch.Tensor,
    limit: torch.Tensor,
    width: int,
    height: int,
    alpha_max: float,
) -> tuple[torch.Tensor, int]:
    """The sums of :func:`composite` in float64, without autograd, and the number of pairs composited."""
    state, pairs = _forward(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height,
                            alpha_max)
    return state[..., :5], pairs


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, depths, colors, order, lo, extent, limit, width, height,
                alpha_max):
        state, _ = _forward(order, lo, extent, limit, means2d, conics, opacities, depths, colors, width, height,
                            alpha_max)
        ctx.save_for_backward(means2d, conics, opacities, depths, colors, order, lo, extent, limit, state)
        ctx.size = (width, height, alpha_max)
        return state[..., :5].to(means2d.dtype, copy=True)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_sums):
        means2d, conics, opacities, depths, colors, order, lo, extent, limit, state = ctx.saved_tensors
        args = _arguments(order, lo, extent, limit, means2d, conics, opacities, depths, colors, *ctx.size)
        grads = _run_backward(args, state.numpy(), grad_sums.double().contiguous().numpy())
        grads = torch.from_numpy(grads).to(means2d.dtype)
        return (grads[..., 0:2], grads[..., 2:5], grads[..., 5], grads[..., 6], grads[..., 7:10],
                None, None, None, None, None, None, None)


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    depths: torch.Tensor,
    colors: torch.Tensor,
    order: torch.Tensor,
    lo: torch.Tensor,
    extent: torch.Tensor,
    limit: torch.Tensor,
    width: int,
    height: int,
    alpha_max: float,
) -> torch.Tensor:
    """Per-pixel sums ``[B, H * W, 5]``: ``sum w_i c_i`` (RGB), ``sum w_i z_i`` and ``sum w_i``.

    ``w_i = alpha_i prod_{j<i} (1 - alpha_j)`` over the Gaussians in ``order``, with ``alpha_i =
    min(o_i exp(-sigma_i), alpha_max)`` and ``sigma_i = d^T conic_i d / 2`` for the offset ``d`` of the
    pixel from the centre; a Gaussian draws the pixels of its box where ``sigma_i <= limit_i``.
    Differentiable w.r.t. the first five arguments: CPU tensors of one dtype, float32 or float64 (the
    kernels are compiled for each on first use and cached on disk).

    Args:
        means2d (Tensor): ``[B, G, 2]`` pixel coordinates ``(u, v)`` of the centres.
        conics (Tensor): ``[B, G, 3]`` ``(a, b, c)`` of the inverse 2D covariances ``[[a, b], [b, c]]``.
        opacities (Tensor): ``[B, G]``.
        depths (Tensor): ``[B, G]`` camera z of the centres.
        colors (Tensor): ``[B, G, 3]``.
        order (Tensor): ``[B, G]`` int64 Gaussian ids, front to back.
        lo (Tensor): ``[B, G, 2]`` int64 first pixel ``(u, v)`` of each box.
        extent (Tensor): ``[B, G, 2]`` int64 box width and height (0 draws nothing); boxes lie inside the image.
        limit (Tensor): ``[B, G]`` the largest ``sigma`` drawn, in the dtype of ``means2d``, at most 4.5.
        width (int): image width ``W``.
        height (int): image height ``H``.
        alpha_max (float): the per-pair alpha clamp, below 1.

    Examples:
        A Gaussian of opacity 0.5 drawing one pixel in front of another of opacity 0.5:

        >>> import torch
        >>> one = lambda *v: torch.tensor([v], dtype=torch.float64)
        >>> sums = composite(
        ...     one([0.0, 0.0], [0.0, 0.0]), one([1.0, 0.0, 1.0], [1.0, 0.0, 1.0]), one(0.5, 0.5),
        ...     one(1.0, 2.0), one([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), torch.tensor([[0, 1]]),
        ...     torch.zeros(1, 2, 2, dtype=torch.long), torch.ones(1, 2, 2, dtype=torch.long),
        ...     one(4.5, 4.5), 1, 1, 0.99)
        >>> sums  # rgb 0.5 * red + 0.25 * green, depth 0.5 * 1 + 0.25 * 2, alpha 0.75
        tensor([[[0.5000, 0.2500, 0.0000, 1.0000, 0.7500]]], dtype=torch.float64)
    """
    return _Composite.apply(
        means2d, conics, opacities, depths, colors, order, lo, extent, limit, width, height, alpha_max
    )
