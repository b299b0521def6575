"""Encoders and their registry: shapes, invariances, gradients, composition, bad input."""

import math
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from dp4rl.geometry import voxelize
from dp4rl.keys import (
    AGENT_POS,
    CONDITION,
    FEATURE_VOLUME,
    GLOBAL_FEAT,
    IMAGE_FEAT,
    LOCAL_FEAT,
    POINT_CLOUD,
    RGB,
    STATE_FEAT,
    VOXEL_GRID,
)
from dp4rl.modules.encoders import (
    ENCODERS,
    GlobalVoxelEncoder,
    ImageEncoder,
    LocalPointEncoder,
    ObservationEncoder,
    StateEncoder,
    make_observation_encoder,
)
from dp4rl.modules.encoders import voxel as voxel_module
from dp4rl.modules.encoders.image import _SpatialSoftmax

STATE_DIM = 9
V = 8
IMAGE = 32
CROP = 24  # the image crop of the cropping ImageEncoder: offsets 0..8 on the 32x32 images
NUM_POINTS = 64
UNIT_BOX = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # where _observation's points lie
# What the recipe passes every entry (the shared keys of dp4 must be given).
DP4_CONFIG = {"volume_channels": 16, "point_bounds": UNIT_BOX}


def _observation(batch_shape, point_channels=3, generator=None):
    """Per-frame observations with arbitrary leading dims, for every encoder key."""
    g = generator or torch.Generator().manual_seed(0)
    return {
        POINT_CLOUD: torch.rand(*batch_shape, NUM_POINTS, point_channels, generator=g),
        VOXEL_GRID: torch.rand(*batch_shape, 10, V, V, V, generator=g),
        FEATURE_VOLUME: torch.randn(*batch_shape, 16, V, V, V, generator=g),
        AGENT_POS: torch.randn(*batch_shape, STATE_DIM, generator=g),
        RGB: torch.randint(0, 256, (*batch_shape, IMAGE, IMAGE, 3), dtype=torch.uint8, generator=g),
    }


def _encoders():
    return {
        "point": LocalPointEncoder(),
        "point_rgb": LocalPointEncoder(point_channels=6),
        "point_fused": _opened(LocalPointEncoder(volume_channels=16, volume_bounds=UNIT_BOX)),
        "state": StateEncoder(STATE_DIM),
        "voxel_group": GlobalVoxelEncoder(voxel_norm="group"),
        "voxel_batch": GlobalVoxelEncoder(voxel_norm="batch"),
        "voxel_posed": GlobalVoxelEncoder(voxel_pose=True, state_dim=STATE_DIM),
        "image": ImageEncoder(),
        "image_cropped": ImageEncoder(image_crop_size=CROP),
    }


def _opened(module):
    """``module`` with every volume gate at 0.5, as after training (a fresh gate is 0 and blocks the volume)."""
    with torch.no_grad():
        for name, param in module.named_parameters():
            if name.endswith("volume_gate"):
                param.fill_(0.5)
    return module


def _run(encoder, batch_shape, generator=None):
    channels = getattr(encoder, "point_channels", 3)
    data = _observation(batch_shape, channels, generator)
    td = TensorDict({key: data[key] for key in encoder.in_keys}, batch_size=batch_shape)
    return encoder(td)


def _random_projection_loss(td, keys):
    # A plain sum of a LayerNorm output has zero gradient; random weights make every output count.
    g = torch.Generator().manual_seed(1)
    return sum((td.get(key) * torch.randn(td.get(key).shape, generator=g)).sum() for key in keys)


@pytest.mark.parametrize("name", list(_encoders()))
@pytest.mark.parametrize("batch_shape", [(), (3,), (2, 3)])
def test_output_shapes_for_any_batch_shape(name, batch_shape):
    # eval: a training-mode BatchNorm cannot normalize one frame's 1x1x1 bottleneck at V=8
    encoder = _encoders()[name].eval()
    td = _run(encoder, batch_shape)
    assert td.get(encoder.feature_key).shape == (*batch_shape, encoder.out_dim)
    assert td.get(encoder.feature_key).dtype == torch.float32
    if isinstance(encoder, GlobalVoxelEncoder):
        assert td.get(FEATURE_VOLUME).shape == (*batch_shape, 64, V, V, V)


@pytest.mark.parametrize("channels", [3, 6])
def test_point_encoder_is_invariant_to_point_order(channels):
    encoder = LocalPointEncoder(point_channels=channels)
    points = torch.randn(4, 2, 256, channels, generator=torch.Generator().manual_seed(0))
    shuffled = points[..., torch.randperm(256, generator=torch.Generator().manual_seed(1)), :]
    out = encoder(TensorDict({POINT_CLOUD: points}))[LOCAL_FEAT]
    out_shuffled = encoder(TensorDict({POINT_CLOUD: shuffled}))[LOCAL_FEAT]
    torch.testing.assert_close(out_shuffled, out, atol=1e-6, rtol=0)
    # and the features do depend on the points, so invariance is not constancy
    assert not torch.allclose(encoder(TensorDict({POINT_CLOUD: points + 0.5}))[LOCAL_FEAT], out)


def test_point_encoder_layers_are_dp3s():
    encoder = LocalPointEncoder()
    layers = [(type(m), tuple(m.weight.shape) if hasattr(m, "weight") else None) for m in encoder.point_mlp]
    expected = []
    for width_in, width_out in ((3, 64), (64, 128), (128, 256)):
        expected += [(nn.Linear, (width_out, width_in)), (nn.LayerNorm, (width_out,)), (nn.ReLU, None)]
    assert layers == expected
    head = [(type(m), tuple(m.weight.shape)) for m in encoder.projection]
    assert head == [(nn.Linear, (64, 256)), (nn.LayerNorm, (64,))]


