"""A MetaWorld task as a TorchRL environment with DP3's RGB-D camera in the OpenCV convention.

The camera is the one DP3 (Ze et al., RSS 2024) used for its MetaWorld results: MetaWorld's ``corner2``
camera (60 degree vertical field of view, its orientation unchanged) moved to ``(0.6, 0.295, 0.8)``, with
the model's clip planes at ``0.1`` and ``1.5`` times its extent. MuJoCo's camera output is converted
here, once:

- MuJoCo renders bottom-up (OpenGL); images and depth are flipped to top-down rows;
- the depth buffer is read reversed (1 at the near plane, 0 at the far one, MuJoCo's ``ZEROFAR`` map,
  whose float precision does not degrade with distance) and turned into metric camera z;
- MuJoCo's camera frame looks down its -z axis with y up; ``cam_to_world`` flips y and z into OpenCV
  axes (x right, y down, z forward);
- pixel centres sit at integer ``u``, so ``cx = W / 2 - 0.5`` (as in :class:`~dp4rl.envs.RobosuiteEnv`).

Rendering settings that matter for depth: the offscreen buffer is multisampled by default (it biases
depth at edges), so ``offsamples`` is set to 0 before the render context is made; the render context is
freed in its own GL context (freeing it in whichever one is current deletes another live env's GL
objects), also when garbage collected or left open at exit, and it is made current before every render.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from dp4rl.envs.camera_env import SLOW_RENDER_FLAGS, CameraEnv, pinhole_intrinsics
from dp4rl.geometry import zbuffer_to_metric
from dp4rl.keys import (
    CAM_TO_WORLD,
    DEPTH,
    INTRINSICS,
    RGB,
)

__all__ = ["DP3_CAMERA_POS", "METAWORLD_AGENT_POS_LAYOUT", "MetaWorldEnv"]

#: Where DP3 put MetaWorld's ``corner2`` camera (world metres); its orientation is the model's.
DP3_CAMERA_POS = (0.6, 0.295, 0.8)
# DP3's clip planes, as fractions of the model's extent (MetaWorld's defaults are 0.01 and 50).
_DP3_CLIP_PLANES = (0.1, 1.5)
# MuJoCo's camera looks down -z with y up; OpenCV's looks down +z with y down.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])

#: What ``agent_pos`` holds: name -> slice, all world positions in metres. It is DP3's MetaWorld robot
#: state: the hand body and the two finger pads (MetaWorld's ``rightEndEffector`` and
#: ``leftEndEffector`` sites).
METAWORLD_AGENT_POS_LAYOUT: dict[str, slice] = {
    "hand_pos": slice(0, 3),
    "right_pad_pos": slice(3, 6),
    "left_pad_pos": slice(6, 9),
}


def _metaworld_env_classes() -> dict:
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as error:
        raise ImportError(
            "MetaWorldEnv needs MetaWorld: pip install 'dp4rl[metaworld]' (MetaWorld 3.x, MuJoCo 3.3.0)"
        ) from error
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE


def _free_in_own_context(gl: mujoco.GLContext, context: mujoco.MjrContext) -> None:
    gl.make_current()
    context.free()
    gl.free()


class _CameraRenderer:
    """One fixed camera's RGB and metric depth from a single render pass, in its own EGL context."""

    def __init__(self, model: mujoco.MjModel, camera_id: int, height: int, width: int, fast_render: bool):
        # Both must be set before the context allocates its offscreen buffer.
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        for flag in SLOW_RENDER_FLAGS if fast_render else ():
            self._scene.flags[flag] = 0
        # MuJoCo's default options: what MetaWorld and DP3 render (visual geoms and the goal sites).
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._zbuffer = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self._near, self._far = float(model.vis.map.znear * extent), float(model.vis.map.zfar * extent)
        # Run by close(), by garbage collection or at interpreter exit (before EGL is unloaded), once.
        self._free = weakref.finalize(self, _free_in_own_context, self._gl, self._context)

    def render(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, torch.Tensor]:
        """Upright ``rgb`` uint8 ``[H, W, 3]`` and metric camera-z ``depth`` float32 ``[H, W]``."""
        if not self._free.alive:
            raise RuntimeError("MetaWorldEnv: render after close")
        # Another context's creation or garbage collection may have unbound ours (EGL is per thread).
        self._gl.make_current()
        mujoco.mjv_updateScene(
            model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._viewport, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._zbuffer, self._viewport, self._context)
        # Reversed z is 1 - the standard z-buffer; the subtraction in float64 keeps its far-range precision.
        standard = torch.from_numpy(1.0 - self._zbuffer[::-1].astype(np.float64))
        depth = zbuffer_to_metric(standard, self._near, self._far).to(torch.float32)
        return np.ascontiguousarray(self._rgb[::-1]), depth

    def close(self) -> None:
        self._free()


