"""The voxel UNet's weight gradients: oneDNN's backward-weights pass against one forward convolution.

``dp4rl.modules.encoders.voxel_conv`` takes a 3x3x3 layer's weight gradient as a forward convolution of
its input with its output's gradient (the batch summed as channels, dilated by the stride) when the
layer's larger grid has at most ``WEIGHT_GRAD_AS_CONV_MAX_VOXELS`` voxels. This times both ways on every
3x3x3 layer of ``GlobalVoxelEncoder``'s UNet (widths 8, 16, 32, 64) at ``V`` = 16 (the cpu preset) and
32, batch 16 and 64, then the whole UNet's forward and backward at the cpu preset's sizes as it is and
with oneDNN's weight gradients everywhere. Variants built once, timed interleaved in this one process,
one thread: median process CPU time and wall time, with the load average.

Run: ``OMP_NUM_THREADS=1 python benchmarks/voxel_conv.py [--repeats 10] [--batches 16 64] [--sides 16 32]``
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from common import load_average, print_table, time_interleaved, with_setting
from voxel_stem import grids

from dp4rl.modules.encoders import GlobalVoxelEncoder, voxel_conv

WIDTHS = (8, 16, 32, 64)


def layers(side: int) -> list[tuple[int, int, int, int, bool]]:
    """``(in, out, input side, stride, transposed)`` of the UNet's 3x3x3 layers past the first block."""
    c0, c1, c2, c3 = WIDTHS
    down = [(c0, c1, side, 2), (c1, c1, side // 2, 1), (c1, c2, side // 2, 2), (c2, c2, side // 4, 1),
            (c2, c3, side // 4, 2), (c3, c3, side // 8, 1)]  # fmt: skip
    up = [(c3, c2, side // 8), (c2, c1, side // 4), (c1, c0, side // 2)]
    return [(*layer, False) for layer in down] + [(*layer, 2, True) for layer in up]


def layer_rows(batch: int, side: int, repeats: int) -> list[tuple]:
    cl = torch.channels_last_3d
    rows = []
    for channels_in, channels_out, size, stride, transposed in layers(side):
        x = torch.randn(batch, channels_in, size, size, size).contiguous(memory_format=cl)
        shape = (channels_in, channels_out) if transposed else (channels_out, channels_in)
        weight = torch.randn(*shape, 3, 3, 3).contiguous(memory_format=cl)
        conv = F.conv_transpose3d if transposed else F.conv3d
        extra = {"output_padding": stride - 1} if transposed else {}
        grad = torch.randn_like(conv(x, weight, None, stride, 1, **extra))
        output_padding = (stride - 1 if transposed else 0,) * 3

        def onednn(x=x, grad=grad, weight=weight, stride=stride, transposed=transposed, padding=output_padding):
            torch.ops.aten.convolution_backward(
                grad, x, weight, None, (stride,) * 3, (1,) * 3, (1,) * 3, transposed, padding, 1, [False, True, False]
            )  # fmt: skip

        def as_conv(x=x, grad=grad, stride=stride, transposed=transposed):
            voxel_conv._weight_grad_as_conv(x, grad, stride, transposed)

        t = time_interleaved({"oneDNN": onednn, "as conv": as_conv}, repeats=repeats)
        largest = max(x[0, 0].numel(), grad[0, 0].numel())
        rows.append((
            f"{'up' if transposed else 'conv'} {channels_in} -> {channels_out}, stride {stride}", f"{batch}", f"{side}",
            f"{round(largest ** (1 / 3))}^3", f"{t['oneDNN'].cpu_ms:.2f} / {t['oneDNN'].wall_ms:.2f}",
            f"{t['as conv'].cpu_ms:.2f} / {t['as conv'].wall_ms:.2f}", f"{t['oneDNN'].cpu_ms / t['as conv'].cpu_ms:.2f}x",
            "as conv" if largest <= voxel_conv.WEIGHT_GRAD_AS_CONV_MAX_VOXELS else "oneDNN",
        ))  # fmt: skip
    return rows


def unet_rows(repeats: int) -> list[tuple]:
    grid = grids(0.02)
    encoder = GlobalVoxelEncoder(voxel_resolution=16, volume_channels=16)

    def update() -> None:
        encoder.zero_grad(set_to_none=True)
        encoder._unet(grid, None).square().mean().backward()

    onednn = with_setting(voxel_conv, "WEIGHT_GRAD_AS_CONV_MAX_VOXELS", 0, update)
    t = time_interleaved({"as is": update, "oneDNN's everywhere": onednn}, repeats=repeats)
    return [(name, f"{timing.cpu_ms:.2f} / {timing.wall_ms:.2f}") for name, timing in t.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--batches", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--sides", type=int, nargs="+", default=[16, 32], help="V, the voxel grid's side")
    args = parser.parse_args()
    print(f"one thread; ms as CPU / wall, medians of {args.repeats} interleaved rounds\n{load_average()}\n")
    print("Weight gradient of each 3x3x3 layer\n")
    rows = [row for batch in args.batches for side in args.sides for row in layer_rows(batch, side, args.repeats)]
    print_table(
        ("layer", "batch", "V", "larger grid", "oneDNN ms", "as conv ms", "oneDNN / as conv (CPU)", "Conv3d uses"), rows
    )
    print(f"\n{load_average()}\n\nGlobalVoxelEncoder's UNet, forward + backward, batch 16, V = 16, 2% occupied\n")
    print_table(("weight gradients", "ms"), unet_rows(args.repeats))
    print(f"\n{load_average()}")


if __name__ == "__main__":
    main()
