"""GaussianWorldModelLoss on a synthetic plane moved by the action: terms, switches, warm-up, keys, targets,
learned dynamics, the image grid, and inside DP4Loss (tests/test_gaussian_fit.py fits a real frame)."""

import imageio.v3 as iio
import pytest
import torch
from tensordict import TensorDict

from dp4rl.keys import CAM_TO_WORLD, DEPTH, INTRINSICS, LOSS_3D, LOSS_4D, NEXT, NEXT_FRAME_VALID, RGB
from dp4rl.modules.gaussian import DeformationNet, GaussianRasterizer, GaussianRegressor, Gaussians
from dp4rl.objectives import GaussianWorldModelLoss
from dp4rl.objectives.world_model import TERMS
from dp4rl.utils import save_world_model_grid

PLANE_BOUNDS = ((-0.6, -0.6, 0.5), (0.6, 0.6, 1.5))
SIZE = 24


def plane_gaussians(shift: torch.Tensor, side: int = 14) -> Gaussians:
    """A coloured grid of Gaussians on z = 1, translated by ``shift [B, 3]``: ``[B, side * side]``."""
    axis = torch.linspace(-0.3, 0.3, side)
    y, x = torch.meshgrid(axis, axis, indexing="ij")
    means = torch.stack((x, y, torch.ones_like(x)), -1).reshape(-1, 3)
    colors = (
        torch.stack((x + 0.5, y + 0.5, 0.5 + 0.4 * torch.sign(torch.sin(12 * x))), -1)
        .reshape(-1, 3)
        .clamp(0, 1)
    )
    batch, num = len(shift), len(means)
    return Gaussians(
        means=means + shift[:, None],
        colors=colors.expand(batch, num, 3),
        quats=torch.tensor([1.0, 0, 0, 0]).expand(batch, num, 4),
        scales=torch.full((batch, num, 3), 0.025),
        opacities=torch.full((batch, num, 1), 0.95),
        batch_size=[batch, num],
    )


def camera_k(size: int = SIZE) -> torch.Tensor:
    return torch.tensor([[size * 1.1, 0, (size - 1) / 2], [0, size * 1.1, (size - 1) / 2], [0, 0, 1]])


def render_frame(gaussians: Gaussians, size: int = SIZE) -> dict:
    """What an RGB-D camera would see of the Gaussians: colour, and depth where they are opaque."""
    batch = gaussians.batch_size[0]
    k, pose = camera_k(size).expand(batch, 3, 3), torch.eye(4).expand(batch, 4, 4)
    rgb, depth, alpha = GaussianRasterizer(size, size, depth_mode="expected")(gaussians, k, pose)
    return {
        RGB: (rgb * 255).round().to(torch.uint8),
        DEPTH: torch.where(alpha > 0.5, depth, 0.0),
        INTRINSICS: k.clone(),
        CAM_TO_WORLD: pose.clone(),
    }


def plane_batch(actions: torch.Tensor, n_obs: int = 2, horizon: int = 4) -> TensorDict:
    """Frame t shows the plane, frame t + 1 the plane moved by ``0.1 * action[:, :3]``."""
    batch = len(actions)
    current = plane_gaussians(torch.zeros(batch, 3))
    shift = torch.zeros(batch, 3)
    shift[:, :2] = 0.1 * actions[:, :2]
    frame = render_frame(current)
    obs = {key: value[:, None].expand(batch, n_obs, *value.shape[1:]).clone() for key, value in frame.items()}
    points = current.means[:, None].expand(batch, n_obs, -1, 3).clone()
    chunk = torch.zeros(batch, horizon, actions.shape[-1])
    chunk[:, n_obs - 1] = actions
    return TensorDict(
        {
            **obs,
            "points": points,
            "point_mask": torch.ones(points.shape[:-1], dtype=torch.bool),
            "feature_volume": torch.zeros(batch, n_obs, 4, 4, 4, 4),
            "action_chunk": chunk,
            NEXT: TensorDict(render_frame(plane_gaussians(shift)), [batch]),
            NEXT_FRAME_VALID: torch.ones(batch, dtype=torch.bool),
        },
        batch_size=[batch],
    )


