"""``dp4rl.policy``: the spec through a checkpoint, and ``TrainedPolicy`` step by step against the encoder and
actor it wraps (frame history, one chunk every ``Ta`` calls, per-row restarts, bad input)."""

import dataclasses
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from dp4rl import keys, load_policy
from dp4rl.keys import IS_INIT
from dp4rl.modules.encoders import ImageEncoder
from dp4rl.policy import Policy, PolicySpec, TrainedPolicy, make_policy
from dp4rl.utils import EMA
from dp4rl.utils.checkpoint import load_checkpoint, save_checkpoint

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
SIZE, STATE_DIM, ACTION_DIM = 16, 9, 7
BOX = ((-0.3, -0.3, 0.8), (0.3, 0.3, 1.3))


def image_policy_spec(**horizon) -> PolicySpec:
    """The image (DP) encoder: no point transforms, so the test is about history and replanning."""
    return PolicySpec(
        "dp", {"state_dim": STATE_DIM, "image_channels": (8, 16)}, state_dim=STATE_DIM, action_dim=ACTION_DIM,
        bounds=BOX, image_size=SIZE, num_points=32, unet_kwargs={"down_dims": (16, 32)}, **horizon,
    )  # fmt: skip


def observations(count: int, batch=()) -> list[TensorDict]:
    generator = torch.Generator().manual_seed(0)
    return [
        TensorDict(
            rgb=torch.randint(0, 255, (*batch, SIZE, SIZE, 3), generator=generator, dtype=torch.uint8),
            agent_pos=torch.randn(*batch, STATE_DIM, generator=generator),
            batch_size=batch,
        )
        for _ in range(count)
    ]


def sample(policy: Policy, history: list[TensorDict], generator: torch.Generator) -> torch.Tensor:
    """The executed actions ``[..., Ta, A]`` the encoder and actor give for ``To`` frames of a batch ``[...]``."""
    batch = history[0].batch_size
    frames = TensorDict(
        {key: torch.stack([frame[key] for frame in history], dim=len(batch)) for key in history[0].keys()},
        batch_size=batch,
    ).unsqueeze(0)  # the actor samples a batch: [1, ...]
    policy.actor.generator = generator
    try:
        with torch.no_grad():
            return policy.actor(policy.encoder(frames))[keys.ACTION][0]
    finally:
        policy.actor.generator = None


def test_spec_goes_through_a_weights_only_checkpoint(tmp_path):
    spec = image_policy_spec(horizon=8, n_obs_steps=3, n_action_steps=4)
    path = save_checkpoint(tmp_path / "spec.pt", {"policy": spec.to_dict()})
    assert PolicySpec.from_dict(load_checkpoint(path)["policy"]) == spec
    with pytest.raises(ValueError, match=r"unknown fields \['voxel_size'\]"):
        PolicySpec.from_dict({**spec.to_dict(), "voxel_size": 8})
    with pytest.raises(ValueError, match="n_obs_steps - 1 \\+ n_action_steps <= horizon"):
        image_policy_spec(horizon=4, n_obs_steps=2, n_action_steps=4)


def test_history_starts_as_copies_and_a_chunk_is_sampled_every_ta_calls():
    torch.manual_seed(0)
    policy = make_policy(image_policy_spec(n_obs_steps=2, n_action_steps=3))
    trained = TrainedPolicy(policy)
    trained.generator = torch.Generator().manual_seed(5)
    obs = observations(7)
    actions = [trained(o.clone())[keys.ACTION] for o in obs]

    reference = torch.Generator().manual_seed(5)
    first = sample(policy, [obs[0], obs[0]], reference)  # the first frame, padded by itself
    second = sample(policy, [obs[2], obs[3]], reference)  # after Ta = 3 calls: the last To frames
    third = sample(policy, [obs[5], obs[6]], reference)
    expected = [*first, *second, third[0]]
    for step, (action, wanted) in enumerate(zip(actions, expected, strict=True)):
        assert torch.equal(action, wanted), step
    trained.reset()  # a new episode: the same first observation gives the first chunk again
    trained.generator = torch.Generator().manual_seed(5)
    assert torch.equal(trained(obs[0].clone())[keys.ACTION], first[0])


def test_is_init_restarts_only_its_row():
    torch.manual_seed(0)
    policy = make_policy(image_policy_spec(n_obs_steps=2, n_action_steps=3))
    batched, fresh = TrainedPolicy(policy), TrainedPolicy(policy)
    obs = observations(3, batch=(2,))
    batched.generator = torch.Generator().manual_seed(5)
    batched(obs[0].clone())
    batched(obs[1].clone())
    restart = obs[2].clone().set(IS_INIT, torch.tensor([[True], [False]]))
    batched.generator = torch.Generator().manual_seed(9)
    out = batched(restart)[keys.ACTION]
    fresh.generator = torch.Generator().manual_seed(9)
    assert torch.equal(out[0], fresh(obs[2][0].clone())[keys.ACTION])  # row 0: a new episode's first action
    # Row 1 goes on with the chunk both rows sampled at the first call: its third action.
    first = sample(policy, [obs[0], obs[0]], torch.Generator().manual_seed(5))
    assert torch.equal(out[1], first[1, 2])
    with pytest.raises(ValueError, match=r"batch shape \[\] after \[2\]; call reset\(\)"):
        batched(obs[0][0].clone())


