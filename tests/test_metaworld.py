"""MetaWorldEnv and MetaWorld's experts: specs, DP3's camera against the simulator's ground truth, seeding,
expert success, the collection path, and a one-update recipe run per chosen task."""

import gc
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import Compose
from torchrl.envs.utils import check_env_specs

pytest.importorskip(
    "metaworld", reason="MetaWorld is the optional extra `metaworld` (pip install 'dp4rl[metaworld]')"
)

from dp4rl.data import DemoDataset, collect_demos, workspace_bounds  # noqa: E402
from dp4rl.envs import (  # noqa: E402
    METAWORLD_AGENT_POS_LAYOUT,
    MetaWorldEnv,
    env_settings,
    make_env,
    make_expert,
)
from dp4rl.envs.metaworld_env import DP3_CAMERA_POS  # noqa: E402
from dp4rl.keys import (  # noqa: E402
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
from dp4rl.transforms import CropPointCloud, DepthToPointCloud  # noqa: E402

SIZE = 84
RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "dp4_robosuite.py"
# The recipe's MetaWorld task group (recipes/config/task/mw_*.yaml) -> MetaWorld task.
TASKS = {
    "mw_button_press": "button-press-v3",
    "mw_hammer": "hammer-v3",
    "mw_assembly": "assembly-v3",
    "mw_pick_place": "pick-place-v3",
    "mw_stick_push": "stick-push-v3",
}


@pytest.fixture(scope="module")
def assembly():
    env = MetaWorldEnv("assembly-v3", image_size=SIZE, seed=0)
    yield env
    env.close()


@pytest.mark.parametrize("task", TASKS.values())
def test_specs(task):
    env = MetaWorldEnv(task, image_size=32, seed=0)
    check_env_specs(env)
    assert env.action_spec.shape == (4,)
    assert env.control_freq == env_settings(task)["control_freq"]  # the rate make_env records
    env.close()
    blind = MetaWorldEnv(task, use_camera=False, seed=0)
    check_env_specs(blind)
    assert set(blind.observation_spec.keys()) == {AGENT_POS, SUCCESS}
    blind.close()


def test_observation_keys_and_conventions(assembly):
    assembly.set_seed(0)
    frame = assembly.reset()
    assert frame[RGB].shape == (SIZE, SIZE, 3) and frame[RGB].dtype == torch.uint8
    assert frame[DEPTH].shape == (SIZE, SIZE, 1) and frame[DEPTH].dtype == torch.float32
    assert bool(torch.isfinite(frame[DEPTH]).all()) and bool((frame[DEPTH] > 0).all())
    k, pose = frame[INTRINSICS], frame[CAM_TO_WORLD]
    assert k[0, 2] == k[1, 2] == SIZE / 2 - 0.5
    assert k[0, 0] == k[1, 1] == pytest.approx(SIZE / 2 / np.tan(np.deg2rad(60) / 2))  # corner2's fovy
    rotation = pose[:3, :3].double()
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    assert abs(torch.linalg.det(rotation).item() - 1) < 1e-5
    # DP3's camera position, looking down (its optical axis, OpenCV z, points below the horizon).
    torch.testing.assert_close(pose[:3, 3], torch.tensor(DP3_CAMERA_POS, dtype=torch.float32))
    assert pose[2, 2] < -0.3
    sim = assembly.metaworld_env
    agent_pos = frame[AGENT_POS].double().numpy()
    np.testing.assert_allclose(
        agent_pos[METAWORLD_AGENT_POS_LAYOUT["hand_pos"]], sim.get_endeff_pos(), atol=1e-6
    )
    np.testing.assert_allclose(
        agent_pos[METAWORLD_AGENT_POS_LAYOUT["left_pad_pos"]], sim._get_site_pos("leftEndEffector"), atol=1e-6
    )
    # MetaWorld's state vector of the same step (what its policies read) starts with the hand position.
    np.testing.assert_allclose(
        assembly.state_observation()[:3], agent_pos[METAWORLD_AGENT_POS_LAYOUT["hand_pos"]], atol=1e-6
    )


def _segmentation(env) -> torch.Tensor:
    """Per-pixel (object id, object type) of the current frame from MuJoCo's segmentation render."""
    renderer = mujoco.Renderer(env.metaworld_env.model, SIZE, SIZE)
    renderer.update_scene(env.metaworld_env.data, camera=env.camera)
    renderer.enable_segmentation_rendering()
    seg = renderer.render()
    renderer.close()  # right after its own render: its context is the current one, not the env's
    return torch.from_numpy(seg.copy())


def test_table_points_on_the_table_plane_within_1mm(assembly):
    """Each table-top pixel's point is where its camera ray meets the table plane (closed form), <= 1 mm."""
    assembly.set_seed(0)
    frame = assembly.reset()
    for _ in range(5):  # a frame with the arm moved, not only the reset pose
        frame = assembly.step(frame.set(ACTION, torch.tensor([0.3, 0.5, -0.3, 1.0])))[NEXT]
    cloud = DepthToPointCloud()(frame.select(RGB, DEPTH, INTRINSICS, CAM_TO_WORLD))
    points, valid = cloud[POINTS].double(), cloud[POINT_MASK]
    model, data = assembly.metaworld_env.model, assembly.metaworld_env.data
    table = next(  # the table top: the visual box of MetaWorld's table body
        g
        for g in range(model.ngeom)
        if model.body(model.geom_bodyid[g]).name == "tablelink"
        and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        and model.geom_group[g] == 1
    )
    np.testing.assert_allclose(data.geom_xmat[table].reshape(3, 3), np.eye(3), atol=1e-9)  # axis-aligned
    top = data.geom_xpos[table][2] + model.geom_size[table][2]
    seg = _segmentation(assembly).flatten(0, 1)
    on_table = (seg[:, 0] == table) & (seg[:, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & valid
    assert on_table.sum() > 1000

    # The ray through each pixel centre, K^-1 [u, v, 1] in the camera, met with the plane z = top.
    k, pose = frame[INTRINSICS].double(), frame[CAM_TO_WORLD].double()
    v, u = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    pixels = torch.stack((u, v, torch.ones_like(u)), -1).reshape(-1, 3).double()
    rays = pixels @ torch.linalg.inv(k).T @ pose[:3, :3].T
    origin = pose[:3, 3]
    hits = origin + rays * ((top - origin[2]) / rays[:, 2:])
    error = (points[on_table] - hits[on_table]).norm(dim=-1)
    assert error.max() < 1e-3, f"table points up to {error.max() * 1e3:.3f} mm off the table plane"
    assert (points[on_table, 2] - top).abs().max() < 1e-3


def test_fast_render_keeps_the_workspace_points(assembly):
    slow = MetaWorldEnv("assembly-v3", image_size=SIZE, seed=0, fast_render=False)
    slow.set_seed(4)
    assembly.set_seed(4)
    slow_frame, fast_frame = slow.reset(), assembly.reset()
    slow.close()
    to_workspace = Compose(DepthToPointCloud(), CropPointCloud(workspace_bounds("assembly-v3")))
    fast, slow = to_workspace(fast_frame.clone()), to_workspace(slow_frame.clone())
    assert torch.equal(fast[POINT_MASK], slow[POINT_MASK]) and fast[POINT_MASK].sum() > 500
    torch.testing.assert_close(
        fast[POINTS][fast[POINT_MASK]], slow[POINTS][slow[POINT_MASK]], atol=1e-6, rtol=0
    )
    # Only the background differs: with the skybox, pixels beyond the table read its depth, not the far plane.
    differs = (fast_frame[DEPTH] - slow_frame[DEPTH]).abs() > 1e-6
    assert bool((slow_frame[DEPTH][differs] > 1.8).all())
    assert not torch.equal(fast_frame[RGB], slow_frame[RGB])  # shadows and reflections are gone


def test_same_seed_same_rollout(assembly):
    expert = make_expert("assembly-v3", assembly)
    assembly.set_seed(7)
    first = assembly.rollout(200, expert)
    other = MetaWorldEnv("assembly-v3", image_size=SIZE, seed=0)
    other.set_seed(7)
    second = other.rollout(200, make_expert("assembly-v3", other))
    other.close()
    assert bool(first[NEXT, SUCCESS][-1])
    for key in (RGB, DEPTH, CAM_TO_WORLD, AGENT_POS, ACTION):
        assert torch.equal(first[key], second[key]), key
    assembly.set_seed(8)
    assert not torch.equal(assembly.reset()[DEPTH], first[0][DEPTH])  # another placement


def test_info_holds_metaworld_progress_of_the_last_step():
    env = MetaWorldEnv("stick-push-v3", image_size=32, seed=0)
    env.set_seed(7)
    assert env.reset() is not None and env.info == {}  # a reset clears it
    infos = []
    rollout = env.rollout(200, make_expert("stick-push-v3", env), callback=lambda e, _: infos.append(dict(e.info)))
    # TorchRL calls back after every step but the one that ends the episode, whose info the env keeps.
    assert len(infos) == rollout.shape[0] - 1
    infos.append(dict(env.info))
    env.close()
    assert {"success", "near_object", "grasp_success", "obj_to_target"} <= set(infos[-1])
    # Every step's success flag is MetaWorld's own; the expert grasps the stick and pushes the container in.
    assert [bool(i["success"]) for i in infos] == rollout[NEXT, SUCCESS].flatten().tolist() and infos[-1]["success"]
    assert any(i["near_object"] for i in infos) and infos[-1]["grasp_success"]
    assert infos[-1]["obj_to_target"] <= 0.12 < infos[0]["obj_to_target"]


def test_depth_survives_other_envs_and_gc(assembly):
    """Creating and garbage-collecting other envs (other GL contexts) leaves this env's frames intact."""
    assembly.set_seed(3)
    reference = assembly.reset()
    for _ in range(2):
        other = MetaWorldEnv("assembly-v3", image_size=SIZE, seed=0)
        other.set_seed(3)
        assert torch.equal(other.reset()[DEPTH], reference[DEPTH])
        del other
        gc.collect()
        assembly.set_seed(3)
        frame = assembly.reset()
        assert torch.equal(frame[DEPTH], reference[DEPTH]) and torch.equal(frame[RGB], reference[RGB])


@pytest.mark.parametrize("task", TASKS.values())
def test_expert_succeeds_on_at_least_95_percent_of_50_seeds(task):
    env = MetaWorldEnv(task, use_camera=False, horizon=200, seed=0)
    expert = make_expert(task, env)
    successes = 0
    for seed in range(50):
        env.set_seed(seed)
        successes += bool(env.rollout(200, expert)[NEXT, SUCCESS][-1])
    env.close()
    assert successes >= 48, f"{task}: the expert succeeded on {successes} of 50 seeds"


def test_make_env_picks_the_simulator_and_checks_settings():
    env = make_env("hammer-v3", image_size=32, seed=0)
    assert isinstance(env, MetaWorldEnv) and env.camera == "corner2"
    env.close()
    with pytest.raises(ValueError, match="MetaWorld has one robot"):
        make_env("hammer-v3", robot="Panda")
    with pytest.raises(KeyError, match="no MetaWorld v3 task 'hamer-v3'"):
        MetaWorldEnv("hamer-v3")
    with pytest.raises(KeyError, match="no camera 'agentview'"):
        MetaWorldEnv("hammer-v3", camera="agentview")


def test_collect_demos_resumes_into_the_same_dataset(tmp_path):
    root = tmp_path / "button-press"
    first = collect_demos(
        "button-press-v3", 1, root, image_size=32, horizon=120, num_points=64, progress=False
    )
    assert first.config["robot"] == "Sawyer" and first.config["camera"] == "corner2"
    assert first.config["bounds"] == [list(corner) for corner in workspace_bounds("button-press-v3")]
    head = first.frames[AGENT_POS].clone()
    more = collect_demos(
        "button-press-v3", 2, root, image_size=32, horizon=120, num_points=64, progress=False
    )
    assert len(more.episodes) == 2 and [e["seed"] for e in more.episodes] == [0, 1]
    assert torch.equal(more.frames[AGENT_POS][: len(head)], head)
    assert more.frames[ACTION].shape[-1] == 4 and more.frames["point_cloud"].shape[-2:] == (64, 3)
    reopened = DemoDataset(root)
    assert torch.equal(reopened.frames[ACTION], more.frames[ACTION])


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mw_demos")


@pytest.mark.parametrize("task", TASKS)
def test_one_update_recipe_run(task, demo_root, tmp_path):
    run_dir = tmp_path / "run"
    command = [
        sys.executable,
        str(RECIPE),
        f"task={task}",
        "encoder=dp4",
        "preset=tiny",
        "preset.num_updates=1",
        "preset.eval_every=1",
        "task.max_steps=120",  # the experts need up to 98 steps; the tiny preset collects 2 demos
        "eval.max_steps=12",
        "eval.videos=0",
        "logger.log_every=1",
        f"run_dir={run_dir}",
        f"data.root={demo_root / task}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-4000:]
    assert f"[dp4rl] {TASKS[task]} dp4 (tiny): final success" in result.stdout + result.stderr
    assert (run_dir / "checkpoints" / "last.pt").is_file()
    assert DemoDataset(demo_root / task).config["task"] == TASKS[task]
    if task == "mw_stick_push":  # benchmarks/failures.py on the run: one failed 12-step episode
        script = Path(__file__).resolve().parents[1] / "benchmarks" / "failures.py"
        diagnosis = subprocess.run(
            [sys.executable, str(script), str(run_dir), "--episodes", "1"], capture_output=True, text=True,
            timeout=600, env=env,
        )  # fmt: skip
        assert diagnosis.returncode == 0, diagnosis.stderr[-4000:]
        assert "| 200000 | False   | 12    |" in diagnosis.stdout and "success 0 of 1" in diagnosis.stdout
        assert (run_dir / "failures_last_seed200000.png").stat().st_size > 0
