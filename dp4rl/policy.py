"""A policy as a self-describing object: its spec, its modules, its observation transforms, ``load_policy``.

:class:`PolicySpec` says everything needed to rebuild a policy except its weights: the encoder (a name
of ``dp4rl.modules.encoders.ENCODERS`` and the flat keywords it was built with), the 1D UNet, the
horizon terms, and the observation transforms (crop box, point count, voxel size, point colours, the
image size it was trained on). :func:`make_policy` builds a :class:`Policy` from it; the recipe saves
``spec.to_dict()`` and the EMA weights in every checkpoint, and :func:`load_policy` turns such a
checkpoint into one TensorDict module, :class:`TrainedPolicy`, that maps raw camera observations to the
next action, for use in one's own loop.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import Compose, ExcludeTransform, Transform

from dp4rl import keys
from dp4rl.checks import check_horizon
from dp4rl.modules.diffusion import (
    ConditionalUnet1D,
    DiffusionActor,
    Normalizer,
    make_env_policy,
    make_env_transform,
)
from dp4rl.modules.encoders import make_observation_encoder
from dp4rl.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample, Voxelize
from dp4rl.utils.checkpoint import load_checkpoint
from dp4rl.utils.ema import EMA

__all__ = [
    "EVENT_DIMS",
    "Policy",
    "PolicySpec",
    "TrainedPolicy",
    "env_transform",
    "load_policy",
    "make_policy",
    "observation_transforms",
]

#: Per-frame observation keys a policy can read, with their number of event dims (for the frame history).
EVENT_DIMS: dict[str, int] = {keys.POINT_CLOUD: 2, keys.VOXEL_GRID: 4, keys.AGENT_POS: 1, keys.RGB: 3}


@dataclass(frozen=True)
class PolicySpec:
    """What a policy is, weights aside: enough to rebuild its modules and its observation transforms.

    Every field is a plain Python value, so ``to_dict()`` goes into a checkpoint that loads with
    ``torch.load(weights_only=True)``.

    Args:
        encoder (str): the ``ENCODERS`` entry (``"dp4"``, ``"dp3"``, ``"dp"``, ...).
        encoder_kwargs (mapping): the keywords ``make_observation_encoder`` is called with, besides
            ``n_obs_steps``; passed through as they are (e.g. ``state_dim``, ``point_bounds``,
            ``voxel_resolution``).
        state_dim (int): ``S``, the width of ``agent_pos``.
        action_dim (int): ``A``.
        bounds ((float, float, float), (float, float, float)): the crop box in world metres.
        image_size ((int, int)): ``(H, W)`` of the camera images the policy was trained on.
        num_points (int): ``N``, points kept by farthest point sampling.
        unet_kwargs (mapping, optional): keywords of ``ConditionalUnet1D`` besides its two dims.
        voxel_resolution (int, optional): ``V`` of the voxel grid, for encoders that read one.
        point_colors (bool, optional): ``[N, 6]`` xyz + rgb point clouds instead of ``[N, 3]``.
        voxel_bounds (box, optional): the box of the voxel grid, built from the whole (uncropped)
            cloud, as the paper's global grid; ``None`` (default): the crop box, from the cropped cloud.
        horizon, n_obs_steps, n_action_steps (int, optional): H, To, Ta. Default to 4, 2, 3.
        num_inference_steps (int, optional): DDIM steps per chunk. Defaults to 10.

    Examples:
        >>> spec = PolicySpec("dp3", {"state_dim": 9}, state_dim=9, action_dim=7,
        ...                   bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)), image_size=(84, 84), num_points=64)
        >>> PolicySpec.from_dict(spec.to_dict()) == spec
        True
        >>> PolicySpec.from_dict({"encoder": "dp3"})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: PolicySpec: missing fields ['action_dim', 'bounds', ...]
    """

    encoder: str
    encoder_kwargs: Mapping[str, Any]
    state_dim: int
    action_dim: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    image_size: tuple[int, int]
    num_points: int
    unet_kwargs: Mapping[str, Any] = field(default_factory=dict)
    voxel_resolution: int | None = None
    point_colors: bool = False
    voxel_bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    horizon: int = 4
    n_obs_steps: int = 2
    n_action_steps: int = 3
    num_inference_steps: int = 10

    def __post_init__(self) -> None:
        check_horizon(self.horizon, self.n_obs_steps, self.n_action_steps, where="PolicySpec")
        object.__setattr__(self, "bounds", _box("bounds", self.bounds))
        if self.voxel_bounds is not None:
            object.__setattr__(self, "voxel_bounds", _box("voxel_bounds", self.voxel_bounds))
        size = (
            (self.image_size, self.image_size) if isinstance(self.image_size, int) else tuple(self.image_size)
        )
        # Frozen: normalise through object.__setattr__ so that equal specs compare equal.
        object.__setattr__(self, "image_size", tuple(int(s) for s in size))
        object.__setattr__(self, "encoder_kwargs", dict(self.encoder_kwargs))
        object.__setattr__(self, "unet_kwargs", dict(self.unet_kwargs))

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain containers (what the recipe stores under a checkpoint's ``"policy"``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PolicySpec:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming missing or unknown fields."""
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
        unknown, missing = sorted(set(values) - names), sorted(required - set(values))
        if unknown or missing:
            raise ValueError(f"PolicySpec: missing fields {missing}, unknown fields {unknown}")
        return cls(**values)

    def observation_transforms(self, needed: Sequence[NestedKey]) -> list[Transform]:
        """:func:`observation_transforms` with this spec's boxes, point count, voxel size and colours."""
        return observation_transforms(
            needed,
            bounds=self.bounds,
            num_points=self.num_points,
            voxel_resolution=self.voxel_resolution,
            point_colors=self.point_colors,
            voxel_bounds=self.voxel_bounds,
        )


