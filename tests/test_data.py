"""Demo collection, the crash-safe on-disk storage, padded training windows."""

import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import ReplayBuffer, TensorStorage

from dp4rl.data import (
    DemoDataset,
    DemoWriter,
    FrameStorage,
    PaddedWindowSampler,
    SplitWindow,
    WindowStorage,
    collect_demos,
    load_demo_buffer,
    workspace_bounds,
)
from dp4rl.data.collect import episode_frames
from dp4rl.envs import RobosuiteEnv, make_env, make_expert
from dp4rl.keys import (
    ACTION,
    ACTION_CHUNK,
    AGENT_POS,
    CAM_TO_WORLD,
    COLORS,
    DEPTH,
    EPISODE,
    FINAL_FRAME,
    FRAME_INDEX,
    INTRINSICS,
    NEXT,
    NEXT_FRAME_VALID,
    POINT_CLOUD,
    POINT_MASK,
    POINTS,
    RGB,
    SUCCESS,
    VOXEL_GRID,
)
from dp4rl.transforms import CropPointCloud, DepthToPointCloud, Voxelize

SIZE, POINTS_PER_CLOUD, EPISODES = 32, 64, 3
SETTINGS = {"image_size": SIZE, "num_points": POINTS_PER_CLOUD, "seed": 0}
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    return collect_demos("Lift", EPISODES, tmp_path_factory.mktemp("lift"), progress=False, **SETTINGS)


# --- collection --------------------------------------------------------------------------------------


def test_collected_frames(lift_demos):
    frames = lift_demos.frames
    assert len(lift_demos) == EPISODES and lift_demos.attempts >= EPISODES
    expected = {
        RGB: torch.uint8,
        DEPTH: torch.float32,
        INTRINSICS: torch.float32,
        CAM_TO_WORLD: torch.float32,
    }
    expected |= {
        AGENT_POS: torch.float32,
        ACTION: torch.float32,
        POINT_CLOUD: torch.float32,
        FINAL_FRAME: torch.bool,
        EPISODE: torch.int64,
    }
    assert {key: frames[key].dtype for key in frames.keys()} == expected
    assert frames[RGB].shape[1:] == (SIZE, SIZE, 3) and frames[DEPTH].shape[1:] == (SIZE, SIZE, 1)
    assert frames[POINT_CLOUD].shape[1:] == (POINTS_PER_CLOUD, 3) and frames[AGENT_POS].shape[1:] == (9,)
    low, high = (torch.tensor(corner) for corner in workspace_bounds("Lift"))
    assert bool(((frames[POINT_CLOUD] >= low - 1e-6) & (frames[POINT_CLOUD] <= high + 1e-6)).all())
    for number in range(EPISODES):
        episode = lift_demos.episode(number)
        assert bool((episode[EPISODE] == number).all())
        # one final frame, the last row: the observation after the last action
        assert episode[FINAL_FRAME].tolist() == [False] * (len(episode) - 1) + [True]
        assert torch.equal(episode[ACTION][-1], episode[ACTION][-2])


def test_collector_collection_stores_the_plain_loops_episodes(lift_demos):
    """The collector-based collection stores the episodes of the loop it replaced, attempt for attempt:
    ``set_seed(seed + k)``, ``env.rollout(horizon, expert)``, the successful ones kept."""
    env = make_env("Lift", image_size=SIZE, seed=SETTINGS["seed"])
    expert = make_expert("Lift", env)
    stored = 0
    for attempt in range(lift_demos.attempts):
        env.set_seed(SETTINGS["seed"] + attempt)
        rollout = env.rollout(env.horizon, expert)
        if not bool(rollout[NEXT, SUCCESS][-1]):
            continue
        expected, episode = episode_frames(rollout), lift_demos.episode(stored)
        assert lift_demos.episodes[stored]["seed"] == SETTINGS["seed"] + attempt
        for key in expected.keys():
            assert torch.equal(episode[key], expected[key]), (attempt, key)
        stored += 1
    env.close()
    assert stored == len(lift_demos)


