"""Seeded episodes through TorchRL collectors: episode ``seed + i`` is the same whichever process runs it.

An episode is reproducible when all that is random in it comes from its own seed: the env's reset (the
objects a task draws, their placement, the robot's joint noise) and, for a diffusion policy, the sampling
noise. Three pieces make that hold under TorchRL's collectors, which reset an env themselves as soon as
an episode ends:

- :class:`SeedEpisodes`, an env transform, seeds every reset: the ``k``-th episode of the env gets
  ``seed + k``, or, with a counter shared by worker processes, the next unclaimed number; every step
  carries that seed under ``episode_seed``;
- :class:`EpisodeNoise` wraps a policy and restarts its sampler's generator from ``episode_seed`` at the
  first step of each episode;
- :func:`seeded_episodes` runs episodes ``seed, seed + 1, ...`` with a :class:`~torchrl.collectors.Collector`
  (one process) or a :class:`~torchrl.collectors.MultiAsyncCollector` (worker processes, each with its
  own env and its own copy of the policy) and yields them whole, in seed order.

Demo collection (:func:`dp4rl.data.collect_demos`) and the recipe's evaluation run through
:func:`seeded_episodes`.
"""

from __future__ import annotations

import functools
import multiprocessing
import queue
import threading
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector, MultiAsyncCollector
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, Transform, TransformedEnv

from dp4rl.keys import EPISODE_SEED, IS_INIT, NEXT

__all__ = ["EpisodeNoise", "SeedEpisodes", "seeded_episodes"]

# What the collector adds to each step, and drops from what seeded_episodes yields.
_COLLECTOR = "collector"


