"""The regressor + rasterizer fitting one real robosuite frame (``benchmarks/world_model_fit.py`` runs it long).

The helpers here are the benchmark's too, so what is benchmarked is what is tested.
"""

import math
import time

import pytest
import torch
from tensordict import TensorDict

from dp4rl.envs import RobosuiteEnv
from dp4rl.keys import CAM_TO_WORLD, DEPTH, INTRINSICS, LOSS_3D, RGB, VOXEL_GRID
from dp4rl.modules.gaussian import GaussianRasterizer, GaussianRegressor
from dp4rl.objectives import GaussianWorldModelLoss
from dp4rl.transforms import CropPointCloud, DepthToPointCloud, Voxelize

#: Encloses everything robosuite's Lift agentview camera sees, so every pixel can be explained.
SCENE_BOUNDS = ((-2.2, -1.3, -0.05), (0.5, 1.3, 1.5))
#: The table-top workspace the recipe crops to.
WORKSPACE_BOUNDS = ((-0.5, -0.5, 0.78), (0.5, 0.5, 1.3))


def lift_frame(image_size: int = 84, seed: int = 0) -> TensorDict:
    """The first frame of a seeded RobosuiteEnv("Lift") episode: rgb, depth, intrinsics, cam_to_world."""
    env = RobosuiteEnv("Lift", image_size=image_size, seed=seed)
    try:
        return env.reset().select(RGB, DEPTH, INTRINSICS, CAM_TO_WORLD)
    finally:
        env.close()


def frame_batch(frame: TensorDict, bounds, voxel_resolution: int = 32) -> TensorDict:
    """The frame as a ``[1]`` batch with one observed step, lifted, cropped and voxelized."""
    lifted = Voxelize(bounds, voxel_resolution)(CropPointCloud(bounds)(DepthToPointCloud()(frame.clone())))
    return TensorDict({key: value[None, None] for key, value in lifted.items()}, batch_size=[1])


def fit_loss(bounds, *, num_gaussians: int = 1024, render_size: int = 64, workspace_only: bool = False):
    """Regressor + rasterizer on the voxel grid as the feature volume (no encoder, no dynamics).

    Depth is scored in units of the depth extent of what is rendered, as the recipe's presets do:
    0.3 m for the table-top workspace, 1 m for the whole view.
    """
    loss = GaussianWorldModelLoss(
        GaussianRegressor(10, bounds),
        None,
        GaussianRasterizer(render_size, render_size),
        num_gaussians=num_gaussians,
        use_dynamics=False,
        workspace_only=workspace_only,
        depth_scale=0.3 if workspace_only else 1.0,
    )
    loss.set_keys(feature_volume=VOXEL_GRID)
    return loss


@torch.no_grad()
def frame_metrics(loss: GaussianWorldModelLoss, batch: TensorDict, seed: int = 0) -> dict:
    """PSNR (dB) over the RGB-loss pixels; median |depth error| (cm) and alpha > 0.5 coverage over valid depth.

    The depth compared is the surface depth ``D / alpha`` (what a depth sensor reports), so that
    coverage, measured by itself, does not count twice.
    """
    gaussians, _ = loss.reconstruct(batch, generator=torch.Generator().manual_seed(seed))
    targets = loss.targets(batch, next_frame=False)
    rgb, depth, alpha = loss.rasterizer(gaussians, targets.intrinsics, targets.cam_to_world)
    depth = loss.rasterizer.surface_depth(depth, alpha)
    mse = ((rgb - targets.rgb) ** 2)[targets.mask.expand_as(rgb)].mean()
    mask = targets.depth_mask
    return {
        "psnr": -10 * math.log10(float(mse)),
        "depth_cm": 100 * float((depth - targets.depth).abs()[mask].median()),
        "coverage": float((alpha > 0.5)[mask].float().mean()),
    }


def fit(loss, batch, steps: int, lr: float, eval_every: int) -> list[dict]:
    """Adam on ``loss_3d``; metrics every ``eval_every`` steps (and at 0), each with the elapsed time."""
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    history, start = [], time.perf_counter()
    for step in range(steps + 1):
        if step % eval_every == 0:
            history.append(
                {"step": step, **frame_metrics(loss, batch), "seconds": time.perf_counter() - start}
            )
        if step < steps:
            out = loss(batch)
            optimizer.zero_grad()
            out[LOSS_3D].backward()
            optimizer.step()
    return history


@pytest.mark.parametrize(
    "bounds, workspace_only, max_depth_cm",
    # The cpu preset's set-up (table-top box, renders compared there) fits depth to a few mm fast; the
    # whole view (walls 2-3 m away, 1024 Gaussians) reaches ~2-2.6 cm here with the un-normalised
    # depth, whose optimum lets low alpha lean on farther Gaussians until coverage closes (the
    # benchmark runs it long).
    [(WORKSPACE_BOUNDS, True, 1.0), (SCENE_BOUNDS, False, 3.0)],
    ids=["workspace", "scene"],
)
def test_fits_one_real_robosuite_frame(bounds, workspace_only, max_depth_cm):
    torch.manual_seed(0)
    batch = frame_batch(lift_frame(), bounds)
    loss = fit_loss(bounds, workspace_only=workspace_only)
    # 150 steps ended on the plateau at ~20 dB (19.99 with MuJoCo 3.3.0, 20.01 with 3.3.7); by 250 both
    # are past it at ~26 dB, so the bound below keeps a 3 dB margin.
    history = fit(loss, batch, steps=250, lr=2e-3, eval_every=250)
    first, last = history[0], history[-1]
    assert first["psnr"] < 10
    # The benchmark reaches >= 25 dB; this short run only has to be on its way.
    assert last["psnr"] > 23, history
    assert last["depth_cm"] < max_depth_cm and last["coverage"] > 0.95, history
    # Depth counts: an MSE in m^2 on the alpha-normalised depth was ~0.2% of loss_3d on this frame.
    with torch.no_grad():
        out = loss(batch)
    depth_share = float(loss.depth_weight * out["unweighted_loss_3d_depth"] / out[LOSS_3D])
    assert depth_share > 0.2, f"the depth term is {depth_share:.1%} of loss_3d"