def _box(name: str, box) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    low, high = (tuple(float(v) for v in corner) for corner in box)
    if len(low) != 3 or len(high) != 3 or not all(a < b for a, b in zip(low, high, strict=True)):
        raise ValueError(f"PolicySpec: {name} must be ((xmin, ymin, zmin), (xmax, ymax, zmax)), got {box}")
    return low, high


def observation_transforms(
    needed: Sequence[NestedKey],
    *,
    bounds: Sequence[Sequence[float]],
    num_points: int,
    voxel_resolution: int | None = None,
    point_colors: bool = False,
    voxel_bounds: Sequence[Sequence[float]] | None = None,
) -> list[Transform]:
    """Per-frame transforms that make the ``needed`` keys from an RGB-D frame.

    Depth -> world points -> crop to ``bounds`` -> the FPS ``point_cloud`` (``num_points``, xyz or
    xyz + rgb) and/or the ``voxel_grid`` (``voxel_resolution``); none when ``needed`` asks for no
    point key (``rgb`` and ``agent_pos`` are observed as they are).

    With ``voxel_bounds`` (the paper's full view) the grid is built over that box from the whole
    cloud, before any crop, and ``point_mask`` stays whole (the world model then draws its Gaussians
    from everything seen); the crop to ``bounds`` goes to ``workspace_mask``, which only the FPS reads.

    Examples:
        >>> box = ((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3))
        >>> [type(t).__name__ for t in observation_transforms(["voxel_grid"], bounds=box, num_points=64, voxel_resolution=8)]
        ['DepthToPointCloud', 'CropPointCloud', 'Voxelize']
        >>> observation_transforms(["rgb", "agent_pos"], bounds=box, num_points=64)
        []
        >>> view = ((-2.0, -1.0, 0.0), (0.5, 1.0, 1.5))
        >>> full = observation_transforms(["point_cloud", "voxel_grid"], bounds=box, num_points=64,
        ...                               voxel_resolution=8, voxel_bounds=view)
        >>> [type(t).__name__ for t in full], full[-1].in_keys
        (['DepthToPointCloud', 'Voxelize', 'CropPointCloud', 'FarthestPointSample'], ['points', 'workspace_mask'])
    """
    needed = set(needed)
    if not needed & {keys.POINTS, keys.POINT_CLOUD, keys.VOXEL_GRID}:
        return []
    if keys.VOXEL_GRID in needed and voxel_resolution is None:
        raise ValueError("observation_transforms: 'voxel_grid' is needed but voxel_resolution is None")
    if voxel_bounds is not None:
        transforms: list[Transform] = [DepthToPointCloud()]
        if keys.VOXEL_GRID in needed:
            transforms.append(Voxelize(voxel_bounds, voxel_resolution))
        if keys.POINT_CLOUD in needed:
            mask = (keys.POINTS, keys.WORKSPACE_MASK)
            in_keys = (*mask, keys.COLORS) if point_colors else mask
            transforms += [
                CropPointCloud(bounds, out_keys=[keys.WORKSPACE_MASK]),
                FarthestPointSample(num_points, include_colors=point_colors, in_keys=in_keys),
            ]
        return transforms
    transforms = [DepthToPointCloud(), CropPointCloud(bounds)]
    if keys.POINT_CLOUD in needed:
        transforms.append(FarthestPointSample(num_points, include_colors=point_colors))
    if keys.VOXEL_GRID in needed:
        transforms.append(Voxelize(bounds, voxel_resolution))
    return transforms


