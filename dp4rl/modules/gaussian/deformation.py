"""The dynamics of the Gaussian world model: how the scene's Gaussians move under one action."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from dp4rl.checks import check_tensor
from dp4rl.geometry import as_bounds, normalize_to_bounds, quat_normalize
from dp4rl.modules.gaussian.gaussians import Gaussians
from dp4rl.modules.gaussian.mlp import ResidualMLP, positional_encoding

__all__ = ["DeformationNet"]

# means (3), quats (4), scales (3), opacities (1), colors (3).
_PARAMETER_DIM = 14


class DeformationNet(nn.Module):
    """Predicts the Gaussians of the next frame: ``theta_{t+1} = theta_t + delta(theta_t, f, a_t)``.

    Per Gaussian, the input is its parameters at ``t`` (detached: the dynamics must not move the
    current frame's reconstruction), a positional encoding of its centre over ``bounds``, its sampled
    features ``f`` (not detached: this is how the dynamics loss shapes the encoder) and the action
    ``a_t``. The output is a delta of the centre and of the quaternion; the quaternion is renormalized,
    and scales, opacities and colours are carried over. The output layer starts at zero, so a fresh
    net predicts a static scene.

    Args:
        feature_dim (int): channels ``C`` of the sampled features.
        action_dim (int): action size ``A``.
        bounds: the workspace box, to normalize the centres.
        hidden_dim (int, optional): trunk width. Defaults to 128.
        num_blocks (int, optional): residual blocks. Defaults to 2.
        num_frequencies (int, optional): positional-encoding octaves. Defaults to 4.

    Shapes:
        ``forward(gaussians [..., G], features [..., G, C], action [..., A])`` returns the moved
        ``Gaussians [..., G]``.

    Examples:
        >>> import torch
        >>> from dp4rl.modules.gaussian import Gaussians
        >>> net = DeformationNet(feature_dim=8, action_dim=7, bounds=((-1, -1, -1), (1, 1, 1)), hidden_dim=32)
        >>> g = Gaussians(
        ...     means=torch.rand(2, 50, 3), colors=torch.rand(2, 50, 3), quats=torch.randn(2, 50, 4),
        ...     scales=torch.rand(2, 50, 3), opacities=torch.rand(2, 50, 1), batch_size=[2, 50])
        >>> moved = net(g, torch.randn(2, 50, 8), torch.randn(2, 7))
        >>> torch.equal(moved.means, g.means)  # a fresh net predicts no motion
        True
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        bounds: torch.Tensor | Sequence[Sequence[float]],
        *,
        hidden_dim: int = 128,
        num_blocks: int = 2,
        num_frequencies: int = 4,
    ) -> None:
        super().__init__()
        self.feature_dim, self.action_dim = feature_dim, action_dim
        self.num_frequencies = num_frequencies
        self.register_buffer("bounds", as_bounds(bounds))
        in_dim = _PARAMETER_DIM + 3 * (1 + 2 * num_frequencies) + feature_dim + action_dim
        self.trunk = ResidualMLP(in_dim, hidden_dim, num_blocks)
        self.delta_head = nn.Linear(hidden_dim, 7)
        nn.init.zeros_(self.delta_head.weight)
        nn.init.zeros_(self.delta_head.bias)

    def forward(self, gaussians: Gaussians, features: torch.Tensor, action: torch.Tensor) -> Gaussians:
        check_tensor("features", features, (None, self.feature_dim), floating=True)
        check_tensor("action", action, (self.action_dim,), floating=True)
        batch_shape, num = gaussians.batch_size[:-1], gaussians.batch_size[-1]
        if features.shape[:-1] != gaussians.batch_size or action.shape[:-1] != batch_shape:
            raise ValueError(
                f"features {list(features.shape)} and action {list(action.shape)} must match the Gaussians' "
                f"batch dims {list(gaussians.batch_size)}"
            )
        current = gaussians.detach()
        normalized = normalize_to_bounds(current.means, self.bounds)
        inputs = torch.cat(
            (
                current.means, current.quats, current.scales, current.opacities, current.colors,
                positional_encoding(normalized, self.num_frequencies),
                features,
                action[..., None, :].expand(*batch_shape, num, self.action_dim),
            ),
            dim=-1,
        )  # fmt: skip
        delta = self.delta_head(torch.relu(self.trunk(inputs)))
        return gaussians.replace(
            means=gaussians.means + delta[..., :3],
            quats=quat_normalize(gaussians.quats + delta[..., 3:]),
        )
