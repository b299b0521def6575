"""The voxel UNet's first layer on mostly-empty grids: the scatter convolution against oneDNN's dense one.

``GlobalVoxelEncoder`` convolves the seven channels that are zero in every empty voxel (mean xyz,
mean rgb, occupancy) through the occupied voxels only when at most ``_SCATTER_MAX_OCCUPANCY`` of them
are occupied, else densely. This times the first conv block (convolution, GroupNorm, ReLU; forward
and backward, batch 16 at ``V = 16``, the cpu preset's stem 10 -> 8 channels) both ways on grids of
growing occupancy, and the whole UNet at the occupancy the cpu preset sees on Lift (~2%: ~83 of
4096 voxels of its workspace box). Variants built once, timed interleaved in this one process, one
thread: median process CPU time and wall time.

Run: ``OMP_NUM_THREADS=1 python benchmarks/voxel_stem.py [--repeats 15]``
"""

from __future__ import annotations

import argparse
import math

import torch
from common import load_average, print_table, time_interleaved, with_setting

import dp4rl.modules.encoders.voxel as voxel_module
from dp4rl.geometry import voxelize
from dp4rl.modules.encoders import GlobalVoxelEncoder

V = 16
BATCH = 16
OCCUPANCIES = (0.02, 0.05, 0.1, 0.15, 0.25, 0.5)
BOX = ((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))


def grids(occupancy: float, seed: int = 0) -> torch.Tensor:
    """``[BATCH, 10, V, V, V]`` grids of uniform random points, about ``occupancy`` of the voxels occupied."""
    gen = torch.Generator().manual_seed(seed)
    # n uniform points leave a voxel empty with probability (1 - 1/V^3)^n.
    num = max(1, round(-math.log(1 - occupancy) * V**3))
    points = torch.rand(BATCH, num, 3, generator=gen) - 0.5
    return voxelize(points, torch.rand(BATCH, num, 3, generator=gen), None, BOX, V)


def occupancy(grid: torch.Tensor) -> float:
    """The fraction of voxels holding a point (the occupancy channel)."""
    return grid[:, -1].gt(0).float().mean().item()


def both_ways(encoder: GlobalVoxelEncoder, loss) -> dict:
    """One forward+backward of ``loss()`` (a scalar of the encoder's output), with the scatter stem and dense."""

    def step() -> None:
        encoder.zero_grad(set_to_none=True)
        loss().backward()

    # 1: scatter at any occupancy; -1: always dense.
    return {name: with_setting(voxel_module, "_SCATTER_MAX_OCCUPANCY", bound, step)
            for name, bound in (("scatter", 1.0), ("dense", -1.0))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.manual_seed(0)
    encoder = GlobalVoxelEncoder(voxel_resolution=V, global_feature_dim=0, volume_channels=16)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); batch {BATCH}, V = {V}; "
          f"threshold {voxel_module._SCATTER_MAX_OCCUPANCY}; medians of {args.repeats} interleaved rounds\n")
    print(load_average())
    rows = []
    for target in OCCUPANCIES:
        grid = grids(target)
        stem = both_ways(encoder, lambda grid=grid: encoder._stem(grid, torch.channels_last_3d).sum())
        timings = time_interleaved(stem, repeats=args.repeats)
        scatter, dense = timings["scatter"], timings["dense"]
        rows.append((f"{100 * occupancy(grid):.1f}%", f"{scatter.cpu_ms:.2f} / {scatter.wall_ms:.2f}",
                     f"{dense.cpu_ms:.2f} / {dense.wall_ms:.2f}", f"{(dense / scatter).cpu_ms:.2f}x"))
    print_table(("occupied voxels", "scatter ms (CPU / wall)", "dense ms (CPU / wall)", "dense / scatter"), rows)

    grid = grids(0.02)
    timings = time_interleaved(both_ways(encoder, lambda: encoder._unet(grid, None).square().mean()), repeats=args.repeats)
    print(f"\nThe whole UNet forward+backward at {100 * occupancy(grid):.1f}% occupancy: "
          f"scatter stem {timings['scatter'].cpu_ms:.1f} ms, dense stem {timings['dense'].cpu_ms:.1f} ms (CPU)")
    print(load_average())


if __name__ == "__main__":
    main()
