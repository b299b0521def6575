"""The diffusion actor: UNet shapes and config checks, the scheduler against diffusers, the normalizer,
sampling (determinism, overfitting one chunk), and running in a TorchRL env through the chunk wrapper."""

import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from dp4rl.keys import ACTION, ACTION_CHUNK, AGENT_POS, CONDITION, POINT_CLOUD
from dp4rl.modules.diffusion import (
    ConditionalUnet1D,
    DiffusionActor,
    NoiseScheduler,
    Normalizer,
    make_env_policy,
    make_env_transform,
)
from dp4rl.modules.diffusion import unet as unet_module
from dp4rl.modules.diffusion.unet import _Conv1d, _ConvTranspose1d, _SameConv1d, _SamplingMatrix
from dp4rl.modules.encoders import make_observation_encoder
from dp4rl.objectives import ActionDiffusionLoss

SMALL = (16, 32, 64)


def _unet(action_dim=3, cond_dim=8, down_dims=SMALL, seed=0):
    torch.manual_seed(seed)
    return ConditionalUnet1D(action_dim, cond_dim, down_dims=down_dims)


# ----- ConditionalUnet1D -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "down_dims, horizon, batch_shape",
    [
        (SMALL, 4, (2,)),  # the paper's H=4 with three levels: lengths 4, 2, 1
        (SMALL, 8, (3, 2)),
        (SMALL, 16, ()),
        ((16, 32), 2, (1,)),
        ((16, 32), 6, (2,)),
        ((16,), 3, (2,)),  # no downsampling: any horizon
        ((16, 32, 64, 128), 8, (1,)),
    ],
)
def test_unet_output_shape(down_dims, horizon, batch_shape):
    unet = _unet(down_dims=down_dims)
    sample = torch.randn(*batch_shape, horizon, 3)
    out = unet(sample, torch.randint(0, 100, batch_shape), torch.randn(*batch_shape, 8))
    assert out.shape == sample.shape
    assert torch.isfinite(out).all()


def test_unet_cpu_preset_forward_and_paper_parameter_count():
    # The cpu preset runs; the paper's configuration is counted on the meta device (255M, not run).
    unet = ConditionalUnet1D(7, 384, down_dims=(128, 256, 384))
    assert unet(torch.randn(1, 4, 7), 5, torch.randn(1, 384)).shape == (1, 4, 7)
    with torch.device("meta"):
        paper = ConditionalUnet1D(7, 2 * (64 + 64), down_dims=(512, 1024, 2048))
    assert sum(p.numel() for p in paper.parameters()) == pytest.approx(255e6, rel=0.01)


def test_unet_rejects_incompatible_configs():
    with pytest.raises(ValueError, match=r"horizon 6 must be a multiple of 4"):
        _unet()(torch.randn(1, 6, 3), 0, torch.randn(1, 8))
    with pytest.raises(ValueError, match="divisible by n_groups=8"):
        ConditionalUnet1D(3, 8, down_dims=(12, 24))
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        ConditionalUnet1D(3, 8, kernel_size=4)
    with pytest.raises(ValueError, match=r"'cond': expected shape \[\.\.\., 8\], got \[1, 5\]"):
        _unet()(torch.randn(1, 4, 3), 0, torch.randn(1, 5))
    with pytest.raises(ValueError, match=r"'sample': expected shape \[\.\.\., \*, 3\], got \[1, 4, 2\]"):
        _unet()(torch.randn(1, 4, 2), 0, torch.randn(1, 8))


@pytest.mark.parametrize("length", [1, 2, 3, 4, 7])
def test_same_conv_skipping_padding_taps_is_exact(length):
    conv = _SameConv1d(6, 5, kernel_size=5)
    x = torch.randn(3, 6, length, dtype=torch.float64)
    full = nn.functional.conv1d(
        x, conv.weight.double().permute(1, 2, 0), conv.bias.double(), padding=2
    )  # every tap, zero padding
    torch.testing.assert_close(conv.double()(x), full, rtol=0, atol=1e-12)
    with torch.no_grad():  # inference takes conv1d, training a matrix product: the same output
        torch.testing.assert_close(conv(x), full, rtol=0, atol=1e-12)


