"""RobosuiteEnv: specs, camera conventions against the simulator's ground truth, seeding, per-episode
objects, GL robustness and memory."""

import gc
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from dp4rl.envs import AGENT_POS_LAYOUT, RobosuiteEnv, make_expert
from dp4rl.keys import (
    ACTION,
    AGENT_POS,
    CAM_TO_WORLD,
    DEPTH,
    INTRINSICS,
    NEXT,
    POINT_MASK,
    POINTS,
    RGB,
    SUCCESS,
)
from dp4rl.transforms import DepthToPointCloud

SIZE = 84


@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", image_size=SIZE, seed=0)
    yield env
    env.close()


def test_specs(lift):
    check_env_specs(lift)
    blind = RobosuiteEnv("Lift", use_camera=False, seed=0)
    check_env_specs(blind)
    assert set(blind.observation_spec.keys()) == {AGENT_POS, SUCCESS}
    blind.close()


def test_observation_keys_and_conventions(lift):
    lift.set_seed(0)
    frame = lift.reset()
    assert frame[RGB].shape == (SIZE, SIZE, 3) and frame[RGB].dtype == torch.uint8
    assert frame[DEPTH].shape == (SIZE, SIZE, 1) and frame[DEPTH].dtype == torch.float32
    assert bool(torch.isfinite(frame[DEPTH]).all()) and bool((frame[DEPTH] > 0).all())
    k, pose = frame[INTRINSICS], frame[CAM_TO_WORLD]
    assert k.dtype == pose.dtype == torch.float32
    # OpenCV: pixel centres at integer coordinates, principal point at the image centre.
    assert k[0, 2] == k[1, 2] == SIZE / 2 - 0.5
    rotation = pose[:3, :3].double()
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    assert abs(torch.linalg.det(rotation).item() - 1) < 1e-5
    raw = lift.robosuite_env._get_observations(force_update=True)
    agent_pos = frame[AGENT_POS].double().numpy()
    np.testing.assert_allclose(agent_pos[AGENT_POS_LAYOUT["eef_pos"]], raw["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(
        agent_pos[AGENT_POS_LAYOUT["gripper_qpos"]], raw["robot0_gripper_qpos"], atol=1e-6
    )
    x, y, z, w = raw["robot0_eef_quat"]
    quat = agent_pos[AGENT_POS_LAYOUT["eef_quat"]]
    np.testing.assert_allclose(
        np.abs(quat @ np.array([w, x, y, z])), 1.0, atol=1e-6
    )  # same rotation, w first
    assert quat[1] > 0  # the hemisphere of the gripper-down orientation


def _segmentation(env):
    """Per-pixel MuJoCo geom ids of the current frame, rows top-down like the env's images."""
    env._render_context.gl_ctx.make_current()
    seg = env.robosuite_env.sim.render(SIZE, SIZE, camera_name=env.camera, segmentation=True)
    return torch.from_numpy(np.ascontiguousarray(seg[::-1, :, 1]))


def box_distance(points, centre, rotation, half_size):
    """Unsigned distance of world points to the surface of an oriented box."""
    local = (points - centre) @ rotation  # rotation columns are the box axes
    q = local.abs() - half_size
    outside = q.clamp_min(0).norm(dim=-1)
    inside = q.max(dim=-1).values.clamp_max(0)
    return (outside + inside).abs()


def test_cube_and_table_points_within_1mm(lift):
    """Unprojected depth lands on the true surfaces: both the camera model and the depth are right."""
    lift.set_seed(0)
    frame = lift.reset()
    cloud = DepthToPointCloud()(frame.select(RGB, DEPTH, INTRINSICS, CAM_TO_WORLD))
    points, valid = cloud[POINTS].double(), cloud[POINT_MASK]
    model, data = lift.robosuite_env.sim.model, lift.robosuite_env.sim.data
    geom_of_pixel = _segmentation(lift).flatten()

    cube = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_GEOM, "cube_g0_vis")
    on_cube = (geom_of_pixel == cube) & valid
    assert on_cube.sum() > 20
    distance = box_distance(
        points[on_cube],
        torch.from_numpy(data.geom_xpos[cube].copy()),
        torch.from_numpy(data.geom_xmat[cube].reshape(3, 3).copy()),
        torch.from_numpy(model.geom_size[cube].copy()),
    )
    assert distance.max() < 1e-3, f"cube points up to {distance.max() * 1e3:.2f} mm off the cube"

    table = mujoco.mj_name2id(model._model, mujoco.mjtObj.mjOBJ_GEOM, "table_visual")
    table_top = data.geom_xpos[table][2] + model.geom_size[table][2]
    on_table = (geom_of_pixel == table) & valid & (points[:, 2] > table_top - 0.01)  # the top, not the edge
    assert on_table.sum() > 1000
    height_error = (points[on_table, 2] - table_top).abs()
    assert height_error.max() < 1e-3, f"table points up to {height_error.max() * 1e3:.2f} mm off the top"


