"""The training view of a demo dataset: a replay buffer of padded windows split into training batches."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer
from torchrl.envs import Compose, Transform
from tqdm import tqdm

from dp4rl.checks import check_horizon
from dp4rl.data.sampler import PaddedWindowSampler
from dp4rl.data.storage import DemoDataset
from dp4rl.data.window import SplitWindow, WindowStorage
from dp4rl.keys import ACTION, EPISODE, FINAL_FRAME

__all__ = ["load_demo_buffer"]


def load_demo_buffer(
    dataset: DemoDataset | str | os.PathLike,
    *,
    horizon: int = 4,
    n_obs_steps: int = 2,
    n_action_steps: int = 3,
    batch_size: int = 32,
    transforms: Sequence[Transform] = (),
    precompute: bool = False,
    next_frame: bool = True,
    obs_keys: Sequence[NestedKey] | None = None,
    generator: torch.Generator | None = None,
) -> ReplayBuffer:
    """A :class:`~torchrl.data.ReplayBuffer` whose ``sample()`` is a training batch of ``batch_size`` windows.

    The batch follows the training-batch contract: observation keys ``[B, To, ...]``,
    ``action_chunk`` ``[B, H, A]``, ``("next", rgb | depth | intrinsics | cam_to_world)`` ``[B, ...]``
    and ``next_frame_valid`` ``[B]`` (frame ``t0 + To``, when ``next_frame`` and the dataset has
    cameras; it is the stored final frame after an episode's last action where collection kept one,
    and flagged invalid where it is only the last frame repeated) and ``episode`` ``[B]``.
    Windows are padded at episode edges by repeating the first/last frame, with
    ``pad_before = n_obs_steps - 1`` and ``pad_after = n_action_steps - 1`` (Diffusion Policy's
    convention). ``transforms`` run after the split, on ``[B, To, ...]`` observations, e.g.
    ``DepthToPointCloud``, ``CropPointCloud``, ``Voxelize``.

    Args:
        dataset (DemoDataset or path): the demo dataset (or its folder).
        horizon (int, optional): ``H``. Defaults to 4.
        n_obs_steps (int, optional): ``To``. Defaults to 2.
        n_action_steps (int, optional): ``Ta``, the actions executed per prediction; needs
            ``To - 1 + Ta <= H``. Defaults to 3.
        batch_size (int, optional): windows per batch. Defaults to 32.
        transforms (sequence of Transform, optional): sample-time transforms. Defaults to none.
        precompute (bool, optional): run ``transforms`` once over every stored frame when the buffer
            is built, and keep what they add in memory, instead of on every sampled window: a sample
            is then only a gather (as DP3 stores its point clouds). The transforms must work frame by
            frame, as dp4rl's observation transforms do; a batch is the same either way. Memory is
            what they add for all frames: ~0.25 MB a frame for 84x84 cropped points and a 16^3 voxel
            grid (0.4 GB for 40 Lift demos), but 40 MB a frame for a 100^3 grid. Defaults to ``False``.
        next_frame (bool, optional): expose frame ``t0 + To`` under ``"next"``. Defaults to ``True``.
        obs_keys (sequence of NestedKey, optional): the observation keys the batch needs (e.g. a loss's
            ``in_keys``); the stored keys that sample-time ``transforms`` read are gathered too, the
            rest are not (a DP3 batch skips the images). Keys the frames do not hold (made later by
            an encoder) are passed over. Defaults to every stored key.
        generator (torch.Generator, optional): makes the window draws reproducible.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from dp4rl.data import DemoWriter
        >>> root = tempfile.mkdtemp()
        >>> writer = DemoWriter(root, {"task": "toy"})
        >>> writer.commit(TensorDict(agent_pos=torch.rand(10, 9), action=torch.rand(10, 7), batch_size=[10]))
        >>> batch = load_demo_buffer(root, batch_size=8).sample()
        >>> batch["agent_pos"].shape, batch["action_chunk"].shape
        (torch.Size([8, 2, 9]), torch.Size([8, 4, 7]))
    """
    check_horizon(horizon, n_obs_steps, n_action_steps, where="load_demo_buffer")
    dataset = dataset if isinstance(dataset, DemoDataset) else DemoDataset(dataset)
    next_frame = next_frame and any(key in dataset.frames.keys() for key in SplitWindow.next_frame_keys)
    sampler = PaddedWindowSampler(
        horizon,
        pad_before=n_obs_steps - 1,
        pad_after=n_action_steps - 1,
        next_offset=n_obs_steps if next_frame else None,
    )
    frames = dataset.frames
    if precompute and transforms:
        frames, transforms = _precompute(frames, Compose(*transforms)), ()
    split = SplitWindow(
        n_obs_steps,
        horizon,
        obs_keys=None if obs_keys is None else _gathered_keys(frames, obs_keys, transforms),
        next_keys=None if next_frame else (),
    )
    # The storage splits each window as it gathers it: only the columns the batch keeps are copied.
    return ReplayBuffer(
        storage=WindowStorage(frames, split),
        sampler=sampler,
        batch_size=batch_size,
        transform=Compose(*transforms),
        generator=generator,
    )


def _gathered_keys(
    frames: TensorDictBase, obs_keys: Sequence[NestedKey], transforms: Sequence[Transform]
) -> list[NestedKey]:
    """The stored observation keys among ``obs_keys`` and the ``transforms``' inputs."""
    wanted = {*obs_keys, *(key for transform in transforms for key in transform.in_keys)}
    not_observations = (ACTION, EPISODE, FINAL_FRAME)
    return [key for key in frames.keys() if key in wanted and key not in not_observations]


def _precompute(frames: TensorDictBase, transform: Transform, chunk: int = 256) -> TensorDictBase:
    """``frames`` (left memory-mapped) with what ``transform`` adds to them, computed once, in memory."""
    stored = set(frames.keys(True, True))
    added = []
    for start in tqdm(range(0, len(frames), chunk), desc="precompute transforms", unit="chunk", leave=False):
        out = transform(frames[start : start + chunk].clone())
        added.append(out.select(*(key for key in out.keys(True, True) if key not in stored)))
    return frames.clone(recurse=False).unlock_().update(torch.cat(added))