def env_transform(spec: PolicySpec, observation_keys: Sequence[str]) -> Compose:
    """What to append to an env of raw frames so that a policy reading ``observation_keys`` can act in it.

    ``spec``'s :func:`observation_transforms`, dropping the per-pixel points they make on the way, then
    the frame history of :func:`~dp4rl.modules.diffusion.make_env_transform` (``To`` stacked frames).
    """
    transforms = spec.observation_transforms(observation_keys)
    if transforms:
        made = {key for transform in transforms for key in transform.out_keys}
        per_pixel = [
            key for key in (keys.POINTS, keys.COLORS, keys.POINT_MASK, keys.WORKSPACE_MASK) if key in made
        ]
        transforms.append(ExcludeTransform(*per_pixel))
    history = make_env_transform(spec.n_obs_steps, {key: EVENT_DIMS[key] for key in observation_keys})
    # torchrl 0.14 cannot reset a Compose whose first transform is itself a Compose (IndexError).
    return Compose(*transforms, *history)


@dataclass
class Policy:
    """What is trained and evaluated: the observation encoder (state normalization first) and the actor.

    Attributes:
        spec (PolicySpec): how it was built.
        encoder (TensorDictSequential): ``agent_pos`` normalizer, then the observation encoder; reads
            ``[..., To, ...]`` observations, writes ``condition``.
        actor (DiffusionActor): ``condition`` -> ``action_chunk [..., H, A]``, ``action [..., Ta, A]``.

    Examples:
        >>> spec = PolicySpec("dp3", {"state_dim": 9}, state_dim=9, action_dim=7,
        ...                   bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)), image_size=(32, 32), num_points=64,
        ...                   unet_kwargs={"down_dims": (16, 32)})
        >>> policy = make_policy(spec)
        >>> policy.observation_keys
        ['agent_pos', 'point_cloud']
        >>> [type(t).__name__ for t in policy.env_transform()]  # doctest: +NORMALIZE_WHITESPACE
        ['DepthToPointCloud', 'CropPointCloud', 'FarthestPointSample', 'ExcludeTransform', 'InitTracker',
         'UnsqueezeTransform', 'CatFrames', 'UnsqueezeTransform', 'CatFrames']
    """

    spec: PolicySpec
    encoder: TensorDictSequential
    actor: DiffusionActor

    def modules(self) -> nn.ModuleDict:
        """Encoder and actor as one module (what the EMA averages and the optimizer trains)."""
        return nn.ModuleDict({"encoder": self.encoder, "actor": self.actor})

    @property
    def observation_keys(self) -> list[str]:
        """The per-frame observation keys the encoder reads (``agent_pos``, ``point_cloud``, ...)."""
        return [key for key in self.encoder.in_keys if key in EVENT_DIMS]

    def frame_transforms(self) -> list[Transform]:
        """The transforms that make :attr:`observation_keys` from one RGB-D frame."""
        return self.spec.observation_transforms(self.observation_keys)

    def env_transform(self) -> Compose:
        """What to append to an env of raw frames so that :meth:`env_actor` can act in it (:func:`env_transform`)."""
        return env_transform(self.spec, self.observation_keys)

    def env_actor(self) -> TensorDictModuleBase:
        """Encoder + actor for an env with :meth:`env_transform`: a chunk every ``Ta`` steps, one action a step."""
        return make_env_policy(self.encoder, self.actor)

    def to(self, device: torch.device | str) -> Policy:
        """Moves the encoder and the actor to ``device``; returns ``self``."""
        self.encoder.to(device)
        self.actor.to(device)
        return self

    @classmethod
    def from_checkpoint(cls, state: Mapping[str, Any], device: torch.device | str | None = None) -> Policy:
        """The policy of a recipe checkpoint (already loaded), with its EMA weights, on ``device``.

        Raises:
            ValueError: if ``state`` has no ``"policy"`` spec or no ``"ema"`` weights.
        """
        missing = [name for name in ("policy", "ema") if name not in state]
        if missing:
            raise ValueError(
                f"checkpoint: no {missing} entry (found {sorted(state)}); a policy checkpoint holds the "
                "'policy' spec and the 'ema' weights (recipes/dp4_robosuite.py writes them)"
            )
        policy = make_policy(PolicySpec.from_dict(state["policy"]))
        ema = EMA(policy.modules())
        ema.load_state_dict(state["ema"])
        device = _default_device() if device is None else torch.device(device)
        return cls(policy.spec, ema.module["encoder"], ema.module["actor"]).to(device)


