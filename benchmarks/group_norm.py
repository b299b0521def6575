"""The voxel UNet's GroupNorm + ReLU: the compiled kernels against torch's ops, and the whole UNet.

``GroupNormReLU`` runs ``dp4rl.modules.encoders.numba_group_norm`` on channels-last CPU inputs of at
least ``_MIN_VALUES`` values and torch's ``F.group_norm`` + ``F.relu`` otherwise. This times both on
the shapes of the cpu preset's UNet (batch 16, ``V = 16``: 8 channels at 16^3, 16 at 8^3, 32 at 4^3,
64 at 2^3; 4 channels a group), forward and backward as in training and forward alone at batch 1 as
at a control step, then ``GlobalVoxelEncoder``'s forward and backward with the layer as it is and
with torch's ops everywhere. Variants built once, timed interleaved in this one process, one thread:
median process CPU time and wall time, with the load average.

Run: ``OMP_NUM_THREADS=1 python benchmarks/group_norm.py [--repeats 15]``
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from common import load_average, print_table, time_interleaved, with_setting
from voxel_stem import grids

import dp4rl.modules.encoders.group_norm as group_norm_module
from dp4rl.modules.encoders import GlobalVoxelEncoder, numba_group_norm

BATCH = 16
#: (channels, side) of each stage of the cpu preset's UNet.
STAGES = ((8, 16), (16, 8), (32, 4), (64, 2))
GROUP_CHANNELS = 4


def step(fn, x, weight, bias, groups, backward: bool):
    """One forward (and backward) of ``fn(x, groups, weight, bias)``."""

    def run() -> None:
        out = fn(x, groups, weight, bias)
        if backward:
            out.backward(grad)

    grad = torch.randn(x.shape).contiguous(memory_format=torch.channels_last_3d)
    return run


def torch_ops(x, groups, weight, bias):
    return F.relu(F.group_norm(x, groups, weight, bias, 1e-5), inplace=True)


def layer_rows(repeats: int) -> list[tuple]:
    rows = []
    for batch, backward in ((BATCH, True), (1, False)):
        for channels, side in STAGES:
            x = torch.randn(batch, channels, side, side, side).contiguous(memory_format=torch.channels_last_3d)
            x.requires_grad_(backward)
            weight = torch.ones(channels, requires_grad=backward)
            bias = torch.zeros(channels, requires_grad=backward)
            groups = channels // GROUP_CHANNELS
            variants = {
                "compiled": step(numba_group_norm.group_norm_relu, x, weight, bias, groups, backward),
                "torch": step(torch_ops, x, weight, bias, groups, backward),
            }
            with torch.set_grad_enabled(backward):
                t = time_interleaved(variants, repeats=repeats)
            used = "compiled" if x.numel() >= group_norm_module._MIN_VALUES else "torch"
            rows.append((
                f"[{batch}, {channels}, {side}^3]", "fwd+bwd" if backward else "fwd", f"{t['compiled'].cpu_ms:.3f} / "
                f"{t['compiled'].wall_ms:.3f}", f"{t['torch'].cpu_ms:.3f} / {t['torch'].wall_ms:.3f}",
                f"{t['torch'].cpu_ms / t['compiled'].cpu_ms:.2f}x", used,
            ))  # fmt: skip
    return rows


def unet_rows(repeats: int) -> list[tuple]:
    grid = grids(0.02)
    encoder = GlobalVoxelEncoder(voxel_resolution=16, volume_channels=16)

    def update() -> None:
        volume = encoder._unet(grid, None)
        volume.square().mean().backward()

    # torch's ops everywhere: no volume is that large.
    torch_ops_only = with_setting(group_norm_module, "_MIN_VALUES", 2**62, update)
    t = time_interleaved({"as is": update, "torch's ops": torch_ops_only}, repeats=repeats)
    return [(name, f"{timing.cpu_ms:.2f} / {timing.wall_ms:.2f}") for name, timing in t.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    print(f"one thread; ms as CPU / wall, medians of {args.repeats} interleaved rounds\n{load_average()}\n")
    print("GroupNorm + ReLU, 4 channels a group\n")
    print_table(
        ("input", "pass", "compiled ms", "torch ms", "torch / compiled (CPU)", "GroupNormReLU uses"),
        layer_rows(args.repeats),
    )
    print(f"\n{load_average()}\n\nGlobalVoxelEncoder's UNet, forward + backward, batch {BATCH}, V = 16, 2% occupied\n")
    print_table(("GroupNormReLU", "ms"), unet_rows(args.repeats))
    print(f"\n{load_average()}")


if __name__ == "__main__":
    main()
