"""Where a trained policy's failed episodes stop: the task's own progress signals, episode by episode.

A success rate says how often a policy fails, not where. For a recipe run on robosuite's Lift or on
a MetaWorld task this runs ``--episodes`` seeded episodes as the recipe's evaluation runs them
(``make_eval_env``, the checkpoint's EMA policy, the episode seed for the placement and for the
actor's noise; by default the validation seeds 200000+, never the evaluation ones), reads the task's
state after every step, prints one row per episode and the failures by the last stage they reached,
and writes a contact sheet of the failed episodes (8 frames of each, first to last) next to the
checkpoint.

- Lift (robosuite's own checks): whether the gripper ever came within 3 cm of the cube's centre
  (``_gripper_to_target``, the distance its reaching reward reads), whether it ever held the cube
  (``_check_grasp``, both fingers' pads touching it), and how high the cube's centre came above the
  table top (placed at ~3 cm, it settles at ~2 cm; success is above 4 cm); each row also has the
  cube's start (x, y in cm from the table centre, yaw in degrees modulo the cube's 90-degree
  symmetry), to see whether the failures share a placement.
- MetaWorld (``MetaWorldEnv.info``): whether its ``near_object`` and ``grasp_success`` flags were ever
  set, and how close the object came to its target (``obj_to_target``). The flags are each task's own
  (``evaluate_state`` in MetaWorld's env classes): on stick-push ``near_object`` is the hand within
  3 cm of the stick and ``grasp_success`` the stick held and lifted 1 cm, and its success needs that
  grasp with the container within 12 cm of the target; on tasks without a grasp they mean less
  (button-press's ``grasp_success`` is an open gripper), and some tasks do not compute
  ``obj_to_target`` (assembly's is 0 throughout).

Run: ``OMP_NUM_THREADS=1 python benchmarks/failures.py <run_dir> [--episodes 30] [--seed 200000]``
"""

from __future__ import annotations

import argparse
import math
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
from dp4rl.envs import MetaWorldEnv, RobosuiteEnv  # noqa: E402
from dp4rl.policy import Policy  # noqa: E402
from dp4rl.utils.checkpoint import load_checkpoint  # noqa: E402

SHEET_FRAMES = 8
#: Lift: the gripper "reached" the cube within this distance of its centre (the cube's half-size is 2 cm).
REACH_DISTANCE = 0.03


class MetaWorldProgress:
    """MetaWorld's ``info`` flags over an episode."""

    stages = ("never near_object", "near_object, never grasp_success", "grasp_success, no success")
    columns = ("near_object", "grasp_success", "closest to target (cm)")
    measure = "median closest to target (cm)"

    def __init__(self, env: MetaWorldEnv) -> None:
        self.env, self.infos = env, []

    def start(self) -> None:
        self.infos = []

    def step(self) -> None:
        self.infos.append(dict(self.env.info))

    def summary(self) -> tuple[int, tuple, float]:
        """The last stage reached, the row's columns, and the value the failure table takes the median of."""
        near = any(info["near_object"] for info in self.infos)
        grasped = any(info["grasp_success"] for info in self.infos)
        closest = 100 * min(info["obj_to_target"] for info in self.infos)
        return 2 if grasped else int(near), (near, grasped, f"{closest:.1f}"), closest


class LiftProgress:
    """robosuite Lift's reach, grasp and lift checks over an episode, and where the cube started."""

    stages = ("never reached the cube", "reached, never grasped", "grasped, never 4 cm up")
    columns = ("start x, y (cm)", "start yaw (deg)", "closest (cm)", "grasped", "highest (cm)")
    measure = "median highest (cm)"

    def __init__(self, env: RobosuiteEnv) -> None:
        self.env = env

    def start(self) -> None:
        task = self.env.robosuite_env
        position = task.sim.data.body_xpos[task.cube_body_id]
        w, x, y, z = task.sim.data.body_xquat[task.cube_body_id]
        yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))) % 90.0
        self.table = task.model.mujoco_arena.table_offset
        self.start_xy, self.start_yaw = 100 * (position[:2] - self.table[:2]), yaw
        self.closest, self.grasped, self.highest = math.inf, False, -math.inf
        self.step()

    def step(self) -> None:
        task = self.env.robosuite_env
        gripper = task.robots[0].gripper
        distance = task._gripper_to_target(
            gripper, task.cube.root_body, target_type="body", return_distance=True
        )
        self.closest = min(self.closest, float(distance))
        self.grasped |= bool(task._check_grasp(gripper=gripper, object_geoms=task.cube))
        height = float(task.sim.data.body_xpos[task.cube_body_id][2] - self.table[2])
        self.highest = max(self.highest, height)

    def summary(self) -> tuple[int, tuple, float]:
        stage = 2 if self.grasped else int(self.closest <= REACH_DISTANCE)
        row = (
            f"{self.start_xy[0]:.1f}, {self.start_xy[1]:.1f}", f"{self.start_yaw:.0f}",
            f"{100 * self.closest:.1f}", self.grasped, f"{100 * self.highest:.1f}",
        )  # fmt: skip
        return stage, row, 100 * self.highest