def test_collection_in_two_workers_stores_the_same_dataset(lift_demos, tmp_path):
    """Two worker processes, each with its own env and its own expert inside it (``ExpertAction``), store
    the episodes of the one-process collection, in attempt order."""
    two = collect_demos("Lift", EPISODES, tmp_path, progress=False, workers=2, **SETTINGS)
    assert two.episodes == lift_demos.episodes and two.attempts == lift_demos.attempts
    for key, value in lift_demos.frames.items():
        assert torch.equal(two.frames[key], value), key


def test_stored_episode_replays_to_success(lift_demos):
    """Replaying the stored actions from the stored seed gives the stored frames, the final one too, and succeeds."""
    episode = lift_demos.episode(1)
    env = RobosuiteEnv("Lift", image_size=SIZE, seed=SETTINGS["seed"])
    env.set_seed(lift_demos.episodes[1]["seed"])
    frame = env.reset()
    for t in range(episode.shape[0]):
        for key in (RGB, DEPTH, CAM_TO_WORLD, AGENT_POS):
            assert torch.equal(frame[key], episode[t][key]), (t, key)
        if episode[t][FINAL_FRAME]:
            break
        frame = env.step(frame.set(ACTION, episode[t][ACTION]))["next"]
    env.close()
    assert t == episode.shape[0] - 1 and bool(frame[SUCCESS])


def test_rerun_on_complete_dataset_does_nothing(lift_demos, caplog):
    index = lift_demos.root / "index.json"
    before = (index.read_bytes(), index.stat().st_mtime_ns)
    with caplog.at_level(logging.INFO, logger="dp4rl.data.collect"):
        again = collect_demos("Lift", EPISODES, lift_demos.root, progress=False, **SETTINGS)
    assert "is complete" in caplog.text
    assert (
        index.read_bytes(),
        index.stat().st_mtime_ns,
    ) == before and again.num_frames == lift_demos.num_frames


def test_rerun_with_other_settings_is_refused(lift_demos):
    with pytest.raises(ValueError, match=r"dataset.json was written with other settings \(image_size: 32"):
        collect_demos("Lift", EPISODES, lift_demos.root, progress=False, **{**SETTINGS, "image_size": 48})


def test_complete_dataset_without_final_frames_still_trains(lift_demos, tmp_path, caplog):
    """A dataset collected before final frames were stored: loaded as it is, its padded next frames
    masked out of ``loss_4d``; adding episodes to it is refused, naming the setting."""
    config = {key: value for key, value in lift_demos.config.items() if key != "final_frame"}
    writer = DemoWriter(tmp_path, config)
    for number in range(EPISODES):
        writer.commit(lift_demos.episode(number)[:-1].exclude(FINAL_FRAME, EPISODE).clone())
    with caplog.at_level(logging.WARNING, logger="dp4rl.data.collect"):
        old = collect_demos("Lift", EPISODES, tmp_path, progress=False, **SETTINGS)
    assert "without final frames" in caplog.text and len(old) == EPISODES
    batch = load_demo_buffer(old, batch_size=256, generator=torch.Generator().manual_seed(0)).sample()
    assert 0 < int(batch[NEXT_FRAME_VALID].sum()) < 256
    with pytest.raises(ValueError, match=r"final_frame: None on disk vs True now"):
        collect_demos("Lift", EPISODES + 1, tmp_path, progress=False, **SETTINGS)


def test_collection_stopped_before_its_first_commit_resumes(lift_demos, tmp_path):
    DemoWriter(tmp_path, lift_demos.config)  # dataset.json written, no episode committed, no index
    assert not (tmp_path / "index.json").exists()
    resumed = collect_demos("Lift", 1, tmp_path, progress=False, **SETTINGS)
    assert len(resumed) == 1 and torch.equal(resumed.episode(0)[ACTION], lift_demos.episode(0)[ACTION])


