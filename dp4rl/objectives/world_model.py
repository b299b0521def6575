"""``GaussianWorldModelLoss``: DP4's 3D (reconstruct the current frame) and 4D (predict the next) terms."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from dp4rl.checks import check_tensor
from dp4rl.geometry import transform_points, unproject_depth
from dp4rl.keys import (
    ACTION_CHUNK,
    CAM_TO_WORLD,
    DEPTH,
    FEATURE_VOLUME,
    INTRINSICS,
    LOSS_3D,
    LOSS_4D,
    NEXT,
    NEXT_FRAME_VALID,
    POINT_MASK,
    POINTS,
    RGB,
)
from dp4rl.modules.diffusion import Normalizer
from dp4rl.modules.gaussian import (
    DeformationNet,
    GaussianRasterizer,
    GaussianRegressor,
    Gaussians,
    sample_centres,
)

__all__ = ["GaussianWorldModelLoss", "RenderTargets"]

#: The unweighted terms of each rendered frame, logged as ``unweighted_loss_{3d|4d}_{term}``.
TERMS = ("rgb", "depth", "coverage")


class RenderTargets(NamedTuple):
    """One observed frame brought to the render size: what a render is compared with."""

    rgb: torch.Tensor  # [B, h, w, 3] in [0, 1]
    depth: torch.Tensor  # [B, h, w, 1] metres
    mask: torch.Tensor  # [B, h, w, 1] bool: pixels the RGB term is computed on
    depth_mask: torch.Tensor  # [B, h, w, 1] bool: ``mask`` and a valid ground-truth depth: what to cover
    intrinsics: torch.Tensor  # [B, 3, 3], scaled to the render size
    cam_to_world: torch.Tensor  # [B, 4, 4]


class GaussianWorldModelLoss(LossModule):
    """The Gaussian world model's losses: render the observed frame (``loss_3d``) and the next one (``loss_4d``).

    From the last observed frame (index ``To - 1`` of the observation window), ``num_gaussians``
    centres are drawn from the cropped point cloud (:func:`~dp4rl.modules.gaussian.sample_centres`,
    with torch's global RNG), the regressor turns them and the encoder's ``feature_volume`` into
    Gaussians, and the rasterizer renders them through that frame's camera:

    - ``loss_3d = MSE(rgb) + depth_weight * MSE((D - depth) / depth_scale) + coverage_weight *
      MSE(alpha - target_alpha)``. ``D`` is the rasterizer's depth, the paper's un-normalised
      ``sum_i w_i z_i`` (``GaussianRasterizer(depth_mode="accumulated")``): a pixel the Gaussians
      do not cover renders near 0 and costs its whole depth, so missing coverage is penalised on
      every pixel with a valid ground-truth depth (finite, in ``(0, far)``) that the RGB term scores.
      Depth is in units of ``depth_scale`` (30 cm by default, about the depth extent of the table-top
      workspace seen from the camera), where an MSE in m^2 made the term ~0.2% of the loss: fitting
      one real Lift frame for 400 steps, 0.3 m reached 28.3 dB and a 0.42 cm median depth error,
      against 26.6 dB / 0.53 cm at 0.1 m (depth drowns RGB) and 29.8 dB / 0.88 cm at 1 m. The
      coverage term compares the rendered alpha, on every pixel, with 1 where the depth term scores
      and 0 elsewhere, so Gaussians spilling onto what they should not explain (off the workspace
      with ``workspace_only``, or where the sensor saw nothing) cost too. ``use_depth=False`` drops
      both geometric terms (depth and coverage);
    - ``loss_4d``: the same terms for frame ``t + 1`` (the ``("next", ...)`` keys), after the
      deformation net moved the Gaussians by the action ``a_t = action_chunk[:, To - 1]`` (mapped to
      ``[-1, 1]`` by ``action_normalizer`` when given, as the actor sees actions). Rows whose
      ``next_frame_valid`` is false (the frame after an episode's last action was not stored, so the
      batch holds a padded copy of frame ``t``) are left out of it.

    Renders are ``rasterizer.height x rasterizer.width``; the observed frames are brought to that size
    (RGB area-averaged; depth by nearest pixel, so foreground and background depths never blend into
    a surface that is not there) and the intrinsics scaled to match (pixel centres stay put:
    ``c' = (c + 0.5) s - 0.5``).

    ``step`` is a buffer counting the forward calls made in training mode; it is saved in the
    ``state_dict``, so a resumed run keeps its place. While ``step < warmup_steps`` the deformation
    net is frozen, as in the paper: ``loss_4d`` is computed and trains the regressor and the encoder
    through the (static, at first) dynamics, but the deformation net's parameters get no gradient
    (``requires_grad`` is off while warming up, so an optimizer skips them, weight decay included).

    Besides ``loss_3d`` and ``loss_4d`` the output holds every term of both, unweighted and detached,
    as ``unweighted_loss_3d_rgb``, ``unweighted_loss_3d_depth``, ``unweighted_loss_3d_coverage`` and
    the same for ``4d``, so a run's log shows which terms learn.

    Args:
        regressor (GaussianRegressor): Gaussians from centres and the feature volume.
        deformation (DeformationNet, optional): the dynamics; ``None`` turns ``loss_4d`` off.
        rasterizer (GaussianRasterizer, optional): the renderer; its size is the render size.
            Defaults to a 64 x 64 ``GaussianRasterizer``.

    Keyword Args:
        num_gaussians (int, optional): Gaussians per frame ``G``. Defaults to 1024.
        use_rgb (bool, optional): include the RGB terms. Defaults to ``True``.
        use_depth (bool, optional): include the depth terms. Defaults to ``True``.
        use_dynamics (bool, optional): compute ``loss_4d`` (needs ``deformation``). Defaults to ``True``.
        depth_weight (float, optional): weight of the depth term. Defaults to 1.
        depth_scale (float, optional): the depth unit of the depth term, in metres. Defaults to 0.3.
        coverage_weight (float, optional): weight of the coverage term (0 turns it off). Defaults to 1.
        action_normalizer (Normalizer, optional): maps actions to ``[-1, 1]`` before the deformation net
            (the actor's; shared, not copied). Defaults to ``None`` (actions as the batch holds them).
        warmup_steps (int, optional): training steps with the deformation net frozen. Defaults to 500.
        far (float, optional): ground-truth depths at or beyond this are invalid. Defaults to 10 m.
        max_frames (int, optional): render only the first ``max_frames`` batch elements (a random subset of
            a sampled batch): rendering dominates the cost of a training step on a CPU. Defaults to all.
        workspace_only (bool, optional): compute both terms only on pixels whose observed point lies in
            the regressor's ``bounds`` (the pixels the cropped cloud can explain); otherwise RGB is
            compared on the whole image. Defaults to ``False``.

    Reads (``[B]`` batch, ``To`` observed frames): ``feature_volume [B, To, C, V, V, V]``,
    ``points [B, To, P, 3]``, ``point_mask [B, To, P]``, ``rgb [B, To, H, W, 3]`` (uint8, or float in
    [0, 1]), ``depth [B, To, H, W, 1]``, ``intrinsics [B, To, 3, 3]``, ``cam_to_world [B, To, 4, 4]``,
    and for ``loss_4d`` ``action_chunk [B, horizon, A]``, ``("next", rgb | depth | intrinsics |
    cam_to_world)`` without the ``To`` dim and ``next_frame_valid [B]`` (all rows valid when absent).
    Returns ``TensorDict(loss_3d=scalar, loss_4d=scalar, unweighted_loss_3d_rgb=scalar, ...)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dp4rl.modules.gaussian import DeformationNet, GaussianRasterizer, GaussianRegressor
        >>> bounds = ((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5))
        >>> loss_fn = GaussianWorldModelLoss(
        ...     GaussianRegressor(8, bounds, hidden_dim=32), DeformationNet(8, 7, bounds, hidden_dim=32),
        ...     GaussianRasterizer(16, 16), num_gaussians=64, warmup_steps=1)
        >>> B, To, H = 2, 2, 24
        >>> k = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 11.5], [0, 0, 1]])
        >>> frame = TensorDict(rgb=torch.randint(0, 255, (B, H, H, 3), dtype=torch.uint8), depth=torch.ones(B, H, H, 1),
        ...                    intrinsics=k.expand(B, 3, 3), cam_to_world=torch.eye(4).expand(B, 4, 4), batch_size=[B])
        >>> batch = TensorDict({key: v[:, None].expand(B, To, *v.shape[1:]) for key, v in frame.items()}, [B])
        >>> _ = batch.update({"feature_volume": torch.randn(B, To, 8, 8, 8, 8), "next": frame,
        ...               "points": (torch.rand(B, To, 100, 3) - 0.5) * 0.4 + torch.tensor([0.0, 0.0, 1.0]),
        ...               "point_mask": torch.ones(B, To, 100, dtype=torch.bool), "action_chunk": torch.randn(B, 4, 7)})
        >>> losses = loss_fn(batch)  # step 0: warming up, the deformation net is frozen
        >>> [key for key in losses.keys() if not key.startswith("unweighted")]
        ['loss_3d', 'loss_4d']
        >>> (losses["loss_3d"] + losses["loss_4d"]).backward()
        >>> loss_fn.deformation.delta_head.weight.grad is None
        True
        >>> losses = loss_fn(batch)
        >>> (losses["loss_3d"] + losses["loss_4d"]).backward()
        >>> int(loss_fn.step), loss_fn.deformation.delta_head.weight.grad is not None
        (2, True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            feature_volume (NestedKey): the encoder's volume ``[B, To, C, V, V, V]``. Defaults to ``FEATURE_VOLUME``.
            points (NestedKey): the cropped cloud ``[B, To, P, 3]``. Defaults to ``POINTS``.
            point_mask (NestedKey): its validity ``[B, To, P]``. Defaults to ``POINT_MASK``.
            rgb (NestedKey): observed images ``[B, To, H, W, 3]``. Defaults to ``RGB``.
            depth (NestedKey): observed depth ``[B, To, H, W, 1]``. Defaults to ``DEPTH``.
            intrinsics (NestedKey): ``[B, To, 3, 3]``. Defaults to ``INTRINSICS``.
            cam_to_world (NestedKey): ``[B, To, 4, 4]``. Defaults to ``CAM_TO_WORLD``.
            action_chunk (NestedKey): ``[B, horizon, A]``. Defaults to ``ACTION_CHUNK``.
            next_rgb (NestedKey): frame ``t + 1`` ``[B, H, W, 3]``. Defaults to ``("next", RGB)``.
            next_depth (NestedKey): ``[B, H, W, 1]``. Defaults to ``("next", DEPTH)``.
            next_intrinsics (NestedKey): ``[B, 3, 3]``. Defaults to ``("next", INTRINSICS)``.
            next_cam_to_world (NestedKey): ``[B, 4, 4]``. Defaults to ``("next", CAM_TO_WORLD)``.
            next_frame_valid (NestedKey): ``[B]`` bool, frame ``t + 1`` is a stored frame.
                Defaults to ``NEXT_FRAME_VALID``.
        """

        feature_volume: NestedKey = FEATURE_VOLUME
        points: NestedKey = POINTS
        point_mask: NestedKey = POINT_MASK
        rgb: NestedKey = RGB
        depth: NestedKey = DEPTH
        intrinsics: NestedKey = INTRINSICS
        cam_to_world: NestedKey = CAM_TO_WORLD
        action_chunk: NestedKey = ACTION_CHUNK
        next_rgb: NestedKey = (NEXT, RGB)
        next_depth: NestedKey = (NEXT, DEPTH)
        next_intrinsics: NestedKey = (NEXT, INTRINSICS)
        next_cam_to_world: NestedKey = (NEXT, CAM_TO_WORLD)
        next_frame_valid: NestedKey = NEXT_FRAME_VALID

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        regressor: GaussianRegressor,
        deformation: DeformationNet | None = None,
        rasterizer: GaussianRasterizer | None = None,
        *,
        num_gaussians: int = 1024,
        use_rgb: bool = True,
        use_depth: bool = True,
        use_dynamics: bool = True,
        depth_weight: float = 1.0,
        depth_scale: float = 0.3,
        coverage_weight: float = 1.0,
        action_normalizer: Normalizer | None = None,
        warmup_steps: int = 500,
        far: float = 10.0,
        workspace_only: bool = False,
        max_frames: int | None = None,
    ) -> None:
        super().__init__()
        if not (use_rgb or use_depth):
            raise ValueError("GaussianWorldModelLoss: use_rgb and use_depth cannot both be False")
        if use_dynamics and deformation is None:
            raise ValueError("GaussianWorldModelLoss: use_dynamics=True needs a DeformationNet")
        if num_gaussians < 1 or warmup_steps < 0:
            raise ValueError(
                f"need num_gaussians >= 1 and warmup_steps >= 0, got {num_gaussians}, {warmup_steps}"
            )
        if depth_scale <= 0 or depth_weight < 0 or coverage_weight < 0:
            raise ValueError(
                f"need depth_scale > 0, depth_weight >= 0 and coverage_weight >= 0, got {depth_scale}, "
                f"{depth_weight}, {coverage_weight}"
            )
        self.regressor = regressor
        self.deformation = deformation
        self.rasterizer = rasterizer if rasterizer is not None else GaussianRasterizer(64, 64)
        self.num_gaussians = int(num_gaussians)
        self.use_rgb, self.use_depth, self.use_dynamics = bool(use_rgb), bool(use_depth), bool(use_dynamics)
        self.depth_weight = float(depth_weight)
        self.depth_scale = float(depth_scale)
        self.coverage_weight = float(coverage_weight)
        # A plain attribute, not a submodule: the actor owns (and saves) the normalizer.
        self.__dict__["action_normalizer"] = action_normalizer
        self.warmup_steps = int(warmup_steps)
        self.far = float(far)
        self.workspace_only = bool(workspace_only)
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
        self.max_frames = max_frames
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    @property
    def deformation_frozen(self) -> bool:
        """Whether the next :meth:`forward` keeps the deformation net's parameters fixed (warm-up)."""
        return int(self.step) < self.warmup_steps

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        current = [keys.feature_volume, keys.points, keys.point_mask, keys.rgb, keys.depth, keys.intrinsics,
                   keys.cam_to_world]  # fmt: skip
        if not self.use_dynamics:
            return current
        return current + [keys.action_chunk, keys.next_rgb, keys.next_depth, keys.next_intrinsics,
                          keys.next_cam_to_world, keys.next_frame_valid]  # fmt: skip

    @property
    def out_keys(self) -> list[NestedKey]:
        return [LOSS_3D, LOSS_4D]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        # Only what is read: indexing rows below would copy every other entry (voxel grids, clouds).
        tensordict = tensordict.select(*self.in_keys, strict=False)
        if self.max_frames is not None and tensordict.batch_size[0] > self.max_frames:
            # Training batches are drawn at random, so their first rows are a random subset.
            volume = tensordict.get(self.tensor_keys.feature_volume)
            tensordict = tensordict[: self.max_frames]
            tensordict.set(self.tensor_keys.feature_volume, _LeadingRows.apply(volume, self.max_frames))
        gaussians, features = self.reconstruct(tensordict)
        terms = {"3d": self.frame_terms(gaussians, self.targets(tensordict, next_frame=False))}
        valid = self.next_frame_valid(tensordict) if self.use_dynamics else None
        if valid is not None and bool(valid.any()):
            for parameter in self.deformation.parameters():
                parameter.requires_grad_(not self.deformation_frozen)
            rows = tensordict[valid]
            moved = self.deformation(gaussians[valid], features[valid], self.action(rows))
            terms["4d"] = self.frame_terms(moved, self.targets(rows, next_frame=True))
        if self.training:
            self.step += 1
        out = {}
        for frame, loss_key in (("3d", LOSS_3D), ("4d", LOSS_4D)):
            values = terms.get(frame)
            if values is None:  # no dynamics, or no row with a stored next frame
                values = dict.fromkeys(TERMS, terms["3d"]["rgb"].new_zeros(()))
            # Coverage is geometry, like depth: the ablation's "+RGB" row supervises colour only.
            weights = (
                self.use_rgb,
                self.depth_weight * self.use_depth,
                self.coverage_weight * self.use_depth,
            )
            out[loss_key] = sum(weight * values[term] for weight, term in zip(weights, TERMS, strict=True))
            out.update({f"unweighted_{loss_key}_{term}": values[term].detach() for term in TERMS})
        return TensorDict(out, batch_size=[])

    def next_frame_valid(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[B]`` bool: rows whose frame ``t + 1`` is a stored frame (all rows when the key is absent)."""
        key = self.tensor_keys.next_frame_valid
        valid = tensordict.get(key, None)
        if valid is None:
            return torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        check_tensor(str(key), valid, (), dtype=torch.bool)
        if valid.shape != tensordict.batch_size:
            raise ValueError(
                f"{key!r}: expected shape {list(tensordict.batch_size)}, got {list(valid.shape)}"
            )
        return valid

    def reconstruct(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> tuple[Gaussians, torch.Tensor]:
        """The Gaussians of the last observed frame ``[B, G]`` and their sampled features ``[B, G, C]``.

        ``generator`` draws the centres (torch's global RNG by default); pass a seeded one for renders
        that can be compared across models.
        """
        keys = self.tensor_keys
        volume = _read(
            tensordict, keys.feature_volume, (None, None, None, None), last_frame=True, floating=True
        )
        points = _read(tensordict, keys.points, (None, 3), last_frame=True, floating=True)
        mask = _read(tensordict, keys.point_mask, (None,), last_frame=True)
        if mask.shape != points.shape[:-1]:
            raise ValueError(
                f"{keys.point_mask!r}: expected shape {list(points.shape[:-1])}, got {list(mask.shape)}"
            )
        return self.regressor(sample_centres(points, mask, self.num_gaussians, generator=generator), volume)

    def action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action taken at the last observed frame, ``action_chunk[:, To - 1]``: ``[B, A]``."""
        keys = self.tensor_keys
        chunk = tensordict.get(keys.action_chunk)
        check_tensor(str(keys.action_chunk), chunk, (None, None), floating=True)
        num_obs = tensordict.get(keys.rgb).shape[tensordict.batch_dims]
        if chunk.shape[tensordict.batch_dims] < num_obs:
            raise ValueError(
                f"{keys.action_chunk!r}: the horizon {chunk.shape[tensordict.batch_dims]} is shorter than the "
                f"{num_obs} observed frames"
            )
        action = chunk.select(tensordict.batch_dims, num_obs - 1)
        return action if self.action_normalizer is None else self.action_normalizer.normalize(action)

    def targets(self, tensordict: TensorDictBase, *, next_frame: bool) -> RenderTargets:
        """The last observed frame (or frame ``t + 1``) at the render size, with its masks and camera."""
        keys = self.tensor_keys
        if next_frame:
            names = (keys.next_rgb, keys.next_depth, keys.next_intrinsics, keys.next_cam_to_world)
        else:
            names = (keys.rgb, keys.depth, keys.intrinsics, keys.cam_to_world)
        last = not next_frame
        rgb = _read(tensordict, names[0], (None, None, 3), last_frame=last)
        depth = _read(tensordict, names[1], (*rgb.shape[-3:-1], 1), last_frame=last, floating=True)
        k = _read(tensordict, names[2], (3, 3), last_frame=last, floating=True)
        pose = _read(tensordict, names[3], (4, 4), last_frame=last, floating=True)
        height, width = self.rasterizer.height, self.rasterizer.width
        image_size = tuple(rgb.shape[-3:-1])
        rgb = rgb.float() / 255.0 if not rgb.is_floating_point() else rgb.float()
        rgb = _resize(rgb, (height, width), "area")
        depth = _resize(depth.float(), (height, width), "nearest-exact")
        k = _resize_intrinsics(k.float(), image_size, (height, width))
        depth_valid = torch.isfinite(depth) & (depth > 0) & (depth < self.far)
        mask = torch.ones_like(depth_valid)
        if self.workspace_only:
            points = transform_points(unproject_depth(depth[..., 0], k).flatten(-3, -2), pose)
            lo, hi = self.regressor.bounds.to(points)
            mask = (((points >= lo) & (points <= hi)).all(-1).reshape(depth.shape)) & depth_valid
        return RenderTargets(
            rgb, torch.where(depth_valid, depth, 0.0), mask, mask & depth_valid, k, pose.float()
        )

    def frame_terms(self, gaussians: Gaussians, targets: RenderTargets) -> dict[str, torch.Tensor]:
        """The unweighted ``TERMS`` of one rendered frame against its targets."""
        rgb, depth, alpha = self.rasterizer(gaussians, targets.intrinsics, targets.cam_to_world)
        return {
            "rgb": _masked_mean((rgb - targets.rgb).square(), targets.mask),
            "depth": _masked_mean(((depth - targets.depth) / self.depth_scale).square(), targets.depth_mask),
            # Every pixel: opaque where there is something to explain, transparent elsewhere.
            "coverage": (alpha - targets.depth_mask.to(alpha.dtype)).square().mean(),
        }


class _LeadingRows(torch.autograd.Function):
    """``x[:count]``, with its gradient laid out as ``x`` is.

    Autograd's slice backward pads the gradient into a contiguous zero tensor. For the 3D UNet's
    channels-last feature volume, the point encoder's gradient is then summed into that layout, and
    the UNet's backward copies the sum back to channels-last (2.4 ms of a cpu-preset update).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, count: int) -> torch.Tensor:
        ctx.save_for_backward(x)
        return x[:count].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (x,) = ctx.saved_tensors
        # preserve_format keeps a dense input's strides (an expanded one's gradient comes out contiguous).
        out = torch.zeros_like(x, dtype=grad.dtype, memory_format=torch.preserve_format)
        out[: grad.shape[0]] = grad
        return out, None


def _read(
    tensordict: TensorDictBase, key: NestedKey, trailing: tuple, *, last_frame: bool, floating: bool = False
) -> torch.Tensor:
    """``tensordict[key]`` checked to be ``[*batch, (To,) *trailing]``; with ``last_frame``, its frame ``To - 1``."""
    value = tensordict.get(key)
    check_tensor(str(key), value, trailing, floating=floating)
    expected = tensordict.batch_dims + int(last_frame) + len(trailing)
    if value.ndim != expected:
        layout = "[*batch, To, " if last_frame else "[*batch, "
        layout += ", ".join("*" if size is None else str(size) for size in trailing) + "]"
        raise ValueError(
            f"{key!r}: expected {layout} with batch {list(tensordict.batch_size)}, got {list(value.shape)}"
        )
    return value.select(tensordict.batch_dims, -1) if last_frame else value


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values [..., C]`` over the pixels where ``mask [..., 1]`` holds (0 where none does)."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / (mask.sum() * values.shape[-1]).clamp_min(1.0)


def _resize(image: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """Resizes ``[..., H, W, C]`` images to ``size`` (a no-op at the same size)."""
    if tuple(image.shape[-3:-1]) == tuple(size):
        return image
    flat = image.reshape(-1, *image.shape[-3:]).permute(0, 3, 1, 2)
    out = F.interpolate(flat, size=size, mode=mode).permute(0, 2, 3, 1)
    return out.reshape(*image.shape[:-3], *size, image.shape[-1])


def _resize_intrinsics(k: torch.Tensor, image_size: tuple[int, int], size: tuple[int, int]) -> torch.Tensor:
    """Scales ``K`` from ``image_size`` to ``size`` with pixel centres at integer coordinates."""
    (height, width), (new_height, new_width) = image_size, size
    scale = k.new_tensor([new_width / width, new_height / height])
    out = k.clone()
    out[..., 0, 0] *= scale[0]
    out[..., 1, 1] *= scale[1]
    out[..., :2, 2] = (k[..., :2, 2] + 0.5) * scale - 0.5
    return out
