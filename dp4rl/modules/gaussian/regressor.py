"""Gaussians from a feature volume: one Gaussian per centre, its parameters regressed from local features."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dp4rl.checks import check_tensor
from dp4rl.geometry import as_bounds, normalize_to_bounds, quat_normalize, trilinear_sample
from dp4rl.modules.gaussian.gaussians import Gaussians
from dp4rl.modules.gaussian.mlp import ResidualMLP, positional_encoding

__all__ = ["GaussianRegressor", "sample_centres"]


def sample_centres(
    points: torch.Tensor,
    mask: torch.Tensor | None,
    num: int,
    *,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draws ``num`` Gaussian centres per frame from a point cloud ``[..., P, 3]`` -> ``[..., num, 3]``.

    Uniformly at random among the points with ``mask`` true, without replacement (with replacement
    for a frame that has fewer than ``num`` valid points). For the one-point-per-pixel cloud of
    ``DepthToPointCloud`` this spreads the Gaussians evenly over the image, which is where they are
    rendered (farthest point sampling would spread them evenly in 3D and starve near surfaces).

    Raises:
        ValueError: if a frame has no valid point.
    """
    check_tensor("points", points, (None, 3), floating=True)
    flat = points.reshape(-1, points.shape[-2], 3)
    weights = (
        torch.ones(flat.shape[:2], device=points.device)
        if mask is None
        else mask.reshape(flat.shape[:2]).float()
    )
    counts = weights.sum(-1)
    if bool((counts == 0).any()):
        raise ValueError(
            f"sample_centres: no valid point in frame(s) {torch.nonzero(counts == 0).flatten()[:8].tolist()}"
        )
    if num <= flat.shape[1]:
        # Exponential race: the ``num`` smallest -log(u) / w are a uniform draw without replacement among
        # the valid points (w = 1; invalid ones get w = 0, an infinite key), for all frames at once.
        keys = -torch.log(torch.rand(flat.shape[:2], generator=generator, device=points.device)) / weights
        index = torch.topk(keys, num, dim=-1, largest=False).indices
    else:
        index = torch.empty(flat.shape[0], num, dtype=torch.long, device=points.device)
    short = counts < num
    if bool(short.any()):
        index[short] = torch.multinomial(weights[short], num, replacement=True, generator=generator)
    centres = flat.gather(1, index[..., None].expand(-1, -1, 3))
    return centres.reshape(*points.shape[:-2], num, 3)


