"""The global scene encoder: a 3D convolutional UNet over the voxel grid, and its pooled summary."""

from __future__ import annotations

import functools
import itertools
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from dp4rl.checks import check_tensor
from dp4rl.geometry import VOXEL_CHANNELS, VOXEL_INDEX_CHANNELS
from dp4rl.keys import AGENT_POS, FEATURE_VOLUME, GLOBAL_FEAT, VOXEL_GRID
from dp4rl.modules.encoders.group_norm import GroupNormReLU
from dp4rl.modules.encoders.pooling import max_pool
from dp4rl.modules.encoders.voxel_conv import Conv3d, ConvTranspose3d

__all__ = ["GlobalVoxelEncoder"]

_NORMS = ("group", "batch")
_FRAMES = ("all", "last")


def _norm_relu(kind: str, channels: int, group_channels: int) -> list[nn.Module]:
    # One GroupNormReLU keeps a group-norm block's state dict keys those of (conv, GroupNorm, ReLU).
    if kind == "group":
        return [GroupNormReLU(max(1, channels // group_channels), channels)]
    return [nn.BatchNorm3d(channels), nn.ReLU(inplace=True)]


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether oneDNN runs bfloat16 natively on this CPU (else ``voxel_bf16`` is emulated, and slow)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _same_in_every_grid(channels: torch.Tensor) -> bool:
    return torch.equal(channels, channels[:1].expand_as(channels))


#: The stem convolves the varying channels through their non-zero voxels at most at this occupancy:
#: ``benchmarks/voxel_stem.py`` measured the scatter 1.5x faster than oneDNN's dense convolution at 2%
#: (batch 16, V = 16), 1.2x at 5%, 0.7x at 10%.
_SCATTER_MAX_OCCUPANCY = 0.05


@functools.lru_cache(maxsize=8)
def _tap_targets(size: tuple[int, int, int], device: torch.device) -> torch.Tensor:
    """``[X * Y * Z, 27]``: the output voxel that each tap of a 3x3x3 kernel (padding 1) sends each
    input voxel to, as a row index in one grid, or -1 off the grid."""
    # Tap (i, j, l) reads input p + (i, j, l) - 1 for output p: input q feeds output q + 1 - (i, j, l).
    offsets = 1 - torch.tensor(list(itertools.product(range(3), repeat=3)))
    coords = torch.stack(torch.meshgrid(*(torch.arange(s) for s in size), indexing="ij"), -1).reshape(-1, 1, 3)
    target = coords + offsets
    inside = ((target >= 0) & (target < torch.tensor(size))).all(-1)
    return torch.where(inside, (target[..., 0] * size[1] + target[..., 1]) * size[2] + target[..., 2], -1).to(device)


def _scatter_conv3d(
    grid: torch.Tensor, weight: torch.Tensor, active: torch.Tensor, base: torch.Tensor
) -> torch.Tensor:
    """``base`` plus the 3x3x3 convolution (stride 1, padding 1, no bias) of ``grid [N, C, X, Y, Z]``, which
    is zero outside ``active [N, X, Y, Z]``: each active voxel's 27 taps, scattered into the outputs they reach.

    The same sums as the dense convolution in another order, in ``A x 27`` rows of work for ``A``
    active voxels instead of ``N X Y Z``; differentiable w.r.t. ``weight``, ``grid`` and ``base``
    (``[1, O, X, Y, Z]``, channels-last, added to every output). Returns ``[N, O, X, Y, Z]`` channels-last.
    """
    n, channels, *size = grid.shape
    cells, out_channels = active[0].numel(), weight.shape[0]
    frame, position = active.view(n, cells).nonzero().unbind(1)
    features = grid.reshape(n, channels, cells)[frame, :, position]  # [A, C]
    taps = (features @ weight.permute(1, 2, 3, 4, 0).reshape(channels, 27 * out_channels)).view(-1, out_channels)
    targets = _tap_targets(tuple(size), grid.device)[position]  # [A, 27]
    # A tap off the grid is zeroed and added to the frame's first output: fewer steps than dropping it.
    taps = taps.index_fill(0, (targets.flatten() < 0).nonzero().squeeze(1), 0.0)
    rows = (frame[:, None] * cells + targets.clamp_min(0)).flatten()
    out = base.permute(0, 2, 3, 4, 1).reshape(cells, out_channels).repeat(n, 1).index_add_(0, rows, taps)
    return out.view(n, *size, out_channels).permute(0, 4, 1, 2, 3)


def _conv_block(
    in_channels: int, out_channels: int, stride: int, norm: str, group_channels: int
) -> nn.Sequential:
    return nn.Sequential(
        Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        *_norm_relu(norm, out_channels, group_channels),
    )


def _up_block(in_channels: int, out_channels: int, norm: str, group_channels: int) -> nn.Sequential:
    # output_padding=1 makes a stride-2 transposed conv exactly double the size: (V/2) -> V.
    return nn.Sequential(
        ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False),
        *_norm_relu(norm, out_channels, group_channels),
    )


class GlobalVoxelEncoder(TensorDictModuleBase):
    """DP4's global encoder: ``voxel_grid [..., 10, V, V, V] -> feature_volume [..., 64, V, V, V]``
    and ``global_feat [..., G]``.

    A 3D convolutional UNet with widths ``unet_channels = (8, 16, 32, 64)``: a stride-1 block at full
    resolution, then three stages that each halve the resolution (a stride-2 block and a stride-1
    block), then three stride-2 transposed convolutions back up, each added to the encoder output of
    the same resolution (skip connections), and a ``1x1x1`` convolution to ``volume_channels``. Every
    convolution is followed by a norm and a ReLU except the last. The feature volume is what the
    Gaussian world model samples trilinearly at each point, and what the DP4 policy reads at its
    points (``LocalPointEncoder(volume_channels=...)``). With ``global_feature_dim > 0`` a pooled
    ``global_feat`` is also written: the max over all voxels of the feature volume, then
    ``Linear(volume_channels -> G) + LayerNorm``; with 0 the encoder adds nothing to the condition
    (``out_dim = 0``).

    With ``voxel_pose=True`` the robot state enters the encoder as the paper has it: ``agent_pos`` (as
    the tensordict holds it, normalized by the recipe) goes through ``Linear(state_dim -> width)`` and
    is added to every voxel of the coarsest stage, where it costs ``(V/8)^3`` additions.

    With ``voxel_frames="last"`` only the last observed frame of a ``[..., To, 10, V, V, V]`` history is
    encoded: the volume is ``[..., 1, C, V, V, V]``, which every frame's points sample
    (:func:`~dp4rl.geometry.trilinear_sample` broadcasts it), and the pooled feature is repeated over
    the ``To`` frames. The world model reads the last frame's volume either way, so this halves the 3D
    UNet's cost at ``To = 2`` and leaves what the world model supervises unchanged; the earlier frames'
    points then read the current scene rather than their own.

    ``V`` must be divisible by 8 so that the three halvings and doublings land on the same sizes.

    On :func:`~dp4rl.geometry.voxelize`'s 10-channel grids the first convolution is split by input
    channels. The three voxel-index channels are the same in every grid, so their share is computed
    once per call and added to every grid's (35% of the first convolution's cost, its largest layer).
    The other seven (mean xyz, mean rgb, occupancy) are zero in every empty voxel: on CPU, when at most
    5% of the voxels hold a point (~2% in the cpu preset's Lift workspace), each occupied voxel's 27 taps
    are scattered into the outputs they reach instead of convolving the whole grid (the first block's
    forward+backward 13.4 -> 8.8 ms at batch 16, ``benchmarks/voxel_stem.py``). Both are the same sums
    in another order. A batch whose index channels differ (a grid from elsewhere) and a batch of one
    take the plain convolution; under bfloat16 autocast the seven are convolved densely.

    The paper uses InPlaceABN; here ``voxel_norm`` is ``"group"`` (``GroupNorm`` with ``voxel_group_channels``
    channels per group, the default) or ``"batch"`` (``BatchNorm3d``). GroupNorm is the default
    because BatchNorm's statistics are wrong twice over for this use: a training batch of
    ``[B * To]`` frames holds pairs of near-identical consecutive frames, so its batch statistics are
    correlated, and at deployment one env step is a batch of one, normalized by running averages
    that the training batches never matched. GroupNorm normalizes each frame by itself, so a frame's
    feature is the same in training, in evaluation and whatever else is in the batch
    (``benchmarks/encoders.py`` measures that coupling for both).

    Args:
        voxel_resolution (int, optional): ``V``; if given, inputs must have exactly this size and it is
            checked for divisibility by 8 here. Defaults to ``None`` (any size divisible by 8).
        voxel_channels (int, optional): input channels. Defaults to ``VOXEL_CHANNELS`` (10).
        unet_channels (sequence of 4 int, optional): UNet widths at ``V, V/2, V/4, V/8``.
            Defaults to ``(8, 16, 32, 64)``.
        volume_channels (int, optional): channels of the feature volume. Defaults to 64.
        global_feature_dim (int, optional): ``G``, the width of ``global_feat``; 0 writes none.
            Defaults to 64.
        voxel_norm (str, optional): ``"group"`` or ``"batch"``. Defaults to ``"group"``.
        voxel_group_channels (int, optional): channels per group for ``voxel_norm="group"``.
            Defaults to 4.
        voxel_pose (bool, optional): feed ``agent_pos`` into the coarsest stage. Defaults to ``False``.
        voxel_bf16 (bool, optional): run the UNet under bfloat16 autocast (channels-first, where
            oneDNN's bf16 3D convolutions are fast); the volume comes out in float32. Off by default:
            it changes the numbers (relative error ~5e-3) and has not been checked on the policy's
            success. A CPU without bfloat16 arithmetic (oneDNN's check; e.g. AVX2-only) emulates it,
            measured ~10x slower than float32 there: such a forward warns.
        voxel_frames (str, optional): ``"all"`` encodes every observed frame, ``"last"`` only the last
            one (the input then needs its frame axis). Defaults to ``"all"``.
        state_dim (int, optional): the size of ``agent_pos``; needed with ``voxel_pose``.
        in_keys (sequence of NestedKey, optional): the grid, then the state with ``voxel_pose``.
            Defaults to ``[VOXEL_GRID]`` or ``[VOXEL_GRID, AGENT_POS]``.
        out_keys (sequence of NestedKey, optional): the volume, then the pooled feature when
            ``global_feature_dim > 0``. Defaults to ``[FEATURE_VOLUME, GLOBAL_FEAT]`` or ``[FEATURE_VOLUME]``.

    Attributes:
        out_dim (int): ``G`` (0 without a pooled feature).
        feature_key (NestedKey or None): the key of the ``[..., G]`` feature (``out_keys[1]``), or ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> encoder = GlobalVoxelEncoder(voxel_resolution=16)
        >>> td = encoder(TensorDict(voxel_grid=torch.rand(2, 10, 16, 16, 16), batch_size=[2]))
        >>> td["feature_volume"].shape, td["global_feat"].shape
        (torch.Size([2, 64, 16, 16, 16]), torch.Size([2, 64]))
        >>> encoder(TensorDict(voxel_grid=torch.rand(2, 10, 12, 12, 12), batch_size=[2]))
        Traceback (most recent call last):
        ...
        ValueError: 'voxel_grid': expected shape [..., 10, 16, 16, 16], got [2, 10, 12, 12, 12]
        >>> posed = GlobalVoxelEncoder(global_feature_dim=0, voxel_pose=True, state_dim=9)
        >>> posed.in_keys, posed.out_keys, posed.out_dim
        (['voxel_grid', 'agent_pos'], ['feature_volume'], 0)
        >>> current = GlobalVoxelEncoder(voxel_resolution=16, voxel_frames="last")
        >>> td = current(TensorDict(voxel_grid=torch.rand(4, 2, 10, 16, 16, 16), batch_size=[4]))
        >>> td["feature_volume"].shape, td["global_feat"].shape
        (torch.Size([4, 1, 64, 16, 16, 16]), torch.Size([4, 2, 64]))
    """

    #: Three stride-2 stages: every spatial size must be a multiple of this.
    size_multiple = 8

    def __init__(
        self,
        voxel_resolution: int | None = None,
        voxel_channels: int = VOXEL_CHANNELS,
        unet_channels: Sequence[int] = (8, 16, 32, 64),
        volume_channels: int = 64,
        global_feature_dim: int = 64,
        voxel_norm: str = "group",
        voxel_group_channels: int = 4,
        voxel_pose: bool = False,
        state_dim: int | None = None,
        voxel_bf16: bool = False,
        voxel_frames: str = "all",
        *,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
    ) -> None:
        super().__init__()
        if voxel_norm not in _NORMS:
            raise ValueError(f"voxel_norm: expected one of {_NORMS}, got {voxel_norm!r}")
        if len(unet_channels) != 4:
            raise ValueError(
                f"unet_channels: expected 4 widths (V, V/2, V/4, V/8), got {tuple(unet_channels)}"
            )
        if voxel_resolution is not None and (voxel_resolution < 1 or voxel_resolution % self.size_multiple):
            raise ValueError(
                f"voxel_resolution: expected a positive multiple of {self.size_multiple}, got {voxel_resolution}"
            )
        if voxel_frames not in _FRAMES:
            raise ValueError(f"voxel_frames: expected one of {_FRAMES}, got {voxel_frames!r}")
        if voxel_pose and not state_dim:
            raise ValueError("GlobalVoxelEncoder: voxel_pose=True needs state_dim")
        if global_feature_dim < 0:
            raise ValueError(f"global_feature_dim: expected >= 0, got {global_feature_dim}")
        default_in = (VOXEL_GRID, AGENT_POS) if voxel_pose else (VOXEL_GRID,)
        default_out = (FEATURE_VOLUME, GLOBAL_FEAT) if global_feature_dim else (FEATURE_VOLUME,)
        self.in_keys = list(default_in if in_keys is None else in_keys)
        self.out_keys = list(default_out if out_keys is None else out_keys)
        if len(self.in_keys) != len(default_in) or len(self.out_keys) != len(default_out):
            raise ValueError(
                f"GlobalVoxelEncoder: expected in_keys like {list(default_in)} and out_keys like "
                f"{list(default_out)}, got {self.in_keys} and {self.out_keys}"
            )
        self.voxel_resolution = voxel_resolution
        self.voxel_channels = voxel_channels
        self.volume_channels = volume_channels
        self.out_dim = global_feature_dim
        self.voxel_norm = voxel_norm
        self.voxel_bf16 = bool(voxel_bf16)
        self.voxel_frames = voxel_frames
        conv = functools.partial(_conv_block, norm=voxel_norm, group_channels=voxel_group_channels)
        up = functools.partial(_up_block, norm=voxel_norm, group_channels=voxel_group_channels)
        c0, c1, c2, c3 = unet_channels
        self.stem = conv(voxel_channels, c0, 1)
        self._shared = VOXEL_INDEX_CHANNELS if voxel_channels == VOXEL_CHANNELS else None
        index_channels = range(VOXEL_CHANNELS)[VOXEL_INDEX_CHANNELS]
        self._varying = torch.tensor([c for c in range(voxel_channels) if c not in index_channels])
        self.down = nn.ModuleList(
            nn.Sequential(conv(c_in, c_out, 2), conv(c_out, c_out, 1))
            for c_in, c_out in ((c0, c1), (c1, c2), (c2, c3))
        )
        self.up = nn.ModuleList(up(c_in, c_out) for c_in, c_out in ((c3, c2), (c2, c1), (c1, c0)))
        self.head = Conv3d(c0, volume_channels, 1)
        self.pose_projection = nn.Linear(state_dim, c3) if voxel_pose else None
        self.global_projection = (
            nn.Sequential(nn.Linear(volume_channels, global_feature_dim), nn.LayerNorm(global_feature_dim))
            if global_feature_dim
            else None
        )

    @property
    def feature_key(self):
        return self.out_keys_source[1] if self.global_projection is not None else None

    def _check(self, grid: torch.Tensor) -> None:
        key = self.in_keys[0]
        if self.voxel_resolution is not None:
            check_tensor(key, grid, (self.voxel_channels,) + (self.voxel_resolution,) * 3, floating=True)
            return
        check_tensor(key, grid, (self.voxel_channels, None, None, None), floating=True)
        sizes = set(grid.shape[-3:])
        if len(sizes) != 1 or sizes.pop() % self.size_multiple or grid.shape[-1] == 0:
            raise ValueError(
                f"{key!r}: expected shape [..., {self.voxel_channels}, V, V, V] with V a positive multiple of "
                f"{self.size_multiple}, got {list(grid.shape)}"
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        grid = tensordict.get(self.in_keys[0])
        self._check(grid)
        pose = tensordict.get(self.in_keys[1]) if self.pose_projection is not None else None
        frames_shape = grid.shape[:-4]
        if self.voxel_frames == "last":
            if grid.ndim < 5:
                raise ValueError(
                    f"{self.in_keys[0]!r}: voxel_frames='last' needs a frame axis, shape [..., To, "
                    f"{self.voxel_channels}, V, V, V], got {list(grid.shape)}"
                )
            grid = grid[..., -1:, :, :, :, :]
            pose = None if pose is None else pose[..., -1:, :]
        batch_shape = grid.shape[:-4]
        flat = grid.reshape(-1, *grid.shape[-4:])
        if pose is not None:
            pose = pose.reshape(flat.shape[0], -1)
        if self.voxel_bf16 and grid.device.type == "cpu" and not cpu_has_bf16():
            warnings.warn(
                "GlobalVoxelEncoder(voxel_bf16=True) on a CPU without bfloat16 arithmetic (oneDNN emulates "
                "it: the encoder was measured ~10x slower than in float32 on such CPUs); set voxel_bf16=False",
                RuntimeWarning,
                stacklevel=1,  # the caller is a torch or tensordict wrapper: point at this check
            )
        with torch.autocast(grid.device.type, dtype=torch.bfloat16, enabled=self.voxel_bf16):
            volume = self._unet(flat, pose).float()
        tensordict.set(self.out_keys_source[0], volume.reshape(*batch_shape, *volume.shape[1:]))
        if self.global_projection is not None:
            pooled = max_pool(volume.flatten(2), dim=-1)
            feature = self.global_projection(pooled).reshape(*batch_shape, self.out_dim)
            tensordict.set(self.out_keys_source[1], feature.expand(*frames_shape, self.out_dim))
        return tensordict

    def _stem(self, grid: torch.Tensor, layout: torch.memory_format) -> torch.Tensor:
        """The first conv block, its convolution split by input channels (see the class doc)."""
        shared, varying = self._shared, self._varying
        if shared is None or grid.shape[0] < 2 or not _same_in_every_grid(grid[:, shared]):
            return self.stem(grid.contiguous(memory_format=layout))
        conv = self.stem[0]
        varying = varying.to(grid.device)
        own = grid.index_select(1, varying)
        weight = conv.weight[:, varying]
        common = conv._conv_forward(grid[:1, shared].contiguous(memory_format=layout), conv.weight[:, shared], None)
        # CPU only: measured there; on a GPU the dense convolution is microseconds and the scatter's
        # occupancy count would synchronize the device.
        scatter = (
            grid.device.type == "cpu"
            and grid.dtype == torch.float32
            and not torch.is_autocast_enabled(grid.device.type)
        )
        active = own.any(1) if scatter else None  # the occupancy pass only where the scatter may run
        if scatter and active.sum() <= _SCATTER_MAX_OCCUPANCY * active.numel():
            x = _scatter_conv3d(own, weight, active, common)
        else:
            x = conv._conv_forward(own.contiguous(memory_format=layout), weight, None) + common
        return self.stem[1:](x)

    def _unet(self, grid: torch.Tensor, pose: torch.Tensor | None) -> torch.Tensor:
        """``grid [N, C_in, V, V, V]`` (and ``pose [N, S]``) ``-> [N, volume_channels, V, V, V]``."""
        # Channels-last: oneDNN's float32 3D convolutions (and their backward) run ~1.5x faster in it
        # on CPU; its bfloat16 ones are faster channels-first.
        layout = torch.contiguous_format if self.voxel_bf16 else torch.channels_last_3d
        x = self._stem(grid, layout)
        skips = [x]
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        if pose is not None:
            x = x + self.pose_projection(pose)[:, :, None, None, None]
        skips.pop()  # the deepest output is where the way up starts, not a skip
        for up, skip in zip(self.up, reversed(skips), strict=True):
            x = up(x) + skip
        return self.head(x)
