"""``make_*`` builders of the DP4 robosuite recipe: data, policy, losses, optimizer, evaluation env."""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import random
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase, InitTracker, StepCounter, TransformedEnv

from dp4rl import keys
from dp4rl.data import DemoDataset, collect_demos, load_demo_buffer, scene_bounds, workspace_bounds
from dp4rl.envs import EpisodeNoise, make_env, seeded_episodes
from dp4rl.modules.diffusion import DiffusionActor
from dp4rl.modules.encoders import GlobalVoxelEncoder
from dp4rl.modules.gaussian import DeformationNet, GaussianRasterizer, GaussianRegressor
from dp4rl.objectives import ActionDiffusionLoss, DP4Loss, GaussianWorldModelLoss
from dp4rl.policy import Policy, PolicySpec, TrainedPolicy, env_transform, observation_transforms
from dp4rl.policy import make_policy as make_policy_from_spec
from dp4rl.robosuite_logging import install as robosuite_log_filter

log = logging.getLogger(__name__)


def resolve_device(name: str) -> torch.device:
    """``auto`` is CUDA when available, else CPU; anything else is passed to ``torch.device``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def make_dataset(cfg: DictConfig) -> DemoDataset:
    """The task's demo dataset, collected with the scripted expert when missing or incomplete."""
    return collect_demos(
        cfg.task.env_name,
        cfg.data.num_demos,
        Path(cfg.data.root),
        seed=cfg.data.seed,
        image_size=cfg.preset.image_size,
        horizon=cfg.task.max_steps,
        num_points=cfg.preset.num_points,
        point_cloud_colors=cfg.encoder.point_colors,
        workers=cfg.data.workers,
    )


def policy_spec(cfg: DictConfig, dataset: DemoDataset) -> PolicySpec:
    """The spec of the policy ``cfg`` trains on ``dataset`` (saved in every checkpoint; see ``dp4rl.policy``)."""
    frames = dataset.frames
    state_dim, action_dim = frames[keys.AGENT_POS].shape[-1], frames[keys.ACTION].shape[-1]
    return PolicySpec(
        encoder=cfg.encoder.name,
        # The preset's encoder keywords as they are: make_observation_encoder sorts them out.
        encoder_kwargs={
            "state_dim": state_dim,
            "point_bounds": task_bounds(cfg),  # the crop box: every point of the cloud lies inside it
            "volume_bounds": grid_bounds(cfg) or task_bounds(cfg),  # where the feature volume lies
            **OmegaConf.to_container(cfg.preset.encoder, resolve=True),
        },
        state_dim=state_dim,
        action_dim=action_dim,
        bounds=task_bounds(cfg),
        image_size=cfg.preset.image_size,
        num_points=cfg.preset.num_points,
        unet_kwargs=OmegaConf.to_container(cfg.preset.unet, resolve=True),
        voxel_resolution=cfg.preset.encoder.get("voxel_resolution"),
        point_colors=cfg.encoder.point_colors,
        voxel_bounds=grid_bounds(cfg),
        horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps,
        num_inference_steps=cfg.preset.num_inference_steps,
    )


def make_policy(cfg: DictConfig, dataset: DemoDataset, device: torch.device) -> Policy:
    """Encoder from the registry (by ``encoder.name``) and a DDIM ``DiffusionActor``, normalizers fitted on ``dataset``."""
    frames = dataset.frames
    policy = make_policy_from_spec(
        policy_spec(cfg, dataset), states=frames[keys.AGENT_POS], actions=frames[keys.ACTION]
    )
    return policy.to(device)