@pytest.mark.parametrize("name", list(_encoders()))
def test_gradients_reach_every_parameter(name):
    encoder = _encoders()[name]
    td = _run(encoder, (2, 2))
    _random_projection_loss(td, encoder.out_keys).backward()
    for param_name, param in encoder.named_parameters():
        assert param.grad is not None, param_name
        assert param.grad.abs().sum() > 0, param_name


@pytest.mark.parametrize("resolution", [8, 16, 24])
def test_voxel_encoder_takes_any_multiple_of_eight(resolution):
    encoder = GlobalVoxelEncoder(unet_channels=(4, 8, 8, 8), volume_channels=16, global_feature_dim=32)
    td = encoder(TensorDict({VOXEL_GRID: torch.rand(1, 10, resolution, resolution, resolution)}))
    assert td[FEATURE_VOLUME].shape == (1, 16, resolution, resolution, resolution)
    assert td[GLOBAL_FEAT].shape == (1, 32)


def test_feature_volume_is_spatially_local():
    # The full-resolution skip path puts an edit's largest effect on the edited voxel's neighbourhood;
    # a UNet without skips would spread it over the 8-voxel blocks of its V/8 bottleneck.
    torch.manual_seed(0)
    encoder = GlobalVoxelEncoder(voxel_resolution=16).eval()
    empty = torch.zeros(1, 10, 16, 16, 16)
    edited = empty.clone()
    edited[0, :, 5, 9, 3] = 1.0
    with torch.no_grad():
        before = encoder(TensorDict({VOXEL_GRID: empty}))[FEATURE_VOLUME]
        after = encoder(TensorDict({VOXEL_GRID: edited}))[FEATURE_VOLUME]
    change = (after - before).abs().sum(1)[0]
    peak = torch.nonzero(change == change.max())[0]
    assert (peak - torch.tensor([5, 9, 3])).abs().max() <= 1
    assert change.max() > 10 * change.median()


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_frame_feature_depends_on_other_frames_only_with_batch_norm(norm):
    encoder = GlobalVoxelEncoder(voxel_norm=norm).train()
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(4, 10, V, V, V, generator=g)
    others = torch.rand(3, 10, V, V, V, generator=g)
    alone = encoder(TensorDict({VOXEL_GRID: frames}))[GLOBAL_FEAT][0]
    mixed = encoder(TensorDict({VOXEL_GRID: torch.cat([frames[:1], others])}))[GLOBAL_FEAT][0]
    coupled = not torch.allclose(alone, mixed, atol=1e-5)
    assert coupled == (norm == "batch")


def test_spatial_softmax_reads_out_the_peak_position():
    keypoints = _SpatialSoftmax(in_channels=1, num_keypoints=1)
    with torch.no_grad():
        keypoints.keypoint_maps.weight.fill_(100.0)
        keypoints.keypoint_maps.bias.zero_()
    features = torch.zeros(1, 1, 8, 10)
    features[0, 0, 2, 7] = 1.0  # row 2 (y), column 7 (x)
    xy = keypoints(features)
    expected = torch.tensor([[torch.linspace(-1, 1, 10)[7], torch.linspace(-1, 1, 8)[2]]])
    torch.testing.assert_close(xy, expected, atol=1e-4, rtol=0)


def test_image_encoder_rescales_uint8_to_unit_range():
    encoder = ImageEncoder()
    seen = {}
    encoder.stem.register_forward_pre_hook(lambda module, args: seen.update(x=args[0]))
    rgb = torch.tensor([0, 255, 51], dtype=torch.uint8).expand(1, IMAGE, IMAGE, 3)
    encoder(TensorDict({RGB: rgb}))
    torch.testing.assert_close(seen["x"][0, :, 0, 0], torch.tensor([-1.0, 1.0, -0.6]))


def _position_images(batch_shape):
    """uint8 images ``[*batch_shape, IMAGE, IMAGE, 3]`` whose pixel ``(y, x)`` of the ``i``-th image is
    ``(y, x, i)``: a crop tells where in which image it was taken."""
    count = math.prod(batch_shape)
    y, x = torch.meshgrid(torch.arange(IMAGE), torch.arange(IMAGE), indexing="ij")
    index = torch.arange(count).view(-1, 1, 1).expand(count, IMAGE, IMAGE)
    images = torch.stack((y.expand_as(index), x.expand_as(index), index), dim=-1)
    return images.to(torch.uint8).reshape(*batch_shape, IMAGE, IMAGE, 3)


def _window_offsets(crops, images_shape):
    """The ``(top, left)`` of every crop, after checking that each is a whole window of its own image."""
    count, window = math.prod(images_shape[:-3]), torch.arange(CROP)
    crops = crops.reshape(count, CROP, CROP, 3).long()
    offsets = crops[:, 0, 0, :2]
    assert torch.equal(crops[..., 0], offsets[:, :1, None] + window.view(1, -1, 1).expand(count, -1, CROP))
    assert torch.equal(crops[..., 1], offsets[:, 1:, None] + window.view(1, 1, -1).expand(count, CROP, -1))
    assert torch.equal(crops[..., 2], torch.arange(count).view(-1, 1, 1).expand(count, CROP, CROP))
    return offsets.reshape(*images_shape[:-3], 2)


