"""Seeded episodes through TorchRL collectors (``dp4rl.envs.episodes``): the seed of every reset, shared by
processes through a counter; the noise restarted per episode; ``seeded_episodes`` against the plain loop.

Worker processes are exercised here with a slow reader, and by the recipe's evaluation
(``tests/test_distributed.py``)."""

import functools
import multiprocessing
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from dp4rl.envs import EpisodeNoise, RobosuiteEnv, SeedEpisodes, make_expert, seeded_episodes
from dp4rl.envs.experts import expert_env, follow_expert
from dp4rl.keys import ACTION, AGENT_POS, EPISODE_SEED, NEXT, SUCCESS

HORIZON = 300


@pytest.fixture(scope="module")
def door():
    """State-only Door: no camera, no per-episode model rebuild, an expert that succeeds in ~110 steps."""
    env = RobosuiteEnv("Door", use_camera=False, horizon=HORIZON, seed=0)
    yield env
    env.close()


def test_shared_counter_gives_each_seed_once(door):
    counter = multiprocessing.get_context("spawn").Value("q", 0)
    first, second = (TransformedEnv(door, SeedEpisodes(50, counter)) for _ in range(2))
    seeds = [int(env.reset()[EPISODE_SEED]) for env in (first, second, second, first)]
    assert seeds == [50, 51, 52, 53] and counter.value == 4
    # the reset state is that of set_seed(seed) then reset, and each step carries the seed
    door.set_seed(52)
    expected = door.reset()[AGENT_POS]
    again = TransformedEnv(door, SeedEpisodes(52))
    step = again.rand_step(again.reset())
    assert torch.equal(step[AGENT_POS], expected) and int(step[NEXT, EPISODE_SEED]) == 52


def test_seeded_episodes_are_the_plain_loops_episodes(door):
    """Episode seed + i of the collector is set_seed(seed + i) and env.rollout, key for key, in seed order."""
    expert = make_expert("Door", door)
    rollouts = list(seeded_episodes(door, expert, 7, count=2))
    assert [int(r[EPISODE_SEED][0]) for r in rollouts] == [7, 8]
    for seed, rollout in zip((7, 8), rollouts, strict=True):
        door.set_seed(seed)
        expected = door.rollout(HORIZON, expert)
        assert bool(expected[NEXT, SUCCESS][-1])
        assert set(rollout.keys(True, True)) == set(expected.keys(True, True)) | {EPISODE_SEED, (NEXT, EPISODE_SEED)}
        for key in expected.keys(True, True):
            assert torch.equal(rollout[key], expected[key]), (seed, key)
    kept = [ACTION, (NEXT, SUCCESS)]
    (slim,) = seeded_episodes(door, expert, 8, count=1, keys=kept)
    assert set(slim.keys(True, True)) == set(kept) and torch.equal(slim[ACTION], rollouts[1][ACTION])


def test_seeded_episodes_bad_arguments(door):
    expert = make_expert("Door", door)
    with pytest.raises(ValueError, match="expected workers >= 1, got 0"):
        next(seeded_episodes(door, expert, 0, workers=0))
    with pytest.raises(TypeError, match="workers > 1 needs a picklable callable .* got an env instance"):
        next(seeded_episodes(door, expert, 0, workers=2))
    assert list(seeded_episodes(door, expert, 0, count=0)) == []


def test_workers_hand_on_every_episode_to_a_slow_reader():
    """A TorchRL worker whose rollout is not taken within a second goes on to its next episode; seeded_episodes
    takes each one at once, so a reader that pauses longer per episode still gets them all, in seed order."""
    make = functools.partial(expert_env, "Door", use_camera=False, horizon=HORIZON, seed=0)
    expected = list(seeded_episodes(make, follow_expert(), 3, count=3))
    read = []
    for rollout in seeded_episodes(make, follow_expert(), 3, count=3, workers=2):
        time.sleep(1.5)
        read.append(rollout)
    assert [int(r[EPISODE_SEED][0]) for r in read] == [3, 4, 5]
    for got, want in zip(read, expected, strict=True):
        assert torch.equal(got[ACTION], want[ACTION]) and torch.equal(got[NEXT, AGENT_POS], want[NEXT, AGENT_POS])


class _Noise(torch.nn.Module):
    """Writes one draw of its generator as the action."""

    in_keys, out_keys = [], [ACTION]

    def __init__(self) -> None:
        super().__init__()
        self.generator = None
        self.weight = torch.nn.Parameter(torch.zeros(()))

    def forward(self, tensordict):
        return tensordict.set(ACTION, torch.randn(2, generator=self.generator))


def test_episode_noise_restarts_at_each_episode():
    policy = EpisodeNoise(_Noise())

    def step(seed, first):
        td = TensorDict(is_init=torch.tensor([first]), episode_seed=torch.tensor([seed]))
        return policy(td)[ACTION]

    first = step(3, True)
    later = step(3, False)
    assert not torch.equal(first, later)  # the generator goes on within the episode
    assert torch.equal(step(3, True), first) and not torch.equal(step(4, True), first)
    with pytest.raises(KeyError, match=r"missing \['episode_seed'\].*SeedEpisodes"):
        policy(TensorDict(is_init=torch.tensor([True])))
    with pytest.raises(ValueError, match=r"one episode per step .* got \[2, 1\]"):
        policy(TensorDict(is_init=torch.ones(2, 1, dtype=torch.bool), episode_seed=torch.zeros(2, 1), batch_size=[2]))