def make_policy(
    spec: PolicySpec, *, states: torch.Tensor | None = None, actions: torch.Tensor | None = None
) -> Policy:
    """Builds the encoder and the DDIM actor of ``spec``, with normalizers fitted on the data given.

    Args:
        spec (PolicySpec): what to build.

    Keyword Args:
        states (torch.Tensor, optional): ``agent_pos [..., S]`` of the training data, to fit the state
            normalizer; unfitted (identity) when omitted, e.g. before loading weights.
        actions (torch.Tensor, optional): ``action [..., A]`` likewise, for the action normalizer.

    Examples:
        >>> import torch
        >>> spec = PolicySpec("dp", {"state_dim": 9}, state_dim=9, action_dim=7,
        ...                   bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)), image_size=(32, 32), num_points=64,
        ...                   unet_kwargs={"down_dims": (16, 32)})
        >>> policy = make_policy(spec, actions=torch.rand(100, 7))
        >>> policy.observation_keys, policy.actor.horizon
        (['agent_pos', 'rgb'], 4)
    """
    state_normalizer = Normalizer(spec.state_dim)
    action_normalizer = Normalizer(spec.action_dim)
    if states is not None:
        state_normalizer.fit(states.float())
    if actions is not None:
        action_normalizer.fit(actions.float())
    observation_encoder = make_observation_encoder(
        spec.encoder, n_obs_steps=spec.n_obs_steps, **spec.encoder_kwargs
    )
    encoder = TensorDictSequential(
        TensorDictModule(state_normalizer, in_keys=[keys.AGENT_POS], out_keys=[keys.AGENT_POS]),
        observation_encoder,
    )
    unet = ConditionalUnet1D(spec.action_dim, observation_encoder.condition_dim, **spec.unet_kwargs)
    actor = DiffusionActor(
        unet,
        action_normalizer=action_normalizer,
        horizon=spec.horizon,
        n_obs_steps=spec.n_obs_steps,
        n_action_steps=spec.n_action_steps,
        num_inference_steps=spec.num_inference_steps,
    )
    return Policy(spec, encoder, actor)