def test_image_crop_in_training_mode_is_a_random_window_of_each_image():
    # Diffusion Policy flattens [B, To] before its CropRandomizer: each frame of a history gets its own crop.
    encoder = ImageEncoder(image_crop_size=CROP)
    images = _position_images((64, 2))
    torch.manual_seed(0)
    first = _window_offsets(encoder.crop(images), images.shape)
    second = _window_offsets(encoder.crop(images), images.shape)
    assert first.shape == (64, 2, 2)
    # every window inside the image is drawn, and none beyond it (32 - 24 = 8)
    assert sorted(first.unique().tolist()) == list(range(IMAGE - CROP + 1))
    assert len(first.reshape(-1, 2).unique(dim=0)) > 40  # samples differ from one another
    assert (first[:, 0] != first[:, 1]).any(-1).sum() > 40  # so do the frames of one sample
    assert (first != second).any(-1).sum() > 100  # and calls
    # the encoder sees the crop: its training-mode feature moves with it
    td = TensorDict({RGB: images}, batch_size=[64])
    assert not torch.equal(encoder(td.clone())[IMAGE_FEAT], encoder(td.clone())[IMAGE_FEAT])


def test_image_crop_in_eval_mode_is_the_centre_crop():
    torch.manual_seed(0)
    encoder = ImageEncoder(image_crop_size=CROP).eval()
    images = torch.randint(0, 256, (3, 2, IMAGE, IMAGE, 3), dtype=torch.uint8)
    centre = images[..., 4:28, 4:28, :]
    assert torch.equal(encoder.crop(images), centre) and torch.equal(encoder.crop(images), centre)
    # the same weights without a crop, given the centre crop, give exactly the same feature
    plain = ImageEncoder().eval()
    plain.load_state_dict(encoder.state_dict())
    feature = encoder(TensorDict({RGB: images}, batch_size=[3]))[IMAGE_FEAT]
    assert torch.equal(feature, plain(TensorDict({RGB: centre}, batch_size=[3]))[IMAGE_FEAT])
    # (h, w) crops: the offset is rounded down where the margin is odd
    assert torch.equal(ImageEncoder(image_crop_size=(20, 27)).eval().crop(images), images[..., 6:26, 2:29, :])
    # .train() switches back to random windows; a crop of the whole image is the image in both modes
    assert not torch.equal(encoder.train().crop(images), centre)
    whole = ImageEncoder(image_crop_size=IMAGE)
    assert torch.equal(whole.crop(images), images) and torch.equal(whole.eval().crop(images), images)


@pytest.mark.parametrize("size", [0, -4, (24,), (24, 24, 3), (24, 0), 24.0, True, "24"])
def test_image_crop_size_must_be_one_or_two_positive_ints(size):
    message = f"image_crop_size: expected a positive int or (height, width), got {size!r}"
    with pytest.raises(ValueError, match=re.escape(message)):
        ImageEncoder(image_crop_size=size)


@pytest.mark.parametrize("training", [True, False])
def test_image_crop_larger_than_the_image_names_the_key_and_the_shapes(training):
    encoder = ImageEncoder(image_crop_size=(24, 40)).train(training)
    rgb = torch.zeros(2, IMAGE, IMAGE, 3, dtype=torch.uint8)
    message = "'rgb': image_crop_size [24, 40] is larger than the image, got shape [2, 32, 32, 3]"
    with pytest.raises(ValueError, match=re.escape(message)):
        encoder(TensorDict({RGB: rgb}, batch_size=[2]))


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_each_registry_entry_builds_from_config_and_trains(name):
    encoder = _opened(
        make_observation_encoder(
            name, n_obs_steps=2, state_dim=STATE_DIM, voxel_resolution=V, point_feature_dim=32, **DP4_CONFIG
        )
    )
    batch = 3
    channels = 6 if name == "dp3_rgb" else 3
    data = _observation((batch, 2), channels)
    td = TensorDict({key: data[key] for key in encoder.in_keys}, batch_size=[batch])
    out = encoder(td)
    assert out[CONDITION].shape == (batch, encoder.condition_dim)
    _random_projection_loss(out, [CONDITION]).backward()
    for param_name, param in encoder.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, param_name


def test_registry_entries_read_the_keys_their_transforms_must_make():
    keys = {
        name: make_observation_encoder(name, state_dim=STATE_DIM, **DP4_CONFIG).in_keys for name in ENCODERS
    }
    assert keys == {
        "dp4": [VOXEL_GRID, POINT_CLOUD, AGENT_POS],  # the feature volume is made inside
        "dp4_pooled": [POINT_CLOUD, VOXEL_GRID, AGENT_POS],
        "dp3": [POINT_CLOUD, AGENT_POS],
        "dp3_rgb": [POINT_CLOUD, AGENT_POS],
        "dp": [RGB, AGENT_POS],
    }
    assert make_observation_encoder("dp3_rgb", state_dim=STATE_DIM).encoders[0].point_channels == 6