def make_loss(**kwargs) -> GaussianWorldModelLoss:
    torch.manual_seed(0)
    options = {"num_gaussians": 150, "warmup_steps": 0, **kwargs}
    return GaussianWorldModelLoss(
        GaussianRegressor(4, PLANE_BOUNDS, hidden_dim=64, num_blocks=2, init_opacity=0.5, init_scale=0.03),
        DeformationNet(4, 2, PLANE_BOUNDS, hidden_dim=64) if options.get("use_dynamics", True) else None,
        GaussianRasterizer(SIZE, SIZE),
        **options,
    )


def manual_terms(loss, batch, seed):
    """The 3D RGB, depth and coverage terms computed by hand from the loss's own pieces."""
    torch.manual_seed(seed)
    gaussians, _ = loss.reconstruct(batch)
    targets = loss.targets(batch, next_frame=False)
    rgb, depth, alpha = loss.rasterizer(gaussians, targets.intrinsics, targets.cam_to_world)
    rgb_term = ((rgb - targets.rgb) ** 2).mean()
    depth_term = (((depth - targets.depth) / loss.depth_scale) ** 2)[targets.depth_mask].mean()
    coverage_term = ((alpha - targets.depth_mask.float()) ** 2).mean()
    return rgb_term, depth_term, coverage_term


@pytest.mark.parametrize("use_rgb,use_depth", [(True, True), (True, False), (False, True)])
def test_loss_3d_is_the_switched_sum_of_its_terms(use_rgb, use_depth):
    loss = make_loss(
        use_rgb=use_rgb, use_depth=use_depth, depth_weight=3.0, coverage_weight=0.5, use_dynamics=False
    )
    batch = plane_batch(torch.rand(2, 2) * 2 - 1)
    with torch.no_grad():
        torch.manual_seed(7)
        out = loss(batch)
        rgb_term, depth_term, coverage_term = manual_terms(loss, batch, seed=7)
    terms = [f"unweighted_{loss_key}_{term}" for loss_key in (LOSS_3D, LOSS_4D) for term in TERMS]
    assert list(out.keys()) == [LOSS_3D, *terms[:3], LOSS_4D, *terms[3:]] and out[LOSS_3D].shape == ()
    assert rgb_term > 0 and depth_term > 0 and coverage_term > 0
    expected = use_rgb * rgb_term + use_depth * (3.0 * depth_term + 0.5 * coverage_term)
    torch.testing.assert_close(out[LOSS_3D], expected)
    # every term is logged unweighted, whether it is switched on or not
    for name, value in zip(TERMS, (rgb_term, depth_term, coverage_term), strict=True):
        torch.testing.assert_close(out[f"unweighted_{LOSS_3D}_{name}"], value)
    assert out[LOSS_4D] == 0


def test_switch_validation():
    with pytest.raises(ValueError, match="use_rgb and use_depth"):
        make_loss(use_rgb=False, use_depth=False)
    with pytest.raises(ValueError, match="depth_scale > 0"):
        make_loss(depth_scale=0.0)
    with pytest.raises(ValueError, match="needs a DeformationNet"):
        GaussianWorldModelLoss(GaussianRegressor(4, PLANE_BOUNDS), None)


def test_without_dynamics_the_next_frame_is_not_read():
    loss = make_loss(use_dynamics=False)
    assert not any(isinstance(key, tuple) and key[0] == NEXT for key in loss.in_keys)
    batch = plane_batch(torch.rand(2, 2)).exclude(NEXT, "action_chunk")
    assert loss(batch)[LOSS_4D] == 0