class TrainedPolicy(TensorDictModuleBase):
    """A policy that maps one raw camera observation per call to the action to execute now.

    Inside, in order: the policy's observation transforms (depth -> world points -> crop -> FPS /
    voxels), the history of the last ``To`` frames, the state normalization, the encoder, the DDIM
    actor and the action denormalization. As in the recipe's evaluation, a chunk is sampled at the
    first call after :meth:`reset` and then every ``Ta`` calls, and its executed actions are returned
    one per call; the history starts as ``To`` copies of the first frame (the training windows' edge
    padding). The same observations and the same ``generator`` give the same actions as the recipe's
    evaluation of the same checkpoint (tested).

    Reads (unbatched, or with leading batch dims ``[B]`` shared by every call until :meth:`reset`):
    ``rgb`` uint8 ``[H, W, 3]``, ``depth`` float32 metres ``[H, W, 1]`` (camera z), ``intrinsics``
    ``[3, 3]`` (OpenCV pinhole), ``cam_to_world`` ``[4, 4]`` (OpenCV axes: x right, y down, z forward),
    ``agent_pos`` ``[S]``; only the keys the encoder needs (see :attr:`in_keys`), and optionally
    ``is_init`` bool ``[1]``: ``True`` restarts that row's history and chunk (a new episode).
    Writes ``action`` ``[A]`` in robosuite's units (OSC_POSE deltas and gripper for the recipe).

    Args:
        policy (Policy): e.g. ``Policy.from_checkpoint(state)``; :func:`load_policy` builds one.

    Attributes:
        policy (Policy): the modules and the spec.
        generator (torch.Generator or None): the actor's noise source; set it for repeatable actions
            (a generator of the policy's device: ``torch.Generator(device="cuda")`` on a GPU).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> spec = PolicySpec("dp", {"state_dim": 9}, state_dim=9, action_dim=7,
        ...                   bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)), image_size=(32, 32), num_points=64,
        ...                   unet_kwargs={"down_dims": (16, 32)})
        >>> trained = TrainedPolicy(make_policy(spec))
        >>> trained.in_keys
        ['agent_pos', 'rgb']
        >>> obs = TensorDict(rgb=torch.zeros(32, 32, 3, dtype=torch.uint8), agent_pos=torch.zeros(9))
        >>> trained(obs)["action"].shape
        torch.Size([7])
    """

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy
        # Registered as sub-modules, so that .to() moves the networks and the transforms' boxes together.
        self.env_actor = policy.env_actor().eval()
        self.transforms = nn.ModuleList(policy.frame_transforms()).to(self.device)
        made = {key for t in self.transforms for key in t.out_keys}
        read = [key for t in self.transforms for key in t.in_keys] + policy.observation_keys
        self.in_keys = list(dict.fromkeys(key for key in read if key not in made))
        self.out_keys = [keys.ACTION]
        inner = {*policy.encoder.out_keys, *policy.actor.out_keys}
        # What the chunk replay carries from one step to the next (the cached chunk and its step counter).
        self._carried = [key for key in self.env_actor.out_keys if key not in inner]
        self._history: TensorDictBase | None = None
        self._state: TensorDictBase | None = None

    @property
    def generator(self) -> torch.Generator | None:
        return self.policy.actor.generator

    @generator.setter
    def generator(self, value: torch.Generator | None) -> None:
        self.policy.actor.generator = value

    @property
    def device(self) -> torch.device:
        return next(self.env_actor.parameters()).device

    def reset(self) -> None:
        """Forgets the frame history and the current chunk: the next call starts an episode."""
        self._history = self._state = None

    @torch.inference_mode()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [key for key in self.in_keys if key not in tensordict.keys()]
        if missing:
            raise KeyError(
                f"TrainedPolicy: missing observation keys {missing}; it reads {self.in_keys} "
                f"(got {sorted(tensordict.keys())})"
            )
        frame = tensordict.select(*self.in_keys).to(self.device)
        for transform in self.transforms:
            frame = transform(frame)
        frame = frame.select(*self.policy.observation_keys)
        is_init = tensordict.get(keys.IS_INIT, None)
        if is_init is None or self._history is None:  # the first call after reset() starts every row
            is_init = torch.full((*frame.batch_size, 1), self._history is None, dtype=torch.bool)
        is_init = is_init.to(self.device, torch.bool)
        if self._history is not None and self._history.batch_size != frame.batch_size:
            raise ValueError(
                f"TrainedPolicy: batch shape {list(frame.batch_size)} after {list(self._history.batch_size)}; "
                "call reset() before changing the batch"
            )
        self._history = self._push(frame, is_init)
        step = self._history.clone(False).set(keys.IS_INIT, is_init)
        if self._state is not None:
            step.update(self._state)
        step = self.env_actor(step)
        self._state = step.select(*self._carried)
        action = step.get(keys.ACTION)
        return tensordict.set(
            keys.ACTION, action if tensordict.device is None else action.to(tensordict.device)
        )

    def _push(self, frame: TensorDictBase, is_init: torch.Tensor) -> TensorDictBase:
        """The history with ``frame`` appended as its newest step; rows starting over hold ``To`` copies of it."""
        to = self.policy.spec.n_obs_steps
        history = frame.empty()
        for key, value in frame.items():
            axis = value.ndim - EVENT_DIMS[key]  # the frame axis sits just before the event dims
            newest = value.unsqueeze(axis)
            repeated = newest.expand(*value.shape[:axis], to, *value.shape[axis:])
            if self._history is None:
                history.set(key, repeated.clone())
                continue
            shifted = torch.cat((self._history.get(key).narrow(axis, 1, to - 1), newest), dim=axis)
            restart = is_init.reshape(*is_init.shape[:-1], *([1] * (1 + EVENT_DIMS[key])))
            history.set(key, torch.where(restart, repeated, shifted))
        return history