def test_registry_routes_config_and_rejects_typos():
    encoder = make_observation_encoder(
        "dp4", n_obs_steps=3, state_dim=4, voxel_resolution=16, voxel_norm="batch", global_feature_dim=32,
        **DP4_CONFIG,
    )  # fmt: skip
    voxel, point, state = encoder.encoders
    assert (voxel.voxel_resolution, voxel.voxel_norm, voxel.out_dim, state.state_dim) == (16, "batch", 32, 4)
    # the shared key reaches both ends of the fusion
    assert voxel.volume_channels == point.volume_channels == 16
    assert isinstance(voxel.down[0][0][1], nn.BatchNorm3d)
    assert encoder.condition_dim == 3 * (32 + 64 + 64)
    no_pool = make_observation_encoder("dp4", state_dim=4, global_feature_dim=0, **DP4_CONFIG)
    assert no_pool.condition_dim == 2 * (64 + 64) and GLOBAL_FEAT not in no_pool.out_keys
    # the pre-fusion design: its point encoder never reads the volume, whatever the config says
    pooled = make_observation_encoder("dp4_pooled", state_dim=4, **DP4_CONFIG)
    assert pooled.encoders[0].volume_channels == 0 and pooled.encoders[1].out_dim == 64
    # keys that only other entries use are ignored, so one preset serves every entry
    assert make_observation_encoder("dp", state_dim=4, voxel_resolution=16).condition_dim == 2 * (64 + 64)
    image, _ = make_observation_encoder("dp", state_dim=4, image_crop_size=24).encoders
    assert image.image_crop_size == (24, 24)
    assert make_observation_encoder("dp3", state_dim=4, image_crop_size=24).condition_dim == 2 * (64 + 64)
    # an entry's fixed arguments win over the shared config
    assert make_observation_encoder("dp3_rgb", state_dim=4, point_channels=3).encoders[0].point_channels == 6
    with pytest.raises(TypeError, match=r"unknown config keys \['voxel_res'\]"):
        make_observation_encoder("dp4", state_dim=4, voxel_res=16)
    with pytest.raises(TypeError, match=r"missing config keys \['state_dim'\]"):
        make_observation_encoder("dp3")
    # a key two encoders share must be given, so their defaults cannot silently differ
    with pytest.raises(TypeError, match=r"missing config keys \['volume_channels'\]"):
        make_observation_encoder("dp4", state_dim=4, point_bounds=UNIT_BOX)
    with pytest.raises(KeyError, match="unknown encoder 'dp5'"):
        make_observation_encoder("dp5", state_dim=4)


def test_observation_encoder_keeps_feature_volume_and_orders_condition_frame_major():
    encoder = make_observation_encoder(
        "dp4", n_obs_steps=2, state_dim=STATE_DIM, voxel_resolution=V, global_feature_dim=32, **DP4_CONFIG
    )
    data = _observation((3, 2))
    out = encoder(TensorDict({key: data[key] for key in encoder.in_keys}, batch_size=[3]))
    assert out[FEATURE_VOLUME].shape == (3, 2, 16, V, V, V)
    assert set(encoder.out_keys) == {CONDITION, LOCAL_FEAT, FEATURE_VOLUME, GLOBAL_FEAT, STATE_FEAT}
    per_frame = torch.cat([out[GLOBAL_FEAT], out[LOCAL_FEAT], out[STATE_FEAT]], dim=-1)
    torch.testing.assert_close(out[CONDITION].view(3, 2, encoder.feature_dim), per_frame)


def test_keys_are_overridable_and_compose_with_an_actor_head():
    point = LocalPointEncoder(in_keys=[("obs", "cloud")], out_keys=["my_local"])
    state = StateEncoder(STATE_DIM, in_keys=[("obs", "pos")], out_keys=["my_state"])
    encoder = ObservationEncoder([point, state], n_obs_steps=2, out_keys=["cond"])
    assert encoder.in_keys == [("obs", "cloud"), ("obs", "pos")]
    head = TensorDictModule(nn.Linear(encoder.condition_dim, 7), in_keys=["cond"], out_keys=["action_chunk"])
    policy = TensorDictSequential(encoder, head)
    td = TensorDict(
        {"obs": {"cloud": torch.rand(5, 2, 32, 3), "pos": torch.zeros(5, 2, STATE_DIM)}}, batch_size=[5]
    )
    assert policy(td)["action_chunk"].shape == (5, 7)
    assert td["my_local"].shape == (5, 2, 64) and td["my_state"].shape == (5, 2, 64)


def test_selecting_out_keys_drops_outputs_without_moving_them():
    encoder = GlobalVoxelEncoder().eval()
    grid = torch.rand(2, 10, V, V, V)
    full = encoder(TensorDict({VOXEL_GRID: grid}))
    encoder.select_out_keys(GLOBAL_FEAT)
    assert encoder.feature_key == GLOBAL_FEAT
    selected = encoder(TensorDict({VOXEL_GRID: grid}))
    assert FEATURE_VOLUME not in selected.keys()
    torch.testing.assert_close(selected[GLOBAL_FEAT], full[GLOBAL_FEAT])
    observation = ObservationEncoder([encoder], n_obs_steps=2).select_out_keys(CONDITION)
    out = observation(TensorDict({VOXEL_GRID: grid[None].expand(3, 2, 10, V, V, V)}, batch_size=[3]))
    assert set(out.keys()) == {VOXEL_GRID, CONDITION}


