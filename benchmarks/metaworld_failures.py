"""Where a trained MetaWorld policy's episodes stop: MetaWorld's own progress signals, episode by episode.

A success rate says how often a policy fails, not where. For a recipe run on a MetaWorld task this
runs ``--episodes`` seeded episodes as the recipe's evaluation runs them (``make_eval_env``, the
checkpoint's EMA policy, the episode seed for the placement and for the actor's noise; by default the
validation seeds 200000+, never the evaluation ones) and reads MetaWorld's ``info`` after every step
(``MetaWorldEnv.info``): whether its ``near_object`` and ``grasp_success`` flags were ever set, and how
close the object came to its target (``obj_to_target``). It prints one row per episode and the
failures by the last of those stages they reached, and writes a contact sheet of the failed episodes
(8 frames of each, first to last) next to the checkpoint.

The flags are each task's own (``evaluate_state`` in MetaWorld's env classes): on stick-push
``near_object`` is the hand within 3 cm of the stick and ``grasp_success`` the stick held and lifted
1 cm, and its success needs that grasp with the container within 12 cm of the target; on tasks without
a grasp they mean less (button-press's ``grasp_success`` is an open gripper), and some tasks do not
compute ``obj_to_target`` (assembly's is 0 throughout).

Run: ``OMP_NUM_THREADS=1 python benchmarks/metaworld_failures.py <run_dir> [--episodes 30] [--seed 200000]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from common import print_table
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

from dp4_recipe_utils import make_eval_env  # noqa: E402

from dp4rl import keys  # noqa: E402
from dp4rl.envs import MetaWorldEnv  # noqa: E402
from dp4rl.policy import Policy  # noqa: E402
from dp4rl.utils.checkpoint import load_checkpoint  # noqa: E402

#: The stages a failed episode can have reached, in order (MetaWorld's flags).
STAGES = ("never near_object", "near_object, never grasp_success", "grasp_success, no success")
SHEET_FRAMES = 8


@dataclass
class Episode:
    seed: int
    success: bool
    steps: int
    near: bool
    grasped: bool
    closest: float  # the object's smallest distance to its target over the episode, metres
    frames: np.ndarray

    @property
    def stage(self) -> str:
        return STAGES[2] if self.grasped else STAGES[1] if self.near else STAGES[0]


def run_episode(env, policy: Policy, actor, seed: int, max_steps: int) -> Episode:
    """Episode ``seed`` of the recipe's evaluation, with MetaWorld's info read after every step."""
    task_env = env.base_env
    infos = []
    policy.actor.generator = torch.Generator().manual_seed(seed)
    env.set_seed(seed)
    try:
        with torch.inference_mode():
            rollout = env.rollout(
                max_steps, actor, break_when_any_done=True,
                callback=lambda *_: infos.append(dict(task_env.info)),
            )  # fmt: skip
    finally:
        policy.actor.generator = None
    infos.append(dict(task_env.info))  # the last step's: TorchRL calls back after every step but that one
    return Episode(
        seed,
        bool(rollout["next", keys.SUCCESS].any()),
        rollout.shape[0],
        any(info["near_object"] for info in infos),
        any(info["grasp_success"] for info in infos),
        min(info["obj_to_target"] for info in infos),
        rollout[keys.RGB].numpy(),
    )


def contact_sheet(episodes: list[Episode]) -> np.ndarray:
    """One row per episode: ``SHEET_FRAMES`` frames evenly spaced from its first to its last."""
    rows = []
    for episode in episodes:
        picks = np.linspace(0, len(episode.frames) - 1, SHEET_FRAMES).round().astype(int)
        rows.append(np.concatenate([episode.frames[i] for i in picks], axis=1))
    return np.concatenate(rows, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="a recipe run folder (its config.yaml and checkpoints/)")
    parser.add_argument("--checkpoint", default="last.pt", help="under <run_dir>/checkpoints (default last.pt)")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=200000, help="the first episode seed (default: validation)")
    parser.add_argument("--sheet", type=int, default=8, help="failed episodes on the contact sheet")
    args = parser.parse_args()
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    checkpoint = args.run_dir / "checkpoints" / args.checkpoint
    policy = Policy.from_checkpoint(load_checkpoint(checkpoint), "cpu")
    env = make_eval_env(cfg, policy, torch.device("cpu"))
    if not isinstance(env.base_env, MetaWorldEnv):
        sys.exit(f"{args.run_dir}: a {cfg.task.env_name} run; this reads MetaWorld's info, MetaWorld tasks only")
    actor = policy.env_actor()
    episodes = []
    for seed in range(args.seed, args.seed + args.episodes):
        episodes.append(run_episode(env, policy, actor, seed, cfg.eval.max_steps))
    env.close()

    print(f"{cfg.task.env_name}, {policy.spec.encoder}, {checkpoint}: episodes {args.seed}..{seed}\n")
    print_table(
        ("seed", "success", "steps", "near_object", "grasp_success", "closest to target (cm)"),
        [(e.seed, e.success, e.steps, e.near, e.grasped, f"{100 * e.closest:.1f}") for e in episodes],
    )
    failed = [e for e in episodes if not e.success]
    print(f"\nsuccess {len(episodes) - len(failed)} of {len(episodes)}; the failures by the last stage reached:\n")
    rows = []
    for stage in STAGES:
        these = [e for e in failed if e.stage == stage]
        closest = f"{100 * statistics.median(e.closest for e in these):.1f}" if these else "-"
        rows.append((stage, len(these), closest))
    print_table(("stage", "failed episodes", "median closest to target (cm)"), rows)
    if failed:
        import imageio.v2 as imageio

        sheet = checkpoint.parent.parent / f"failures_{checkpoint.stem}_seed{args.seed}.png"
        imageio.imwrite(sheet, contact_sheet(failed[: args.sheet]))
        print(f"\n{min(len(failed), args.sheet)} failed episode(s), {SHEET_FRAMES} frames each: {sheet}")


if __name__ == "__main__":
    main()
