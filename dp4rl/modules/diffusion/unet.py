"""``ConditionalUnet1D``: the Diffusion Policy / DP3 denoiser over an action chunk.

A 1D convolutional UNet whose sequence axis is the action horizon and whose channels are the action
dimensions. Every residual block is modulated by FiLM (a per-channel scale and bias) computed from the
global conditioning vector concatenated with a sinusoidal embedding of the diffusion step.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from dp4rl.checks import check_tensor

__all__ = ["ConditionalUnet1D"]


def _step_embedding(timesteps: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer-style sinusoidal embedding ``[B] -> [B, dim]`` (sines then cosines)."""
    half = dim // 2
    frequencies = torch.exp(
        torch.arange(half, device=timesteps.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1))
    )
    angles = timesteps.to(torch.float32)[:, None] * frequencies
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


#: The largest matrix (entries) a convolution becomes while sampling: 1 MB in float32. Every convolution
#: of the cpu preset's UNet at the paper's horizon fits; the paper's widths do not, where a batch-1 step
#: is bound by reading weights and the matrix, at length 4, holds ~3x the bytes of the taps conv1d reads.
_SAMPLING_MATRIX_MAX_ENTRIES = 2**18


def _storage_key(tensor: torch.Tensor | None) -> tuple[int, int] | None:
    """What a copy made from ``tensor`` without autograd is kept by: its storage and its version.

    The version catches in-place updates (an optimizer step, an EMA update, ``load_state_dict``); the
    storage a replaced tensor (a dtype or device move, a new Parameter), as long as the keeper holds an
    alias of the old one, so that its address cannot be reused.
    """
    return None if tensor is None else (tensor.data_ptr(), tensor._version)


class _SamplingMatrix:
    """For the UNet's 1D convolutions: without autograd, the convolution as one matrix product.

    At the horizons a policy samples (4, 2 and 1 at the paper's sizes) a convolution of ``[B, C, L]``
    is a small linear map from ``C * L`` inputs to ``O * L_out`` outputs. On a CPU at batch 1 a
    ``conv1d`` call spends ~40 us of fixed work on a few thousand multiply-adds, and a DDIM chunk makes
    ~330 of them (a third of its time); one matrix product over the flattened input costs a few us. The
    matrix is the convolution applied, without bias, to the identity: each entry is the one weight an
    input value meets at an output (or zero), exactly. It is made at the first call for an input shape
    and kept until the weights change (:func:`_storage_key`); a convolution whose matrix would exceed
    ``_SAMPLING_MATRIX_MAX_ENTRIES`` keeps its own path. With autograd, nothing changes.
    """

    _matrix: tuple | None = None

    def _as_matrix_product(
        self, x: torch.Tensor, linear_map: Callable[[torch.Tensor], torch.Tensor]
    ) -> torch.Tensor | None:
        """``linear_map(x) + bias`` as one matrix product, or ``None`` where that path does not apply."""
        if torch.is_grad_enabled() or x.dim() != 3:
            return None
        weight, bias = self.weight, self.bias
        key = (x.shape[1:], x.dtype, x.device, _storage_key(weight), _storage_key(bias))
        if self._matrix is None or self._matrix[0] != key:
            out_shape = linear_map(x[:0]).shape[1:]
            matrix = flat_bias = None
            if out_shape.numel() * x.shape[1:].numel() <= _SAMPLING_MATRIX_MAX_ENTRIES:
                basis = torch.eye(x.shape[1:].numel(), dtype=x.dtype, device=x.device).view(-1, *x.shape[1:])
                matrix = linear_map(basis).flatten(1)  # [C * L, O * L_out]
                flat_bias = None if bias is None else bias.detach().repeat_interleave(out_shape[1])
            aliases = (weight.detach(), None if bias is None else bias.detach())  # see _storage_key
            self._matrix = (key, aliases, matrix, flat_bias, out_shape)
        _, _, matrix, flat_bias, out_shape = self._matrix
        if matrix is None:
            return None
        flat = x.flatten(1)
        out = flat @ matrix if flat_bias is None else torch.addmm(flat_bias, flat, matrix)
        return out.view(x.shape[0], *out_shape)