@pytest.mark.parametrize(
    "encoder, key, value, message",
    [
        (
            LocalPointEncoder(),
            POINT_CLOUD,
            torch.rand(2, 16, 6),
            "expected shape [..., *, 3], got [2, 16, 6]",
        ),
        (
            LocalPointEncoder(point_channels=6),
            POINT_CLOUD,
            torch.rand(2, 16, 3),
            "expected shape [..., *, 6], got [2, 16, 3]",
        ),
        (StateEncoder(STATE_DIM), AGENT_POS, torch.rand(2, 7), "expected shape [..., 9], got [2, 7]"),
        (
            GlobalVoxelEncoder(),
            VOXEL_GRID,
            torch.rand(2, 9, 8, 8, 8),
            "expected shape [..., 10, *, *, *], got [2, 9, 8, 8, 8]",
        ),
        (
            GlobalVoxelEncoder(),
            VOXEL_GRID,
            torch.rand(2, 10, 12, 12, 12),
            "expected shape [..., 10, V, V, V] with V a positive multiple of 8, got [2, 10, 12, 12, 12]",
        ),
        (
            GlobalVoxelEncoder(),
            VOXEL_GRID,
            torch.rand(1, 10, 8, 8, 16),
            "expected shape [..., 10, V, V, V] with V a positive multiple of 8, got [1, 10, 8, 8, 16]",
        ),
        (
            GlobalVoxelEncoder(voxel_resolution=16),
            VOXEL_GRID,
            torch.rand(1, 10, 8, 8, 8),
            "expected shape [..., 10, 16, 16, 16], got [1, 10, 8, 8, 8]",
        ),
        (
            ImageEncoder(),
            RGB,
            torch.zeros(2, 8, 8, 4, dtype=torch.uint8),
            "expected shape [..., *, *, 3], got [2, 8, 8, 4]",
        ),
        (ImageEncoder(), RGB, torch.zeros(2, 8, 8, 3), "expected dtype torch.uint8, got torch.float32"),
    ],
)
def test_bad_input_names_key_expected_and_received(encoder, key, value, message):
    with pytest.raises((ValueError, TypeError), match=re.escape(f"{key!r}: {message}")):
        encoder(TensorDict({key: value}))


def test_bad_config_and_frame_count_raise():
    with pytest.raises(ValueError, match="voxel_resolution: expected a positive multiple of 8, got 100"):
        GlobalVoxelEncoder(voxel_resolution=100)
    with pytest.raises(ValueError, match="voxel_norm: expected one of"):
        GlobalVoxelEncoder(voxel_norm="instance")
    encoder = ObservationEncoder([StateEncoder(STATE_DIM)], n_obs_steps=2)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "'agent_pos': expected n_obs_steps=2 frames, shape [..., 2, <frame dims>], got [4, 3, 9]"
        ),
    ):
        encoder(TensorDict({AGENT_POS: torch.zeros(4, 3, STATE_DIM)}, batch_size=[4]))
    with pytest.raises(TypeError, match="lacks"):
        ObservationEncoder([TensorDictModule(nn.Identity(), in_keys=["a"], out_keys=["b"])], n_obs_steps=2)


def test_local_point_encoder_normalizes_xyz_over_its_bounds():
    bounds = ((-0.3, -0.2, 0.8), (0.3, 0.4, 1.3))
    torch.manual_seed(0)
    normalized = LocalPointEncoder(point_channels=6, point_bounds=bounds)
    raw = LocalPointEncoder(point_channels=6)
    raw.load_state_dict({k: v for k, v in normalized.state_dict().items() if k != "point_bounds"})
    lo, hi = torch.tensor(bounds)
    corners = torch.stack((lo, hi, (lo + hi) / 2))
    assert torch.allclose(normalized.normalize(torch.cat((corners, torch.ones(3, 3)), -1))[:, :3],
                          torch.tensor([[-1.0] * 3, [1.0] * 3, [0.0] * 3]), atol=1e-6)  # fmt: skip
    cloud = torch.cat((lo + (hi - lo) * torch.rand(2, 3, 50, 3), torch.rand(2, 3, 50, 3)), -1)
    expected = torch.cat((2 * (cloud[..., :3] - lo) / (hi - lo) - 1, cloud[..., 3:]), -1)  # colours untouched
    out = normalized(TensorDict(point_cloud=cloud, batch_size=[2]))["local_feat"]
    torch.testing.assert_close(out, raw(TensorDict(point_cloud=expected, batch_size=[2]))["local_feat"])
    assert torch.equal(normalized.state_dict()["point_bounds"], torch.tensor(bounds))


