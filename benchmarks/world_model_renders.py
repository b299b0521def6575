"""What a trained DP4's world model renders on held-out frames: PSNR, depth RMSE, alpha-coverage IoU.

Run: ``python benchmarks/world_model_renders.py RUN_DIR [RUN_DIR ...] [--episodes 4] [--windows 96]``.
Each ``RUN_DIR`` is a recipe run folder (``config.yaml`` and ``checkpoints/last.pt``, as
``recipes/dp4_robosuite.py`` writes them) of an encoder with a world model. The held-out frames are
``--episodes`` expert episodes of the run's task seeded ``--seed`` (200000+: the validation seeds,
disjoint from the demos and from the evaluation episodes), collected once into ``--data``. From them
``--windows`` training windows are drawn with the run's own sample-time transforms, encoded by the
run's encoder, and the world model renders the last observed frame ``t`` (its Gaussians: ``3d``) and
frame ``t + 1`` (the same Gaussians moved by the deformation net for the action taken: ``4d``).

Per frame kind, over all windows:

- PSNR (dB) of the rendered RGB over the pixels the RGB term scores;
- depth RMSE (cm) of the rendered surface depth (``D / alpha`` for the un-normalised ``D``) against
  the observed depth, over the pixels the Gaussians should explain and do (alpha > 0.5);
- coverage IoU between where the render is opaque (alpha > 0.5) and where it should be.

The script only uses what the recipe's builders and ``GaussianWorldModelLoss`` have had since before
the paper-faithful world model (``reconstruct``, ``targets``, ``action``, ``deformation``), so it also
measures runs of the earlier code: run it with that tree first on ``PYTHONPATH``. Windows whose
frame ``t + 1`` is only the last frame repeated (an episode's end, where older datasets stored no
final frame) are left out of ``4d``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import math
import sys
import tempfile
from pathlib import Path

import torch
from common import print_table
from omegaconf import OmegaConf

import dp4rl
from dp4rl import keys
from dp4rl.utils import save_world_model_grid
from dp4rl.utils.checkpoint import load_checkpoint

# The recipe of whichever dp4rl is imported (this tree's, or an earlier one's on PYTHONPATH).
RECIPES = Path(dp4rl.__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))
builders = importlib.import_module(
    "dp4_recipe_utils" if (RECIPES / "dp4_recipe_utils.py").exists() else "utils"
)


def load_run(run_dir: Path, data_root: Path, episodes: int, seed: int):
    """The run's loss (encoder + world model) with its final weights, and a buffer of held-out windows."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    overrides = {"data": {"root": str(data_root / cfg.task.name), "num_demos": episodes, "seed": seed}}
    cfg = OmegaConf.merge(cfg, overrides)
    device = torch.device("cpu")
    dataset = builders.make_dataset(cfg)
    bounds = builders.task_bounds(cfg)
    policy = builders.make_policy(cfg, dataset, device)
    loss = builders.make_loss(cfg, policy, dataset.frames[keys.ACTION].shape[-1], bounds, device)
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt", device)
    loss.load_state_dict(state["loss"])
    buffer = builders.make_buffer(cfg, dataset, loss, bounds, torch.Generator().manual_seed(seed))
    return cfg, loss.eval(), buffer, int(state["step"])


def add_heldout_arguments(parser: argparse.ArgumentParser, windows: int) -> None:
    """The run folders and the held-out windows drawn for them (what :func:`load_run` needs)."""
    parser.add_argument("runs", nargs="+", type=Path, help="recipe run folders")
    parser.add_argument("--episodes", type=int, default=4, help="held-out expert episodes")
    parser.add_argument("--windows", type=int, default=windows, help="windows per run")
    parser.add_argument("--seed", type=int, default=200000, help="first held-out episode seed")
    parser.add_argument("--data", type=Path, help="where the held-out episodes are collected (reused)")


