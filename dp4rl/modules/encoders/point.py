"""The DP3 point-cloud encoder: a shared per-point MLP, a max-pool over points, a projection; in DP4 its
points also carry the global feature volume sampled where they are (multi-level fusion)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from dp4rl.checks import check_tensor
from dp4rl.geometry import as_bounds, normalize_to_bounds, trilinear_sample
from dp4rl.keys import FEATURE_VOLUME, LOCAL_FEAT, POINT_CLOUD
from dp4rl.modules.encoders.pooling import max_pool

__all__ = ["LocalPointEncoder"]


class LocalPointEncoder(TensorDictModuleBase):
    """DP3's point encoder: ``point_cloud [..., N, C] -> local_feat [..., F]``.

    Every point goes through the same ``Linear-LayerNorm-ReLU`` blocks (``C -> 64 -> 128 -> 256``), a
    max-pool over the ``N`` points makes the result independent of their order, and a
    ``Linear(256 -> F) + LayerNorm`` projects it. ``C = 3`` is xyz; ``C = 6`` is xyz + rgb (the
    ``FarthestPointSample(include_colors=True)`` output). Leading dims are free, so ``[B, To, N, C]``
    gives ``[B, To, F]``.

    With ``point_bounds`` (the crop box the cloud was cut to), xyz is mapped to ``[-1, 1]`` over the box
    before the first layer. In robosuite the table sits ~0.8 m up and the workspace is ~0.6 m wide, so
    raw coordinates carry a large constant ``z`` next to small ``x, y`` differences; on Lift (DP3, 20
    demos, 600 updates) the normalized input raised validation success from 35/55/50% to 60/65/65% at
    updates 200/400/600 (episodes seeded 200000+, disjoint from the evaluation seeds).

    With ``volume_channels > 0`` (DP4), the encoder also reads a ``feature_volume [..., C, V, V, V]``
    over ``volume_bounds`` (the global encoder's output) and appends to every point the volume's
    features trilinearly sampled at its xyz, times a per-channel gate that starts at 0. The policy
    thus reads the volume where the points are, at the resolution the world model shapes it, instead
    of through a pooled summary; and at initialisation the encoder is exactly DP3's function of the
    points, so the volume enters only as far as the action loss finds it useful.

    Args:
        point_channels (int, optional): ``C``, the channels per point (3 or 6). Defaults to 3.
        point_hidden_dims (sequence of int, optional): widths of the per-point blocks.
            Defaults to ``(64, 128, 256)``.
        point_feature_dim (int, optional): ``F``, the output width. Defaults to 64.
        point_bounds (box, optional): ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` to normalize xyz over
            (saved in the ``state_dict``). Defaults to ``None`` (raw coordinates, as DP3).
        volume_channels (int, optional): ``C`` of the feature volume sampled at the points; 0 reads no
            volume (DP3). Defaults to 0.
        volume_bounds (box, optional): the box the volume spans; needed with ``volume_channels > 0``.
            Defaults to ``point_bounds``.
        volume_dropout (float, optional): in training mode, each frame's sampled volume features are
            zeroed with this probability (those kept scaled by ``1 / (1 - p)``), all its points at once;
            off in eval mode. Defaults to 0.
        in_keys (sequence of NestedKey, optional): the point cloud, then the feature volume when
            ``volume_channels > 0``. Defaults to ``[POINT_CLOUD]`` or ``[POINT_CLOUD, FEATURE_VOLUME]``.
        out_keys (sequence of NestedKey, optional): the feature. Defaults to ``[LOCAL_FEAT]``.

    Attributes:
        out_dim (int): ``F``.
        feature_key (NestedKey): the key of the ``[..., F]`` feature (``out_keys[0]``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> encoder = LocalPointEncoder(point_channels=6)
        >>> td = TensorDict(point_cloud=torch.rand(4, 2, 128, 6), batch_size=[4])
        >>> encoder(td)["local_feat"].shape
        torch.Size([4, 2, 64])
        >>> normalized = LocalPointEncoder(point_bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)))
        >>> normalized.normalize(torch.tensor([[0.3, 0.0, 0.8]]))
        tensor([[ 1.,  0., -1.]])
        >>> fused = LocalPointEncoder(volume_channels=16, volume_bounds=((0, 0, 0), (1, 1, 1)))
        >>> td = TensorDict(point_cloud=torch.rand(4, 2, 128, 3), feature_volume=torch.randn(4, 2, 16, 8, 8, 8),
        ...                 batch_size=[4])
        >>> fused.in_keys, fused(td)["local_feat"].shape
        (['point_cloud', 'feature_volume'], torch.Size([4, 2, 64]))
    """

    def __init__(
        self,
        point_channels: int = 3,
        point_hidden_dims: Sequence[int] = (64, 128, 256),
        point_feature_dim: int = 64,
        point_bounds: torch.Tensor | Sequence[Sequence[float]] | None = None,
        volume_channels: int = 0,
        volume_bounds: torch.Tensor | Sequence[Sequence[float]] | None = None,
        volume_dropout: float = 0.0,
        *,
        in_keys: Sequence | None = None,
        out_keys: Sequence = (LOCAL_FEAT,),
    ) -> None:
        super().__init__()
        if volume_channels < 0:
            raise ValueError(f"volume_channels: expected >= 0, got {volume_channels}")
        if not 0.0 <= volume_dropout < 1.0:
            raise ValueError(f"volume_dropout: expected a probability in [0, 1), got {volume_dropout}")
        volume_bounds = point_bounds if volume_bounds is None else volume_bounds
        if volume_channels and volume_bounds is None:
            raise ValueError("LocalPointEncoder: volume_channels > 0 needs volume_bounds (or point_bounds)")
        default_keys = (POINT_CLOUD, FEATURE_VOLUME) if volume_channels else (POINT_CLOUD,)
        self.in_keys = list(default_keys if in_keys is None else in_keys)
        if len(self.in_keys) != len(default_keys):
            raise ValueError(
                f"in_keys: expected {len(default_keys)} keys (point cloud{', volume' * bool(volume_channels)}), got {self.in_keys}"
            )
        self.out_keys = list(out_keys)
        self.point_channels = point_channels
        self.volume_channels = volume_channels
        self.volume_dropout = float(volume_dropout)
        self.out_dim = point_feature_dim
        self.register_buffer("point_bounds", None if point_bounds is None else as_bounds(point_bounds))
        if volume_channels:
            self.register_buffer("volume_bounds", as_bounds(volume_bounds))
            self.volume_gate = nn.Parameter(torch.zeros(volume_channels))
        layers = []
        width = point_channels + volume_channels
        for hidden in point_hidden_dims:
            layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            width = hidden
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(width, point_feature_dim), nn.LayerNorm(point_feature_dim))

    @property
    def feature_key(self):
        return self.out_keys_source[0]

    def normalize(self, points: torch.Tensor) -> torch.Tensor:
        """``points [..., C]`` with xyz mapped to ``[-1, 1]`` over ``point_bounds`` (unchanged without them)."""
        if self.point_bounds is None:
            return points
        return torch.cat((normalize_to_bounds(points[..., :3], self.point_bounds), points[..., 3:]), dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        points = tensordict.get(self.in_keys[0])
        check_tensor(self.in_keys[0], points, (None, self.point_channels), floating=True)
        inputs = self.normalize(points)
        if self.volume_channels:
            volume = tensordict.get(self.in_keys[1])
            check_tensor(self.in_keys[1], volume, (self.volume_channels, None, None, None), floating=True)
            sampled = trilinear_sample(volume, points[..., :3], self.volume_bounds)
            if self.volume_dropout and self.training:
                # A whole frame's cloud at once: that frame is encoded as DP3 would, so the policy
                # learns to act from the points alone and the volume can only add to it.
                keep = torch.rand(sampled.shape[:-2], device=sampled.device) >= self.volume_dropout
                sampled = sampled * (keep[..., None, None] / (1.0 - self.volume_dropout))
            inputs = torch.cat((inputs, self.volume_gate * sampled), dim=-1)
        pooled = max_pool(self.point_mlp(inputs), dim=-2)
        tensordict.set(self.out_keys_source[0], self.projection(pooled))
        return tensordict