def test_warmup_freezes_the_deformation_net_but_trains_the_rest_and_the_step_is_saved():
    loss = make_loss(warmup_steps=2)
    batch = plane_batch(torch.rand(2, 2) * 2 - 1)
    for expected_step in (1, 2):
        assert loss.deformation_frozen
        loss.zero_grad()
        out = loss(batch)
        out[LOSS_4D].backward()
        # loss_4d is computed and trains the regressor, but the deformation net stays as it is
        assert out[LOSS_4D] > 0
        assert all(p.grad is None for p in loss.deformation.parameters())
        assert loss.regressor.offset_head.weight.grad.abs().sum() > 0
        assert int(loss.step) == expected_step
    loss.eval()
    loss(batch)
    assert int(loss.step) == 2, "evaluation does not advance the warm-up"
    loss.train()
    out = loss(batch)
    out[LOSS_4D].backward()
    assert out[LOSS_4D] > 0 and loss.deformation.delta_head.weight.grad.abs().sum() > 0

    state = loss.state_dict()
    assert int(state["step"]) == 3
    resumed = make_loss(warmup_steps=2)
    assert resumed.deformation_frozen
    resumed.load_state_dict(state)
    assert not resumed.deformation_frozen and int(resumed.step) == 3


def test_gradients_reach_the_feature_volume():
    loss = make_loss()
    batch = plane_batch(torch.rand(2, 2))
    volume = torch.randn(2, 2, 4, 4, 4, 4, requires_grad=True)
    batch["feature_volume"] = volume
    out = loss(batch)
    (out[LOSS_3D] + out[LOSS_4D]).backward()
    assert volume.grad[:, -1].abs().sum() > 0, "the last observed frame's volume gets a gradient"
    assert (volume.grad[:, 0] == 0).all(), "earlier frames are not rendered"


def test_set_keys_renames_every_key():
    loss = make_loss()
    batch = plane_batch(torch.rand(2, 2) * 2 - 1)
    renames = {name: f"my_{name}" for name in ("feature_volume", "points", "point_mask", "rgb", "depth",
                                               "intrinsics", "cam_to_world", "action_chunk")}  # fmt: skip
    renames.update(
        {f"next_{name}": ("future", name) for name in ("rgb", "depth", "intrinsics", "cam_to_world")}
    )
    renames["next_frame_valid"] = ("future", "valid")
    renamed = TensorDict(batch_size=batch.batch_size)
    for field, key in renames.items():
        source = (NEXT, field[5:]) if field.startswith("next_") and field != "next_frame_valid" else field
        renamed.set(key, batch.get(source))
    torch.manual_seed(3)
    expected = loss(batch)
    loss.set_keys(**renames)
    assert set(loss.in_keys) == set(renames.values())
    torch.manual_seed(3)
    out = loss(renamed)
    torch.testing.assert_close(out[LOSS_3D], expected[LOSS_3D])
    torch.testing.assert_close(out[LOSS_4D], expected[LOSS_4D])


def test_bad_input_names_the_key():
    loss = make_loss()
    batch = plane_batch(torch.rand(2, 2))
    with pytest.raises(ValueError, match="'depth'"):
        loss(batch.set(DEPTH, batch[DEPTH][..., :5, :]))
    batch = plane_batch(torch.rand(2, 2))
    no_time = batch.clone().set("points", batch["points"][:, 0])
    with pytest.raises(ValueError, match="'points'"):
        loss(no_time)
    with pytest.raises(ValueError, match="'action_chunk'"):
        loss(batch.clone().set("action_chunk", batch["action_chunk"][:, :1]))
    with pytest.raises(ValueError, match=r"'rgb': expected \[\*batch, To, \*, \*, 3\]"):
        loss.targets(
            batch.clone().set(RGB, batch[RGB][:, 0]).set(DEPTH, batch[DEPTH][:, 0]), next_frame=False
        )
    with pytest.raises(ValueError, match="'next', 'depth'"):
        loss.targets(batch.clone().set((NEXT, DEPTH), batch[DEPTH]), next_frame=True)