def make_world_model_loss(
    cfg: DictConfig, policy: Policy, action_dim: int, bounds
) -> GaussianWorldModelLoss | None:
    if not cfg.encoder.world_model:
        return None
    # The regressor samples the voxel encoder's feature volume: its width sets the regressor's input.
    volumes = [m for m in policy.encoder.modules() if isinstance(m, GlobalVoxelEncoder)]
    if not volumes:
        raise ValueError(
            f"encoder={cfg.encoder.name} makes no feature volume for the world model (world_model=true)"
        )
    feature_dim = volumes[0].volume_channels
    bounds = policy.spec.voxel_bounds or bounds  # the Gaussians live where the volume does
    wm = cfg.preset.world_model
    use_dynamics = bool(cfg.encoder.use_dynamics)
    return GaussianWorldModelLoss(
        GaussianRegressor(feature_dim, bounds, hidden_dim=wm.hidden_dim),
        DeformationNet(feature_dim, action_dim, bounds, hidden_dim=wm.hidden_dim) if use_dynamics else None,
        GaussianRasterizer(wm.render_size, wm.render_size),
        num_gaussians=wm.num_gaussians,
        use_rgb=cfg.encoder.use_rgb,
        use_depth=cfg.encoder.use_depth,
        use_dynamics=use_dynamics,
        depth_scale=wm.depth_scale,
        coverage_weight=wm.coverage_weight,
        # The deformation net sees actions in [-1, 1], as the actor does.
        action_normalizer=policy.actor.action_normalizer,
        warmup_steps=wm.warmup_steps,
        workspace_only=wm.workspace_only,
        max_frames=wm.max_frames,
    )


def make_loss(cfg: DictConfig, policy: Policy, action_dim: int, bounds, device: torch.device) -> DP4Loss:
    """``DP4Loss``; with ``encoder=dp3`` (lambdas 0, no world model) it is exactly the DP3 baseline."""
    world_model = make_world_model_loss(cfg, policy, action_dim, bounds)
    return DP4Loss(
        policy.encoder,
        ActionDiffusionLoss(policy.actor),
        world_model,
        lambda_3d=cfg.encoder.lambda_3d,
        lambda_4d=cfg.encoder.lambda_4d,
    ).to(device)


def make_buffer(
    cfg: DictConfig,
    dataset: DemoDataset,
    loss: DP4Loss,
    bounds,
    generator: torch.Generator,
    batch_size: int | None = None,
) -> ReplayBuffer:
    """Training windows with the sample-time transforms the loss needs (voxels and points only for DP4).

    ``batch_size`` defaults to ``preset.batch_size`` (a rank of a multi-process run samples its share).
    """
    # The FPS point cloud is stored at write time; only the cheap rest is recomputed when sampled.
    transforms = observation_transforms(
        set(loss.in_keys) - {keys.POINT_CLOUD},
        bounds=bounds,
        num_points=cfg.preset.num_points,
        voxel_resolution=cfg.preset.encoder.get("voxel_resolution"),
        point_colors=cfg.encoder.point_colors,
        voxel_bounds=grid_bounds(cfg),
    )
    return load_demo_buffer(
        dataset,
        horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps,
        batch_size=cfg.preset.batch_size if batch_size is None else batch_size,
        transforms=transforms,
        precompute=cfg.preset.precompute_transforms,
        next_frame=loss.uses_world_model,
        obs_keys=loss.in_keys,
        generator=generator,
    )