def test_fused_point_encoder_starts_as_dp3_and_reads_the_volume_once_its_gate_opens():
    torch.manual_seed(0)
    fused = LocalPointEncoder(volume_channels=16, point_bounds=UNIT_BOX)
    g = torch.Generator().manual_seed(3)
    # the points fill the upper half of the box; the volume spans all of it
    cloud = 0.5 + 0.5 * torch.rand(2, 3, 50, 3, generator=g)
    volume = torch.randn(2, 3, 16, V, V, V, generator=g)

    def local(volume):
        return fused(TensorDict(point_cloud=cloud, feature_volume=volume, batch_size=[2]))[LOCAL_FEAT]

    # a fresh gate is 0: the feature is DP3's function of the points, whatever the volume holds
    torch.testing.assert_close(local(volume), local(torch.randn(volume.shape, generator=g)), rtol=0, atol=0)
    # the action loss opens it, and from then on the volume moves the feature
    _random_projection_loss(TensorDict(local_feat=local(volume)), [LOCAL_FEAT]).backward()
    assert fused.volume_gate.grad.abs().min() > 0
    torch.optim.Adam(fused.parameters(), lr=1e-3).step()
    moved = (local(volume) - local(volume + torch.randn(volume.shape, generator=g))).abs().max()
    assert moved > 1e-4
    # it samples the volume at the points: a volume edited far from every point changes nothing
    far = volume.clone()
    far[..., : V // 2 - 1, :, :] += 100.0  # voxels whose x is below every point's
    torch.testing.assert_close(local(far), local(volume))


def test_voxel_encoder_feeds_the_robot_pose_into_its_coarsest_stage():
    encoder = GlobalVoxelEncoder(voxel_pose=True, state_dim=STATE_DIM, global_feature_dim=0).eval()
    grid = torch.rand(2, 10, V, V, V)
    pose = torch.randn(2, STATE_DIM)
    with torch.no_grad():
        volume = encoder(TensorDict({VOXEL_GRID: grid, AGENT_POS: pose}, batch_size=[2]))[FEATURE_VOLUME]
        moved = encoder(TensorDict({VOXEL_GRID: grid, AGENT_POS: pose + 1.0}, batch_size=[2]))[FEATURE_VOLUME]
    assert encoder.out_dim == 0 and encoder.feature_key is None
    assert (volume - moved).abs().mean() > 1e-3  # every voxel hears the pose
    with pytest.raises(ValueError, match="voxel_pose=True needs state_dim"):
        GlobalVoxelEncoder(voxel_pose=True)


@pytest.mark.parametrize("bf16", [False, True], ids=["float32", "bfloat16"])
@pytest.mark.parametrize("num_points", [10, 300], ids=["sparse", "dense"])
def test_voxel_encoder_convolves_the_shared_index_channels_once(bf16, num_points):
    torch.manual_seed(0)
    encoder = GlobalVoxelEncoder(
        voxel_resolution=V, voxel_pose=True, state_dim=STATE_DIM, global_feature_dim=0, voxel_bf16=bf16
    )
    points = torch.rand(4, num_points, 3) - 0.5
    grid = voxelize(points, torch.rand(4, num_points, 3), None, ((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5)), V)
    pose = torch.randn(4, STATE_DIM)

    def run(shared, grid):
        encoder.zero_grad()
        encoder._shared = shared
        # as forward runs it: under autocast with voxel_bf16
        with torch.profiler.profile(record_shapes=True) as profile, torch.autocast("cpu", enabled=bf16):
            volume = encoder._unet(grid, pose).float()
        volume.square().mean().backward()
        # The varying channels' own convolution, if the stem convolved them densely.
        dense = any(
            "convolution" in e.key and e.input_shapes and e.input_shapes[0][1:2] == [7]
            for e in profile.key_averages(group_by_input_shape=True)
        )
        return volume.detach(), [p.grad.clone() for p in encoder.parameters()], dense

    shared = encoder._shared
    assert shared is not None
    # voxelize's grids: the index channels convolved once, the others (zero in every empty voxel)
    # through their occupied voxels when few are (float32 only): the same sums in another order
    (volume, grads, dense), (reference, reference_grads, _) = run(shared, grid), run(None, grid)
    occupancy = grid[:, -1].gt(0).float().mean().item()
    assert dense == (bf16 or occupancy > voxel_module._SCATTER_MAX_OCCUPANCY)
    assert occupancy < 0.05 if num_points == 10 else occupancy > 0.3
    tol = 2e-2 if bf16 else 5e-5  # float32 sums in another order (float64 exactness: the test below)
    assert (volume - reference).norm() / reference.norm() < tol
    # Gradients in float32 only: in bfloat16 both the split and the plain UNet's differ from float32's
    # by up to ~15% on some layers, and from each other by as much.
    if not bf16:
        for grad, expected in zip(grads, reference_grads, strict=True):
            assert (grad - expected).norm() <= tol * expected.norm() + 1e-12
    # a batch whose index channels differ takes the plain convolution
    other = grid.clone()
    other[1, 6] += 0.1
    (volume, grads, _), (reference, reference_grads, _) = run(shared, other), run(None, other)
    assert torch.equal(volume, reference)
    # bfloat16 weight gradients are not bitwise repeatable on every CPU (oneDNN's AVX-512 kernels gave
    # one layer 3e-4 apart between two runs of the same plain UNet): equal in float32, close in bfloat16
    for grad, expected in zip(grads, reference_grads, strict=True):
        if bf16:
            assert (grad - expected).norm() <= 1e-2 * expected.norm() + 1e-12
        else:
            assert torch.equal(grad, expected)


def test_scatter_conv3d_is_the_dense_convolution_of_a_sparse_grid():
    torch.manual_seed(0)
    size = (5, 7, 6)  # not cubic; active voxels on every face, so taps fall off the grid
    grid = torch.randn(3, 4, *size, dtype=torch.float64)
    active = torch.rand(3, *size) < 0.15
    active[0, 0, 0, 0] = active[1, -1, -1, -1] = active[2, :, 0, :] = True
    grid = (grid * active[:, None]).requires_grad_(True)
    weight = torch.randn(6, 4, 3, 3, 3, dtype=torch.float64, requires_grad=True)
    base = torch.randn(1, 6, *size, dtype=torch.float64).contiguous(memory_format=torch.channels_last_3d)
    base.requires_grad_(True)
    out = voxel_module._scatter_conv3d(grid, weight, active, base)
    expected = nn.functional.conv3d(grid, weight, padding=1) + base
    assert out.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)
    upstream = torch.randn_like(expected)
    grads = torch.autograd.grad(out, (grid, weight, base), upstream)
    expected_grads = torch.autograd.grad(expected, (grid, weight, base), upstream)
    # the grid's gradient is the dense one on the active voxels, which are all the scatter reads
    torch.testing.assert_close(grads[0], expected_grads[0] * active[:, None], atol=1e-12, rtol=0)
    for grad, reference in zip(grads[1:], expected_grads[1:], strict=True):
        torch.testing.assert_close(grad, reference, atol=1e-12, rtol=0)
    # nothing active: every output is the base
    empty = voxel_module._scatter_conv3d(torch.zeros_like(grid), weight, torch.zeros_like(active), base)
    torch.testing.assert_close(empty, base.expand_as(empty), atol=0, rtol=0)