def _committed_episodes(root):
    try:
        return len(json.loads((root / "index.json").read_text())["episodes"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def test_kill_and_resume_loses_nothing(lift_demos, tmp_path):
    """kill -9 in the middle of a collection, run again: the result is the uninterrupted dataset."""
    root = tmp_path / "killed"
    command = [sys.executable, "-m", "dp4rl.data.collect", "--task", "Lift", "--num-episodes", str(EPISODES)]
    command += [
        "--root",
        str(root),
        "--image-size",
        str(SIZE),
        "--num-points",
        str(POINTS_PER_CLOUD),
        "--no-progress",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONPATH": REPO}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while _committed_episodes(root) == 0 and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL
    killed_at = _committed_episodes(root)
    assert 1 <= killed_at < EPISODES, f"killed after {killed_at} episodes"
    resumed = collect_demos("Lift", EPISODES, root, progress=False, **SETTINGS)
    assert len(resumed) == EPISODES and resumed.episodes == lift_demos.episodes
    for key in lift_demos.frames.keys():
        assert torch.equal(resumed.frames[key], lift_demos.frames[key]), key
    assert sorted(path.name for path in root.iterdir()) == ["dataset.json", "frames-0", "index.json"]


# --- storage -----------------------------------------------------------------------------------------


def _episode(length, value, size=4):
    return TensorDict(
        {
            RGB: torch.full((length, size, size, 3), value, dtype=torch.uint8),
            ACTION: torch.full((length, 2), float(value)),
        },
        batch_size=[length],
    )


def test_writer_recovers_from_a_killed_write(tmp_path):
    writer = DemoWriter(tmp_path, {"task": "toy"}, capacity=16)
    writer.commit(_episode(3, 1))
    # What a kill leaves: frames written past the committed end, a half-grown storage, an index draft.
    writer._frames[3:6] = _episode(3, 99).set(EPISODE, torch.zeros(3, dtype=torch.int64))
    (tmp_path / "frames-1").mkdir()
    (tmp_path / "index.json.tmp").write_text("{")
    resumed = DemoWriter(tmp_path, {"task": "toy"})
    assert not (tmp_path / "frames-1").exists() and not (tmp_path / "index.json.tmp").exists()
    resumed.commit(_episode(2, 2))
    data = DemoDataset(tmp_path)
    assert data.num_frames == 5 and [episode["length"] for episode in data.episodes] == [3, 2]
    assert data.frames[RGB][:, 0, 0, 0].tolist() == [1, 1, 1, 2, 2]


def test_writer_grows_storage(tmp_path):
    writer = DemoWriter(tmp_path, {"task": "toy"}, capacity=4)
    for value in range(5):
        writer.commit(_episode(3, value))
    data = DemoDataset(tmp_path)
    assert data._index["capacity"] >= 15 and sorted(p.name for p in tmp_path.glob("frames-*")) == ["frames-2"]
    assert data.frames[ACTION][:, 0].tolist() == [float(v) for v in range(5) for _ in range(3)]


def test_writer_rejects_another_schema(tmp_path):
    writer = DemoWriter(tmp_path, {"task": "toy"})
    writer.commit(_episode(3, 1))
    with pytest.raises(ValueError, match=r"'rgb': expected shape \[\.\.\., 4, 4, 3\], got \[3, 5, 5, 3\]"):
        writer.commit(_episode(3, 1, size=5))
    with pytest.raises(ValueError, match="episode keys"):
        writer.commit(_episode(3, 1).set(DEPTH, torch.zeros(3, 4, 4, 1)))


def test_dataset_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="no demo dataset at .*missing"):
        DemoDataset(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=r"index.json is missing"):
        DemoDataset(tmp_path)
    DemoWriter(tmp_path, {"task": "toy"}, capacity=8).commit(_episode(3, 1))
    rgb = tmp_path / "frames-0" / "rgb.memmap"
    with open(rgb, "r+b") as file:
        file.truncate(100)
    with pytest.raises(ValueError, match=r"rgb.memmap is truncated or missing: 100 bytes, expected 384"):
        DemoDataset(tmp_path)
    (tmp_path / "index.json").write_text('{"format": 1, "storage": "fr')
    with pytest.raises(ValueError, match=r"index.json is corrupt"):
        DemoDataset(tmp_path)


# --- training windows --------------------------------------------------------------------------------

LENGTHS = (5, 2, 7)


def _numbered_frames():
    """Frames whose every key holds the frame's global index, so a window can be read off its values."""
    t = torch.arange(sum(LENGTHS))
    return TensorDict(
        {
            EPISODE: torch.repeat_interleave(torch.arange(len(LENGTHS)), torch.tensor(LENGTHS)),
            AGENT_POS: t[:, None].float().expand(-1, 3),
            ACTION: t[:, None].float().expand(-1, 2),
            RGB: t[:, None, None, None].to(torch.uint8).expand(-1, 2, 2, 3),
        },
        batch_size=[len(t)],
    )


def _numbered_frames_with_finals():
    """``_numbered_frames`` whose episodes each end with a stored final frame (no action of its own)."""
    frames = _numbered_frames()
    last = torch.cumsum(torch.tensor(LENGTHS), 0) - 1
    final = torch.zeros(len(frames), dtype=torch.bool)
    final[last] = True
    frames[FINAL_FRAME] = final
    return frames


def _reference_windows(horizon, pad_before, pad_after, next_offset, finals=False):
    """Diffusion Policy's SequenceSampler, written out: windows padded by repeating edge frames.

    With ``finals``, each episode's last frame is its final frame: it has no action, so the windows
    are those of the episode without it, and only the next-frame column may reach it.
    """
    windows, offset = [], 0
    for rows in LENGTHS:
        episode_length = rows - finals
        for start in range(-pad_before, episode_length - horizon + pad_after + 1):
            window = [offset + min(max(start + i, 0), episode_length - 1) for i in range(horizon)]
            if next_offset is not None:
                window.append(offset + min(max(start + next_offset, 0), rows - 1))
            windows.append(window)
        offset += rows
    return torch.tensor(windows)


@pytest.mark.parametrize("finals", [False, True])
@pytest.mark.parametrize(
    "horizon, pad_before, pad_after, next_offset",
    [(4, 1, 2, None), (4, 1, 2, 2), (3, 0, 0, None), (1, 0, 0, 1)],
)
def test_sampler_windows_match_diffusion_policy(horizon, pad_before, pad_after, next_offset, finals):
    frames = _numbered_frames_with_finals() if finals else _numbered_frames()
    storage = TensorStorage(frames)
    sampler = PaddedWindowSampler(
        horizon, pad_before=pad_before, pad_after=pad_after, next_offset=next_offset
    )
    reference = _reference_windows(horizon, pad_before, pad_after, next_offset, finals)
    assert torch.equal(sampler.window_indices(storage), reference)
    index, _ = sampler.sample(storage, 64)
    assert index.shape == (64, horizon + (next_offset is not None))
    assert all(row in reference.tolist() for row in index.tolist())
    if finals:  # a final frame is never observed nor acted on, only seen as the next frame
        assert not bool(frames[FINAL_FRAME][sampler.window_indices(storage)[:, :horizon]].any())


def test_sampler_is_reproducible_and_rejects_impossible_windows():
    def draw(seed):
        buffer = ReplayBuffer(
            storage=TensorStorage(_numbered_frames()),
            sampler=PaddedWindowSampler(4, pad_before=1),
            batch_size=16,
            generator=torch.Generator().manual_seed(seed),
        )
        return buffer.sample()[ACTION]

    assert torch.equal(draw(0), draw(0)) and not torch.equal(draw(0), draw(1))
    with pytest.raises(RuntimeError, match="no episode is long enough for horizon=8"):
        PaddedWindowSampler(8).sample(TensorStorage(_numbered_frames()), 4)
    with pytest.raises(ValueError, match="next_offset >= 0"):
        PaddedWindowSampler(4, next_offset=-1)
    misplaced = _numbered_frames()
    misplaced[FINAL_FRAME] = torch.zeros(len(misplaced), dtype=torch.bool)
    misplaced[FINAL_FRAME][1] = True  # in the middle of episode 0
    with pytest.raises(ValueError, match="may only flag the last row of an episode"):
        PaddedWindowSampler(2).sample(TensorStorage(misplaced), 4)


@pytest.mark.parametrize("finals", [False, True])
def test_split_window_follows_the_training_contract(finals):
    frames = _numbered_frames_with_finals() if finals else _numbered_frames()
    storage = FrameStorage(frames)
    windows = PaddedWindowSampler(4, pad_before=1, pad_after=2, next_offset=2).window_indices(storage)
    batch = SplitWindow(n_obs_steps=2, horizon=4)(storage.get(windows))
    assert batch.batch_size == (len(windows),)
    assert torch.equal(batch[AGENT_POS][..., 0], windows[:, :2].float())  # frames t0, t0 + 1
    assert torch.equal(batch[ACTION_CHUNK][..., 0], windows[:, :4].float())  # actions t0 .. t0 + 3
    # the frame after the last observation: stored, or (without final frames) the last one repeated
    assert torch.equal(batch[NEXT, RGB][:, 0, 0, 0], windows[:, 4].to(torch.uint8))
    padded = windows[:, 4] == windows[:, 1]
    assert torch.equal(batch[NEXT_FRAME_VALID], ~padded)
    # with final frames no window's next frame is padding; without, every episode's last windows are
    assert bool(padded.any()) != finals
    assert torch.equal(batch[EPISODE], frames[EPISODE][windows[:, 0]])
    assert set(batch.keys()) == {AGENT_POS, RGB, ACTION_CHUNK, NEXT, NEXT_FRAME_VALID, EPISODE}
    with pytest.raises(ValueError, match="windows of 4 frames, need 5"):
        SplitWindow(n_obs_steps=2, horizon=4)(storage.get(windows[:, :4]))
    with pytest.raises(KeyError, match="frame_index"):
        SplitWindow(n_obs_steps=2, horizon=4)(storage.get(windows).exclude(FRAME_INDEX))


@pytest.mark.parametrize("finals", [False, True])
def test_window_storage_gathers_the_split_batch(finals):
    frames = _numbered_frames_with_finals() if finals else _numbered_frames()
    windows = PaddedWindowSampler(4, pad_before=1, pad_after=2, next_offset=2).window_indices(FrameStorage(frames))
    split = SplitWindow(n_obs_steps=2, horizon=4)
    batch = WindowStorage(frames, split).get(windows)
    expected = split(FrameStorage(frames).get(windows))
    assert set(batch.keys(True, True)) == set(expected.keys(True, True))
    assert (batch == expected).all()
    # only the named observation keys; the next frame's keys come with it
    only = WindowStorage(frames, SplitWindow(2, 4, obs_keys=[AGENT_POS])).get(windows)
    assert set(only.keys()) == {AGENT_POS, ACTION_CHUNK, NEXT, NEXT_FRAME_VALID, EPISODE}
    # slices and 1D indices are FrameStorage's
    assert torch.equal(WindowStorage(frames, split).get(torch.tensor([3, 1]))[AGENT_POS], frames[AGENT_POS][[3, 1]])
    with pytest.raises(IndexError, match=r"WindowStorage: index out of range"):
        WindowStorage(frames, split).get(windows + len(frames))


def test_training_batch_from_collected_demos(lift_demos):
    bounds = workspace_bounds("Lift")
    transforms = [DepthToPointCloud(), CropPointCloud(bounds), Voxelize(bounds, resolution=8)]
    batch = load_demo_buffer(lift_demos, batch_size=8, transforms=transforms).sample()
    shapes = {
        RGB: (8, 2, SIZE, SIZE, 3),
        DEPTH: (8, 2, SIZE, SIZE, 1),
        INTRINSICS: (8, 2, 3, 3),
        CAM_TO_WORLD: (8, 2, 4, 4),
        AGENT_POS: (8, 2, 9),
        POINT_CLOUD: (8, 2, POINTS_PER_CLOUD, 3),
        POINTS: (8, 2, SIZE * SIZE, 3),
        COLORS: (8, 2, SIZE * SIZE, 3),
        POINT_MASK: (8, 2, SIZE * SIZE),
        VOXEL_GRID: (8, 2, 10, 8, 8, 8),
        ACTION_CHUNK: (8, 4, 7),
        (NEXT, RGB): (8, SIZE, SIZE, 3),
        (NEXT, DEPTH): (8, SIZE, SIZE, 1),
        (NEXT, INTRINSICS): (8, 3, 3),
        (NEXT, CAM_TO_WORLD): (8, 4, 4),
        EPISODE: (8,),
    }
    assert {key: tuple(batch[key].shape) for key in shapes} == shapes
    assert batch[RGB].dtype == torch.uint8 and batch[EPISODE].dtype == torch.int64
    # Each window is a real stretch of one episode: its observed frames are consecutive stored frames.
    flat = lift_demos.frames[AGENT_POS]
    for row in range(8):
        first = int(np.flatnonzero((flat == batch[AGENT_POS][row, 0]).all(-1))[0])
        assert lift_demos.frames[EPISODE][first] == batch[EPISODE][row]
    with pytest.raises(ValueError, match="n_obs_steps - 1 \\+ n_action_steps <= horizon"):
        load_demo_buffer(lift_demos, horizon=4, n_obs_steps=2, n_action_steps=4)


def test_precomputed_transforms_give_the_same_batches(lift_demos):
    bounds = workspace_bounds("Lift")

    def buffer(precompute: bool):
        transforms = [DepthToPointCloud(), CropPointCloud(bounds), Voxelize(bounds, resolution=8)]
        generator = torch.Generator().manual_seed(0)
        return load_demo_buffer(
            lift_demos, batch_size=8, transforms=transforms, precompute=precompute, generator=generator
        )

    plain, precomputed = buffer(False), buffer(True)
    # The precomputed keys live in memory; the stored frames stay memory-mapped on disk.
    storage = precomputed.storage._storage
    assert isinstance(storage[RGB], MemoryMappedTensor) and not isinstance(
        storage[VOXEL_GRID], MemoryMappedTensor
    )
    assert len(precomputed._transform) == 0  # nothing left to run at sample time (the storage splits)
    for _ in range(3):
        expected, batch = plain.sample(), precomputed.sample()
        assert set(batch.keys(True, True)) == set(expected.keys(True, True))
        for key in expected.keys(True, True):
            assert torch.equal(batch[key], expected[key]), key


@pytest.mark.parametrize("precompute", [False, True])
def test_a_batch_gathers_only_the_observation_keys_asked_for(lift_demos, precompute):
    bounds = workspace_bounds("Lift")

    def buffer(obs_keys):
        transforms = [DepthToPointCloud(), CropPointCloud(bounds), Voxelize(bounds, resolution=8)]
        return load_demo_buffer(
            lift_demos, batch_size=8, transforms=transforms, precompute=precompute, next_frame=False,
            obs_keys=obs_keys, generator=torch.Generator().manual_seed(0),
        )  # fmt: skip

    # a DP3 batch: the point cloud and the state, no images (a feature volume is made later: passed over)
    full, dp3 = buffer(None).sample(), buffer([POINT_CLOUD, AGENT_POS, "feature_volume"]).sample()
    stored = {POINT_CLOUD, AGENT_POS, ACTION_CHUNK, EPISODE}
    # without precomputing, the transforms' inputs are gathered to make the voxel grid at sample time
    made = set() if precompute else {RGB, DEPTH, INTRINSICS, CAM_TO_WORLD, POINTS, COLORS, POINT_MASK, VOXEL_GRID}
    assert set(dp3.keys()) == stored | made
    for key in stored | made:
        assert torch.equal(dp3[key], full[key]), key