class MetaWorldEnv(CameraEnv):
    """A MetaWorld (v3) task with DP3's RGB-D camera, its camera matrices and DP3's ``agent_pos``.

    The action is MetaWorld's: 3 hand position deltas (1 = 1 cm of the mocap target per step) and 1
    gripper effort (-1 open, +1 closed), all in ``[-1, 1]``. Each episode's object and goal placement
    is drawn from the episode seed (``set_seed``); the episode terminates when MetaWorld reports success
    (``terminate_on_success``) and is truncated after ``horizon`` steps. The reward is MetaWorld's dense
    shaped reward (0 to 10).

    Args:
        task (str): a MetaWorld v3 environment name, e.g. ``"button-press-v3"``, ``"assembly-v3"``.
            Defaults to ``"button-press-v3"``.
        camera (str, optional): a MetaWorld camera name. Defaults to ``"corner2"``.
        camera_pos (sequence of 3 floats, optional): the camera's position in world metres. ``None``
            (default) puts ``corner2`` where DP3 did (:data:`DP3_CAMERA_POS`) and leaves other cameras
            where the model has them.
        image_size (int or (int, int), optional): ``H`` or ``(H, W)`` of the rendered frames. Defaults to 84
            (DP3's depth resolution).
        horizon (int, optional): steps before the episode is truncated. Defaults to 200 (DP3's MetaWorld
            episode length).
        seed (int, optional): seeds the episode starts; ``set_seed`` re-seeds them.
        device (torch.device, optional): device of the output tensors. Defaults to CPU.
        use_camera (bool, optional): render the camera; ``False`` leaves only ``agent_pos`` and
            ``success``. Defaults to ``True``.
        fast_render (bool, optional): turn off reflections, shadows and the skybox. Depth is unchanged
            in the workspace (the background beyond the table reads the far plane instead of the skybox);
            RGB loses shadows. Defaults to ``True``.
        terminate_on_success (bool, optional): end the episode at the first successful step.
            Defaults to ``True``.

    Observation keys:
        ``rgb`` uint8 ``[H, W, 3]``, ``depth`` float32 metres ``[H, W, 1]`` (camera z),
        ``intrinsics`` float32 ``[3, 3]``, ``cam_to_world`` float32 ``[4, 4]`` (OpenCV axes),
        ``agent_pos`` float32 ``[9]`` (see :data:`METAWORLD_AGENT_POS_LAYOUT`), ``success`` bool ``[1]``.

    Attributes:
        info (dict): MetaWorld's ``info`` of the last step (empty after a reset): its success and the
            task's stages, e.g. ``near_object``, ``grasp_success``, ``obj_to_target`` (metres), which say
            where an unsuccessful episode stopped (``benchmarks/failures.py`` reads them).

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("metaworld")  # the optional extra: this example skips without it
        >>> env = MetaWorldEnv("button-press-v3", image_size=32, seed=0)
        >>> td = env.rollout(3)
        >>> td["rgb"].shape, td["depth"].dtype, td["action"].shape
        (torch.Size([3, 32, 32, 3]), torch.float32, torch.Size([3, 4]))
        >>> env.close()
    """

    def __init__(
        self,
        task: str = "button-press-v3",
        *,
        camera: str = "corner2",
        camera_pos: Sequence[float] | None = None,
        image_size: int | tuple[int, int] = 84,
        horizon: int = 200,
        seed: int | None = None,
        device: torch.device | str | None = None,
        use_camera: bool = True,
        fast_render: bool = True,
        terminate_on_success: bool = True,
    ) -> None:
        super().__init__(device=device, batch_size=[])
        classes = _metaworld_env_classes()
        key = f"{task}-goal-observable"
        if key not in classes:
            names = sorted(name.removesuffix("-goal-observable") for name in classes)
            raise KeyError(f"MetaWorldEnv: no MetaWorld v3 task {task!r}; known: {names}")
        self.task = task
        self.camera = camera
        self.height, self.width = (image_size, image_size) if isinstance(image_size, int) else image_size
        self.horizon = horizon
        self.use_camera = use_camera
        self.terminate_on_success = terminate_on_success
        # The goal-observable variant: MetaWorld's scripted policies read the goal from the state vector.
        self._env = classes[key](seed=seed)
        # Each reset draws a new placement from the env's seeded generator (MetaWorld freezes it by default).
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        # MetaWorld raises on a step past its own limit; truncation is ours, at `horizon`.
        self._env.max_path_length = horizon
        model = self._env.model
        if camera not in {model.camera(i).name for i in range(model.ncam)}:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise KeyError(f"MetaWorldEnv: no camera {camera!r} in {task}; cameras: {names}")
        self._camera_id = model.camera(camera).id
        if camera_pos is None and camera == "corner2":
            camera_pos = DP3_CAMERA_POS
        if camera_pos is not None:
            model.cam_pos[self._camera_id] = camera_pos
            mujoco.mj_forward(model, self._env.data)  # the camera's world pose follows at once, not at reset
        model.vis.map.znear, model.vis.map.zfar = _DP3_CLIP_PLANES
        self._renderer = (
            _CameraRenderer(model, self._camera_id, self.height, self.width, fast_render)
            if use_camera
            else None
        )
        self._intrinsics = torch.tensor(
            pinhole_intrinsics(model.cam_fovy[self._camera_id], self.height, self.width),
            dtype=torch.float32,
            device=self.device,
        )
        self._make_specs(self._env.action_space.low, self._env.action_space.high)
        self._state = None
        self.info: dict = {}
        self.set_seed(seed)

    @property
    def metaworld_env(self):
        """The wrapped MetaWorld environment (a ``SawyerXYZEnv``)."""
        return self._env

    @property
    def control_freq(self) -> float:
        """Policy steps per simulated second (each action runs ``frame_skip`` physics steps)."""
        return 1.0 / (self._env.frame_skip * self._env.model.opt.timestep)

    @property
    def step_count(self) -> int:
        """Steps taken since the last reset."""
        return int(self._env.curr_path_length)

    def state_observation(self) -> np.ndarray:
        """MetaWorld's state vector of the current step (hand, gripper, objects, goal): what its scripted
        policies read. Raises before the first reset."""
        if self._state is None:
            raise RuntimeError("MetaWorldEnv.state_observation: reset the env first")
        return self._state

    def _set_seed(self, seed: int | None) -> None:
        # The placement is drawn from env.np_random at reset (seeded_rand_vec); MetaWorld's seed()
        # needs an integer, so an unseeded env gets a fresh one.
        self._env.seed(int(np.random.SeedSequence().generate_state(1)[0]) if seed is None else int(seed))

    def _start_episode(self) -> bool:
        self._state, _ = self._env.reset()
        self.info = {}
        # MetaWorld evaluates success only on steps; no task starts solved.
        return False

    def _advance(self, action: torch.Tensor) -> tuple[float, bool]:
        # MetaWorld runs mj_forward after its physics steps: the frame and agent_pos are of one state.
        self._state, reward, _, _, self.info = self._env.step(action.numpy().astype(np.float32))
        return float(reward), bool(self.info["success"])

    def _agent_pos(self) -> np.ndarray:
        env = self._env
        return np.concatenate(
            [
                env.get_endeff_pos(),
                env._get_site_pos("rightEndEffector"),
                env._get_site_pos("leftEndEffector"),
            ]
        )

    def render_camera(self) -> TensorDictBase:
        """Renders the camera at the current sim state: ``rgb``, ``depth``, ``intrinsics``, ``cam_to_world``."""
        if self._renderer is None:
            raise RuntimeError("MetaWorldEnv(use_camera=False) has no camera to render")
        model, data = self._env.model, self._env.data
        rgb, depth = self._renderer.render(model, data)
        cam_to_world = np.eye(4)
        cam_to_world[:3, :3] = data.cam_xmat[self._camera_id].reshape(3, 3) @ _GL_TO_CV
        cam_to_world[:3, 3] = data.cam_xpos[self._camera_id]
        return TensorDict(
            {
                RGB: torch.from_numpy(rgb).to(self.device),
                DEPTH: depth.unsqueeze(-1).to(self.device),
                INTRINSICS: self._intrinsics.clone(),
                CAM_TO_WORLD: torch.as_tensor(cam_to_world, dtype=torch.float32, device=self.device),
            },
            batch_size=[],
            device=self.device,
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        renderer, self._renderer = self._renderer, None
        if renderer is not None:
            renderer.close()
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)
