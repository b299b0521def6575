"""The robosuite recipe end to end with tiny sizes: a run's outputs (summary, log, retained checkpoints), an
evaluation in its own folder, ``dp4rl.load_policy`` against the recipe's evaluation, and resume after kill -9."""

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
RECIPE = RECIPES / "dp4_robosuite.py"
sys.path.insert(0, str(RECIPES))
sys.path.insert(0, str(ROOT / "tests"))

from dp4_recipe_utils import make_eval_env, rollout_episode  # noqa: E402
from test_images import header_columns_with_text  # noqa: E402

from dp4rl import keys, load_policy  # noqa: E402
from dp4rl.envs import RobosuiteEnv  # noqa: E402
from dp4rl.policy import Policy  # noqa: E402
from dp4rl.utils.checkpoint import load_checkpoint  # noqa: E402

TINY = [
    "preset=tiny",
    "task.max_steps=40",
    "eval.max_steps=12",
    "eval.videos=1",
    "logger.log_every=1",
]
ANSI_ESCAPE = "\x1b["


def tiny_config(data_root: Path, *overrides: str):
    """The recipe's config with the TINY overrides, composed as the recipe composes it."""
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose(config_name="config", overrides=[*TINY, f"data.root={data_root}", *overrides])


def recipe_command(run_dir: Path, data_root: Path, *overrides: str) -> list[str]:
    return [sys.executable, str(RECIPE), f"run_dir={run_dir}", f"data.root={data_root}", *TINY, *overrides]