def load_policy(checkpoint: str | os.PathLike, device: torch.device | str | None = None) -> TrainedPolicy:
    """The trained policy of a recipe checkpoint as one TensorDict module (see :class:`TrainedPolicy`).

    Args:
        checkpoint (path): a ``.pt`` written by ``recipes/dp4_robosuite.py`` (``checkpoints/last.pt``,
            ``best.pt`` or ``step<N>.pt``): it holds the policy's spec and its EMA weights, which are
            used; normalizers included.
        device (torch.device or str, optional): where the policy runs. Defaults to CUDA when
            available, else CPU.

    Raises:
        FileNotFoundError: if there is no file at ``checkpoint``.
        ValueError: if the file is not a policy checkpoint (no spec or no EMA weights).

    Examples:
        >>> import tempfile, torch
        >>> from dp4rl.utils.checkpoint import save_checkpoint
        >>> from dp4rl.utils import EMA
        >>> spec = PolicySpec("dp", {"state_dim": 9}, state_dim=9, action_dim=7,
        ...                   bounds=((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3)), image_size=(32, 32), num_points=64,
        ...                   unet_kwargs={"down_dims": (16, 32)})
        >>> ema = EMA(make_policy(spec).modules())
        >>> path = save_checkpoint(f"{tempfile.mkdtemp()}/best.pt", {"policy": spec.to_dict(), "ema": ema.state_dict()})
        >>> policy = load_policy(path, device="cpu")
        >>> policy.in_keys, policy.device
        (['agent_pos', 'rgb'], device(type='cpu'))
    """
    return TrainedPolicy(Policy.from_checkpoint(load_checkpoint(checkpoint), device))


def _default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
