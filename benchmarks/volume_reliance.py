"""How much a trained policy reads the feature volume: its condition and actions when the volume is taken away.

Run: ``python benchmarks/volume_reliance.py RUN_DIR [RUN_DIR ...] [--episodes 4] [--windows 64]``.
Each ``RUN_DIR`` is a recipe run folder (``config.yaml``, ``checkpoints/last.pt``) of this tree's code.
The policy is the checkpoint's EMA policy in eval mode, the one the recipe evaluates. Its inputs are
``--windows`` training windows of ``--episodes`` held-out expert episodes (validation seeds
``--seed``+, collected once into ``--data``), made with the run's own sample-time transforms (as
``world_model_renders.py`` makes them). Each window is then altered in one way at a time:

- ``gate 0``: the point encoder's volume gate set to 0 (the volume's features no longer reach the
  points; a fresh DP4 encoder is in this state): the policy without what it reads of the volume;
- ``other volume``: the voxel grid of another window (the next one in the batch), the points and the
  state kept: the volume's content only;
- ``other points``: the point cloud of another window, the voxel grid and the state kept: for scale,
  what the policy reads from the local branch;
- ``other window``: every observation of another window: the spread of the condition and actions
  between windows, the unit of the columns.

For each, the change of the condition (relative L2 over the batch) and of the action chunk (mean
absolute change, the DDIM noise the same for every variant, divided by the mean absolute change of
``other window``: 0 is not read at all, 1 as different as another window's actions). A ``-`` is a
variant the encoder has no input for (no gate in ``dp4_pooled`` or ``dp3``, no volume in ``dp3``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from common import print_table
from world_model_renders import add_heldout_arguments, load_run

from dp4rl import keys
from dp4rl.policy import Policy
from dp4rl.utils.checkpoint import load_checkpoint

VARIANTS = ("gate 0", "other volume", "other points", "other window")


def volume_gates(encoder: torch.nn.Module) -> list[torch.Tensor]:
    return [module.volume_gate for module in encoder.modules() if hasattr(module, "volume_gate")]


@torch.no_grad()
def reliance(policy: Policy, batch, seed: int) -> tuple[float, dict[str, tuple[float, float] | None]]:
    """Mean |gate|, and per variant (condition change, action change in units of another window's)."""
    encoder, actor = policy.encoder.eval(), policy.actor.eval()
    inputs = batch.select(*encoder.in_keys)
    other = inputs.apply(lambda value: value.roll(1, 0))

    def act(observation):
        condition = encoder(observation.copy())[keys.CONDITION]
        return condition, actor.sample(condition, generator=torch.Generator().manual_seed(seed))

    condition, chunk = act(inputs)
    gates = volume_gates(encoder)
    altered = {"other window": other}
    if keys.VOXEL_GRID in inputs.keys():
        altered["other volume"] = inputs.clone(False).set(keys.VOXEL_GRID, other[keys.VOXEL_GRID])
    altered["other points"] = inputs.clone(False).set(keys.POINT_CLOUD, other[keys.POINT_CLOUD])
    changes = {name: act(observation) for name, observation in altered.items()}
    if gates:
        saved = [gate.clone() for gate in gates]
        for gate in gates:
            gate.zero_()
        changes["gate 0"] = act(inputs)
        for gate, value in zip(gates, saved, strict=True):
            gate.copy_(value)
    spread = (changes["other window"][1] - chunk).abs().mean()
    result = {
        name: (
            float((changes[name][0] - condition).norm() / condition.norm()),
            float((changes[name][1] - chunk).abs().mean() / spread),
        )
        if name in changes
        else None
        for name in VARIANTS
    }
    gate = float(torch.cat([g.abs().flatten() for g in gates]).mean()) if gates else None
    return gate, result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_heldout_arguments(parser, windows=64)
    args = parser.parse_args()
    data_root = args.data or Path(tempfile.mkdtemp(prefix="dp4rl-heldout-"))
    rows = []
    for run_dir in args.runs:
        cfg, _, buffer, step = load_run(run_dir, data_root, args.episodes, args.seed)
        policy = Policy.from_checkpoint(load_checkpoint(run_dir / "checkpoints" / "last.pt"), "cpu")
        batch = buffer.sample()
        while batch.shape[0] < args.windows:
            batch = torch.cat([batch, buffer.sample()])
        gate, result = reliance(policy, batch[: args.windows], args.seed)
        cells = [
            "-" if result[name] is None else f"{100 * result[name][0]:.1f}% / {result[name][1]:.2f}"
            for name in VARIANTS
        ]
        name = f"{run_dir.name} ({cfg.encoder.name}, update {step})"
        rows.append([name, "-" if gate is None else f"{gate:.4f}", *cells])
    print(
        f"{args.windows} windows of {args.episodes} held-out episodes (seeds {args.seed}+) per run; "
        "each cell: condition change (relative L2) / action change (x another window's)\n"
    )
    print_table(["run", "mean |gate|", *VARIANTS], rows)


if __name__ == "__main__":
    main()
