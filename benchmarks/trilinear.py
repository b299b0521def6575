"""trilinear_sample on CPU: the compiled sampler (numba) against ``F.grid_sample``, forward + backward.

At the sizes DP4 trains with at the cpu preset (batch 16, ``To = 2``, 256 points, a 16-channel 16^3
volume from the 3D UNet, channels-last): the point encoder reads one volume per window at both
frames' points (16 volumes, 512 points each), the Gaussian regressor reads the rendered windows'
volumes at their Gaussian centres (2 volumes, 512 points). The points are data (no gradient); the
volume gets its gradient, as in training. Both variants are built once and timed interleaved in this
process, one thread: median process CPU time and wall time, with the load average.

Run: ``OMP_NUM_THREADS=1 python benchmarks/trilinear.py [--repeats 30]``
"""

from __future__ import annotations

import argparse

import torch
from common import load_average, print_table, time_interleaved

from dp4rl.geometry import voxels

BOUNDS = ((-0.5, -0.5, 0.78), (0.5, 0.5, 1.3))
#: (name, volumes, points per volume)
SIZES = (("point encoder", 16, 512), ("Gaussian regressor", 2, 512))


def step_fn(volumes: int, points: int, compiled: bool, channels: int = 16, resolution: int = 16):
    """One forward + backward of ``trilinear_sample``, through the compiled sampler or grid_sample."""
    generator = torch.Generator().manual_seed(0)
    volume = torch.randn(volumes, channels, resolution, resolution, resolution, generator=generator)
    volume = volume.contiguous(memory_format=torch.channels_last_3d).requires_grad_()
    lo, hi = torch.tensor(BOUNDS)
    xyz = lo + torch.rand(volumes, points, 3, generator=generator) * (hi - lo)
    grad = torch.randn(volumes, points, channels, generator=generator)

    def step() -> None:
        applies = voxels._compiled_applies
        voxels._compiled_applies = applies if compiled else (lambda volume, points: False)
        try:
            voxels.trilinear_sample(volume, xyz, BOUNDS).backward(grad)
        finally:
            voxels._compiled_applies = applies
        volume.grad = None

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    rows = []
    for name, volumes, points in SIZES:
        timings = time_interleaved(
            {"grid_sample": step_fn(volumes, points, False), "compiled": step_fn(volumes, points, True)},
            repeats=args.repeats,
        )
        reference, compiled = timings["grid_sample"], timings["compiled"]
        rows.append((
            f"{name} ({volumes} x {points} points)",
            f"{reference.cpu_ms:.2f} / {reference.wall_ms:.2f}",
            f"{compiled.cpu_ms:.2f} / {compiled.wall_ms:.2f}",
            f"{reference.cpu_ms / compiled.cpu_ms:.1f}x",
        ))  # fmt: skip
    print(load_average())
    print_table(["forward + backward", "grid_sample ms (CPU / wall)", "compiled ms", "speed-up (CPU)"], rows)


if __name__ == "__main__":
    main()