class _Conv1d(_SamplingMatrix, nn.Conv1d):
    """``nn.Conv1d`` (same parameters and state dict) that samples through :class:`_SamplingMatrix`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self._as_matrix_product(x, lambda basis: self._conv_forward(basis, self.weight, None))
        return super().forward(x) if out is None else out


class _ConvTranspose1d(_SamplingMatrix, nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` (same parameters and state dict) that samples through :class:`_SamplingMatrix`."""

    def _transposed(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.conv_transpose1d(
            x, self.weight, None, self.stride, self.padding, self.output_padding, self.groups, self.dilation
        )

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        out = None if output_size is not None else self._as_matrix_product(x, self._transposed)
        return super().forward(x, output_size) if out is None else out


class _SameConv1d(_SamplingMatrix, nn.Module):
    """``Conv1d(padding=kernel_size // 2)`` that skips the taps which can only ever see the zero padding.

    On a short horizon most of a wide kernel reads padding: at length 1 only the centre tap of a
    kernel-5 filter touches the input, at length 2 only three taps. Dropping those taps gives exactly
    the same output with 5x fewer FLOPs at the coarse levels, where most weights are. The weight is
    stored tap-major, ``[kernel_size, out, in]``, so the used taps are one contiguous block and batch-1
    inference (bound by reading weights) only reads those. Initialized like ``nn.Conv1d``.

    The used taps, ``[out, in, taps]``, are not contiguous in that layout and the convolution would
    copy them at every call. Sampling runs the convolution as :class:`_SamplingMatrix`'s matrix
    product; where that matrix would be too large, it keeps the copy until the weight changes instead:
    a DDIM chunk calls every convolution ten times and an evaluation's chunks all read the same
    weights. With autograd the copy is part of the graph and is made at every call.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_channels * kernel_size)
        self.weight = nn.Parameter(
            torch.empty(kernel_size, out_channels, in_channels).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(out_channels).uniform_(-bound, bound))
        self._kept: tuple[torch.Tensor, tuple, torch.Tensor] | None = None

    def _taps(self, reach: int) -> torch.Tensor:
        half = self.weight.shape[0] // 2
        return self.weight[half - reach : half + reach + 1].permute(1, 2, 0).contiguous()

    def _used_taps(self, reach: int) -> torch.Tensor:
        if torch.is_grad_enabled():
            return self._taps(reach)
        key = (_storage_key(self.weight), reach)
        if self._kept is None or self._kept[1] != key:
            self._kept = (self.weight.detach(), key, self._taps(reach))  # the alias: see _storage_key
        return self._kept[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        reach = min(self.weight.shape[0] // 2, x.shape[-1] - 1)
        out = self._as_matrix_product(
            x, lambda basis: nn.functional.conv1d(basis, self._taps(reach), None, padding=reach)
        )
        if out is not None:
            return out
        weight = self._used_taps(reach)
        if not (torch.is_grad_enabled() and x.device.type == "cpu"):
            return nn.functional.conv1d(x, weight, self.bias, padding=reach)
        # Training on CPU: one GEMM over batch and horizon, whose backward is one GEMM per input too;
        # conv1d's CPU path runs an im2col and a GEMM per sample. The UNet's training step at batch 16 is
        # ~10% faster this way; at batch-1 inference conv1d is the faster (both measured interleaved).
        padded = nn.functional.pad(x, (reach, reach)) if reach else x
        columns = padded.unfold(-1, 2 * reach + 1, 1).transpose(1, 2).flatten(2)  # [B, L, C * taps]
        return nn.functional.linear(columns, weight.flatten(1), self.bias).transpose(1, 2)


class _ConvNormMish(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            _SameConv1d(in_channels, out_channels, kernel_size),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The norm and the activation as functions of the modules' parameters: at batch 1 a module call
        # costs about what its kernel does, and a DDIM chunk runs these 250 times.
        conv, norm, _ = self
        return nn.functional.mish(
            nn.functional.group_norm(conv(x), norm.num_groups, norm.weight, norm.bias, norm.eps)
        )


class _FiLMResidualBlock(nn.Module):
    """Two conv blocks; the first one's output is scaled and shifted per channel (FiLM)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.conv_in = _ConvNormMish(in_channels, out_channels, kernel_size, n_groups)
        self.conv_out = _ConvNormMish(out_channels, out_channels, kernel_size, n_groups)
        self.residual = (
            _Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)
        return self.conv_out(self.conv_in(x) * scale + bias) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """The FiLM-conditioned 1D UNet of Diffusion Policy and DP3, over the action horizon.

    ``len(down_dims)`` resolution levels with two residual blocks each; every level but the last halves
    the horizon (stride-2 conv), two more blocks run at the coarsest level, and the way back up doubles it
    (transposed conv) after concatenating the skip of the same resolution. As in Diffusion Policy, the
    finest level's skip is not concatenated; the final ``Conv-GroupNorm-Mish`` and a 1x1 conv read the
    upsampled features. So the horizon ``H`` must be a multiple of ``2 ** (len(down_dims) - 1)``
    (``downsample_factor``): the paper's ``H=4`` with three levels runs at lengths 4, 2 and 1.

    Each block's FiLM scale and bias are a linear map of ``Mish([step_embedding, cond])``, as in DP3.
    That map is stored as two parts (step and condition) of one linear layer shared by all blocks, so
    :meth:`conditioned_on` can project a fixed ``cond`` once for a whole denoising loop.

    The paper's sizes (``down_dims=(512, 1024, 2048)``, ``step_embed_dim=128``, ``kernel_size=5``) give
    about 255M parameters; ``(128, 256, 384)`` about 14M.

    Args:
        action_dim (int): ``A``, the action dimensions (the UNet's input and output channels).
        cond_dim (int): ``C``, the size of the global conditioning vector.

    Keyword Args:
        down_dims (sequence of int, optional): channels of each level. Defaults to ``(512, 1024, 2048)``.
        step_embed_dim (int, optional): size of the diffusion-step embedding (even). Defaults to ``128``.
        kernel_size (int, optional): odd conv kernel size. Defaults to ``5``.
        n_groups (int, optional): GroupNorm groups; must divide every ``down_dims`` entry. Defaults to ``8``.

    Shapes:
        ``sample [..., H, A]``, ``timestep`` an int or an integer tensor broadcastable to ``[...]``,
        ``cond [..., C]`` -> ``[..., H, A]``.

    Examples:
        >>> import torch
        >>> unet = ConditionalUnet1D(action_dim=7, cond_dim=32, down_dims=(16, 32, 64))
        >>> unet(torch.randn(2, 4, 7), 10, torch.randn(2, 32)).shape
        torch.Size([2, 4, 7])
        >>> denoise = unet.conditioned_on(torch.randn(2, 32))  # reused across denoising steps
        >>> denoise(torch.randn(2, 4, 7), torch.tensor([3, 7])).shape
        torch.Size([2, 4, 7])
        >>> loop = unet.conditioned_on(torch.randn(2, 32), timesteps=[90, 80])  # steps' FiLM shares precomputed
        >>> loop(torch.randn(2, 4, 7), 90).shape
        torch.Size([2, 4, 7])
        >>> unet(torch.randn(2, 6, 7), 10, torch.randn(2, 32))
        Traceback (most recent call last):
        ...
        ValueError: 'sample': horizon 6 must be a multiple of 4 = 2 ** (len(down_dims) - 1) with down_dims (16, 32, 64)
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        *,
        down_dims: Sequence[int] = (512, 1024, 2048),
        step_embed_dim: int = 128,
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims:
            raise ValueError("down_dims must hold at least one level")
        if any(d % n_groups for d in down_dims):
            raise ValueError(
                f"every down_dims entry must be divisible by n_groups={n_groups}, got {down_dims}"
            )
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd to keep the horizon length, got {kernel_size}")
        if step_embed_dim % 2 or step_embed_dim < 4:
            raise ValueError(f"step_embed_dim must be even and >= 4, got {step_embed_dim}")
        self.action_dim = action_dim
        self.cond_dim = cond_dim
        self.down_dims = down_dims
        self.step_embed_dim = step_embed_dim

        def block(c_in: int, c_out: int) -> _FiLMResidualBlock:
            return _FiLMResidualBlock(c_in, c_out, kernel_size, n_groups)

        levels = list(zip((action_dim, *down_dims[:-1]), down_dims, strict=True))
        self.down_blocks = nn.ModuleList(nn.ModuleList([block(i, o), block(o, o)]) for i, o in levels)
        self.downsamples = nn.ModuleList(_Conv1d(d, d, 3, stride=2, padding=1) for d in down_dims[:-1])
        self.mid_blocks = nn.ModuleList(
            [block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])]
        )
        # Up path: from the coarsest level to the second finest, each reading [x, skip] (2 * c_out channels).
        self.up_blocks = nn.ModuleList(
            nn.ModuleList([block(2 * o, i), block(i, i)]) for i, o in reversed(levels[1:])
        )
        self.upsamples = nn.ModuleList(
            _ConvTranspose1d(i, i, 4, stride=2, padding=1) for i, _ in reversed(levels[1:])
        )
        self.final = nn.Sequential(
            _ConvNormMish(down_dims[0], down_dims[0], kernel_size, n_groups),
            _Conv1d(down_dims[0], action_dim, 1),
        )

        self.step_encoder = nn.Sequential(
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        self._film_sizes = [
            2 * b.out_channels for pair in (*self.down_blocks, self.mid_blocks, *self.up_blocks) for b in pair
        ]
        self.film_step = nn.Linear(step_embed_dim, sum(self._film_sizes))
        self.film_cond = nn.Linear(cond_dim, sum(self._film_sizes), bias=False)
        # Initialized as the one Linear over [step_embedding, cond] that the two parts form.
        bound = 1.0 / math.sqrt(step_embed_dim + cond_dim)
        for tensor in (self.film_step.weight, self.film_step.bias, self.film_cond.weight):
            nn.init.uniform_(tensor, -bound, bound)

    @property
    def downsample_factor(self) -> int:
        """The horizon must be a multiple of this: ``2 ** (len(down_dims) - 1)``."""
        return 2 ** (len(self.down_dims) - 1)

    def check_horizon(self, horizon: int, name: str = "sample") -> None:
        """Raises ``ValueError`` unless ``horizon`` survives the down- and upsamplings unchanged."""
        if horizon < 1 or horizon % self.downsample_factor:
            raise ValueError(
                f"{name!r}: horizon {horizon} must be a multiple of {self.downsample_factor} = "
                f"2 ** (len(down_dims) - 1) with down_dims {self.down_dims}"
            )

    def forward(self, sample: torch.Tensor, timestep: int | torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.conditioned_on(cond)(sample, timestep)

    def conditioned_on(
        self, cond: torch.Tensor, timesteps: Sequence[int] | None = None
    ) -> Callable[[torch.Tensor, int | torch.Tensor], torch.Tensor]:
        """Returns ``denoise(sample, timestep)`` for a fixed ``cond [..., C]``.

        The condition's share of every FiLM layer is computed here once, so a denoising loop over the
        same ``cond`` only pays for the step's share at each step. With ``timesteps``, the integer
        steps the loop will visit, the steps' shares are computed here too, in one batched product: at
        batch 1 the step encoder and the step's FiLM layer otherwise read their weights at every step.
        """
        check_tensor("cond", cond, (self.cond_dim,), floating=True)
        cond_film = self.film_cond(nn.functional.mish(cond.reshape(-1, self.cond_dim)))
        step_films = {}
        if timesteps is not None:
            steps = torch.as_tensor(timesteps, device=cond.device).reshape(-1)
            step_films = dict(zip(steps.tolist(), self._step_film(steps), strict=True))
        return functools.partial(
            self._denoise,
            cond_film=cond_film,
            step_films=step_films,
            batch_shape=cond.shape[:-1],
        )

    def _step_film(self, timesteps: torch.Tensor) -> torch.Tensor:
        """The diffusion steps' share of every FiLM layer, ``[N] -> [N, sum(film sizes)]``."""
        step = self.step_encoder(_step_embedding(timesteps, self.step_embed_dim))
        return self.film_step(nn.functional.mish(step))

    def _denoise(
        self,
        sample: torch.Tensor,
        timestep: int | torch.Tensor,
        *,
        cond_film: torch.Tensor,
        step_films: dict[int, torch.Tensor],
        batch_shape: torch.Size,
    ) -> torch.Tensor:
        check_tensor("sample", sample, (None, self.action_dim), floating=True)
        if sample.shape[:-2] != batch_shape:
            raise ValueError(
                f"'sample': expected batch shape {list(batch_shape)} like 'cond', got {list(sample.shape[:-2])}"
            )
        horizon = sample.shape[-2]
        self.check_horizon(horizon)
        x = sample.reshape(-1, horizon, self.action_dim).transpose(1, 2)
        step_film = step_films.get(timestep) if isinstance(timestep, int) else None
        if step_film is None:
            timesteps = torch.as_tensor(timestep, device=sample.device).expand(batch_shape).reshape(-1)
            step_film = self._step_film(timesteps)
        films = iter((step_film + cond_film).split(self._film_sizes, dim=-1))

        skips = []
        for level, (block_a, block_b) in enumerate(self.down_blocks):
            x = block_b(block_a(x, next(films)), next(films))
            if level > 0:
                skips.append(x)
            if level < len(self.downsamples):
                x = self.downsamples[level](x)
        for mid in self.mid_blocks:
            x = mid(x, next(films))
        for (block_a, block_b), upsample in zip(self.up_blocks, self.upsamples, strict=True):
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(block_b(block_a(x, next(films)), next(films)))
        final_block, projection = self.final
        return projection(final_block(x)).transpose(1, 2).reshape(sample.shape)