# Switching oneDNN off warns that its TF32 mode has no Intel GPU to run on.
@pytest.mark.filterwarnings("ignore:TF32 acceleration")
def test_voxel_encoder_at_batch_one_takes_onednn_and_matches_pytorchs_own_path():
    from dp4rl.modules.encoders.voxel_conv import Conv3d

    torch.manual_seed(0)
    encoder = GlobalVoxelEncoder(voxel_resolution=V, voxel_pose=True, state_dim=STATE_DIM).eval()
    td = TensorDict({VOXEL_GRID: torch.rand(1, 10, V, V, V), AGENT_POS: torch.randn(1, STATE_DIM)}, batch_size=[1])
    with torch.no_grad():
        fast = encoder(td.clone())[FEATURE_VOLUME]
        with torch.backends.mkldnn.flags(enabled=False):  # PyTorch's own kernels, im2col at batch 1
            reference = encoder(td.clone())[FEATURE_VOLUME]
    assert (fast - reference).abs().max() < 1e-5
    conv = Conv3d(10, 8, 3, stride=2, padding=1)
    x = torch.randn(1, 10, V, V, V).contiguous(memory_format=torch.channels_last_3d).requires_grad_(True)
    for grad_mode in (False, True):  # inference (a control step) and training (the shared channels' grid)
        with torch.set_grad_enabled(grad_mode), torch.profiler.profile(record_shapes=True) as profile:
            out = conv(x)
        torch.testing.assert_close(out, nn.functional.conv3d(x, conv.weight, conv.bias, 2, 1), atol=1e-5, rtol=0)
        events = profile.key_averages(group_by_input_shape=True)
        assert "aten::mkldnn_convolution" in {event.key for event in events}
        # The weight is kept in the input's channels-last layout: oneDNN reads it without a copy per call.
        assert not [e for e in events if e.key == "aten::copy_" and list(conv.weight.shape) in e.input_shapes]
    grads = torch.autograd.grad(out.square().sum(), (x, conv.weight, conv.bias))
    expected = torch.autograd.grad(nn.functional.conv3d(x, conv.weight, conv.bias, 2, 1).square().sum(),
                                   (x, conv.weight, conv.bias))
    for grad, reference_grad in zip(grads, expected, strict=True):
        torch.testing.assert_close(grad, reference_grad, atol=1e-4, rtol=1e-4)


def test_voxel_encoder_in_bfloat16_autocast_stays_close_to_float32():
    torch.manual_seed(0)
    exact = GlobalVoxelEncoder(voxel_resolution=V, voxel_pose=True, state_dim=STATE_DIM).eval()
    fast = GlobalVoxelEncoder(
        voxel_resolution=V, voxel_pose=True, state_dim=STATE_DIM, voxel_bf16=True
    ).eval()
    fast.load_state_dict(exact.state_dict())
    td = TensorDict(
        {VOXEL_GRID: torch.rand(3, 10, V, V, V), AGENT_POS: torch.randn(3, STATE_DIM)}, batch_size=[3]
    )
    reference, approximate = exact(td.clone())[FEATURE_VOLUME], fast(td.clone())[FEATURE_VOLUME]
    assert approximate.dtype == torch.float32 and not torch.equal(approximate, reference)
    assert (approximate - reference).norm() / reference.norm() < 3e-2
    # bfloat16 runs channels-first (oneDNN's faster layout for it): the channels-last weights of the float32
    # UNet must not pull its convolutions back to channels-last.
    assert approximate.is_contiguous()


@pytest.mark.parametrize("native", [False, True], ids=["emulated", "native"])
def test_voxel_encoder_warns_when_bfloat16_would_be_emulated(monkeypatch, native):
    monkeypatch.setattr(voxel_module, "cpu_has_bf16", lambda: native)
    td = TensorDict({VOXEL_GRID: torch.rand(2, 10, V, V, V)}, batch_size=[2])
    fast, exact = (GlobalVoxelEncoder(voxel_resolution=V, voxel_bf16=bf16) for bf16 in (True, False))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast(td.clone()), exact(td.clone())
    slow = [w for w in caught if issubclass(w.category, RuntimeWarning) and "voxel_bf16" in str(w.message)]
    assert len(slow) == (0 if native else 1)


def test_voxel_encoder_on_the_last_frame_encodes_only_it_and_every_frame_reads_it():
    torch.manual_seed(0)
    config = dict(state_dim=STATE_DIM, voxel_pose=True, global_feature_dim=0, **DP4_CONFIG)
    every = make_observation_encoder("dp4", n_obs_steps=2, voxel_frames="all", **config)
    last = make_observation_encoder("dp4", n_obs_steps=2, voxel_frames="last", **config)
    last.load_state_dict(every.state_dict())
    _opened(every), _opened(last)
    data = _observation((4, 2))
    td = TensorDict({key: data[key] for key in every.in_keys}, batch_size=[4])
    volumes = every(td.clone())[FEATURE_VOLUME]
    current = last(td.clone())
    # one volume per window, the last frame's, the same function as the every-frame encoder's
    assert current[FEATURE_VOLUME].shape == (4, 1, 16, V, V, V)
    torch.testing.assert_close(current[FEATURE_VOLUME][:, 0], volumes[:, 1])
    # the earlier frame's grid and pose no longer matter; the last one's do, through both frames' points
    earlier = td.clone()
    earlier[VOXEL_GRID][:, 0] = torch.rand(4, 10, V, V, V)
    earlier[AGENT_POS][:, 0] += 1.0
    moved = td.clone()
    moved[VOXEL_GRID][:, 1] = torch.rand(4, 10, V, V, V)
    condition = current[CONDITION]
    unchanged = last(earlier)[CONDITION]  # frame-major: [local_feat, state_feat] of frame 0, then of frame 1
    torch.testing.assert_close(unchanged[:, :64], condition[:, :64])
    torch.testing.assert_close(unchanged[:, 128:], condition[:, 128:])
    changed = (last(moved)[CONDITION] - condition).abs().unflatten(-1, (2, -1))
    assert changed[:, 0, :64].max() > 1e-4 and changed[:, 1, :64].max() > 1e-4  # both frames' local_feat
    # an unbatched window [To, ...], as an env step gives it, is read the same way
    single = last(td[0].clone())
    torch.testing.assert_close(single[CONDITION], condition[0])
    assert single[FEATURE_VOLUME].shape == (1, 16, V, V, V)
    with pytest.raises(ValueError, match="voxel_frames='last' needs a frame axis"):
        GlobalVoxelEncoder(voxel_frames="last")(TensorDict({VOXEL_GRID: torch.rand(10, V, V, V)}, []))
    with pytest.raises(ValueError, match="voxel_frames: expected one of"):
        GlobalVoxelEncoder(voxel_frames="first")