def test_targets_at_the_render_size():
    height = 2 * SIZE
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (1, 2, height, height, 3), dtype=torch.uint8, generator=gen)
    depth = torch.where(torch.rand(1, 2, height, height, 1, generator=gen) < 0.5, 1.0, 2.0)
    depth[..., 0, 0, :] = float("nan")
    k = camera_k(height)
    batch = TensorDict(
        rgb=rgb, depth=depth, intrinsics=k.expand(1, 2, 3, 3), cam_to_world=torch.eye(4).expand(1, 2, 4, 4),
        batch_size=[1],
    )  # fmt: skip
    targets = make_loss().targets(batch, next_frame=False)
    blocks = rgb[0, -1].float().div(255).reshape(SIZE, 2, SIZE, 2, 3).mean((1, 3))
    torch.testing.assert_close(targets.rgb[0], blocks)  # area average
    valid = targets.depth[targets.depth_mask]
    assert set(valid.unique().tolist()) <= {1.0, 2.0}, "depth is picked, never blended"
    assert targets.depth_mask.float().mean() > 0.95
    # A point seen at pixel centre (u, v) of the full image is seen at ((u + 0.5) / 2 - 0.5, ...) in the render.
    u, v, z = 37.0, 12.0, 1.3
    point = torch.tensor([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])
    projected = targets.intrinsics[0] @ point
    torch.testing.assert_close(
        projected[:2] / projected[2], torch.tensor([(u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5])
    )


def test_workspace_only_ignores_pixels_outside_the_box():
    batch = plane_batch(torch.zeros(2, 2))
    depth = batch[DEPTH].clone()
    depth[..., :, : SIZE // 2, :] = 3.0  # the left half lies beyond the box (z <= 1.5)
    batch[DEPTH] = depth
    loss = make_loss(workspace_only=True, use_dynamics=False)
    targets = loss.targets(batch, next_frame=False)
    assert not targets.mask[..., : SIZE // 2, :].any() and targets.mask[..., SIZE // 2 :, :].any()
    with torch.no_grad():
        torch.manual_seed(0)
        before = loss(batch)[LOSS_3D]
        changed = batch.clone()
        changed[RGB][..., : SIZE // 2, :] = 0
        torch.manual_seed(0)
        after = loss(changed)[LOSS_3D]
    torch.testing.assert_close(before, after)


def test_deformation_net_learns_the_action_conditioned_motion():
    loss = make_loss(warmup_steps=0)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(120):
        out = loss(plane_batch(torch.rand(4, 2, generator=gen) * 2 - 1))
        optimizer.zero_grad()
        (out[LOSS_3D] + out[LOSS_4D]).backward()
        optimizer.step()
    test_batch = plane_batch(torch.rand(8, 2, generator=gen) * 2 - 1)
    with torch.no_grad():
        torch.manual_seed(1)
        learned = loss(test_batch)[LOSS_4D]
        loss.deformation.delta_head.weight.zero_()
        loss.deformation.delta_head.bias.zero_()
        torch.manual_seed(1)
        static = loss(test_batch)[LOSS_4D]
    assert learned < 0.5 * static, (
        f"the predicted next frame ({learned:.4f}) should beat a static one ({static:.4f})"
    )


def test_grid_shows_observed_and_rendered_frames(tmp_path):
    loss = make_loss()
    batch = plane_batch(torch.rand(3, 2))
    grid = save_world_model_grid(tmp_path / "grid.png", loss, batch, max_rows=2, upscale=2)
    gap = 2
    assert grid.shape == (2 * (2 * SIZE + 2 * gap) - 2 * gap, 8 * (2 * SIZE + 2 * gap) - 2 * gap, 3)
    assert torch.equal(torch.from_numpy(iio.imread(tmp_path / "grid.png")), grid)
    tile = 2 * (SIZE + gap)
    observed = grid[: 2 * SIZE, : 2 * SIZE].float()
    assert torch.equal(
        grid[: 2 * SIZE, : 2 * SIZE],
        (loss.targets(batch[:1], next_frame=False).rgb[0] * 255)
        .round()
        .byte()
        .repeat_interleave(2, 0)
        .repeat_interleave(2, 1),
    )
    assert (grid[: 2 * SIZE, tile : tile + 2 * SIZE].float() - observed).abs().mean() > 1, (
        "the render is drawn"
    )


@pytest.mark.parametrize("term", [LOSS_3D, LOSS_4D])
def test_inside_dp4_loss_each_world_model_term_reaches_the_voxel_encoders_first_layer(term):
    from dp4rl.geometry import voxelize
    from dp4rl.modules.diffusion import ConditionalUnet1D, DiffusionActor
    from dp4rl.modules.encoders import make_observation_encoder
    from dp4rl.objectives import ActionDiffusionLoss, DP4Loss

    torch.manual_seed(0)
    batch = plane_batch(torch.rand(2, 2) * 2 - 1).exclude("feature_volume")
    colors = torch.rand(*batch["points"].shape)
    batch["voxel_grid"] = voxelize(batch["points"], colors, batch["point_mask"], PLANE_BOUNDS, 8)
    batch["point_cloud"] = batch["points"][:, :, :64]
    batch["agent_pos"] = torch.randn(2, 2, 9)
    encoder = make_observation_encoder(
        "dp4", n_obs_steps=2, state_dim=9, voxel_resolution=8, volume_channels=16, global_feature_dim=0,
        voxel_pose=True, point_bounds=PLANE_BOUNDS,
    )  # fmt: skip
    actor = DiffusionActor(
        ConditionalUnet1D(action_dim=2, cond_dim=encoder.condition_dim, down_dims=(16, 32, 64))
    )
    world = GaussianWorldModelLoss(
        GaussianRegressor(16, PLANE_BOUNDS, hidden_dim=32),
        DeformationNet(16, 2, PLANE_BOUNDS, hidden_dim=32),
        GaussianRasterizer(SIZE, SIZE),
        num_gaussians=100,
        warmup_steps=0,
    )
    out = DP4Loss(encoder, ActionDiffusionLoss(actor), world)(batch)
    assert {LOSS_3D, LOSS_4D} <= set(out.keys())
    out[term].backward()
    voxel_encoder = encoder.encoders[0]
    first_layer = voxel_encoder.stem[0].weight
    assert first_layer.grad is not None and first_layer.grad.abs().sum() > 0
    assert voxel_encoder.pose_projection.weight.grad.abs().sum() > 0, "the robot pose is shaped too"


def test_max_frames_renders_only_the_first_batch_elements():
    import torch
    from tensordict import TensorDict

    from dp4rl.modules.gaussian import GaussianRasterizer, GaussianRegressor
    from dp4rl.objectives import GaussianWorldModelLoss

    bounds = ((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5))
    k = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 11.5], [0, 0, 1]])
    b, to, h = 5, 2, 24
    frame = TensorDict(
        rgb=torch.randint(0, 255, (b, h, h, 3), dtype=torch.uint8),
        depth=torch.ones(b, h, h, 1),
        intrinsics=k.expand(b, 3, 3),
        cam_to_world=torch.eye(4).expand(b, 4, 4),
        batch_size=[b],
    )
    batch = TensorDict({key: v[:, None].expand(b, to, *v.shape[1:]) for key, v in frame.items()}, [b])
    volume = torch.randn(b, to, 8, 8, 8, 8, requires_grad=True)
    batch.update(
        {
            "feature_volume": volume,
            "points": (torch.rand(b, to, 100, 3) - 0.5) * 0.4 + torch.tensor([0.0, 0.0, 1.0]),
            "point_mask": torch.ones(b, to, 100, dtype=torch.bool),
        }
    )
    regressor = GaussianRegressor(8, bounds, hidden_dim=16)
    subset = GaussianWorldModelLoss(
        regressor, None, GaussianRasterizer(16, 16), num_gaussians=32, use_dynamics=False, max_frames=2
    )
    full = GaussianWorldModelLoss(
        regressor, None, GaussianRasterizer(16, 16), num_gaussians=32, use_dynamics=False
    )
    torch.manual_seed(0)
    subset(batch)["loss_3d"].backward()
    assert volume.grad[:2].abs().sum() > 0 and volume.grad[2:].abs().sum() == 0
    torch.manual_seed(0)
    expected = full(batch[:2])["loss_3d"]
    torch.manual_seed(0)
    assert torch.equal(subset(batch)["loss_3d"], expected)


def test_max_frames_gives_the_feature_volume_its_gradient_in_the_volumes_layout():
    # The 3D UNet's volume is channels-last: a gradient in another layout costs its backward a copy.
    regressor = GaussianRegressor(8, PLANE_BOUNDS, hidden_dim=16)
    batch = plane_batch(torch.rand(3, 2) * 2 - 1)
    volume = torch.randn(3, 2, 8, 8, 8, 8).permute(0, 1, 5, 2, 3, 4).detach().requires_grad_(True)
    batch.set("feature_volume", volume)
    grads = []
    for max_frames, rows in ((2, batch), (None, batch[:2])):
        loss = GaussianWorldModelLoss(regressor, None, GaussianRasterizer(16, 16), num_gaussians=32,
                                      use_dynamics=False, max_frames=max_frames)
        torch.manual_seed(0)
        grads.append(torch.autograd.grad(loss(rows)[LOSS_3D], volume)[0])
    capped, reference = grads
    assert capped.stride() == volume.stride()
    assert reference[:2].abs().sum() > 0
    torch.testing.assert_close(capped, reference, atol=0, rtol=0)


def test_max_frames_renders_the_first_rows_only():
    batch = plane_batch(torch.rand(3, 2) * 2 - 1)
    with torch.no_grad():
        torch.manual_seed(5)
        capped = make_loss(max_frames=2)(batch)
        torch.manual_seed(5)
        first_two = make_loss()(batch[:2])
    torch.testing.assert_close(capped[LOSS_3D], first_two[LOSS_3D])
    torch.testing.assert_close(capped[LOSS_4D], first_two[LOSS_4D])
    with pytest.raises(ValueError, match="max_frames"):
        make_loss(max_frames=0)


def test_gaussians_that_miss_half_the_plane_score_worse_than_ones_that_cover_it():
    loss = make_loss(use_dynamics=False)
    covering = plane_gaussians(torch.zeros(1, 3))
    batch = plane_batch(torch.zeros(1, 2))
    targets = loss.targets(batch, next_frame=False)
    half = covering.means[..., 0] < 0  # the left half of the plane is gone
    missing = covering.replace(opacities=torch.where(half[..., None], 0.0, covering.opacities))
    with torch.no_grad():
        full, holed = loss.frame_terms(covering, targets), loss.frame_terms(missing, targets)
    # un-normalised depth: an uncovered pixel renders depth 0 and costs its whole depth; coverage too
    assert holed["depth"] > 10 * full["depth"] and holed["coverage"] > 10 * full["coverage"]
    assert holed["rgb"] > full["rgb"]


def test_spilled_gaussians_cost_coverage_outside_what_they_should_explain():
    batch = plane_batch(torch.zeros(1, 2))
    depth = batch[DEPTH].clone()
    depth[..., :, : SIZE // 2, :] = 3.0  # the left half of the view lies beyond the box
    batch[DEPTH] = depth
    loss = make_loss(workspace_only=True, use_dynamics=False)
    targets = loss.targets(batch, next_frame=False)
    right = plane_gaussians(torch.zeros(1, 3))
    inside = right.replace(opacities=torch.where(right.means[..., :1] > 0, right.opacities, 0.0))
    with torch.no_grad():
        spilled, kept = loss.frame_terms(right, targets), loss.frame_terms(inside, targets)
    # RGB and depth are not scored off the box, so only the coverage term sees the spill
    assert spilled["coverage"] > 10 * kept["coverage"]


def test_loss_4d_never_reads_a_padded_next_frame():
    loss = make_loss()
    batch = plane_batch(torch.rand(3, 2) * 2 - 1)
    batch[NEXT_FRAME_VALID] = torch.tensor([True, False, True])
    garbage = batch.clone()
    garbage[NEXT, RGB][1] = 0
    garbage[NEXT, DEPTH][1] = float("nan")
    garbage[NEXT, CAM_TO_WORLD][1] = float("nan")
    with torch.no_grad():
        torch.manual_seed(2)
        out = loss(batch)
        torch.manual_seed(2)
        garbled = loss(garbage)
    assert torch.isfinite(garbled[LOSS_4D]) and garbled[LOSS_4D] > 0
    torch.testing.assert_close(garbled[LOSS_4D], out[LOSS_4D])
    # no stored next frame in the batch at all: no dynamics term, nothing rendered for it
    batch[NEXT_FRAME_VALID] = torch.zeros(3, dtype=torch.bool)
    assert loss(batch)[LOSS_4D] == 0
