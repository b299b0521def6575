"""Turns sampled ``[B, L]`` frame windows into the training batch: observations, action chunk, next frame."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import Transform

from dp4rl.data.storage import FrameStorage, gather_rows, is_row_index
from dp4rl.keys import (
    ACTION,
    ACTION_CHUNK,
    CAM_TO_WORLD,
    DEPTH,
    EPISODE,
    FINAL_FRAME,
    FRAME_INDEX,
    INTRINSICS,
    NEXT,
    NEXT_FRAME_VALID,
    RGB,
)

__all__ = ["SplitWindow", "WindowStorage"]

_NEXT_FRAME_KEYS = (RGB, DEPTH, INTRINSICS, CAM_TO_WORLD)


class SplitWindow(Transform):
    """Splits a ``[B, L]`` window of frames into the ``[B]`` training batch (a replay-buffer transform).

    For a window starting at ``t0`` (see :class:`~dp4rl.data.PaddedWindowSampler`) it writes:

    - each observation key: ``[B, To, ...]``, frames ``t0 .. t0 + To - 1``;
    - ``action_chunk`` ``[B, H, A]``: the actions of frames ``t0 .. t0 + H - 1`` (the action at the
      last observed frame is ``action_chunk[:, To - 1]``);
    - with next-frame keys, the window has ``H + 1`` columns, the last one the sampler's frame
      ``t0 + To`` (``next_offset=To``): ``("next", key)`` ``[B, ...]`` for each next-frame key, the
      frame after the last observation (the world model's future frame), and ``next_frame_valid``
      ``[B]``, false where that column repeats the last observed frame (at an episode's end when
      its final frame was not stored); read from the ``frame_index`` that
      :class:`~dp4rl.data.FrameStorage` adds to every gathered row;
    - ``episode`` ``[B]``.

    Other keys of the window are dropped. It only runs on sampled data (``forward``); it is not an
    environment transform.

    Args:
        n_obs_steps (int): ``To``.
        horizon (int): ``H``, the action chunk length.
        obs_keys (sequence of NestedKey, optional): the observation keys. Defaults to every key of
            the window except ``action``, ``episode``, ``frame_index`` and ``final_frame``.
        next_keys (sequence of NestedKey, optional): keys exposed for frame ``t0 + To``. Defaults to
            those of ``rgb``, ``depth``, ``intrinsics``, ``cam_to_world`` that the window holds; pass
            ``()`` for none.
        action_key (NestedKey, optional): Defaults to ``"action"``.
        episode_key (NestedKey, optional): Defaults to ``"episode"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> window = TensorDict(  # frames 0, 1, 2, 2 and, as the next frame, 2 again: the episode ended
        ...     agent_pos=torch.rand(1, 5, 9), action=torch.rand(1, 5, 7), rgb=torch.zeros(1, 5, 2, 2, 3),
        ...     episode=torch.zeros(1, 5, dtype=torch.long), frame_index=torch.tensor([[0, 1, 2, 2, 2]]),
        ...     batch_size=[1, 5])
        >>> batch = SplitWindow(n_obs_steps=2, horizon=4)(window)
        >>> batch["agent_pos"].shape, batch["action_chunk"].shape, batch["next", "rgb"].shape
        (torch.Size([1, 2, 9]), torch.Size([1, 4, 7]), torch.Size([1, 2, 2, 3]))
        >>> batch["next_frame_valid"]  # frame 2 is right after frame 1, the last observed
        tensor([True])
    """

    #: The keys exposed for frame ``t0 + To`` by default, those of them the window holds.
    next_frame_keys = _NEXT_FRAME_KEYS

    def __init__(
        self,
        n_obs_steps: int,
        horizon: int,
        *,
        obs_keys: Sequence[NestedKey] | None = None,
        next_keys: Sequence[NestedKey] | None = None,
        action_key: NestedKey = ACTION,
        episode_key: NestedKey = EPISODE,
    ) -> None:
        if not 1 <= n_obs_steps <= horizon:
            raise ValueError(
                f"SplitWindow: need 1 <= n_obs_steps <= horizon, got {n_obs_steps} and {horizon}"
            )
        super().__init__(in_keys=[], out_keys=[ACTION_CHUNK, episode_key, NEXT_FRAME_VALID])
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon
        self.obs_keys = None if obs_keys is None else list(obs_keys)
        self.next_keys = None if next_keys is None else list(next_keys)
        self.action_key = action_key
        self.episode_key = episode_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"SplitWindow: expected a [B, L] window of frames, got batch {list(tensordict.shape)}"
            )
        return self.split(
            lambda key, columns: tensordict.get(key)[:, columns],
            tensordict.shape,
            list(tensordict.keys()),
            device=tensordict.device,
        )

    def split(
        self,
        read: Callable[[NestedKey, int | slice], Any],
        shape: Sequence[int],
        keys: Sequence[NestedKey],
        *,
        device: torch.device | None = None,
    ) -> TensorDict:
        """The training batch of a ``[B, L]`` window read leaf by leaf, only the columns it keeps.

        Args:
            read (callable): ``read(key, columns)`` -> the window's ``key`` at ``columns`` (an int or
                a slice of the ``L`` columns), ``[B, ...]`` or ``[B, len(columns), ...]``.
            shape (sequence of int): ``(B, L)``.
            keys (sequence of NestedKey): the window's keys (``frame_index`` among them for next frames).
            device (torch.device, optional): the batch's device.
        """
        batch, length = shape
        next_keys = self._next_keys(keys)
        needed = self.horizon + bool(next_keys)
        if length != needed:
            raise ValueError(
                f"SplitWindow: windows of {length} frames, need {needed} (horizon={self.horizon}"
                f"{', plus the next frame' if next_keys else ''})"
            )
        observed = slice(0, self.n_obs_steps)
        out = TensorDict(
            {key: read(key, observed) for key in self._obs_keys(keys)}, batch_size=[batch], device=device
        )
        out.set(ACTION_CHUNK, read(self.action_key, slice(0, self.horizon)))
        if next_keys:
            for key in next_keys:
                out.set((NEXT, *((key,) if isinstance(key, str) else key)), read(key, -1))
            if FRAME_INDEX not in keys:
                raise KeyError(
                    f"SplitWindow: next-frame windows need {FRAME_INDEX!r} to tell a stored next frame from "
                    "a padded one (FrameStorage adds it)"
                )
            last_observed, following = read(FRAME_INDEX, self.n_obs_steps - 1), read(FRAME_INDEX, -1)
            out.set(NEXT_FRAME_VALID, following == last_observed + 1)
        out.set(self.episode_key, read(self.episode_key, 0))
        return out

    def _obs_keys(self, keys: Sequence[NestedKey]) -> list[NestedKey]:
        if self.obs_keys is not None:
            return self.obs_keys
        ignored = (self.action_key, self.episode_key, FRAME_INDEX, FINAL_FRAME)
        return [key for key in keys if key not in ignored]

    def _next_keys(self, keys: Sequence[NestedKey]) -> list[NestedKey]:
        if self.next_keys is not None:
            return self.next_keys
        return [key for key in _NEXT_FRAME_KEYS if key in keys]


class WindowStorage(FrameStorage):
    """A :class:`~dp4rl.data.FrameStorage` whose gather of ``[B, L]`` windows is the training batch.

    ``get`` with the ``[B, L]`` frame indices of :class:`~dp4rl.data.PaddedWindowSampler` returns what
    ``split(FrameStorage.get(windows))`` returns, but gathers only what the batch keeps: the ``To``
    observed columns of each observation key, the ``H`` actions, the next-frame keys' last column, and
    of the observation keys only those ``split`` names. A replay buffer over it needs no
    ``SplitWindow`` transform. Gathering whole ``L = H + 1`` windows to keep ``To = 2`` of their
    columns copied ~2.5x the bytes (84x84 RGB-D, per-pixel clouds and voxel grids). Any other index
    (int, slice, a 1D tensor) behaves as in ``FrameStorage``.

    Args:
        storage (TensorDictBase): the frames, batch ``[N]``.
        split (SplitWindow): how the gathered windows become the batch.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frames = TensorDict(agent_pos=torch.arange(6.0).view(6, 1), action=torch.arange(6.0).view(6, 1),
        ...                     episode=torch.zeros(6, dtype=torch.long), batch_size=[6])
        >>> storage = WindowStorage(frames, SplitWindow(n_obs_steps=2, horizon=3))
        >>> batch = storage.get(torch.tensor([[0, 1, 2], [3, 4, 5]]))
        >>> batch["agent_pos"].flatten().tolist(), batch["action_chunk"].shape
        ([0.0, 1.0, 3.0, 4.0], torch.Size([2, 3, 1]))
    """

    def __init__(self, storage: TensorDictBase, split: SplitWindow) -> None:
        super().__init__(storage)
        self.split = split

    def get(self, index):
        if not is_row_index(index) or index.dim() != 2:
            return super().get(index)
        frames = self._frames(index)

        def read(key: NestedKey, columns: int | slice):
            rows = index[:, columns]
            if key == FRAME_INDEX:
                return rows.long()
            value = frames.get(key)
            if isinstance(value, TensorDictBase):
                return value.apply(lambda leaf: gather_rows(leaf, rows), batch_size=rows.shape)
            return gather_rows(value, rows)

        return self.split.split(read, index.shape, [*frames.keys(), FRAME_INDEX], device=frames.device)