def surface_depth(rasterizer, depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """The depth a sensor would report: ``D / alpha`` for the un-normalised ``D``, as is for the expected.

    ``GaussianRasterizer.surface_depth``'s rule, written out: the earlier trees this script also measures
    lack that method (and the oldest the ``depth_mode`` attribute).
    """
    if getattr(rasterizer, "depth_mode", "expected") == "accumulated":
        return depth / alpha.clamp_min(1e-6)
    return depth


class Totals:
    """Sums of squared errors and pixel counts over windows, per frame kind."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}

    def add(self, kind: str, rasterizer, gaussians, targets) -> None:
        rgb, depth, alpha = rasterizer(gaussians, targets.intrinsics, targets.cam_to_world)
        opaque = alpha > 0.5
        covered = targets.depth_mask & opaque
        error = surface_depth(rasterizer, depth, alpha) - targets.depth
        values = {
            "rgb_se": ((rgb - targets.rgb).square() * targets.mask).sum(),
            "rgb_n": targets.mask.sum() * rgb.shape[-1],
            "depth_se": (error.square() * covered).sum(),
            "depth_n": covered.sum(),
            "intersection": covered.sum(),
            "union": (targets.depth_mask | opaque).sum(),
        }
        for name, value in values.items():
            key = f"{kind}/{name}"
            self.sums[key] = self.sums.get(key, 0.0) + float(value)

    def row(self, kind: str) -> list:
        get = lambda name: self.sums.get(f"{kind}/{name}", 0.0)  # noqa: E731
        if not get("rgb_n"):
            return ["-", "-", "-"]
        psnr = -10 * math.log10(get("rgb_se") / get("rgb_n"))
        rmse_cm = 100 * math.sqrt(get("depth_se") / max(get("depth_n"), 1.0))
        return [round(psnr, 2), round(rmse_cm, 2), round(get("intersection") / max(get("union"), 1.0), 3)]


@torch.no_grad()
def measure(loss, buffer, windows: int, seed: int, grid: Path | None = None) -> Totals:
    world, totals = loss.world_model_loss, Totals()
    generator = torch.Generator().manual_seed(seed)
    drawn = 0
    while drawn < windows:
        batch = buffer.sample()[: windows - drawn]
        if grid is not None and drawn == 0:
            # Column labels where this tree's grid has them (earlier trees drew none).
            labelled = "labels" in inspect.signature(save_world_model_grid).parameters
            options = {"labels": True} if labelled else {}
            save_world_model_grid(grid, world, batch, encoder=loss.encoder, upscale=2, seed=seed, **options)
        drawn += batch.shape[0]
        encoded = loss.encoder(batch.copy())
        gaussians, features = world.reconstruct(encoded, generator=generator)
        totals.add("3d", world.rasterizer, gaussians, world.targets(encoded, next_frame=False))
        if world.deformation is None:
            continue
        # A stored next frame differs from the last observed one; a padded copy is that frame again.
        last = encoded.get(keys.RGB)[:, -1]
        real = ~(encoded.get((keys.NEXT, keys.RGB)) == last).flatten(1).all(1)
        if bool(real.any()):
            rows = encoded[real]
            moved = world.deformation(gaussians[real], features[real], world.action(rows))
            totals.add("4d", world.rasterizer, moved, world.targets(rows, next_frame=True))
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_heldout_arguments(parser, windows=96)
    parser.add_argument("--grids", type=Path, help="write <run name>.png, observed vs rendered, here")
    args = parser.parse_args()
    data_root = args.data or Path(tempfile.mkdtemp(prefix="dp4rl-heldout-"))
    rows = []
    for run_dir in args.runs:
        cfg, loss, buffer, step = load_run(run_dir, data_root, args.episodes, args.seed)
        if loss.world_model_loss is None:
            raise SystemExit(f"{run_dir}: encoder={cfg.encoder.name} has no world model to render")
        grid = None if args.grids is None else args.grids / f"{run_dir.name}.png"
        if grid is not None:
            grid.parent.mkdir(parents=True, exist_ok=True)
        totals = measure(loss, buffer, args.windows, args.seed, grid)
        name = f"{run_dir.name} ({cfg.task.name}, update {step})"
        rows += [[name, kind, *totals.row(kind)] for kind in ("3d", "4d")]
    print(
        f"dp4rl from {Path(dp4rl.__file__).parent}; {args.windows} windows of {args.episodes} held-out "
        f"episodes (seeds {args.seed}+) per run, one thread\n"
    )
    print_table(["run", "frame", "PSNR dB", "depth RMSE cm", "coverage IoU"], rows)


if __name__ == "__main__":
    main()