def test_volume_dropout_drops_whole_frames_in_training_only():
    torch.manual_seed(0)
    fused = _opened(LocalPointEncoder(volume_channels=16, point_bounds=UNIT_BOX, volume_dropout=0.5))
    plain = _opened(LocalPointEncoder(volume_channels=16, point_bounds=UNIT_BOX))
    plain.load_state_dict(fused.state_dict())
    g = torch.Generator().manual_seed(4)
    td = TensorDict(point_cloud=torch.rand(64, 2, 50, 3, generator=g),
                    feature_volume=torch.randn(64, 2, 16, V, V, V, generator=g), batch_size=[64])
    without = TensorDict(point_cloud=td["point_cloud"], feature_volume=torch.zeros_like(td["feature_volume"]),
                         batch_size=[64])
    # in eval mode it is the plain encoder
    fused.eval(), plain.eval()
    torch.testing.assert_close(fused(td.clone())[LOCAL_FEAT], plain(td.clone())[LOCAL_FEAT])
    # in training mode each frame either reads no volume (DP3's feature) or the volume scaled by 2
    fused.train()
    out = fused(td.clone())[LOCAL_FEAT]
    dropped = (out - plain(without.clone())[LOCAL_FEAT]).abs().amax(-1) < 1e-6
    doubled = td.clone()
    doubled["feature_volume"] = 2 * td["feature_volume"]
    kept = (out - plain(doubled)[LOCAL_FEAT]).abs().amax(-1) < 1e-6
    assert bool((dropped ^ kept).all())  # every frame one or the other
    assert 0.3 < dropped.float().mean() < 0.7
    with pytest.raises(ValueError, match="volume_dropout: expected a probability"):
        LocalPointEncoder(volume_channels=16, point_bounds=UNIT_BOX, volume_dropout=1.0)


def test_max_pool_is_max_in_both_modes_and_keeps_max_gradient():
    from dp4rl.modules.encoders.pooling import max_pool

    x = torch.randn(2, 3, 50, 8, dtype=torch.float64, requires_grad=True)
    expected = x.detach().max(dim=-2).values
    with torch.inference_mode():
        assert torch.equal(max_pool(x.detach(), dim=-2), expected)  # amax, no indices
    pooled = max_pool(x, dim=-2)
    assert torch.equal(pooled.detach(), expected)
    (grad,) = torch.autograd.grad(pooled.sum(), x)
    # max's backward: one unit of gradient per output, at its argmax.
    assert torch.equal(grad.sum(dim=-2), torch.ones_like(expected))
    assert torch.equal(grad, (x == expected.unsqueeze(-2)).double())


@pytest.mark.parametrize(
    "transposed,stride,size",
    [(False, 1, 8), (False, 2, 8), (True, 2, 4), (False, 2, 16), (True, 2, 8)],
    ids=["conv-s1", "conv-s2", "transposed", "conv-above-the-bound", "transposed-above-the-bound"],
)
def test_voxel_unet_layers_weight_gradient_as_a_forward_convolution_matches_pytorchs(transposed, stride, size):
    from dp4rl.modules.encoders import voxel_conv

    torch.manual_seed(0)
    kind, reference_kind = (
        (voxel_conv.ConvTranspose3d, nn.ConvTranspose3d) if transposed else (voxel_conv.Conv3d, nn.Conv3d)
    )
    extra = {"output_padding": stride - 1} if transposed else {}
    layer = kind(6, 5, 3, stride=stride, padding=1, bias=False, **extra)
    reference = reference_kind(6, 5, 3, stride=stride, padding=1, bias=False, **extra)
    reference.load_state_dict(layer.state_dict())
    x = torch.randn(3, 6, size, size, size).contiguous(memory_format=torch.channels_last_3d).requires_grad_(True)
    out, expected = layer(x), reference(x)
    largest = max(x[0, 0].numel(), out[0, 0].numel())
    taken = largest <= voxel_conv.WEIGHT_GRAD_AS_CONV_MAX_VOXELS
    assert ("WeightGradAsConv" in type(out.grad_fn).__name__) == taken
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
    upstream = torch.randn_like(expected)
    grads = torch.autograd.grad(out, (x, layer.weight), upstream)
    expected_grads = torch.autograd.grad(expected, (x, reference.weight), upstream)
    for grad, expected_grad in zip(grads, expected_grads, strict=True):
        torch.testing.assert_close(grad, expected_grad, atol=1e-4, rtol=1e-5)
    # Inference, a batch of one, and the input's gradient alone take PyTorch's usual autograd.
    with torch.no_grad():
        torch.testing.assert_close(layer(x), expected, atol=1e-5, rtol=0)
    assert "WeightGradAsConv" not in type(layer(x[:1]).grad_fn).__name__
    layer.weight.requires_grad_(False)
    assert "WeightGradAsConv" not in type(layer(x).grad_fn).__name__
