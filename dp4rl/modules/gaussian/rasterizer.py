"""Differentiable Gaussian splatting to RGB, depth and alpha: compiled on CPU, pure PyTorch, gsplat on CUDA.

Rendering works on sparse (Gaussian, pixel) pairs, so its cost grows with the number of pairs, not
with ``G x H x W``:

1. EWA-project every Gaussian: :func:`~dp4rl.modules.gaussian.projection.project_gaussians` (torch
   autograd), or for ``"numba"`` the same projection compiled forward and backward (the kernels of
   :func:`~dp4rl.modules.gaussian.numba_projection.project`).
2. Without gradient, per Gaussian: the largest ``sigma = d^T conic d / 2`` it draws
   (:func:`_sigma_limit`), then its pixel box and depth rank (:func:`_footprints`, or for
   ``"numba"`` the same rule compiled, ``numba_compositing.footprints``, which gives the same values
   exactly), so given the same projection both backends draw the same pairs.
3. Composite front to back into the per-pixel sums ``sum w_i c_i``, ``sum w_i z_i`` and ``sum w_i``:

   - ``"numba"`` (:mod:`~dp4rl.modules.gaussian.numba_compositing`): compiled forward and backward
     loops, CPU only. Where the cameras need no gradient (always in training) the three steps and the
     output assembly run as one ``torch.autograd.Function`` on NumPy views
     (:mod:`~dp4rl.modules.gaussian.numba_render`); a camera that needs one takes steps 1-2 in torch.
   - ``"torch"``: enumerate the pairs and sort them by (pixel, depth); then, with gradient,
     transmittance from a segmented exclusive cumulative sum of ``log(1 - alpha)`` (in float64: a
     float32 prefix sum over millions of pairs loses several percent of ``T``) and one ``index_add``
     per output into the pixels. Any device; the reference the compiled path is tested against.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from dp4rl.checks import check_tensor
from dp4rl.geometry import invert_rigid
from dp4rl.modules.gaussian.gaussians import Gaussians
from dp4rl.modules.gaussian.projection import ProjectedGaussians, project_gaussians

__all__ = ["GaussianRasterizer"]

_BACKENDS = ("auto", "numba", "torch", "gsplat")
_DEPTH_MODES = ("accumulated", "expected")
# 3-sigma footprint: Mahalanobis distance <= 3, i.e. d^T conic d / 2 <= 4.5.
_FOOTPRINT_SIGMA = 4.5


class GaussianRasterizer(nn.Module):
    """Renders :class:`~dp4rl.modules.gaussian.Gaussians` through one pinhole camera per batch element.

    Front-to-back alpha compositing as in 3D Gaussian Splatting: Gaussians with camera ``z <= near``
    are culled, each covers the pixels inside its 3-sigma ellipse, per-pixel alpha is clamped to
    ``alpha_max`` and contributions below ``alpha_min`` are dropped. Outputs, per pixel with weights
    ``w_i = alpha_i prod_{j<i} (1 - alpha_j)`` over the depth-sorted Gaussians and ``z_i`` the camera
    z of their centres:

    - ``rgb = sum w_i c_i + (1 - sum w_i) background``;
    - ``alpha = sum w_i``;
    - ``depth = sum w_i z_i`` with ``depth_mode="accumulated"`` (the DP4 paper's un-normalised ``D``:
      a half-covered pixel reports half its depth, so coverage and depth are learnt together), or
      ``sum w_i z_i / max(sum w_i, eps)`` with ``depth_mode="expected"`` (the depth an RGB-D sensor
      would report wherever anything is drawn). Both are 0 where nothing is drawn.

    Differentiable w.r.t. every Gaussian parameter. Pixel ``(u, v)`` is centred at the integer
    coordinate (OpenCV).

    Backends: ``"numba"`` (compiled CPU loops) and ``"torch"`` (any device) draw the same pairs and
    agree to rounding; ``"gsplat"`` (``gsplat.rasterization``, the ``gsplat`` extra, CUDA only) uses
    alpha <= 0.999, a 3.33-sigma tile footprint and stops at ``T < 1e-4``, so its renders differ
    slightly. ``"auto"`` picks numba for CPU tensors, gsplat for CUDA tensors when it is installed,
    and torch otherwise.

    Args:
        height (int): image height in pixels.
        width (int): image width in pixels.
        near (float, optional): near plane in metres. Defaults to ``0.01``.
        background (sequence of float, optional): colour behind the Gaussians. Defaults to black.
        eps2d (float, optional): low-pass term added to each 2D covariance. Defaults to ``0.3``.
        alpha_max (float, optional): per-pair alpha clamp. Defaults to ``0.99``.
        alpha_min (float, optional): pairs below this alpha are dropped. Defaults to ``1 / 255``.
        eps (float, optional): floor of the expected-depth normalizer. Defaults to ``1e-6``.
        depth_mode (str, optional): ``"accumulated"`` or ``"expected"``. Defaults to ``"accumulated"``.
        backend (str, optional): ``"auto"``, ``"numba"``, ``"torch"`` or ``"gsplat"``. Defaults to
            ``"auto"``.

    Shapes:
        ``forward(gaussians [..., G], intrinsics [..., 3, 3], cam_to_world [..., 4, 4])`` returns
        ``(rgb [..., H, W, 3], depth [..., H, W, 1], alpha [..., H, W, 1])``.

    Examples:
        One Gaussian of opacity 0.9 at 1 m: its centre pixel has alpha 0.9, accumulated depth
        0.9 x 1 m and expected depth 1 m.

        >>> import torch
        >>> from dp4rl.modules.gaussian import Gaussians, GaussianRasterizer
        >>> gaussians = Gaussians(
        ...     means=torch.tensor([[0.0, 0.0, 1.0]]), colors=torch.tensor([[1.0, 0.0, 0.0]]),
        ...     quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]), scales=torch.full((1, 3), 0.05),
        ...     opacities=torch.tensor([[0.9]]), batch_size=[1])
        >>> k = torch.tensor([[32.0, 0.0, 15.0], [0.0, 32.0, 15.0], [0.0, 0.0, 1.0]])
        >>> rgb, depth, alpha = GaussianRasterizer(32, 32)(gaussians, k, torch.eye(4))
        >>> rgb.shape, depth.shape
        (torch.Size([32, 32, 3]), torch.Size([32, 32, 1]))
        >>> round(alpha[15, 15, 0].item(), 3), round(depth[15, 15, 0].item(), 3)
        (0.9, 0.9)
        >>> _, expected, _ = GaussianRasterizer(32, 32, depth_mode="expected")(gaussians, k, torch.eye(4))
        >>> round(expected[15, 15, 0].item(), 3)
        1.0
    """

    def __init__(
        self,
        height: int,
        width: int,
        *,
        near: float = 0.01,
        background: Sequence[float] = (0.0, 0.0, 0.0),
        eps2d: float = 0.3,
        alpha_max: float = 0.99,
        alpha_min: float = 1.0 / 255.0,
        eps: float = 1e-6,
        depth_mode: str = "accumulated",
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        if not 0.0 < alpha_min < alpha_max < 1.0:
            raise ValueError(f"need 0 < alpha_min < alpha_max < 1, got {alpha_min}, {alpha_max}")
        if depth_mode not in _DEPTH_MODES:
            raise ValueError(f"depth_mode must be one of {_DEPTH_MODES}, got {depth_mode!r}")
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        self.height, self.width = int(height), int(width)
        self.near, self.eps2d, self.eps = float(near), float(eps2d), float(eps)
        self.alpha_max, self.alpha_min = float(alpha_max), float(alpha_min)
        self.depth_mode, self.backend = depth_mode, backend
        self.register_buffer("background", torch.as_tensor(background, dtype=torch.float32), persistent=False)
        check_tensor("background", self.background, (3,))

    def extra_repr(self) -> str:
        return (
            f"height={self.height}, width={self.width}, near={self.near}, depth_mode={self.depth_mode!r}, "
            f"backend={self.backend!r}"
        )

    def surface_depth(self, depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """The depth a sensor would report, from this rasterizer's ``depth`` and ``alpha`` outputs.

        The un-normalised ``D`` (``depth_mode="accumulated"``) shades a silhouette's fading edge as if it
        were near; divided by ``max(alpha, eps)`` it is the expected depth, which ``"expected"`` already renders.
        """
        if self.depth_mode == "accumulated":
            return depth / alpha.clamp_min(self.eps)
        return depth

    def backend_for(self, device: torch.device) -> str:
        """The backend that renders tensors on ``device``: ``"numba"``, ``"torch"`` or ``"gsplat"``."""
        if self.backend != "auto":
            return self.backend
        if device.type == "cpu":
            return "numba"
        if device.type == "cuda" and importlib.util.find_spec("gsplat") is not None:
            return "gsplat"
        return "torch"

    def forward(
        self, gaussians: Gaussians, intrinsics: torch.Tensor, cam_to_world: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        check_tensor("intrinsics", intrinsics, (3, 3), floating=True)
        check_tensor("cam_to_world", cam_to_world, (4, 4), floating=True)
        batch_shape = gaussians.batch_size[:-1]
        if intrinsics.shape[:-2] != batch_shape or cam_to_world.shape[:-2] != batch_shape:
            raise ValueError(
                f"cameras must match the Gaussians' batch dims {list(batch_shape)}: got intrinsics "
                f"{list(intrinsics.shape)} and cam_to_world {list(cam_to_world.shape)}"
            )
        flat = gaussians.reshape(-1, gaussians.batch_size[-1])
        world_to_cam = invert_rigid(cam_to_world.reshape(-1, 4, 4).to(flat.means.dtype))
        k = intrinsics.reshape(-1, 3, 3).to(flat.means.dtype)
        background = self.background.to(flat.means.dtype)
        device = flat.means.device
        backend = self.backend_for(device)
        if backend == "gsplat" and device.type != "cuda":
            raise ValueError(f"backend='gsplat' renders CUDA tensors only, got {device} tensors")
        if backend == "numba" and device.type != "cpu":
            raise ValueError(f"backend='numba' renders CPU tensors only, got {device} tensors")
        if backend == "gsplat":
            outputs = self._render_gsplat(flat, world_to_cam, k, background)
        else:
            outputs = self._render(flat, world_to_cam, k, background, backend)
        return tuple(out.reshape(*batch_shape, self.height, self.width, out.shape[-1]) for out in outputs)

    def _render(
        self,
        gaussians: Gaussians,
        world_to_cam: torch.Tensor,
        k: torch.Tensor,
        background: torch.Tensor,
        backend: str,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The numba or torch renderer over a flat batch ``[B, G]`` (see the module docstring)."""
        if backend == "numba" and not (world_to_cam.requires_grad or k.requires_grad):
            # Imported on first use: numba costs ~0.5 s to import, and CUDA-only runs never need it.
            from dp4rl.modules.gaussian.numba_render import render

            opacities = gaussians.opacities[..., 0]
            return render(
                gaussians.means, gaussians.quats, gaussians.scales, opacities, gaussians.colors, world_to_cam, k,
                background, _sigma_limit(opacities.to(gaussians.means.dtype), self.alpha_min), width=self.width,
                height=self.height, near=self.near, eps2d=self.eps2d, alpha_max=self.alpha_max,
                expected_depth=self.depth_mode == "expected", eps=self.eps,
            )  # fmt: skip
        proj = project_gaussians(
            gaussians.means,
            gaussians.quats,
            gaussians.scales,
            world_to_cam,
            k,
            self.width,
            self.height,
            near=self.near,
            eps2d=self.eps2d,
        )
        dtype = proj.means2d.dtype
        opacities, colors = gaussians.opacities[..., 0].to(dtype), gaussians.colors.to(dtype)
        if backend == "numba":
            from dp4rl.modules.gaussian.numba_compositing import composite, footprints
        else:
            composite, footprints = _composite_torch, _footprints
        boxes = footprints(proj, _sigma_limit(opacities, self.alpha_min), self.width, self.height)
        sums = composite(
            proj.means2d, proj.conics, opacities, proj.depths, colors, *boxes, self.width, self.height,
            self.alpha_max
        )
        channels = colors.shape[-1]
        acc = sums[..., -1:]
        rgb = sums[..., :channels] + (1.0 - acc) * background
        depth = sums[..., channels : channels + 1]
        if self.depth_mode == "expected":
            depth = depth / acc.clamp_min(self.eps)
        return rgb, depth, acc

    def _render_gsplat(
        self, gaussians: Gaussians, world_to_cam: torch.Tensor, k: torch.Tensor, background: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """gsplat's CUDA rasterizer on a flat batch ``[B, G]`` (needs gsplat >= 1.5 for batch dims)."""
        from gsplat import rasterization

        # gsplat centres pixel i at i + 0.5; dp4rl centres it at i.
        k = k.clone()
        k[:, :2, 2] += 0.5
        batch = gaussians.batch_size[0]
        renders, alphas, _ = rasterization(
            gaussians.means,
            gaussians.quats,
            gaussians.scales,
            gaussians.opacities[..., 0],
            gaussians.colors,
            world_to_cam[:, None],
            k[:, None],
            self.width,
            self.height,
            near_plane=self.near,
            eps2d=self.eps2d,
            backgrounds=background.expand(batch, 1, -1),
            # gsplat's "D" is the accumulated depth sum w_i z_i, "ED" the expected one.
            render_mode="RGB+D" if self.depth_mode == "accumulated" else "RGB+ED",
        )
        renders, alphas = renders[:, 0], alphas[:, 0]
        return (
            renders[..., :3].reshape(batch, -1, 3),
            renders[..., 3:].reshape(batch, -1, 1),
            alphas.reshape(batch, -1, 1),
        )


class _Footprints(NamedTuple):
    """Where each Gaussian of a flat batch ``[B, G]`` draws; the compositors' shared pair rule."""

    order: torch.Tensor  # [B, G] int64 Gaussian ids by camera depth, the drawn ones first
    lo: torch.Tensor  # [B, G, 2] int64 first pixel (u, v) of the box, in [0, W] x [0, H]
    extent: torch.Tensor  # [B, G, 2] int64 box width and height, inside the image; 0 draws nothing
    limit: torch.Tensor  # [B, G] a pair draws where sigma = d^T conic d / 2 <= limit


def _sigma_limit(opacities: torch.Tensor, alpha_min: float) -> torch.Tensor:
    """``[B, G]``: the largest ``sigma`` a Gaussian draws, ``log(o / alpha_min)`` capped at 3 sigma.

    A Gaussian of opacity ``o`` only reaches ``alpha_min`` where ``sigma <= log(o / alpha_min)``, so
    its limit and box shrink below 3 sigma when it is faint; pairs are then tested exactly against
    that limit. Computed in torch for both backends: the compiled footprints read it, so a ``log``
    rounded differently cannot give them another box.
    """
    return torch.log(opacities.detach().clamp_min(1e-30) / alpha_min).clamp(max=_FOOTPRINT_SIGMA)


@torch.no_grad()
def _footprints(proj: ProjectedGaussians, limit: torch.Tensor, width: int, height: int) -> _Footprints:
    """Each Gaussian's box and depth rank, drawing where ``sigma <= limit`` (:func:`_sigma_limit`).

    ``numba_compositing.footprints`` computes the same values in one compiled pass.
    """
    half = proj.radii / 3.0 * torch.sqrt(2.0 * limit.clamp_min(0))[..., None]
    # Clamp in float before the integer cast, so off-screen or huge Gaussians cannot overflow.
    size = proj.means2d.new_tensor([width, height])
    lo = torch.ceil(proj.means2d - half).clamp_min(0).minimum(size)
    box = torch.floor(proj.means2d + half).minimum(size - 1) - lo + 1
    # NaN > 0 is false: a Gaussian with NaN parameters draws nothing rather than an undefined integer range.
    drawn = proj.visible & (limit >= 0) & (box > 0).all(-1)
    order = torch.argsort(torch.where(drawn, proj.depths, math.inf), dim=-1, stable=True)
    lo, extent = (torch.where(drawn[..., None], t, 0).long() for t in (lo, box))
    return _Footprints(order, lo, extent, limit)


def _composite_torch(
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
    """The torch compositor: per-pixel sums ``[B, H * W, C + 2]`` (as ``numba_compositing.composite``)."""
    batch, num = opacities.shape
    gaussian_id, pixel = _sorted_pairs(means2d.detach(), conics.detach(), order, lo, extent, limit, width, height)

    # Per-Gaussian quantities as contiguous rows, gathered one by one: the elementwise math then runs on
    # contiguous memory and each backward is a cheap 1-D index_add (a [k, pairs] gather + slicing is ~3x slower).
    rows = (
        torch.cat((means2d, conics, opacities[..., None], depths[..., None], colors), dim=-1)
        .reshape(batch * num, -1)
        .T.contiguous()
    )
    mean_u, mean_v, conic_a, conic_b, conic_c, opacity, depth, *channels = (
        row.index_select(0, gaussian_id) for row in rows.unbind(0)
    )
    du = (pixel % width).to(rows.dtype) - mean_u
    dv = (pixel // width % height).to(rows.dtype) - mean_v
    sigma = 0.5 * (conic_a * du * du + conic_c * dv * dv) + conic_b * du * dv
    alpha = (opacity * torch.exp(-sigma)).clamp_max(alpha_max)

    log_keep = torch.log1p(-alpha).double()
    exclusive = torch.cumsum(log_keep, 0) - log_keep
    first = torch.ones_like(pixel, dtype=torch.bool)
    first[1:] = pixel[1:] != pixel[:-1]
    segment_start = torch.nonzero(first).squeeze(1).index_select(0, torch.cumsum(first, 0) - 1)
    transmittance = torch.exp(exclusive - exclusive.index_select(0, segment_start)).to(alpha.dtype)
    weight = alpha * transmittance

    features = torch.stack((*channels, depth, torch.ones_like(depth)))
    summed = torch.zeros(len(features), batch * height * width, dtype=alpha.dtype, device=alpha.device)
    return summed.index_add(1, pixel, weight * features).T.reshape(batch, height * width, -1)


@torch.no_grad()
def _sorted_pairs(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    order: torch.Tensor,
    lo: torch.Tensor,
    extent: torch.Tensor,
    limit: torch.Tensor,
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat ``(gaussian_id, pixel)`` pairs with a contribution, sorted by pixel then depth.

    ``gaussian_id = b * G + g`` and ``pixel = (b * H + v) * W + u``; the footprint arguments are
    :class:`_Footprints`' fields.
    """
    batch, num = order.shape
    gaussian_ids = (order + torch.arange(batch, device=order.device)[:, None] * num).flatten()
    count = (extent[..., 0] * extent[..., 1]).flatten().index_select(0, gaussian_ids)
    nonempty = torch.nonzero(count).squeeze(1)
    gaussian_ids, count = gaussian_ids.index_select(0, nonempty), count.index_select(0, nonempty)
    # Per drawn Gaussian, in depth order: its first pixel's id, box width, and the footprint test.
    image = torch.div(gaussian_ids, num, rounding_mode="floor")
    lo_u, lo_v = (lo[..., i].flatten().index_select(0, gaussian_ids) for i in (0, 1))
    first_pixel = (image * height + lo_v) * width + lo_u
    box_width = extent[..., 0].flatten().index_select(0, gaussian_ids)
    rows = torch.cat((means2d - lo.to(means2d.dtype), conics, limit[..., None]), -1).reshape(batch * num, -1)
    rows = rows.index_select(0, gaussian_ids).T.contiguous()

    # Pair k of slot s is pixel (k % width_s, k // width_s) of the box; 1-D gathers, contiguous math.
    slot = torch.repeat_interleave(torch.arange(len(count), device=order.device), count)
    local = torch.arange(len(slot), device=order.device) - (torch.cumsum(count, 0) - count).index_select(0, slot)
    width_of_pair = box_width.index_select(0, slot)
    row = torch.div(local, width_of_pair, rounding_mode="floor")
    column = local - row * width_of_pair
    mean_u, mean_v, a, b, c, sigma_max = (r.index_select(0, slot) for r in rows)
    du, dv = column.to(rows.dtype) - mean_u, row.to(rows.dtype) - mean_v
    sigma = 0.5 * (a * du * du + c * dv * dv) + b * du * dv
    keep = torch.nonzero(sigma <= sigma_max).squeeze(1)
    slot = slot.index_select(0, keep)
    # int32 sorts several times faster than int64 here; ids stay below 2**31 for any sane batch.
    pixel = (
        first_pixel.index_select(0, slot) + row.index_select(0, keep) * width + column.index_select(0, keep)
    ).int()
    pixel, order_by_pixel = torch.sort(pixel, stable=True)
    # int64 again for index_add, whose int32 path is several times slower.
    return gaussian_ids.index_select(0, slot.index_select(0, order_by_pixel)), pixel.long()