def progress_reader(env) -> MetaWorldProgress | LiftProgress:
    task = env.base_env
    if isinstance(task, MetaWorldEnv):
        return MetaWorldProgress(task)
    if isinstance(task, RobosuiteEnv) and task.task == "Lift":
        return LiftProgress(task)
    raise SystemExit(
        f"{type(task).__name__} {getattr(task, 'task', '')}: this reads robosuite Lift and MetaWorld only"
    )


@dataclass
class Episode:
    seed: int
    success: bool
    steps: int
    stage: int
    row: tuple
    measure: float
    frames: np.ndarray


def read_rollout(env, actor, reader, seed: int, max_steps: int):
    """Episode ``seed`` of ``env`` under ``actor`` with ``reader`` read after every step: the rollout
    and ``reader.summary()``."""
    env.set_seed(seed)
    with torch.inference_mode():
        start = env.reset()
        reader.start()
        rollout = env.rollout(
            max_steps, actor, auto_reset=False, tensordict=start, break_when_any_done=True,
            callback=lambda *_: reader.step(),
        )  # fmt: skip
    reader.step()  # the last step's state: TorchRL calls back after every step but that one
    return rollout, reader.summary()


def run_episode(env, policy: Policy, actor, reader, seed: int, max_steps: int) -> Episode:
    """Episode ``seed`` of the recipe's evaluation (the actor's noise seeded ``seed`` too), read by ``reader``."""
    policy.actor.generator = torch.Generator().manual_seed(seed)
    try:
        rollout, (stage, row, measure) = read_rollout(env, actor, reader, seed, max_steps)
    finally:
        policy.actor.generator = None
    success = bool(rollout["next", keys.SUCCESS].any())
    return Episode(seed, success, rollout.shape[0], stage, row, measure, rollout[keys.RGB].numpy())


def contact_sheet(episodes: list[Episode]) -> np.ndarray:
    """One row per episode: ``SHEET_FRAMES`` frames evenly spaced from its first to its last."""
    rows = []
    for episode in episodes:
        picks = np.linspace(0, len(episode.frames) - 1, SHEET_FRAMES).round().astype(int)
        rows.append(np.concatenate([episode.frames[i] for i in picks], axis=1))
    return np.concatenate(rows, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run_dir", type=Path, help="a recipe run folder (its config.yaml and checkpoints/)")
    parser.add_argument(
        "--checkpoint", default="last.pt", help="under <run_dir>/checkpoints (default last.pt)"
    )
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument(
        "--seed", type=int, default=200000, help="the first episode seed (default: validation)"
    )
    parser.add_argument("--sheet", type=int, default=8, help="failed episodes on the contact sheet")
    args = parser.parse_args()
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    checkpoint = args.run_dir / "checkpoints" / args.checkpoint
    policy = Policy.from_checkpoint(load_checkpoint(checkpoint), "cpu")
    env = make_eval_env(cfg, policy, torch.device("cpu"))
    reader = progress_reader(env)
    actor = policy.env_actor()
    episodes = [
        run_episode(env, policy, actor, reader, seed, cfg.eval.max_steps)
        for seed in range(args.seed, args.seed + args.episodes)
    ]
    env.close()

    print(
        f"{cfg.task.env_name}, {policy.spec.encoder}, {checkpoint}: episodes {args.seed}..{episodes[-1].seed}\n"
    )
    print_table(
        ("seed", "success", "steps", *reader.columns),
        [(e.seed, e.success, e.steps, *e.row) for e in episodes],
    )
    failed = [e for e in episodes if not e.success]
    print(
        f"\nsuccess {len(episodes) - len(failed)} of {len(episodes)}; the failures by the last stage reached:\n"
    )
    rows = []
    for index, stage in enumerate(reader.stages):
        these = [e.measure for e in failed if e.stage == index]
        rows.append((stage, len(these), f"{statistics.median(these):.1f}" if these else "-"))
    print_table(("stage", "failed episodes", reader.measure), rows)
    if failed:
        import imageio.v2 as imageio

        sheet = checkpoint.parent.parent / f"failures_{checkpoint.stem}_seed{args.seed}.png"
        imageio.imwrite(sheet, contact_sheet(failed[: args.sheet]))
        print(f"\n{min(len(failed), args.sheet)} failed episode(s), {SHEET_FRAMES} frames each: {sheet}")


if __name__ == "__main__":
    main()