def test_fast_render_keeps_depth(lift):
    slow = RobosuiteEnv("Lift", image_size=SIZE, seed=0, fast_render=False)
    lift.set_seed(0)
    fast_frame = lift.reset()
    slow_frame = slow.reset()
    slow.close()
    torch.testing.assert_close(fast_frame[DEPTH], slow_frame[DEPTH], atol=1e-6, rtol=0)
    torch.testing.assert_close(fast_frame[AGENT_POS], slow_frame[AGENT_POS])


def test_same_seed_same_rollout(lift):
    expert = make_expert("Lift", lift)
    lift.set_seed(7)
    first = lift.rollout(45, expert)
    lift.set_seed(7)
    second = lift.rollout(45, expert)
    assert bool(first[NEXT, SUCCESS][-1])
    for key in (RGB, DEPTH, CAM_TO_WORLD, AGENT_POS, ACTION):
        assert torch.equal(first[key], second[key]), key
    lift.set_seed(8)
    assert not torch.equal(lift.reset()[AGENT_POS], first[0][AGENT_POS])


def test_depth_survives_other_envs_and_gc(lift):
    """Creating and garbage-collecting other envs (other GL contexts) leaves this env's frames intact."""
    lift.set_seed(3)
    reference = lift.reset()
    for _ in range(2):
        other = RobosuiteEnv("Lift", image_size=SIZE, seed=0)
        other.set_seed(3)
        assert torch.equal(other.reset()[DEPTH], reference[DEPTH])  # same seeds, same state
        for _ in range(3):
            lift.set_seed(3)
            assert torch.equal(lift.reset()[DEPTH], reference[DEPTH])
        del other
        gc.collect()
        for _ in range(5):
            lift.set_seed(3)
            frame = lift.reset()
            assert bool(torch.isfinite(frame[DEPTH]).all())
            assert torch.equal(frame[DEPTH], reference[DEPTH]) and torch.equal(frame[RGB], reference[RGB])


def _cube_half_size(env) -> np.ndarray:
    model = env.robosuite_env.sim.model
    return model.geom_size[model.geom_name2id("cube_g0")].copy()


def test_each_episode_seed_draws_its_own_objects(lift):
    episodes = []
    for seed in (0, 1, 0):
        lift.set_seed(seed)
        frame = lift.reset()
        episodes.append((_cube_half_size(lift), frame))
    (size0, frame0), (size1, frame1), (again, frame_again) = episodes
    assert np.abs(size0 - size1).max() > 2e-4  # Lift's cube: 20-22 mm, drawn per episode
    assert np.array_equal(size0, again) and torch.equal(frame0[DEPTH], frame_again[DEPTH])
    assert not torch.equal(frame0[DEPTH], frame1[DEPTH])
    # The episode's seed decides, not the construction's: another env gives seed 1 the same cube and frame.
    other = RobosuiteEnv("Lift", image_size=SIZE, seed=123)
    other.set_seed(1)
    frame = other.reset()
    assert np.array_equal(_cube_half_size(other), size1)
    assert torch.equal(frame[DEPTH], frame1[DEPTH]) and torch.equal(frame[RGB], frame1[RGB])
    other.close()


def test_a_task_whose_model_draws_nothing_keeps_its_compiled_model(lift):
    stack = RobosuiteEnv("Stack", image_size=16, seed=0)
    stack.reset()
    compiled = stack.robosuite_env.sim
    stack.set_seed(1)
    stack.reset()
    assert stack.robosuite_env.sim is compiled  # no rebuild: Stack's cube sizes are fixed
    stack.close()
    compiled = lift.robosuite_env.sim
    lift.reset()
    assert lift.robosuite_env.sim is not compiled  # Lift draws its cube: a model per episode


_MEMORY_PROBE = """
import os, torch
from dp4rl.envs import RobosuiteEnv
from dp4rl.keys import DEPTH

def resident_mb():
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

env = RobosuiteEnv("Lift", image_size=16, seed=0)
for seed in range(40):  # the allocator's and the EGL driver's pools fill up first
    env.set_seed(seed)
    env.reset()
start = resident_mb()
for seed in range(200):
    env.set_seed(seed)
    assert bool(torch.isfinite(env.reset()[DEPTH]).all())
print(resident_mb() - start)
env.close()
"""


def test_memory_stays_flat_over_200_resets():
    """A model per episode, rendered: no sim, render context or GL memory is left behind."""
    # In a fresh process: the heap of a process that has run other tests grows by tens of MB on its
    # own (measured: 58 MB over these resets after the tests before this file, under 20 MB alone).
    probe = subprocess.run([sys.executable, "-c", _MEMORY_PROBE], capture_output=True, text=True, check=True)
    growth = float(probe.stdout.split()[-1])
    # A leaked model and its render context are ~10 MB each (meshes and textures): 200 would be ~2 GB.
    # Without a leak the resident size still moves with the allocator's and the driver's pools: -27 to
    # +27 MB over these resets in fresh processes on one machine. 100 MB catches 0.5 MB leaked a reset.
    assert growth < 100, f"resident memory grew {growth:.1f} MB over 200 resets"