def make_optimizer(
    cfg: DictConfig, loss: DP4Loss
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW with a linear warm-up and a cosine decay to zero at ``preset.num_updates``."""
    optimizer = torch.optim.AdamW(
        [p for p in loss.parameters() if p.requires_grad],
        lr=cfg.optim.lr,
        betas=tuple(cfg.optim.betas),
        weight_decay=cfg.optim.weight_decay,
        # The fused kernel is ~4x faster than the per-tensor loop for the UNet (measured on CPU).
        fused=True,
    )
    warmup, total = cfg.optim.warmup_steps, cfg.preset.num_updates

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def make_eval_env(cfg: DictConfig, policy: Policy, device: torch.device) -> TransformedEnv:
    """One task env that makes the policy's observations itself: its observation transforms and frame history
    (``Policy.env_transform``), the layout of the tutorial and of :func:`rollout_episode`.

    :func:`evaluate` runs the same episodes on the raw frames (:func:`make_frame_env`), the policy
    carrying its transforms (``TrainedPolicy``).
    """
    env = make_task_env(cfg, policy.spec.image_size, device)
    return TransformedEnv(env, env_transform(policy.spec, policy.observation_keys))


def make_frame_env(cfg: DictConfig, image_size, device: torch.device) -> TransformedEnv:
    """The env :func:`evaluate` runs: the task's raw frames and ``is_init`` (module level: workers unpickle it)."""
    return TransformedEnv(make_task_env(cfg, image_size, device), InitTracker())


def make_task_env(cfg: DictConfig, image_size, device: torch.device) -> EnvBase:
    """The task env of evaluation: RGB-D frames and ``agent_pos``, episodes of at most ``eval.max_steps`` steps."""
    # The task's name picks the simulator (robosuite, or MetaWorld for e.g. task=mw_button_press).
    return make_env(
        cfg.task.env_name, image_size=image_size, horizon=cfg.eval.max_steps, seed=cfg.eval.seed, device=device
    )


def task_bounds(cfg: DictConfig):
    return workspace_bounds(cfg.task.env_name)


def grid_bounds(cfg: DictConfig):
    """The voxel grid's own box with ``preset.voxel_bounds=scene`` (the paper's full view), else ``None``."""
    choice = cfg.preset.get("voxel_bounds", "workspace")
    if choice not in ("workspace", "scene"):
        raise ValueError(f"preset.voxel_bounds: expected 'workspace' or 'scene', got {choice!r}")
    return scene_bounds(cfg.task.env_name) if choice == "scene" else None


def evaluate(
    cfg: DictConfig,
    policy: Policy,
    *,
    seed: int,
    episodes: int,
    videos: int = 0,
    progress: bool = False,
) -> tuple[float, list[np.ndarray]]:
    """Success rate over ``episodes`` seeded episodes (``seed``, ``seed + 1``, ...) and up to ``videos`` RGB clips.

    The episodes are a TorchRL collector run (:func:`~dp4rl.envs.seeded_episodes`): in this process
    with ``eval.workers=1``, else in that many worker processes, each with its own env and its own copy
    of the policy, started for this evaluation and closed after it. The policy acts as a
    ``TrainedPolicy`` (observation transforms, frame history, encoder and actor, in eval mode) on the
    env's raw frames, so a rollout holds frames and actions, never voxel grids; only the actions, the
    frames filmed and the success flags are kept. Episode ``i`` seeds the env and the actor's own
    generator with ``seed + i`` whichever process runs it (``SeedEpisodes``, ``EpisodeNoise``), so
    evaluation neither consumes nor depends on the training RNG, the other episodes or ``eval.workers``:
    the same checkpoint gives the same number every time, the episodes of :func:`rollout_episode` on
    :func:`make_eval_env` (tested). ``progress`` shows a bar of the episodes done and the successes so far.
    """
    modules = policy.modules()
    training = modules.training
    trained = EpisodeNoise(TrainedPolicy(policy))
    create_env = functools.partial(make_frame_env, cfg, policy.spec.image_size, trained.policy.device)
    # Only what is scored and filmed.
    kept = [keys.ACTION, keys.RGB, (keys.NEXT, keys.RGB), (keys.NEXT, keys.SUCCESS)]
    rollouts = seeded_episodes(create_env, trained, seed, episodes, workers=cfg.eval.workers, keys=kept)
    successes, clips = [], []
    bar = tqdm.tqdm(
        total=episodes, desc="eval", unit="ep", leave=False, dynamic_ncols=True, disable=not progress
    )
    try:
        with bar:
            for episode, rollout in enumerate(rollouts):
                successes.append(bool(rollout["next", keys.SUCCESS].any()))
                bar.update(1)
                bar.set_postfix(successes=f"{sum(successes)}/{len(successes)}")
                if episode < videos:
                    clips.append(torch.cat((rollout[keys.RGB][:1], rollout["next", keys.RGB])).cpu().numpy())
    finally:
        rollouts.close()
        policy.actor.generator = None
        modules.train(training)
    return float(np.mean(successes)), clips


def rollout_episode(
    env: EnvBase,
    actor: TensorDictModuleBase,
    sampler: DiffusionActor,
    seed: int,
    max_steps: int,
    kept: list | None = None,
) -> TensorDictBase:
    """One episode of ``env`` under ``actor``, the env and ``sampler.generator`` (the actor's noise) seeded ``seed``.

    A single-episode collector run (:func:`~dp4rl.envs.seeded_episodes`), ended by the env or after
    ``max_steps`` steps: ``[T]`` steps as ``env.rollout`` gives them, each restricted to ``kept`` as
    it is taken (``None`` keeps every entry, every observation included). On :func:`make_eval_env`
    with ``policy.env_actor()`` it is the episode ``seed`` of :func:`evaluate`.
    """
    capped = TransformedEnv(env, StepCounter(max_steps), auto_unwrap=False)
    try:
        (rollout,) = seeded_episodes(capped, EpisodeNoise(actor, sampler), seed, 1, keys=kept)
    finally:
        sampler.generator = None
    return rollout


def save_video(path: Path, frames: np.ndarray, fps: int = 20) -> Path:
    """Writes an ``[T, H, W, 3]`` uint8 clip as mp4 when imageio-ffmpeg is installed, else as a GIF."""
    import imageio.v2 as imageio

    try:
        import imageio_ffmpeg  # noqa: F401

        path = path.with_suffix(".mp4")
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    except ImportError:
        path = path.with_suffix(".gif")
        imageio.mimwrite(path, list(frames), duration=1000 / fps, loop=0)
    return path


def top5_mean(rates: Sequence[float]) -> float:
    """The paper's metric: the mean of the five best periodic evaluations (of all, when fewer)."""
    best = sorted(rates, reverse=True)[:5]
    return sum(best) / len(best) if best else float("nan")


def eval_folder(checkpoint: str | os.PathLike) -> Path:
    """Where ``mode=eval`` of ``checkpoint`` writes: ``<its run folder>/eval/<its name>/``.

    The run folder is the one above ``checkpoints/`` for a checkpoint the recipe wrote, else the
    checkpoint's own folder. Nothing of the training run is written over.
    """
    checkpoint = Path(checkpoint)
    run = checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent
    return run / "eval" / checkpoint.stem


def start_run_log(folder: Path, log: logging.Logger) -> None:
    """Also logs to ``folder/dp4_robosuite.log`` (appended) and routes robosuite's messages through it.

    robosuite logs through its own console handler *and* propagates to the root logger, so each of its
    lines came twice; with its handler removed they come once, on the console and in the file. The
    known-harmless ones are filtered by ``dp4rl.envs`` (one line here says which).
    """
    handler = logging.FileHandler(folder / "dp4_robosuite.log")
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    logging.getLogger().addHandler(handler)
    quiet = robosuite_log_filter()  # the filter ``import dp4rl`` installed
    robosuite_logger = logging.getLogger(quiet.logger_name)
    for robosuite_handler in list(robosuite_logger.handlers):
        robosuite_logger.removeHandler(robosuite_handler)
    log.info("%s", quiet.summary())


def git_commit() -> str | None:
    """The commit of this checkout, with ``-dirty`` when tracked files differ from it; ``None`` without git."""
    repo = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        )
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit.stdout.strip() + ("-dirty" if status.stdout.strip() else "")