class SeedEpisodes(Transform):
    """Seeds each reset of an env: episode ``k`` (counted from 0) is seeded ``seed + k``; a TorchRL transform.

    Before every reset it calls ``set_seed`` of the env it is appended to, with the next episode's seed,
    and it writes that seed, int64 ``[1]``, under ``episode_seed`` at the reset and at every step, so a
    rollout says which episode it is. ``k`` counts this transform's resets; with ``counter``, it is the
    next number of a counter shared by processes (each number is claimed once, by whichever process
    resets first), which is how the workers of :func:`seeded_episodes` share out the episodes.

    The env must be unbatched (one episode at a time).

    Args:
        seed (int): the seed of the first episode.
        counter (multiprocessing.Value, optional): a shared int64 (``Value("q", 0)``) holding the next
            episode's number; ``None`` (default) counts this transform's own resets.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from dp4rl.envs import RobosuiteEnv
        >>> env = TransformedEnv(RobosuiteEnv("Door", use_camera=False), SeedEpisodes(10))
        >>> [int(env.reset()["episode_seed"]) for _ in range(3)]
        [10, 11, 12]
        >>> int(env.rand_step(env.reset())["next", "episode_seed"])
        13
        >>> env.close()
    """

    def __init__(self, seed: int, counter=None) -> None:
        super().__init__(in_keys=[], out_keys=[EPISODE_SEED])
        self.seed = int(seed)
        self.counter = counter
        self._resets = 0
        self._episode_seed: int | None = None

    def _claim(self) -> int:
        if self.counter is None:
            number, self._resets = self._resets, self._resets + 1
            return number
        with self.counter.get_lock():
            number = int(self.counter.value)
            self.counter.value = number + 1
        return number

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        parent = self.parent
        if parent.batch_size:
            raise ValueError(
                f"SeedEpisodes: expected an unbatched env (one episode at a time), got batch size "
                f"{list(parent.batch_size)}"
            )
        self._episode_seed = self.seed + self._claim()
        parent.set_seed(self._episode_seed)
        return tensordict

    def _seed_tensor(self, device: torch.device | None) -> torch.Tensor:
        return torch.tensor([self._episode_seed], dtype=torch.int64, device=device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(EPISODE_SEED, self._seed_tensor(tensordict_reset.device))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(EPISODE_SEED, self._seed_tensor(next_tensordict.device))

    def transform_observation_spec(self, observation_spec):
        observation_spec[EPISODE_SEED] = Unbounded(
            shape=(1,), dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


class EpisodeNoise(TensorDictModuleBase):
    """A policy whose sampling noise starts afresh at each episode, from that episode's seed.

    At the first step of an episode (``is_init`` true, from torchrl's ``InitTracker``) it sets
    ``sampler.generator`` to a new ``torch.Generator`` seeded with the step's ``episode_seed`` (from
    :class:`SeedEpisodes`), on the device of the sampler's parameters; then it calls ``policy``. An
    episode's actions then depend on its seed only, not on the episodes run before it. Reads
    ``is_init`` and ``episode_seed`` ``[1]`` besides what ``policy`` reads; unbatched envs only (one
    generator, one episode).

    Args:
        policy (TensorDictModuleBase): writes the action, e.g. :class:`~dp4rl.policy.TrainedPolicy`.
        sampler (nn.Module, optional): what draws the noise, through its ``generator`` attribute (e.g.
            the ``DiffusionActor`` inside ``policy``). Defaults to ``policy``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dp4rl.modules.diffusion import ConditionalUnet1D, DiffusionActor, make_env_policy
        >>> from tensordict.nn import TensorDictModule
        >>> actor = DiffusionActor(ConditionalUnet1D(2, 6, down_dims=(16, 32)))
        >>> encoder = TensorDictModule(lambda x: x.flatten(-2), in_keys=["agent_pos"], out_keys=["condition"])
        >>> policy = EpisodeNoise(make_env_policy(encoder, actor), sampler=actor)
        >>> def first_action(seed):
        ...     step = TensorDict(agent_pos=torch.zeros(2, 3), is_init=torch.ones(1, dtype=torch.bool),
        ...                       episode_seed=torch.tensor([seed]))
        ...     return policy(step)["action"]
        >>> torch.equal(first_action(7), first_action(7)), torch.equal(first_action(7), first_action(8))
        (True, False)
    """

    def __init__(self, policy: TensorDictModuleBase, sampler: torch.nn.Module | None = None) -> None:
        super().__init__()
        self.policy = policy
        self.sampler = policy if sampler is None else sampler
        self.in_keys = list(dict.fromkeys([*policy.in_keys, IS_INIT, EPISODE_SEED]))
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [key for key in (IS_INIT, EPISODE_SEED) if key not in tensordict.keys()]
        if missing:
            raise KeyError(
                f"EpisodeNoise: missing {missing} in the step (got {sorted(map(str, tensordict.keys()))}); "
                "the env needs torchrl's InitTracker and dp4rl's SeedEpisodes"
            )
        is_init = tensordict.get(IS_INIT)
        if is_init.numel() != 1:
            raise ValueError(
                f"EpisodeNoise: expected one episode per step ('is_init' of shape [1]), got "
                f"{list(is_init.shape)}: one generator cannot seed several episodes"
            )
        if bool(is_init):
            parameter = next(self.sampler.parameters(), None)
            device = torch.device("cpu") if parameter is None else parameter.device
            seed = int(tensordict.get(EPISODE_SEED))
            self.sampler.generator = torch.Generator(device=device).manual_seed(seed)
        return self.policy(tensordict)


def seeded_episodes(
    create_env_fn: EnvBase | Callable[[], EnvBase],
    policy: TensorDictModuleBase,
    seed: int,
    count: int | None = None,
    *,
    workers: int = 1,
    keys: Sequence[NestedKey] | None = None,
) -> Iterator[TensorDictBase]:
    """Episodes ``seed, seed + 1, ...`` of an env under ``policy``, run by TorchRL collectors, yielded whole and in seed order.

    The env is ``create_env_fn`` with :class:`SeedEpisodes` appended. With ``workers=1`` a
    :class:`~torchrl.collectors.Collector` steps it in this process. With more, a
    :class:`~torchrl.collectors.MultiAsyncCollector` starts ``workers`` processes; each builds its own env
    with ``create_env_fn()``, gets a copy of ``policy`` and runs whole episodes, claiming the next
    episode's number from a shared counter as soon as one ends (short episodes do not wait for long ones),
    and the episodes come back as they end. Either way rollout ``i`` is episode ``seed + i``, with the
    env reset after ``set_seed(seed + i)``; with :class:`EpisodeNoise` around the policy its noise is
    seeded likewise, so the rollouts do not depend on ``workers``. A collector resets an env as soon as
    its episode ends, so a worker left without episodes starts one past the last, which is dropped when
    the collector shuts down (after the last rollout is yielded, or when the iterator is closed).

    Args:
        create_env_fn (EnvBase or callable): an unbatched env (``workers=1`` only; it is left open), or a
            picklable callable that makes one (each is closed at the end). The policy runs on what the
            env observes: if it needs ``is_init``, the env has ``InitTracker``.
        policy (TensorDictModuleBase): writes the action (a scripted expert, or :class:`EpisodeNoise`
            around a trained policy); picklable when ``workers > 1``.
        seed (int): the first episode's seed.
        count (int, optional): episodes to run; ``None`` (default) runs until the iterator is closed.

    Keyword Args:
        workers (int, optional): processes stepping envs; 1 (default) is this one.
        keys (sequence of NestedKey, optional): the entries kept per step (e.g. the action and
            ``("next", "success")``); ``None`` keeps all that ``env.rollout`` would, plus
            ``episode_seed``. With one process the others are dropped as each step is taken (an env
            whose transforms make voxel grids does not hold an episode of them); from workers, when the
            rollout arrives (TorchRL's multi-process collectors run no post-processing in their workers
            unless they write to a replay buffer).

    Yields:
        TensorDictBase: a ``[T]`` rollout per episode, each step with its ``("next", ...)`` entry.

    Examples:
        >>> from dp4rl.envs import RobosuiteEnv, make_expert
        >>> env = RobosuiteEnv("Door", use_camera=False, horizon=300)
        >>> [int(r["episode_seed"][0]) for r in seeded_episodes(env, make_expert("Door", env), 5, count=2)]
        [5, 6]
        >>> env.close()
    """
    if workers < 1:
        raise ValueError(f"seeded_episodes: expected workers >= 1, got {workers}")
    if workers > 1 and isinstance(create_env_fn, EnvBase):
        raise TypeError(
            "seeded_episodes: workers > 1 needs a picklable callable that makes the env (each worker "
            f"makes its own), got an env instance ({type(create_env_fn).__name__})"
        )
    if count is not None and count <= 0:
        return
    if workers == 1:
        collector, made = _collector_here(create_env_fn, policy, seed, keys)
        rollouts = iter(collector)
    else:
        collector, made = _collector_in_workers(create_env_fn, policy, seed, workers), None
        rollouts = _taken_at_once(collector, seed, count)
    try:
        yield from _in_seed_order(rollouts, seed, count, keys)
    finally:
        rollouts.close()
        if workers == 1:
            # The env stays: a given one is the caller's, a made one is closed below.
            collector.shutdown(close_env=False)
        else:
            collector.shutdown()  # stops the workers, whose envs go with them
        if made is not None:
            made.close()


# The collectors' own settings: one env step per collector batch, so an episode is handed over as soon
# as it ends (the trajectory is assembled from the batches, each kept to `keys` first); whole episodes,
# concatenated ("cat": no padding). The env already holds the transforms the policy needs, so the
# collector adds none (auto_register_policy_transforms=False).
_COLLECTOR_SETTINGS = {
    "frames_per_batch": 1,
    "total_frames": -1,
    "trajs_per_batch": 1,
    "traj_format": "cat",
    "auto_register_policy_transforms": False,
}


def _collector_here(create_env_fn, policy, seed, keys) -> tuple[Collector, EnvBase | None]:
    """A single-process collector and the env it made (``None`` when it was given one)."""
    made = None if isinstance(create_env_fn, EnvBase) else create_env_fn()
    try:
        env = TransformedEnv(create_env_fn if made is None else made, SeedEpisodes(seed), auto_unwrap=False)
        postproc = None
        if keys is not None:
            # The trajectory assembly reads the collector's trajectory ids and the done flags.
            bookkeeping = [EPISODE_SEED, (_COLLECTOR, "traj_ids"), *((NEXT, key) for key in env.done_keys)]
            postproc = functools.partial(_select, keys=(*keys, *bookkeeping))
        return Collector(env, policy, postproc=postproc, **_COLLECTOR_SETTINGS), made
    except BaseException:
        if made is not None:
            made.close()
        raise


def _collector_in_workers(create_env_fn, policy, seed, workers) -> MultiAsyncCollector:
    # A spawn-context counter works with spawned and forked workers alike; it reaches them through
    # create_env_kwargs, which the worker processes inherit (the env function itself is cloud-pickled,
    # which a shared value does not survive).
    counter = multiprocessing.get_context("spawn").Value("q", 0)
    return MultiAsyncCollector(
        [functools.partial(_seeded_env, create_env_fn, seed)] * workers,
        policy,
        create_env_kwargs=[{"counter": counter}] * workers,
        # This process keeps its thread count; each worker runs one torch thread.
        num_threads=torch.get_num_threads(),
        num_sub_threads=1,
        **_COLLECTOR_SETTINGS,
    )


def _seeded_env(create_env_fn: Callable[[], EnvBase], seed: int, counter) -> TransformedEnv:
    """A worker's env: ``create_env_fn()`` seeded from the workers' shared episode counter."""
    return TransformedEnv(create_env_fn(), SeedEpisodes(seed, counter), auto_unwrap=False)


def _select(tensordict: TensorDictBase, keys: tuple) -> TensorDictBase:
    return tensordict.select(*keys)


def _taken_at_once(collector: MultiAsyncCollector, seed: int, count: int | None) -> Iterator[TensorDictBase]:
    """The workers' rollouts, taken from them by a thread as soon as each one ends, and handed on in that order.

    A TorchRL worker hands a rollout over through a one-slot queue and, when it is not taken within a
    second, goes on to its next episode: a consumer that spends longer than that on a rollout (a
    demo's point clouds and commit) would lose episodes, and wait for their seeds forever (measured:
    a 4 s pause per rollout hung two workers' Lift episodes). The thread stops once the episodes
    ``seed .. seed + count - 1`` have all arrived, or when this iterator is closed.
    """
    arrived: queue.Queue = queue.Queue()
    stop = threading.Event()

    def take() -> None:
        missing = None if count is None else set(range(seed, seed + count))
        try:
            for rollout in collector:
                arrived.put(rollout)
                if missing is not None:
                    missing.discard(int(rollout.get(EPISODE_SEED)[0]))
                if stop.is_set() or missing == set():
                    break
        except BaseException as error:  # handed on: raised where the rollouts are read
            arrived.put(error)
        arrived.put(None)

    thread = threading.Thread(target=take, name="seeded_episodes", daemon=True)
    thread.start()
    try:
        while (item := arrived.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()  # before the collector shuts down: at most the episode a worker is running


def _in_seed_order(rollouts, seed: int, count: int | None, keys) -> Iterator[TensorDictBase]:
    arrived: dict[int, TensorDictBase] = {}
    wanted = seed
    for rollout in rollouts:
        episode_seed = int(rollout.get(EPISODE_SEED)[0])
        if count is not None and episode_seed >= seed + count:
            continue  # a worker's episode past the last
        arrived[episode_seed] = rollout.exclude(_COLLECTOR) if keys is None else rollout.select(*keys)
        while wanted in arrived:
            yield arrived.pop(wanted)
            wanted += 1
            if count is not None and wanted == seed + count:
                return
