"""``benchmarks/volume_reliance.py``: a DP4 policy whose volume gate is closed reads nothing of the volume; one
whose gate is open does, and the measure says so."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from dp4rl import keys
from dp4rl.policy import PolicySpec, make_policy

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
BOX = ((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3))
STATE_DIM, ACTION_DIM, POINTS, VOXELS, WINDOWS = 9, 7, 32, 8, 6


@pytest.fixture
def volume_reliance(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("volume_reliance")


def dp4_policy():
    encoder_kwargs = {
        "state_dim": STATE_DIM, "point_bounds": BOX, "volume_bounds": BOX, "voxel_resolution": VOXELS,
        "voxel_pose": True, "global_feature_dim": 0, "volume_channels": 4,
    }  # fmt: skip
    spec = PolicySpec(
        "dp4", encoder_kwargs, state_dim=STATE_DIM, action_dim=ACTION_DIM, bounds=BOX, image_size=16,
        num_points=POINTS, unet_kwargs={"down_dims": (16, 32), "step_embed_dim": 16}, voxel_resolution=VOXELS,
    )  # fmt: skip
    torch.manual_seed(0)
    return make_policy(spec)


def windows():
    generator = torch.Generator().manual_seed(1)
    low, high = torch.tensor(BOX[0]), torch.tensor(BOX[1])
    return TensorDict(
        {
            keys.POINT_CLOUD: low + (high - low) * torch.rand(WINDOWS, 2, POINTS, 3, generator=generator),
            keys.VOXEL_GRID: torch.rand(WINDOWS, 2, 10, VOXELS, VOXELS, VOXELS, generator=generator),
            keys.AGENT_POS: torch.randn(WINDOWS, 2, STATE_DIM, generator=generator),
        },
        batch_size=[WINDOWS],
    )


def test_a_closed_gate_reads_nothing_of_the_volume_an_open_one_does(volume_reliance):
    policy = dp4_policy()
    batch = windows()
    gate, closed = volume_reliance.reliance(policy, batch, seed=0)
    assert gate == 0.0  # a fresh DP4 encoder: DP3's condition, the volume unread
    assert closed["gate 0"] == (0.0, 0.0) and closed["other volume"] == (0.0, 0.0)
    assert closed["other points"][0] > 0 and closed["other window"][1] == pytest.approx(1.0)

    (gate_tensor,) = volume_reliance.volume_gates(policy.encoder)
    with torch.no_grad():
        gate_tensor.fill_(1.0)
    gate, opened = volume_reliance.reliance(policy, batch, seed=0)
    assert gate == pytest.approx(1.0)
    for name in ("gate 0", "other volume"):
        assert opened[name][0] > 0.01 and opened[name][1] > 0.01, name
    assert torch.equal(gate_tensor, torch.ones_like(gate_tensor))  # the measure puts the gate back