def test_missing_observations_are_named():
    trained = TrainedPolicy(make_policy(image_policy_spec()))
    with pytest.raises(KeyError, match=r"missing observation keys \['rgb'\]"):
        trained(TensorDict(agent_pos=torch.zeros(STATE_DIM)))


def test_point_cloud_policy_reads_the_raw_camera_frame_and_loads_from_a_checkpoint(tmp_path):
    spec = PolicySpec(
        "dp3", {"state_dim": STATE_DIM, "point_bounds": BOX}, state_dim=STATE_DIM, action_dim=ACTION_DIM,
        bounds=BOX, image_size=SIZE, num_points=32, unet_kwargs={"down_dims": (16, 32)},
    )  # fmt: skip
    ema = EMA(make_policy(spec).modules())
    path = save_checkpoint(tmp_path / "best.pt", {"policy": spec.to_dict(), "ema": ema.state_dict()})
    trained = load_policy(path, device="cpu")
    assert trained.in_keys == [keys.DEPTH, keys.RGB, keys.INTRINSICS, keys.CAM_TO_WORLD, keys.AGENT_POS]
    pose = torch.eye(4)  # 2 m up, looking straight down (x right, y down in the image: world x, -y)
    pose[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    pose[2, 3] = 2.0
    frame = TensorDict(
        rgb=torch.zeros(SIZE, SIZE, 3, dtype=torch.uint8),
        depth=torch.full((SIZE, SIZE, 1), 1.0),  # a plane at world z = 1 m, inside the box
        intrinsics=torch.tensor([[20.0, 0, SIZE / 2 - 0.5], [0, 20.0, SIZE / 2 - 0.5], [0, 0, 1]]),
        cam_to_world=pose,
        agent_pos=torch.zeros(STATE_DIM),
    )
    assert trained(frame)[keys.ACTION].shape == (ACTION_DIM,)
    with pytest.raises(ValueError, match="no \\['ema'\\] entry"):
        Policy.from_checkpoint({"policy": spec.to_dict()})


def test_image_policy_trains_on_random_crops_and_loads_for_evaluation_with_the_centre_crop(tmp_path):
    spec = image_policy_spec()
    cropped = dataclasses.replace(spec, encoder_kwargs={**spec.encoder_kwargs, "image_crop_size": 12})
    torch.manual_seed(0)
    policy = make_policy(cropped)
    (image,) = [m for m in policy.encoder.modules() if isinstance(m, ImageEncoder)]
    assert image.training and image.image_crop_size == (12, 12)  # what the loss trains: random windows
    ema = EMA(policy.modules())
    path = save_checkpoint(tmp_path / "best.pt", {"policy": cropped.to_dict(), "ema": ema.state_dict()})
    trained = load_policy(path, device="cpu")
    trained.generator = torch.Generator().manual_seed(5)
    obs = observations(2)
    actions = [trained(o.clone())[keys.ACTION] for o in obs]
    # The same weights without a crop, shown the centre 12x12 of each image, act exactly the same.
    plain = make_policy(spec)
    plain.modules().load_state_dict(ema.module.state_dict())
    centre = obs[0].clone().set(keys.RGB, obs[0][keys.RGB][2:14, 2:14])
    expected = sample(plain, [centre, centre], torch.Generator().manual_seed(5))
    assert torch.equal(actions[0], expected[0]) and torch.equal(actions[1], expected[1])


@pytest.mark.parametrize(("preset", "crop"), [("cpu", 76), ("paper", 76), ("tiny", 28)])
def test_the_recipes_image_baseline_gets_its_presets_crop(preset, crop, monkeypatch):
    from hydra import compose, initialize_config_dir

    monkeypatch.syspath_prepend(str(RECIPES))
    monkeypatch.delitem(sys.modules, "dp4_recipe_utils", raising=False)
    from dp4_recipe_utils import policy_spec

    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        cfg = compose(config_name="config", overrides=["encoder=dp", f"preset={preset}"])
    frames = {keys.AGENT_POS: torch.zeros(1, STATE_DIM), keys.ACTION: torch.zeros(1, ACTION_DIM)}
    spec = policy_spec(cfg, SimpleNamespace(frames=frames))
    encoder = make_policy(PolicySpec.from_dict(spec.to_dict())).encoder  # as a checkpoint rebuilds it
    (image,) = [m for m in encoder.modules() if isinstance(m, ImageEncoder)]
    assert image.image_crop_size == (crop, crop)
    size = spec.image_size[0]
    frame = TensorDict(
        rgb=torch.zeros(1, 2, size, size, 3, dtype=torch.uint8), agent_pos=torch.zeros(1, 2, STATE_DIM),
        batch_size=[1],
    )  # fmt: skip
    for mode in (True, False):  # the crop fits the preset's images, in training and at evaluation
        assert encoder.train(mode)(frame.clone())[keys.CONDITION].shape == (1, encoder[-1].condition_dim)