def write_summary(
    path: Path,
    cfg: DictConfig,
    evaluations: Sequence[tuple[int, float]],
    *,
    updates: int,
    wall_seconds: float,
    finished: bool,
    **extra: Any,
) -> dict[str, Any]:
    """Writes the run's result as JSON, atomically (a reader never sees half a file); returns it.

    ``evaluations`` are ``(update, success rate)`` pairs in order; ``final_success_rate`` is the last,
    ``top5_mean_success_rate`` the paper's metric over all of them. ``extra`` adds fields (the
    evaluated checkpoint of ``mode=eval``).
    """
    rates = [rate for _, rate in evaluations]
    summary = {
        "mode": cfg.mode,
        "task": cfg.task.env_name,
        "encoder": cfg.encoder.name,
        "preset": cfg.preset.name,
        "seed": cfg.seed,
        "finished": finished,
        "updates": updates,
        "eval_episodes": cfg.eval.episodes,
        "evaluations": [{"update": step, "success_rate": rate} for step, rate in evaluations],
        "final_success_rate": rates[-1] if rates else None,
        "top5_mean_success_rate": top5_mean(rates) if rates else None,
        "wall_seconds": round(wall_seconds, 1),
        "git_commit": git_commit(),
        **extra,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(summary, indent=1) + "\n")
    os.replace(tmp, path)
    return summary
