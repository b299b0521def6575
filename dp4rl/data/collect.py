"""Collect scripted-expert demonstrations into a demo dataset; resumable, also a command-line tool.

The expert is a TorchRL policy and a TorchRL collector runs it (:func:`~dp4rl.envs.seeded_episodes`):
each whole episode it yields is an attempt, stored when it succeeds.

Usage::

    python -m dp4rl.data.collect --task Lift --num-episodes 50 --root data/Lift

Run it again after an interruption (even ``kill -9``) and it continues; on a complete dataset it only
says so.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import time
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from dp4rl.data.point_cloud import point_cloud_transform
from dp4rl.data.storage import CONFIG_FILE, INDEX_FILE, DemoDataset, DemoWriter, _canonical
from dp4rl.data.workspace import workspace_bounds
from dp4rl.envs import env_settings, seeded_episodes
from dp4rl.envs.experts.expert_action import expert_env, follow_expert
from dp4rl.keys import (
    ACTION,
    AGENT_POS,
    CAM_TO_WORLD,
    DEPTH,
    EPISODE_SEED,
    FINAL_FRAME,
    INTRINSICS,
    NEXT,
    RGB,
    SUCCESS,
)

__all__ = ["STORED_KEYS", "collect_demos", "episode_frames", "main"]

logger = logging.getLogger(__name__)

#: Per-frame keys taken from the rollout; ``point_cloud``, ``final_frame`` and ``episode`` are added
#: at write time.
STORED_KEYS = (RGB, DEPTH, INTRINSICS, CAM_TO_WORLD, AGENT_POS, ACTION)


def episode_frames(rollout: TensorDictBase) -> TensorDictBase:
    """The ``T + 1`` stored frames of a ``[T]`` rollout: its ``T`` steps, then the observation after the last action.

    Each of the first ``T`` rows holds the ``STORED_KEYS`` of its step (the observation at ``t`` and
    the action taken there); the last row holds the rollout's final ``("next", ...)`` observation,
    with a copy of the last action (no policy acted on it: the window sampler never trains on it,
    and a copy leaves a range-fitted normalizer unchanged) and ``final_frame`` true. Without it the
    world model's frame ``t + 1`` at the end of an episode could only be a padded copy of frame ``t``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs = {key: torch.arange(3.0)[:, None] for key in ("rgb", "depth", "intrinsics", "cam_to_world", "agent_pos")}
        >>> rollout = TensorDict({**obs, "action": torch.ones(3, 1), "next": {k: v + 1 for k, v in obs.items()}}, [3])
        >>> frames = episode_frames(rollout)
        >>> frames["agent_pos"].flatten().tolist(), frames["final_frame"].tolist()
        ([0.0, 1.0, 2.0, 3.0], [False, False, False, True])
    """
    steps = rollout.select(*STORED_KEYS)
    final = rollout[-1:].get(NEXT).select(*(key for key in STORED_KEYS if key != ACTION))
    final.set(ACTION, steps.get(ACTION)[-1:])
    frames = torch.cat((steps, final.to_tensordict()))
    flags = torch.zeros(frames.shape, dtype=torch.bool, device=frames.device)
    flags[-1] = True
    frames.set(FINAL_FRAME, flags)
    return frames


def collect_demos(
    task: str,
    num_episodes: int,
    root: str | os.PathLike,
    *,
    seed: int = 0,
    robot: str | None = None,
    camera: str | None = None,
    image_size: int = 84,
    control_freq: int | None = None,
    horizon: int = 500,
    num_points: int = 512,
    bounds: Sequence[Sequence[float]] | None = None,
    point_cloud_colors: bool = False,
    fast_render: bool = True,
    max_failures: int | None = None,
    progress: bool = True,
    workers: int = 1,
) -> DemoDataset:
    """Runs the task's scripted expert in a TorchRL collector until ``root`` holds ``num_episodes`` successful episodes.

    Attempt ``k`` (counting failed ones) is the collector's episode seeded ``seed + k``
    (:func:`~dp4rl.envs.seeded_episodes`), so a resumed collection produces
    exactly the episodes an uninterrupted one would. Each successful episode is stored with, per
    frame: ``rgb``, ``depth``, ``intrinsics``, ``cam_to_world``, ``agent_pos``, ``action`` and
    ``point_cloud`` (depth -> world points -> crop to ``bounds`` -> FPS to ``num_points``), and
    committed atomically (see :mod:`dp4rl.data.storage`), followed by one final frame, the observation
    after the last action (:func:`episode_frames`). Failed attempts are counted, not stored.

    Args:
        task (str): a task with a scripted expert (``Lift``, ``Stack``, ``Door``, ``PickPlaceCan``, or a
            MetaWorld task such as ``button-press-v3``); :func:`~dp4rl.envs.make_env` picks the simulator.
        num_episodes (int): successful episodes wanted in ``root``.
        root (path): the dataset folder; resumed if it exists (with the same settings).
        seed (int, optional): base seed. Defaults to 0.
        robot, camera, image_size, control_freq, horizon: as in :class:`~dp4rl.envs.RobosuiteEnv` (or
            :class:`~dp4rl.envs.MetaWorldEnv`); ``None`` is the env's default (:func:`~dp4rl.envs.env_settings`),
            and ``horizon`` bounds an attempt's length.
        num_points (int, optional): points per stored point cloud. Defaults to 512.
        bounds (box, optional): the crop box; defaults to :func:`~dp4rl.data.workspace_bounds`.
        point_cloud_colors (bool, optional): store ``[N, 6]`` xyz + rgb clouds instead of ``[N, 3]``.
        fast_render (bool, optional): see :class:`~dp4rl.envs.RobosuiteEnv`. Defaults to ``True``.
        max_failures (int, optional): raise after this many failed attempts in one call (an expert
            that no longer works should not loop forever). Defaults to ``num_episodes``.
        progress (bool, optional): show a tqdm bar (episodes, attempts, success rate, env steps/s).
        workers (int, optional): processes running attempts, each with its own env and expert; the
            dataset is the same for any number. Defaults to 1 (this process).

    Returns:
        DemoDataset: the dataset in ``root``.
    """
    bounds = workspace_bounds(task) if bounds is None else bounds
    settings = env_settings(task, robot=robot, camera=camera, control_freq=control_freq)
    config = {
        "source": "scripted_expert",
        "task": task,
        **settings,  # robot, camera, control_freq
        "image_size": image_size,
        "horizon": horizon,
        "seed": seed,
        "num_points": num_points,
        "bounds": [list(map(float, corner)) for corner in bounds],
        "point_cloud_colors": point_cloud_colors,
        "fast_render": fast_render,
        "final_frame": True,
    }
    old = _complete_without_final_frames(root, config, num_episodes)
    if old is not None:
        return old
    writer = DemoWriter(root, config, capacity=num_episodes * horizon)
    if writer.num_episodes >= num_episodes:
        logger.info(
            "%s is complete: %d episodes (%d asked), nothing to do", root, writer.num_episodes, num_episodes
        )
        return DemoDataset(root)
    # The expert acts inside each env (ExpertAction), so the attempts can run in worker processes.
    create_env = functools.partial(
        expert_env,
        task,
        **settings,
        image_size=image_size,
        horizon=horizon,
        fast_render=fast_render,
        seed=seed,  # also seeds the model build (object sizes), so a resumed run builds the same scene
    )
    to_point_cloud = point_cloud_transform(bounds, num_points, include_colors=point_cloud_colors)
    _run_expert(create_env, task, writer, num_episodes, seed, max_failures, progress, to_point_cloud, workers)
    logger.info("%s: %d episodes after %d attempts", root, writer.num_episodes, writer.attempts)
    return DemoDataset(root)


def _complete_without_final_frames(root, config, num_episodes) -> DemoDataset | None:
    """A dataset collected before final frames were stored, with these settings and enough episodes.

    It still trains: the world model masks the windows whose frame ``t + 1`` would be padding
    (``next_frame_valid``). More episodes cannot be added to it, because the new ones would end
    differently; the writer then refuses it, naming the setting.
    """
    config_path, index_path = Path(root) / CONFIG_FILE, Path(root) / INDEX_FILE
    if not (config_path.exists() and index_path.exists()):
        return None  # a new dataset, or one stopped before its first commit: the writer resumes it
    stored_config = json.loads(config_path.read_text())
    if stored_config != {key: value for key, value in _canonical(config).items() if key != "final_frame"}:
        return None  # written with final frames, or with other settings: the writer decides
    if len(json.loads(index_path.read_text())["episodes"]) < num_episodes:
        return None
    stored = DemoDataset(root)
    logger.warning(
        "%s was collected without final frames: loss_4d skips the last window of each of its %d episodes "
        "(collect into a new root to train on them)", root, len(stored.episodes)
    )
    return stored


def _run_expert(
    create_env, task, writer, num_episodes, seed, max_failures, progress, to_point_cloud, workers
) -> None:
    """Commits attempts ``writer.attempts, ...`` until ``writer`` holds ``num_episodes`` episodes.

    The attempts are episodes of a TorchRL collector (:func:`~dp4rl.envs.seeded_episodes`, in
    ``workers`` processes): attempt ``k`` is the episode seeded ``seed + k``, each one ended by success
    or by the env's ``horizon``, committed in that order whichever process ran it. The ones the
    collector has started when enough are committed are dropped, as a killed run's are: the next run
    starts again at ``writer.attempts``.
    """
    max_failures = num_episodes if max_failures is None else max_failures
    failures = steps = 0
    started = time.perf_counter()
    bar = tqdm(
        total=num_episodes,
        initial=writer.num_episodes,
        desc=f"{task} demos",
        unit="ep",
        disable=not progress,
    )
    attempts = seeded_episodes(create_env, follow_expert(), seed + writer.attempts, workers=workers)
    with bar, closing(attempts):
        for rollout in attempts:
            steps += rollout.shape[0]
            success = bool(rollout[NEXT, SUCCESS][-1])
            episode = to_point_cloud(episode_frames(rollout)) if success else None
            writer.commit(episode, seed=int(rollout[EPISODE_SEED][0]))
            failures += not success
            bar.update(int(success))
            bar.set_postfix(
                attempts=writer.attempts,
                success=f"{writer.num_episodes / writer.attempts:.0%}",
                steps_per_s=f"{steps / (time.perf_counter() - started):.0f}",
            )
            if failures > max_failures:
                raise RuntimeError(
                    f"collect_demos({task!r}): {failures} failed attempts in this run, more than "
                    f"max_failures={max_failures}; the expert is not solving the task"
                )
            if writer.num_episodes >= num_episodes:
                break


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point: ``python -m dp4rl.data.collect --task Lift --num-episodes 50 --root DIR``."""
    parser = argparse.ArgumentParser(
        prog="python -m dp4rl.data.collect", description=collect_demos.__doc__.split("\n")[0]
    )
    parser.add_argument("--task", required=True)
    parser.add_argument("--num-episodes", type=int, required=True)
    parser.add_argument("--root", required=True, help="dataset folder (resumed if it exists)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--robot", help="robosuite robot (default Panda)")
    parser.add_argument("--camera", help="default: agentview (robosuite), corner2 (MetaWorld)")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--control-freq", type=int, help="robosuite's policy rate (default 20)")
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--num-points", type=int, default=512)
    parser.add_argument(
        "--bounds", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX")
    )
    parser.add_argument("--point-cloud-colors", action="store_true", help="store xyz+rgb point clouds")
    parser.add_argument("--slow-render", action="store_true", help="keep shadows, reflections and the skybox")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--workers", type=int, default=1, help="processes running attempts (same dataset)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    collect_demos(
        args.task,
        args.num_episodes,
        args.root,
        seed=args.seed,
        robot=args.robot,
        camera=args.camera,
        image_size=args.image_size,
        control_freq=args.control_freq,
        horizon=args.horizon,
        num_points=args.num_points,
        bounds=None if args.bounds is None else (args.bounds[:3], args.bounds[3:]),
        point_cloud_colors=args.point_cloud_colors,
        fast_render=not args.slow_render,
        progress=not args.no_progress,
        workers=args.workers,
    )


if __name__ == "__main__":
    main()
