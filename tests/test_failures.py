"""benchmarks/failures.py's Lift reading: robosuite's reach, grasp and lift checks over an episode, by stage."""

import pytest
import torch

from dp4rl.envs import RobosuiteEnv, make_expert
from dp4rl.keys import ACTION, NEXT, SUCCESS


class OpenGripper:
    """The Lift expert with its gripper command held open: it reaches the cube and never holds it."""

    def __init__(self, expert):
        self.expert = expert

    def __call__(self, tensordict):
        self.expert(tensordict)
        tensordict[ACTION][-1] = -1.0
        return tensordict


@pytest.fixture
def lift():
    env = RobosuiteEnv("Lift", use_camera=False, horizon=100, seed=0)
    yield env
    env.close()


def read_episode(failures, env, actor, seed):
    class CheckedStart(failures.LiftProgress):
        """Checks its reading of the placement, right after the reset."""

        def start(self):
            super().start()
            task = self.env.robosuite_env
            cube = task.sim.data.body_xpos[task.cube_body_id]
            table = task.model.mujoco_arena.table_offset
            torch.testing.assert_close(
                torch.as_tensor(self.start_xy), torch.as_tensor(100 * (cube[:2] - table[:2]))
            )
            assert self.closest > failures.REACH_DISTANCE and not self.grasped and 0.015 < self.highest < 0.035

    rollout, summary = failures.read_rollout(env, actor, CheckedStart(env), seed, 100)
    return bool(rollout[NEXT, SUCCESS].any()), *summary


def test_lift_progress_reads_the_experts_reach_grasp_and_lift(benchmark_script, lift):
    failures = benchmark_script("failures")
    expert = make_expert("Lift", lift)
    success, stage, row, highest = read_episode(failures, lift, expert, 100)
    # success: the cube's centre 4 cm above the table, ~2 cm above where it rests
    assert success and row[3] is True and 4.0 < highest < 5.0
    assert float(row[2]) < 100 * failures.REACH_DISTANCE and 0 <= float(row[1]) < 90

    # the same placement with the gripper held open: reached, never grasped, never lifted
    success, stage, row, highest = read_episode(failures, lift, OpenGripper(make_expert("Lift", lift)), 100)
    assert not success and failures.LiftProgress.stages[stage] == "reached, never grasped"
    assert row[3] is False and highest < 3.5  # where it was placed
