"""GaussianRasterizer forward+backward: the numba backend against the torch backend, and its compile time.

Run: ``python benchmarks/rasterizer.py`` (one thread; ``--dense`` adds the dense reference where it fits).
Scenes: G Gaussians spread over the view frustum at 0.8-1.5 m, scales around 2 cm (the regressor's
initial scale), opacities in [0.1, 0.9], seen by a 45-degree camera; the same Gaussians are fixed in
the world, so larger images give each one more pixels. Per scene, every variant is built once and
the variants are timed interleaved (torch, numba, kernel, torch, numba, ...) in this one process:
median process CPU time and median wall time of ``--repeats`` rounds. "kernel" is the numba
compositing Function alone (forward+backward on the projected Gaussians); the rest of the numba
row is the EWA projection and its backward in torch, the footprints and the output assembly.
Pairs are the (Gaussian, pixel) pairs the kernel composites; the torch backend draws the same ones.

The compile time is the first forward+backward in a fresh process: with an empty numba cache (cold)
and then with the cache that run left (cached, what every later process pays); numba's own start-up
(its first compiled call in a process, which the FPS kernel of the observation transforms pays
anyway) is measured first, on a trivial function, and reported apart.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numba
import torch
from common import load_average, print_table, time_interleaved

from dp4rl.modules.gaussian import GaussianRasterizer, Gaussians
from dp4rl.modules.gaussian.numba_compositing import composite, composite_forward
from dp4rl.modules.gaussian.projection import project_gaussians
from dp4rl.modules.gaussian.rasterizer import _footprints, _sigma_limit, _sorted_pairs

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from test_gaussian_rasterizer import render_dense_reference  # noqa: E402

SCENES = ((84, 1024), (64, 512), (128, 4096))  # (image size, Gaussians)
LEAVES = ("means", "colors", "quats", "scales", "opacities")


def frustum_scene(num: int, seed: int = 0) -> Gaussians:
    """``num`` Gaussians filling a 45-degree frustum between 0.8 and 1.5 m (camera at the origin)."""
    gen = torch.Generator().manual_seed(seed)
    depth = torch.empty(num).uniform_(0.8, 1.5, generator=gen)
    half = math.tan(math.radians(45) / 2)
    xy = (torch.rand(num, 2, generator=gen) * 2 - 1) * half * depth[:, None]
    return Gaussians(
        means=torch.cat((xy, depth[:, None]), -1),
        colors=torch.rand(num, 3, generator=gen),
        quats=torch.randn(num, 4, generator=gen),
        scales=0.02 * torch.exp(torch.randn(num, 3, generator=gen) * 0.3),
        opacities=torch.empty(num, 1).uniform_(0.1, 0.9, generator=gen),
        batch_size=[num],
    )


def camera(size: int) -> torch.Tensor:
    focal = size / 2 / math.tan(math.radians(45) / 2)
    return torch.tensor([[focal, 0.0, (size - 1) / 2], [0.0, focal, (size - 1) / 2], [0.0, 0.0, 1.0]])


def step_fn(render, scene: Gaussians):
    """One forward+backward of the summed outputs w.r.t. every Gaussian parameter."""
    leaves = scene.clone()
    for name in LEAVES:
        getattr(leaves, name).requires_grad_(True)

    def step() -> None:
        outputs = render(leaves)
        sum(out.sum() for out in outputs).backward()

    return step


def kernel_inputs(scene: Gaussians, size: int):
    """The projected quantities and footprints the numba Function takes, for one image."""
    flat = scene.reshape(1, -1)
    proj = project_gaussians(flat.means, flat.quats, flat.scales, torch.eye(4)[None], camera(size)[None], size, size)
    opacities = flat.opacities[..., 0]
    quantities = [t.detach().clone().requires_grad_(True)
                  for t in (proj.means2d, proj.conics, opacities, proj.depths, flat.colors)]
    return proj, quantities, _footprints(proj, _sigma_limit(opacities, 1 / 255), size, size)


def render_fn(size: int, backend: str):
    raster = GaussianRasterizer(size, size, backend=backend)
    return lambda g: raster(g, camera(size), torch.eye(4))


def scene_variants(size: int, num: int, dense: bool) -> tuple[dict, int]:
    """The timed variants of one scene, each built once, and the number of pairs the kernel composites."""
    scene = frustum_scene(num)
    variants = {backend: step_fn(render_fn(size, backend), scene) for backend in ("torch", "numba")}
    proj, quantities, footprints = kernel_inputs(scene, size)
    _, pairs = composite_forward(*quantities, *footprints, size, size, 0.99)
    if pairs != len(_sorted_pairs(proj.means2d, proj.conics, *footprints, size, size)[1]):
        raise RuntimeError("the numba and torch backends drew different pairs")
    variants["kernel"] = lambda: composite(*quantities, *footprints, size, size, 0.99).sum().backward()
    if dense and size * size * num <= 3e7:
        variants["dense"] = step_fn(lambda g: render_dense_reference(g, camera(size), torch.eye(4), size, size), scene)
    return variants, pairs


def first_call_seconds(size: int, num: int, cache_dir: str) -> tuple[float, float]:
    """Wall seconds, in a fresh process using ``cache_dir``: numba's start-up, then the first forward+backward."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    out = subprocess.run(
        [sys.executable, __file__, "--first-call", str(size), str(num)],
        env=env, check=True, capture_output=True, text=True,
    )
    start_up, first = out.stdout.split()[-2:]
    return float(start_up), float(first)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--dense", action="store_true", help="also time the dense reference (pixels x G <= 3e7)")
    parser.add_argument("--first-call", type=int, nargs=2, metavar=("SIZE", "G"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.first_call:
        size, num = args.first_call
        step = step_fn(render_fn(size, "numba"), frustum_scene(num))
        start = time.perf_counter()
        numba.njit(lambda x: x + 1)(1)
        start_up = time.perf_counter() - start
        start = time.perf_counter()
        step()
        print(start_up, time.perf_counter() - start)
        return

    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), float32; medians of {args.repeats} "
          "interleaved rounds\n")
    print(load_average())
    rows, kernel_rows = [], []
    for size, num in SCENES:
        variants, pairs = scene_variants(size, num, args.dense)
        timings = time_interleaved(variants, repeats=args.repeats)
        torch_t, numba_t, kernel_t = timings["torch"], timings["numba"], timings["kernel"]
        speedup = torch_t / numba_t
        rows.append((
            f"{size}x{size}", num, f"{pairs / 1e3:.0f}k",
            f"{torch_t.cpu_ms:.1f} / {torch_t.wall_ms:.1f}", f"{numba_t.cpu_ms:.2f} / {numba_t.wall_ms:.2f}",
            f"{speedup.cpu_ms:.1f}x / {speedup.wall_ms:.1f}x",
            f"{numba_t.cpu_ms * 1e6 / pairs:.1f}", f"{torch_t.cpu_ms * 1e6 / pairs:.0f}",
            f"{timings['dense'].cpu_ms:.0f}" if "dense" in timings else "-",
        ))
        kernel_rows.append((
            f"{size}x{size}", num, f"{kernel_t.cpu_ms:.2f} / {kernel_t.wall_ms:.2f}",
            f"{kernel_t.cpu_ms * 1e6 / pairs:.1f}", f"{numba_t.cpu_ms - kernel_t.cpu_ms:.2f}",
        ))
    print_table(
        ("image", "G", "pairs", "torch ms (CPU / wall)", "numba ms (CPU / wall)", "speed-up (CPU / wall)",
         "numba ns/pair (CPU)", "torch ns/pair (CPU)", "dense ms (CPU)"),
        rows,
    )
    print("\nThe numba row split: the compositing kernel alone, and the rest (projection, footprints, assembly)\n")
    print_table(("image", "G", "kernel ms (CPU / wall)", "kernel ns/pair (CPU)", "rest ms (CPU)"), kernel_rows)
    print(f"\n{load_average()}\n")

    size, num = 64, 512
    with tempfile.TemporaryDirectory() as cache:
        (start_up, cold), (_, cached) = first_call_seconds(size, num, cache), first_call_seconds(size, num, cache)
    print(f"First numba forward+backward in a fresh process ({size}x{size}, {num} Gaussians, float32): "
          f"{cold:.1f} s with an empty numba cache (compiling), {cached:.2f} s with the cache it left; "
          f"before it, numba's own start-up took {start_up:.2f} s")
    print(load_average())


if __name__ == "__main__":
    main()