@pytest.mark.parametrize("length", [1, 2, 4])
def test_same_conv_training_gradients_equal_conv1d(length):
    conv = _SameConv1d(6, 5, kernel_size=5).double()
    x = torch.randn(3, 6, length, dtype=torch.float64, requires_grad=True)
    out = conv(x)
    grads = torch.autograd.grad(out, [x, conv.weight, conv.bias], torch.ones_like(out))
    weight = conv.weight.detach().permute(1, 2, 0).requires_grad_()
    bias = conv.bias.detach().requires_grad_()
    x_ref = x.detach().requires_grad_()
    ref = nn.functional.conv1d(x_ref, weight, bias, padding=2)
    ref_grads = torch.autograd.grad(ref, [x_ref, weight, bias], torch.ones_like(ref))
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(grads[0], ref_grads[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(grads[1], ref_grads[1].permute(2, 0, 1), rtol=0, atol=1e-12)
    torch.testing.assert_close(grads[2], ref_grads[2], rtol=0, atol=1e-12)


def test_conditioned_on_equals_forward_and_condition_matters():
    unet = _unet()
    sample, cond = torch.randn(4, 4, 3), torch.randn(4, 8)
    steps = torch.tensor([0, 10, 50, 99])
    torch.testing.assert_close(unet.conditioned_on(cond)(sample, steps), unet(sample, steps, cond))
    assert not torch.allclose(unet(sample, steps, cond), unet(sample, steps, cond + 1))
    assert not torch.allclose(unet(sample, steps, cond), unet(sample, steps + 1, cond))


def test_precomputed_step_films_equal_the_per_step_ones():
    unet = _unet()
    sample, cond = torch.randn(3, 4, 3), torch.randn(3, 8)
    loop = unet.conditioned_on(cond, timesteps=[90, 40, 0])
    assert sorted(loop.keywords["step_films"]) == [0, 40, 90]
    for t in (90, 40, 0):
        torch.testing.assert_close(loop(sample, t), unet(sample, t, cond))
    # A step outside the precomputed ones, or a per-sample tensor of steps, is computed as before.
    torch.testing.assert_close(loop(sample, 7), unet(sample, 7, cond))
    steps = torch.tensor([90, 5, 0])
    torch.testing.assert_close(loop(sample, steps), unet(sample, steps, cond))



@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("length", [1, 2, 4, 7])
@pytest.mark.parametrize(
    "make",
    [
        lambda: _SameConv1d(6, 5, kernel_size=5),
        lambda: _Conv1d(6, 5, 1),
        lambda: _Conv1d(6, 6, 3, stride=2, padding=1),
        lambda: _ConvTranspose1d(6, 6, 4, stride=2, padding=1),
    ],
    ids=["same-conv", "1x1", "downsample", "upsample"],
)
def test_sampling_as_one_matrix_product_equals_each_convolution(make, length, batch):
    conv = make().double()
    x = torch.randn(batch, 6, length, dtype=torch.float64)
    reference = conv(x)  # under autograd: the convolution itself
    with torch.no_grad():
        sampled = conv(x)
    assert conv._matrix[2] is not None  # the matrix product ran
    torch.testing.assert_close(sampled, reference, rtol=0, atol=1e-12)


def test_a_sampling_matrix_above_the_size_limit_leaves_the_convolution_to_itself(monkeypatch):
    monkeypatch.setattr(unet_module, "_SAMPLING_MATRIX_MAX_ENTRIES", 6 * 4 * 5 * 4 - 1)
    conv = _SameConv1d(6, 5, kernel_size=5).double()
    x = torch.randn(2, 6, 4, dtype=torch.float64)
    with torch.no_grad():
        sampled = conv(x)
    assert conv._matrix[2] is None and conv._kept is not None  # conv1d on the kept taps instead
    torch.testing.assert_close(sampled, conv(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "cache, kind, count, limit",
    [
        # The matrix of every convolution (25 block convolutions, 6 residual and final 1x1, 2 down-, 2
        # upsamplings), keyed on its weight and bias.
        ("_matrix", _SamplingMatrix, 35, None),
        # Above the matrix size limit (the path of large widths): each block convolution's kept taps,
        # keyed on its weight only.
        ("_kept", _SameConv1d, 25, 0),
    ],
    ids=["matrices", "taps"],
)
def test_sampling_keeps_each_convs_copy_only_while_the_weights_are_unchanged(cache, kind, count, limit, monkeypatch):
    if limit is not None:
        monkeypatch.setattr(unet_module, "_SAMPLING_MATRIX_MAX_ENTRIES", limit)
    unet = _unet()
    sample, cond = torch.randn(2, 4, 3), torch.randn(2, 8)
    convs = [m for m in unet.modules() if isinstance(m, kind)]
    assert len(convs) == count

    def changed(i, conv):  # what an in-place update of conv i changes: the matrices also read the bias
        return conv.bias if cache == "_matrix" and i % 2 == 0 else conv.weight

    def kept_copies():
        return [getattr(conv, cache)[2] for conv in convs]

    with torch.no_grad():
        first = unet.conditioned_on(cond)(sample, 5)
        kept = kept_copies()
        assert all(copy is not None for copy in kept)
        again = unet.conditioned_on(cond)(sample, 5)  # a new loop, the same weights: no new copy
        assert all(now is copy for now, copy in zip(kept_copies(), kept, strict=True))
        for i, conv in enumerate(convs):  # in-place updates, as an optimizer step or an EMA makes
            changed(i, conv).mul_(2.0)
        updated = unet.conditioned_on(cond)(sample, 5)
        assert all(now is not copy for now, copy in zip(kept_copies(), kept, strict=True))
        kept = kept_copies()
        for i, conv in enumerate(convs):  # new storage (as a device or dtype move makes), its version back at 0
            back = changed(i, conv)
            for tensor in (conv.weight, conv.bias):
                tensor.data = tensor.data.clone() * (0.5 if tensor is back else 1.0)
        restored = unet.conditioned_on(cond)(sample, 5)
        assert all(now is not copy for now, copy in zip(kept_copies(), kept, strict=True))
    assert torch.equal(first, again)
    assert not torch.allclose(updated, first)
    torch.testing.assert_close(restored, first)
    # Under autograd nothing is kept: training runs the convolutions themselves.
    for conv in convs:
        setattr(conv, cache, None)
    unet(sample, 5, cond).sum().backward()
    assert all(getattr(conv, cache) is None for conv in convs)


# ----- NoiseScheduler vs diffusers ---------------------------------------------------------------------


def _diffusers_kwargs(prediction_type):
    # DP3's configuration (3D-Diffusion-Policy/diffusion_policy_3d/config/dp3.yaml).
    return dict(
        num_train_timesteps=100,
        beta_start=0.0001,
        beta_end=0.02,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        prediction_type=prediction_type,
    )


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
@pytest.mark.parametrize("num_inference_steps", [10, 7, 100])
def test_ddim_matches_diffusers_step_for_step(prediction_type, num_inference_steps):
    ours = NoiseScheduler(100, prediction_type=prediction_type)
    theirs = DDIMScheduler(**_diffusers_kwargs(prediction_type), set_alpha_to_one=True, steps_offset=0)
    theirs.set_timesteps(num_inference_steps)
    torch.testing.assert_close(ours.alphas_cumprod, theirs.alphas_cumprod, rtol=0, atol=0)
    assert ours.inference_timesteps(num_inference_steps).tolist() == theirs.timesteps.tolist()

    g = torch.Generator().manual_seed(0)
    x_ours = x_theirs = torch.randn(5, 4, 7, generator=g)
    for t in theirs.timesteps.tolist():
        # Large outputs so that the clipping to [-1, 1] is exercised.
        model_output = 2.0 * torch.randn(5, 4, 7, generator=g)
        x_ours = ours.step(model_output, t, x_ours, num_inference_steps=num_inference_steps)
        x_theirs = theirs.step(model_output, t, x_theirs).prev_sample
        torch.testing.assert_close(x_ours, x_theirs, rtol=1e-6, atol=1e-6)
    assert x_ours.abs().max() <= 1.0  # the last step lands on the clipped clean estimate


def test_add_noise_matches_diffusers_ddpm():
    ours = NoiseScheduler(100)
    theirs = DDPMScheduler(**_diffusers_kwargs("sample"))
    g = torch.Generator().manual_seed(1)
    sample, noise = torch.randn(16, 4, 7, generator=g), torch.randn(16, 4, 7, generator=g)
    steps = torch.randint(0, 100, (16,), generator=g)
    torch.testing.assert_close(
        ours.add_noise(sample, noise, steps), theirs.add_noise(sample, noise, steps), rtol=0, atol=0
    )
    # Batch dims of any rank: one step per leading index.
    grid = ours.add_noise(sample.reshape(4, 4, 4, 7), noise.reshape(4, 4, 4, 7), steps.reshape(4, 4))
    torch.testing.assert_close(grid.reshape(16, 4, 7), ours.add_noise(sample, noise, steps))


def test_scheduler_targets_and_bad_arguments():
    sample, noise = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    assert NoiseScheduler(prediction_type="sample").training_target(sample, noise) is sample
    assert NoiseScheduler(prediction_type="epsilon").training_target(sample, noise) is noise
    with pytest.raises(ValueError, match="prediction_type must be one of"):
        NoiseScheduler(prediction_type="v_prediction")
    with pytest.raises(ValueError, match=r"num_inference_steps must be in \[1, 100\]"):
        NoiseScheduler().inference_timesteps(101)


# ----- Normalizer --------------------------------------------------------------------------------------


def test_normalizer_round_trip_range_and_constant_dims():
    g = torch.Generator().manual_seed(0)
    data = torch.randn(50, 3, 4, generator=g) * torch.tensor([1.0, 10.0, 0.0, 1e-3]) + torch.tensor(
        [0.0, -5.0, 0.3, 2.0]
    )
    normalizer = Normalizer(4).fit(data)
    normalized = normalizer.normalize(data)
    assert torch.isfinite(normalized).all()
    flat = normalized.reshape(-1, 4)
    # float32: dim 3 spans ~5e-3 around 2.0, so its normalized values carry ~1e-5 of rounding.
    torch.testing.assert_close(flat.amin(0)[[0, 1, 3]], -torch.ones(3), rtol=0, atol=1e-4)
    torch.testing.assert_close(flat.amax(0)[[0, 1, 3]], torch.ones(3), rtol=0, atol=1e-4)
    assert torch.equal(flat[:, 2], torch.zeros(150))  # constant dim -> 0
    torch.testing.assert_close(normalizer.denormalize(normalized), data, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(normalizer.denormalize(torch.zeros(4))[2], torch.tensor(0.3))


def test_normalizer_is_saved_in_the_state_dict():
    fitted = Normalizer(2).fit(torch.tensor([[0.0, 1.0], [4.0, 3.0]]))
    assert set(fitted.state_dict()) == {"low", "high"}
    restored = Normalizer(2)
    restored.load_state_dict(fitted.state_dict())
    x = torch.tensor([1.0, 2.0])
    torch.testing.assert_close(restored.normalize(x), fitted.normalize(x))
    torch.testing.assert_close(restored.normalize(x), torch.tensor([-0.5, 0.0]))


def test_normalizer_bad_input():
    with pytest.raises(ValueError, match=r"'data': expected shape \[\.\.\., 3\], got \[5, 2\]"):
        Normalizer(3).fit(torch.zeros(5, 2))
    with pytest.raises(ValueError, match=r"non-finite values in dimension\(s\) \[1\]"):
        Normalizer(2).fit(torch.tensor([[0.0, float("nan")], [1.0, 2.0]]))
    with pytest.raises(TypeError, match="floating dtype"):
        Normalizer(2).fit(torch.zeros(5, 2, dtype=torch.long))


# ----- DiffusionActor ----------------------------------------------------------------------------------


def test_actor_config_checks():
    with pytest.raises(ValueError, match=r"DiffusionActor: .* got horizon=4, n_obs_steps=2, n_action_steps=4"):
        DiffusionActor(_unet(), horizon=4, n_obs_steps=2, n_action_steps=4)
    with pytest.raises(ValueError, match=r"DiffusionActor: need 1 <= n_obs_steps <= horizon"):
        DiffusionActor(_unet(), horizon=4, n_obs_steps=0, n_action_steps=1)
    with pytest.raises(ValueError, match=r"'horizon': horizon 6 must be a multiple of 4"):
        DiffusionActor(_unet(), horizon=6)
    with pytest.raises(ValueError, match=r"num_inference_steps must be in"):
        DiffusionActor(_unet(), num_inference_steps=0)
    with pytest.raises(ValueError, match="action_normalizer has dim 2"):
        DiffusionActor(_unet(), action_normalizer=Normalizer(2))
    actor = DiffusionActor(_unet())
    with pytest.raises(ValueError, match=r"'condition': expected shape \[\.\.\., 8\], got \[2, 7\]"):
        actor(TensorDict({CONDITION: torch.zeros(2, 7)}, batch_size=[2]))


def test_actor_sampling_is_deterministic_given_a_generator():
    actor = DiffusionActor(_unet())
    cond = torch.randn(3, 8)
    first = actor.sample(cond, generator=torch.Generator().manual_seed(7))
    again = actor.sample(cond, generator=torch.Generator().manual_seed(7))
    other = actor.sample(cond, generator=torch.Generator().manual_seed(8))
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)
    actor.generator = torch.Generator().manual_seed(7)
    td = actor(TensorDict({CONDITION: cond}, batch_size=[3]))
    assert torch.equal(td[ACTION_CHUNK], first)
    assert torch.equal(td[ACTION], first[:, 1:4])  # chunk[To - 1 : To - 1 + Ta]


def test_actor_state_dict_holds_the_normalizer_and_loads_with_weights_only(tmp_path):
    actor = DiffusionActor(_unet(), action_normalizer=Normalizer(3).fit(torch.tensor([[0.0, 1, 2], [4, 5, 6]])))
    assert {"action_normalizer.low", "action_normalizer.high"} <= set(actor.state_dict())
    torch.save(actor.state_dict(), tmp_path / "actor.pt")
    restored = DiffusionActor(_unet(seed=1))
    restored.load_state_dict(torch.load(tmp_path / "actor.pt", weights_only=True))
    cond = torch.randn(2, 8)
    expected = actor.sample(cond, generator=torch.Generator().manual_seed(0))
    assert torch.equal(restored.sample(cond, generator=torch.Generator().manual_seed(0)), expected)


def test_actor_executed_steps_follow_n_obs_steps():
    actor = DiffusionActor(_unet(down_dims=(16, 32)), horizon=8, n_obs_steps=3, n_action_steps=4)
    td = actor(TensorDict({CONDITION: torch.randn(2, 8)}, batch_size=[2]))
    assert td[ACTION_CHUNK].shape == (2, 8, 3)
    assert torch.equal(td[ACTION], td[ACTION_CHUNK][:, 2:6])


def test_ddim_sampling_of_a_model_overfit_on_two_chunks_returns_them():
    # Two conditions, two chunks in action units: after overfitting (prediction_type="sample", the
    # paper's), DDIM from any noise returns the chunk of the condition it is given.
    torch.manual_seed(0)
    chunks = torch.stack([torch.linspace(-2.0, 3.0, 12).reshape(4, 3), torch.linspace(5.0, 0.0, 12).reshape(4, 3)])
    cond = torch.eye(2, 8)
    actor = DiffusionActor(
        ConditionalUnet1D(3, 8, down_dims=(16, 32), step_embed_dim=16), action_normalizer=Normalizer(3).fit(chunks)
    )
    loss_fn = ActionDiffusionLoss(actor)
    optimizer = torch.optim.Adam(actor.parameters(), lr=3e-3)
    batch = TensorDict({CONDITION: cond.repeat(8, 1), ACTION_CHUNK: chunks.repeat(8, 1, 1)}, batch_size=[16])
    for _ in range(150):
        optimizer.zero_grad()
        loss_fn(batch)["loss_action"].backward()
        optimizer.step()
    sampled = actor.sample(cond.repeat(4, 1), generator=torch.Generator().manual_seed(1))
    error = (sampled - chunks.repeat(4, 1, 1)).abs().max()
    assert error < 0.02 * (chunks.max() - chunks.min()), f"max error {error:.3f}"


# ----- In a TorchRL env, step by step ------------------------------------------------------------------

STATE_DIM, NUM_POINTS, ACTION_DIM, EPISODE_LENGTH = 4, 32, 2, 5


class _PointReachEnv(EnvBase):
    """A point cloud and a robot state that moves by the action; episodes of EPISODE_LENGTH steps."""

    def __init__(self, batch_size=()):
        super().__init__(batch_size=batch_size)
        shape = self.batch_size
        self.observation_spec = Composite(
            {
                POINT_CLOUD: Unbounded((*shape, NUM_POINTS, 3)),
                AGENT_POS: Unbounded((*shape, STATE_DIM)),
            },
            shape=shape,
        )
        self.action_spec = Bounded(-10.0, 10.0, (*shape, ACTION_DIM))
        self.reward_spec = Unbounded((*shape, 1))
        self._generator = torch.Generator().manual_seed(0)

    def _observation(self, pos):
        cloud = torch.rand(*self.batch_size, NUM_POINTS, 3, generator=self._generator)
        return {POINT_CLOUD: cloud + pos[..., None, :3], AGENT_POS: pos}

    def _reset(self, tensordict):
        if tensordict is None or "_reset" not in tensordict.keys():
            self._pos = torch.zeros(*self.batch_size, STATE_DIM)
            self._t = torch.zeros(*self.batch_size, 1, dtype=torch.long)
        else:  # partial reset of a batched env
            reset = tensordict["_reset"]
            self._pos = torch.where(reset, 0.0, self._pos)
            self._t = torch.where(reset, 0, self._t)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {**self._observation(self._pos), "done": done, "terminated": done.clone()}, batch_size=self.batch_size
        )

    def _step(self, tensordict):
        self._pos = self._pos.clone()
        self._pos[..., :ACTION_DIM] += tensordict[ACTION]
        self._pos[..., -1] += 1  # a step counter in the state, to check the frame history
        self._t = self._t + 1
        done = self._t >= EPISODE_LENGTH
        return TensorDict(
            {
                **self._observation(self._pos),
                "reward": -self._pos[..., :1].abs(),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        self._generator.manual_seed(seed)


def _env_and_policy(batch_size):
    env = TransformedEnv(_PointReachEnv(batch_size), make_env_transform(2, {POINT_CLOUD: 2, AGENT_POS: 1}))
    encoder = make_observation_encoder("dp3", n_obs_steps=2, state_dim=STATE_DIM)
    unet = ConditionalUnet1D(ACTION_DIM, encoder.condition_dim, down_dims=(16, 32, 64))
    actor = DiffusionActor(unet, generator=torch.Generator().manual_seed(0))
    return env, encoder, actor


def test_env_transform_stacks_history_with_edge_padding():
    env, _, _ = _env_and_policy(())
    check_env_specs(env)
    rollout = env.rollout(3, policy=lambda td: td.set(ACTION, torch.ones(ACTION_DIM)))
    pos = rollout[AGENT_POS]  # [T, To, S]
    assert pos.shape == (3, 2, STATE_DIM) and rollout[POINT_CLOUD].shape == (3, 2, NUM_POINTS, 3)
    assert torch.equal(pos[0, 0], pos[0, 1])  # first frame repeated after a reset
    assert torch.equal(pos[1, 0], pos[0, 1])  # then a sliding window
    assert pos[1, 1, -1] == 1 and pos[2, 1, -1] == 2


@pytest.mark.parametrize("batch_size", [(), (2,)])
def test_env_policy_executes_n_action_steps_of_each_chunk(batch_size):
    env, encoder, actor = _env_and_policy(batch_size)
    policy = make_env_policy(encoder, actor)
    steps = 2 * EPISODE_LENGTH + 1  # crosses two automatic resets
    rollout = env.rollout(steps, policy=policy, break_when_any_done=False)
    rows = rollout.reshape(-1, steps) if batch_size else rollout.unsqueeze(0)
    # The wrapper re-plans at a reset and every n_action_steps=3 steps; the counter says which.
    replans = [0, 3, 5, 8, 10]  # resets after steps 4 and 9 (episodes of 5 steps)
    for row in rows:
        counter = row["counter"].flatten().tolist()
        assert [t for t, c in enumerate(counter) if c == 1] == replans
        for start, end in zip(replans, replans[1:] + [steps], strict=True):
            cache = row["action_orig"][start]  # [Ta, A]: the executed steps of the chunk sampled at start
            assert cache.shape == (actor.n_action_steps, ACTION_DIM)
            for t in range(start, end):
                assert torch.equal(row["action_orig"][t], cache)
                assert torch.equal(row[ACTION][t], cache[t - start])


def test_env_policy_is_deterministic_given_the_actor_seed():
    env, encoder, actor = _env_and_policy(())
    policy = make_env_policy(encoder, actor)
    actions = []
    for _ in range(2):
        env.set_seed(0)
        actor.generator = torch.Generator().manual_seed(3)
        actions.append(env.rollout(6, policy=policy)[ACTION])
    assert torch.equal(actions[0], actions[1])


def test_normalizer_as_a_state_module_in_the_policy():
    # The state normalizer goes in front of the encoder, inside the policy: the env stays in raw units.
    env, encoder, actor = _env_and_policy(())
    state_normalizer = Normalizer(STATE_DIM).fit(torch.tensor([[0.0] * STATE_DIM, [10.0] * STATE_DIM]))
    normalize = TensorDictModule(state_normalizer, in_keys=[AGENT_POS], out_keys=[AGENT_POS])
    policy = make_env_policy(TensorDictSequential(normalize, encoder), actor)
    rollout = env.rollout(4, policy=policy)
    assert rollout[AGENT_POS][0, 1, 0] == 0  # raw state in the rollout
    assert rollout[ACTION].shape == (4, ACTION_DIM)

