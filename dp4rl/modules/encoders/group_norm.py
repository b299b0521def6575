"""``GroupNorm`` followed by ``ReLU`` as one layer, the 3D UNet's normalization."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dp4rl.modules.encoders import numba_group_norm

__all__ = ["GroupNormReLU"]

#: Inputs of at least this many values take the compiled kernels: ``benchmarks/group_norm.py`` measured
#: them 2.4x and 2.1x faster than torch's ops forward + backward at the UNet's [16, 8, 16^3] and
#: [16, 16, 8^3] (524k and 131k values), slower at [16, 32, 4^3] (33k) and below, where a call's fixed
#: cost (~0.1 ms) dominates, as in every batch-1 forward at a control step.
_MIN_VALUES = 2**16


class GroupNormReLU(nn.GroupNorm):
    """``relu(GroupNorm(x))``: an ``nn.GroupNorm`` (same arguments, parameters and state dict) with its ReLU.

    On a CPU, a channels-last float32/float64 5D input of at least 65536 values (``[N, C, X, Y, Z]``,
    the layout ``GlobalVoxelEncoder`` runs in; its training batches at 16^3 and 8^3) goes through
    compiled kernels that fuse the two, forward and backward
    (:mod:`~dp4rl.modules.encoders.numba_group_norm`); anything else (other devices, layouts, dtypes,
    autocast) through ``F.group_norm`` and ``F.relu``. Both compute the same function.

    Examples:
        >>> layer = GroupNormReLU(2, 8)
        >>> x = torch.randn(16, 8, 8, 8, 8).contiguous(memory_format=torch.channels_last_3d)
        >>> out = layer(x)
        >>> torch.allclose(out, torch.relu(nn.GroupNorm(2, 8)(x)), atol=1e-5), bool((out >= 0).all())
        (True, True)
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._compiled_applies(x):
            return numba_group_norm.group_norm_relu(x, self.num_groups, self.weight, self.bias, self.eps)
        return F.relu(super().forward(x), inplace=True)

    def _compiled_applies(self, x: torch.Tensor) -> bool:
        return (
            self.affine
            and x.dim() == 5
            and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.float64)
            and x.dtype == self.weight.dtype
            and not torch.is_autocast_enabled("cpu")
            and x.numel() >= _MIN_VALUES
            and x.is_contiguous(memory_format=torch.channels_last_3d)
        )
