"""The 3D UNet's convolution layers on CPU: oneDNN at batch 1, weight gradients as forward convolutions.

``Conv3d`` and ``ConvTranspose3d`` here are ``nn.Conv3d`` and ``nn.ConvTranspose3d`` (same arguments,
parameters and state dict) that compute the same function along faster CPU paths:

- A batch of one takes oneDNN's kernel (PyTorch's heuristic sends it to its im2col path, ~5x slower).
- In training, a 3x3x3 layer (padding 1, stride 1 or 2) whose larger grid has at most
  ``WEIGHT_GRAD_AS_CONV_MAX_VOXELS`` voxels takes its weight gradient as one forward convolution:
  ``grad_w[o, c, k] = sum over n, p of grad[n, o, p] * x_pad[n, c, stride * p + k]`` is a convolution of
  ``x`` with ``grad`` as the kernel, summing over the batch as its channels, dilated by the stride. At
  the UNet's widths (8-64 channels) and grids of 8^3 or fewer voxels, oneDNN's forward pass computes it
  1.3-2.6x faster than its own backward-weights pass at the cpu preset's batch 16 (the UNet's forward
  and backward 54.2 -> 50.3 ms, ``benchmarks/voxel_conv.py``). The input's gradient stays oneDNN's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

__all__ = ["Conv3d", "ConvTranspose3d", "WEIGHT_GRAD_AS_CONV_MAX_VOXELS"]

#: The largest grid (input or output, voxels per frame) whose layer takes its weight gradient as a forward
#: convolution. ``benchmarks/voxel_conv.py`` (one thread, AVX2 EPYC) measured it faster at every layer of
#: the UNet with an 8^3 grid or smaller (1.04-2.61x at batch 16 and 64, V = 16 and 32); at 32^3 it was
#: 3-4x slower, at 16^3 0.44-1.15x by the width and batch.
WEIGHT_GRAD_AS_CONV_MAX_VOXELS = 8**3


def _weight_grad_as_conv(x: torch.Tensor, grad: torch.Tensor, stride: int, transposed: bool) -> torch.Tensor:
    """The weight gradient of a 3x3x3 (transposed) convolution of ``x`` (padding 1) whose output got ``grad``."""
    if transposed:
        # A transposed convolution is the adjoint of the strided one from its output to its input: in
        # that convolution's weight gradient its output gradient is the input and its input the gradient.
        x, grad = grad, x
    # Stride 2 reads x[2p + k - 1] for k = 0, 1, 2: only the low side needs the padding.
    pad = (1,) * 6 if stride == 1 else (1, 0) * 3
    return F.conv3d(F.pad(x, pad).transpose(0, 1), grad.transpose(0, 1), dilation=stride).transpose(0, 1)


class _WeightGradAsConv(torch.autograd.Function):
    """A bias-free 3x3x3 (transposed) convolution, padding 1, whose weight gradient is a forward convolution."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, stride: int, transposed: bool) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.transposed = stride, transposed
        if transposed:
            return F.conv_transpose3d(x, weight, None, stride, 1, stride - 1)
        return F.conv3d(x, weight, None, stride, 1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None, None]:
        x, weight = ctx.saved_tensors
        stride, transposed = ctx.stride, ctx.transposed
        grad_x = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad, x, weight, None, (stride,) * 3, (1,) * 3, (1,) * 3, transposed,
                (stride - 1 if transposed else 0,) * 3, 1, [True, False, False],
            )[0]  # fmt: skip
        if ctx.needs_input_grad[1]:
            grad_weight = _weight_grad_as_conv(x, grad, stride, transposed)
        return grad_x, grad_weight, None, None


def _takes_weight_grad_as_conv(layer: nn.modules.conv._ConvNd, x: torch.Tensor, weight: torch.Tensor) -> bool:
    stride = layer.stride[0]
    output_padding = stride - 1 if layer.transposed else 0
    # Input and output grids differ by the stride: the larger is the input's of a strided convolution.
    largest = x[0, 0].numel() * (stride**3 if layer.transposed else 1)
    return (
        torch.is_grad_enabled()
        and weight.requires_grad
        and x.shape[0] > 1
        and x.device.type == "cpu"
        and x.dtype == weight.dtype == torch.float32
        and not torch.is_autocast_enabled(x.device.type)
        and layer.bias is None
        and layer.kernel_size == (3, 3, 3)
        and layer.padding == (1, 1, 1)
        and layer.stride in ((1, 1, 1), (2, 2, 2))
        and layer.dilation == (1, 1, 1)
        and layer.groups == 1
        and layer.padding_mode == "zeros"
        and tuple(layer.output_padding) == (output_padding,) * 3
        and largest <= WEIGHT_GRAD_AS_CONV_MAX_VOXELS
    )


def _onednn_at_batch_one(x: torch.Tensor, weight: torch.Tensor, padding_mode: str) -> bool:
    return (
        x.shape[0] == 1
        and x.device.type == "cpu"
        and x.dtype == weight.dtype == torch.float32
        and padding_mode == "zeros"
        and torch.backends.mkldnn.is_available()
        and torch.backends.mkldnn.enabled
    )


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` with oneDNN at batch 1 and, in training, the weight gradient as a forward convolution.

    PyTorch's CPU heuristic sends a batch of one to its im2col path (``slow_conv3d``), which for the
    first 3x3x3 layer at ``V = 16`` is ~5x slower than oneDNN's (1.3 vs 0.25 ms, one thread): a
    control step encodes one frame, and the first layer's shared channels are one grid in training
    (forward+backward 0.85 vs 1.27 ms). The weight is kept channels-last, the layout oneDNN reads with
    channels-last input, instead of being copied into it on every call (the whole UNet at batch 1:
    2.40 -> 2.14 ms). See the module's doc for the weight gradient.

    Examples:
        >>> conv = Conv3d(8, 16, 3, stride=2, padding=1, bias=False)
        >>> x = torch.randn(4, 8, 8, 8, 8).contiguous(memory_format=torch.channels_last_3d)
        >>> conv(x).shape
        torch.Size([4, 16, 4, 4, 4])
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.to(memory_format=torch.channels_last_3d)

    def _conv_forward(self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if torch.is_autocast_enabled(input.device.type):
            # The bfloat16 UNet runs channels-first, oneDNN's faster layout for it: a channels-last weight
            # would pull every convolution back to channels-last.
            weight = weight.clone(memory_format=torch.contiguous_format)
        if _onednn_at_batch_one(input, weight, self.padding_mode):
            return torch.mkldnn_convolution(input, weight, bias, self.padding, self.stride, self.dilation, self.groups)
        if bias is None and _takes_weight_grad_as_conv(self, input, weight):
            return _WeightGradAsConv.apply(input, weight, self.stride[0], False)
        return super()._conv_forward(input, weight, bias)


class ConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` whose weight gradient is, in training, a forward convolution (module doc).

    Examples:
        >>> up = ConvTranspose3d(16, 8, 3, stride=2, padding=1, output_padding=1, bias=False)
        >>> up(torch.randn(4, 16, 4, 4, 4)).shape
        torch.Size([4, 8, 8, 8, 8])
    """

    def forward(self, input: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if output_size is None and _takes_weight_grad_as_conv(self, input, self.weight):
            return _WeightGradAsConv.apply(input, self.weight, self.stride[0], True)
        return super().forward(input, output_size)