class GaussianRegressor(nn.Module):
    """Regresses a 3D Gaussian at each centre from a positional encoding and the sampled feature volume.

    The input of each Gaussian is ``[PE(x_normalized), trilinear(feature_volume, x)]`` with ``x``
    normalized to ``[-1, 1]`` over ``bounds``; a :class:`~dp4rl.modules.gaussian.mlp.ResidualMLP`
    trunk feeds five heads:

    - offset: ``means = x + max_offset tanh(.)``;
    - opacity: ``sigmoid(.)``;
    - scale: ``exp(.)`` clamped smoothly to ``max_scale`` (``log s = log m - softplus(log m - .)``, so a
      saturated scale still gets a gradient back);
    - rotation: a normalized quaternion;
    - colour: ``sigmoid(.)``.

    The heads start small and biased to the initial values on purpose (opacity ``init_opacity``,
    scale ``init_scale``, identity rotation, zero offset, grey): a fresh model renders a faint,
    fine-grained copy of the point cloud instead of noise.

    Args:
        feature_dim (int): channels ``C`` of the feature volume.
        bounds: the workspace box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` the volume spans.
        hidden_dim (int, optional): trunk width. Defaults to 128.
        num_blocks (int, optional): residual blocks. Defaults to 3.
        num_frequencies (int, optional): positional-encoding octaves. Defaults to 6.
        init_opacity (float, optional): initial opacity. Defaults to ``sigmoid(-2) = 0.12``.
        init_scale (float, optional): initial scale in metres. Defaults to 0.02.
        max_scale (float, optional): scale clamp in metres. Defaults to 0.1.
        max_offset (float, optional): largest centre offset in metres. Defaults to 0.05.

    Shapes:
        ``forward(centres [..., G, 3], feature_volume [..., C, V, V, V])`` returns
        ``(Gaussians [..., G], features [..., G, C])``; the features are returned for the deformation net.

    Examples:
        >>> import torch
        >>> bounds = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))
        >>> regressor = GaussianRegressor(feature_dim=8, bounds=bounds, hidden_dim=32)
        >>> gaussians, features = regressor(torch.rand(2, 100, 3) - 0.5, torch.randn(2, 8, 16, 16, 16))
        >>> gaussians.shape, features.shape
        (torch.Size([2, 100]), torch.Size([2, 100, 8]))
        >>> round(gaussians.opacities.mean().item(), 2), round(gaussians.scales.mean().item(), 3)
        (0.12, 0.02)
    """

    def __init__(
        self,
        feature_dim: int,
        bounds: torch.Tensor | Sequence[Sequence[float]],
        *,
        hidden_dim: int = 128,
        num_blocks: int = 3,
        num_frequencies: int = 6,
        init_opacity: float = 1.0 / (1.0 + math.exp(2.0)),
        init_scale: float = 0.02,
        max_scale: float = 0.1,
        max_offset: float = 0.05,
    ) -> None:
        super().__init__()
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f"init_opacity must be in (0, 1), got {init_opacity}")
        if not 0.0 < init_scale < max_scale:
            raise ValueError(f"need 0 < init_scale < max_scale, got {init_scale}, {max_scale}")
        self.feature_dim = feature_dim
        self.num_frequencies = num_frequencies
        self.max_offset = float(max_offset)
        self.log_max_scale = math.log(max_scale)
        self.register_buffer("bounds", as_bounds(bounds))
        self.trunk = ResidualMLP(3 * (1 + 2 * num_frequencies) + feature_dim, hidden_dim, num_blocks)
        self.offset_head = nn.Linear(hidden_dim, 3)
        self.opacity_head = nn.Linear(hidden_dim, 1)
        self.scale_head = nn.Linear(hidden_dim, 3)
        self.rotation_head = nn.Linear(hidden_dim, 4)
        self.color_head = nn.Linear(hidden_dim, 3)
        initial_bias = {
            self.offset_head: 0.0,
            self.opacity_head: math.log(init_opacity / (1.0 - init_opacity)),
            # The inverse of the soft clamp below at init_scale.
            self.scale_head: self.log_max_scale - math.log(max_scale / init_scale - 1.0),
            self.rotation_head: torch.tensor([1.0, 0.0, 0.0, 0.0]),
            self.color_head: 0.0,
        }
        with torch.no_grad():
            for head, bias in initial_bias.items():
                head.weight.mul_(0.01)
                head.bias.copy_(torch.as_tensor(bias).expand_as(head.bias))

    def forward(self, centres: torch.Tensor, feature_volume: torch.Tensor) -> tuple[Gaussians, torch.Tensor]:
        check_tensor("centres", centres, (None, 3), floating=True)
        check_tensor("feature_volume", feature_volume, (self.feature_dim, None, None, None), floating=True)
        if centres.shape[:-2] != feature_volume.shape[:-4]:
            raise ValueError(
                f"centres {list(centres.shape)} and feature_volume {list(feature_volume.shape)} must share batch dims"
            )
        features = trilinear_sample(feature_volume, centres, self.bounds)
        normalized = normalize_to_bounds(centres, self.bounds)
        h = torch.relu(
            self.trunk(torch.cat((positional_encoding(normalized, self.num_frequencies), features), -1))
        )
        gaussians = Gaussians(
            means=centres + self.max_offset * torch.tanh(self.offset_head(h)),
            colors=torch.sigmoid(self.color_head(h)),
            quats=quat_normalize(self.rotation_head(h)),
            # A smooth min(log_scale, log_max_scale): a hard clamp's zero gradient traps saturated scales.
            scales=torch.exp(self.log_max_scale - F.softplus(self.log_max_scale - self.scale_head(h))),
            opacities=torch.sigmoid(self.opacity_head(h)),
            batch_size=centres.shape[:-1],
        )
        return gaussians, features
