"""The scripted expert as an env transform: its next action written into each observation."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import Transform, TransformedEnv

from dp4rl.envs.experts.base import make_expert
from dp4rl.envs.factory import make_env
from dp4rl.keys import ACTION

__all__ = ["EXPERT_ACTION", "ExpertAction", "expert_env", "follow_expert"]

EXPERT_ACTION = "expert_action"


class ExpertAction(Transform):
    """Writes the scripted expert's action for the current state into every observation; a TorchRL transform.

    An expert reads the simulator state of the env it acts in (:func:`~dp4rl.envs.make_expert`), so as a
    policy it cannot be copied into a collector's worker process, whose env is another one. As a
    transform it is part of the env: each worker's env builds its own expert (at its first reset), and
    the collector's policy is :func:`follow_expert`, which copies ``expert_action`` to ``action``. The
    action for the state at step ``t`` is computed right after the reset or step that produced it,
    which is when the expert as a policy would be called: the rollouts are the same.

    Args:
        task (str): the task whose expert acts (``make_expert(task, env)``, ``env`` the base env).
        out_key (str, optional): where the action goes. Defaults to ``"expert_action"``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from dp4rl.envs import RobosuiteEnv
        >>> env = TransformedEnv(RobosuiteEnv("Lift", use_camera=False, seed=1), ExpertAction("Lift"))
        >>> td = env.rollout(200, follow_expert())
        >>> td["action"].shape[-1], bool(td["next", "success"][-1])
        (7, True)
        >>> env.close()
    """

    def __init__(self, task: str, out_key: str = EXPERT_ACTION) -> None:
        super().__init__(in_keys=[], out_keys=[out_key])
        self.task = task
        self._expert = None

    def _act(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._expert is None:
            self._expert = make_expert(self.task, self.parent.base_env)
        action = self._expert(tensordict.empty()).get(ACTION)
        return tensordict.set(self.out_keys[0], action)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._act(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._act(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_keys[0]] = self.parent.full_action_spec[ACTION].clone()
        return observation_spec


def follow_expert(key: str = EXPERT_ACTION) -> TensorDictModule:
    """The policy of an env with :class:`ExpertAction`: ``action`` is a copy of the expert's (picklable)."""
    return TensorDictModule(nn.Identity(), in_keys=[key], out_keys=[ACTION])


def expert_env(task: str, **kwargs: Any) -> TransformedEnv:
    """``make_env(task, **kwargs)`` with :class:`ExpertAction` appended: an env factory for collector workers
    (picklable as ``functools.partial(expert_env, task, ...)``), whose policy is :func:`follow_expert`."""
    return TransformedEnv(make_env(task, **kwargs), ExpertAction(task))