def run_recipe(run_dir: Path, data_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    result = subprocess.run(
        recipe_command(run_dir, data_root, *overrides), capture_output=True, text=True, timeout=600, env=_env()
    )
    assert result.returncode == 0, result.stderr[-4000:]
    return result


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def read_losses(run_dir: Path) -> dict[int, float]:
    """The logged total loss per update (a resumed run re-logs the updates after its checkpoint)."""
    with open(run_dir / "metrics" / "scalars" / "train" / "loss.csv") as handle:
        return {int(step): float(value) for step, value in csv.reader(handle)}


def file_digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("demos") / "lift"


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data_root) -> tuple[Path, subprocess.CompletedProcess]:
    """One tiny DP4 run: 4 updates, evaluated (and checkpointed) at updates 2 and 4."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    return run_dir, run_recipe(run_dir, data_root, "preset.num_updates=4", "preset.eval_every=2")


def test_a_run_writes_its_result_log_and_retained_checkpoints(trained):
    run_dir, result = trained
    assert "[dp4rl] Lift dp4 (tiny): final success" in result.stdout and "top-5 mean" in result.stdout
    assert (run_dir / "config.yaml").is_file()
    # Retention by default: the last state (for resume) and the best policy, no per-evaluation copies.
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["best.pt", "last.pt"]
    best = torch.load(run_dir / "checkpoints" / "best.pt", weights_only=True)
    assert set(best) == {"step", "policy", "config", "ema", "success_rate"}  # no optimizer: a policy file
    assert sorted(read_losses(run_dir)) == [1, 2, 3, 4]
    assert list(run_dir.glob("rollout_step4_episode0.*"))
    # The world model's grid names its eight columns (observed / rendered, RGB / depth, t / t+1).
    grid = torch.from_numpy(iio.imread(run_dir / "world_model_step4.png"))
    column = (tiny_config(Path("unused")).preset.world_model.render_size + 2) * 3  # tile and gap, upscaled
    assert header_columns_with_text(grid, 8, column) == [True] * 8

    summary = json.loads((run_dir / "summary.json").read_text())
    rates = [e["success_rate"] for e in summary["evaluations"]]
    assert [e["update"] for e in summary["evaluations"]] == [2, 4]
    assert summary["finished"] and summary["updates"] == 4 and summary["mode"] == "train"
    assert summary["final_success_rate"] == rates[-1] and summary["top5_mean_success_rate"] == sum(rates) / 2
    best_update = max(e["update"] for e in summary["evaluations"] if e["success_rate"] == max(rates))
    assert best["success_rate"] == max(rates) and best["step"] == best_update  # the latest of equal rates
    assert summary["task"] == "Lift" and summary["config"]["preset"]["num_updates"] == 4
    assert summary["wall_seconds"] > 0 and len(summary["git_commit"].split("-")[0]) == 40

    log = (run_dir / "dp4_robosuite.log").read_text()
    assert "[dp4rl] Lift dp4 (tiny): final success" in log and "update 4: success" in log
    assert "mean time per call" in log  # the timings, in the log and without torchrl's colours
    assert ANSI_ESCAPE not in log and ANSI_ESCAPE not in result.stdout
    # robosuite's start-up warnings are hidden, one line says so; its controller line comes once.
    everything = result.stdout + result.stderr
    for warning in ("No private macro file found", "Could not import robosuite_models", "mink-based whole-body IK"):
        assert warning not in everything, warning
    # (How many depends on what is installed: with mink, as MetaWorld brings it, there is no mink warning.)
    assert log.count("known-harmless robosuite message(s)") == 1
    assert everything.count("Loading controller configuration") == 1


def test_evaluation_has_its_own_folder_and_checks_the_checkpoint_first(trained, tmp_path):
    run_dir, _ = trained
    before = file_digests(run_dir)
    checkpoint = run_dir / "checkpoints" / "best.pt"
    # No demos at data.root: evaluation reads the checkpoint, never the dataset.
    result = run_recipe(tmp_path / "unused", tmp_path / "no_demos", "mode=eval", f"checkpoint={checkpoint}")
    assert "[dp4rl] Lift dp4: success" in result.stdout
    out = run_dir / "eval" / "best"
    assert {p for p in file_digests(run_dir) if not p.startswith("eval/")} == set(before)
    assert {p: d for p, d in file_digests(run_dir).items() if not p.startswith("eval/")} == before
    assert not (tmp_path / "no_demos").exists() and not (tmp_path / "unused").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "eval" and summary["checkpoint"] == str(checkpoint.resolve())
    assert [e["update"] for e in summary["evaluations"]] == [torch.load(checkpoint, weights_only=True)["step"]]
    assert "mode: eval" in (out / "config.yaml").read_text() and list(out.glob("eval_episode0.*"))
    assert "success" in (out / "dp4_robosuite.log").read_text()

    started = time.perf_counter()
    missing = subprocess.run(
        recipe_command(tmp_path / "unused", tmp_path / "no_demos", "mode=eval", f"checkpoint={run_dir / 'gone.pt'}"),
        capture_output=True, text=True, timeout=600, env=_env(),
    )  # fmt: skip
    assert missing.returncode != 0 and f"no checkpoint at {run_dir / 'gone.pt'}" in missing.stderr
    assert time.perf_counter() - started < 60  # fails at once: no env or demos are built first
    assert {p: d for p, d in file_digests(run_dir).items() if not p.startswith("eval/")} == before
    assert sorted(p.name for p in (run_dir / "eval").iterdir()) == ["best"]


def test_load_policy_gives_the_actions_of_the_recipes_evaluation(trained, data_root):
    run_dir, _ = trained
    checkpoint = run_dir / "checkpoints" / "last.pt"
    cfg = tiny_config(data_root)
    seed, cpu = cfg.eval.seed + 3, torch.device("cpu")

    # The recipe's evaluation of this checkpoint: transforms and frame history in the env.
    policy = Policy.from_checkpoint(load_checkpoint(checkpoint), cpu)
    env = make_eval_env(cfg, policy, cpu)
    expected = rollout_episode(env, policy.env_actor(), policy.actor, seed, cfg.eval.max_steps, [keys.ACTION])
    env.close()

    # The same episode in a plain loop: raw frames in, one action out per call.
    trained_policy = load_policy(checkpoint, device="cpu")
    env = RobosuiteEnv(cfg.task.env_name, image_size=policy.spec.image_size, horizon=cfg.eval.max_steps)
    env.set_seed(seed)
    trained_policy.generator = torch.Generator().manual_seed(seed)
    observation, actions = env.reset(), []
    for _ in range(cfg.eval.max_steps):
        action = trained_policy(observation)[keys.ACTION]
        actions.append(action)
        step = env.step(observation.set(keys.ACTION, action))["next"]
        if bool(step[keys.DONE]):
            break
        observation = step
    env.close()
    assert len(actions) == expected.shape[0] >= 2 * policy.spec.n_action_steps  # several chunks
    assert torch.equal(torch.stack(actions), expected[keys.ACTION])


def test_failure_reading_replays_the_recipes_evaluation_episode(trained, data_root, benchmark_script):
    failures = benchmark_script("failures")
    run_dir, _ = trained
    cfg = tiny_config(data_root)
    seed, cpu = cfg.eval.seed + 1, torch.device("cpu")
    policy = Policy.from_checkpoint(load_checkpoint(run_dir / "checkpoints" / "last.pt"), cpu)
    env = make_eval_env(cfg, policy, cpu)
    expected = rollout_episode(env, policy.env_actor(), policy.actor, seed, cfg.eval.max_steps, [keys.RGB])
    reader = failures.progress_reader(env)
    episode = failures.run_episode(env, policy, policy.env_actor(), reader, seed, cfg.eval.max_steps)
    env.close()
    assert isinstance(reader, failures.LiftProgress)
    assert episode.steps == expected.shape[0] and (episode.frames == expected[keys.RGB].numpy()).all()
    # an untrained tiny policy in 12 steps: the first stage, the cube on the table (placed ~3 cm up)
    assert not episode.success and episode.stage == 0 and 1.5 < episode.measure < 3.5


def test_resume_after_kill_gives_the_losses_of_an_uninterrupted_run(tmp_path, data_root):
    settings = ("encoder=dp4", "preset.num_updates=8", "preset.eval_every=4")
    reference = tmp_path / "reference"
    run_recipe(reference, data_root, *settings)

    interrupted = tmp_path / "interrupted"
    process = subprocess.Popen(
        recipe_command(interrupted, data_root, *settings),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=_env(),
    )
    checkpoint = interrupted / "checkpoints" / "last.pt"  # first written at update 4
    deadline = time.monotonic() + 600
    while not checkpoint.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert checkpoint.exists(), "the run ended or timed out before its first checkpoint"
    process.send_signal(signal.SIGKILL)
    process.wait()
    run_recipe(interrupted, data_root, *settings, "resume=true")

    expected, resumed = read_losses(reference), read_losses(interrupted)
    assert sorted(resumed) == list(range(1, 9))
    for step in range(1, 9):
        assert resumed[step] == pytest.approx(expected[step], rel=1e-6, abs=1e-7), step
    summary = json.loads((interrupted / "summary.json").read_text())
    assert [e["update"] for e in summary["evaluations"]] == [4, 8] and summary["finished"]
