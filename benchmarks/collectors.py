"""Demo collection and evaluation: the TorchRL collector runs against the hand-written loops they replaced.

The "before" code is read from git (``--before``, by default the commit before the collectors came in:
``dp4rl/data/collect.py``, ``recipes/dp4_recipe_utils.py`` and ``recipes/dp4_parallel_eval.py`` of that
commit, loaded next to today's modules), so both run in this process on the same machine state. Every
variant is built once and timed in rounds (before, after, before, after, ...; ``common.time_interleaved``),
and the medians of this process's CPU time and of the wall time are printed with the load average:

- demos/minute: ``collect_demos`` of ``--demos`` Lift demos at 84x84 into a fresh folder (env start-up,
  expert, point clouds, fsync), before (``env.rollout`` per attempt) and after (a ``Collector``, and a
  ``MultiAsyncCollector`` on ``--workers`` processes, each env with its ``ExpertAction``; the same dataset);
- evaluation episodes/minute: the recipe's ``evaluate`` of an untrained ``cpu``-preset DP4 policy (in eval
  mode, as the EMA policy) on ``--episodes`` Lift episodes of ``--steps`` steps, in this process and on
  ``--workers`` worker processes (before: the serial loop on the recipe's one long-lived env, and a
  ``ParallelEnv`` started per evaluation with the policy in this process; after: a ``Collector`` on an env
  made per evaluation, and a ``MultiAsyncCollector`` started per evaluation, policy copies in the
  workers). The worker variants' CPU column is this process's only; their wall time includes starting
  and closing the workers, which every evaluation pays. The first round checks that all four give the
  same success rate and the same frames.

Run: ``OMP_NUM_THREADS=1 python benchmarks/collectors.py [--demos 3] [--episodes 4] [--steps 30] [--parts demos]``.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from common import load_average, print_table, time_interleaved
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

import dp4_recipe_utils as after_recipe  # noqa: E402

from dp4rl.data import collect as after_collect  # noqa: E402

# The last commit with the hand-written loops (its child brought the collectors).
BEFORE = "3c5a687f2391585e7f24dcecbd8c31168b3e74c9"
# The files of the "before" code, and the module names they are loaded under: importable by name (the
# ParallelEnv workers unpickle the old env factory by its module), none shadowing today's.
BEFORE_FILES = {
    "dp4rl/data/collect.py": "before_collect",
    "recipes/dp4_recipe_utils.py": "before_dp4_recipe_utils",
    "recipes/dp4_parallel_eval.py": "dp4_parallel_eval",  # the old recipe imports it by this name
}
TASK, IMAGE_SIZE, HORIZON = "Lift", 84, 150


def load_before(revision: str, folder: Path) -> dict[str, object]:
    """The ``BEFORE_FILES`` of ``revision``, written to ``folder`` and imported from there."""
    for path, name in BEFORE_FILES.items():
        source = subprocess.run(
            ["git", "show", f"{revision}:{path}"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
        (folder / f"{name}.py").write_text(source)
    sys.path.insert(0, str(folder))  # spawned workers inherit sys.path
    return {name: importlib.import_module(name) for name in BEFORE_FILES.values()}


def collection_variants(before_collect, demos: int, workers: int) -> dict[str, object]:
    def collect(module, **kwargs):
        def run():
            root = tempfile.mkdtemp(prefix="dp4rl-collectors-")
            try:
                module.collect_demos(
                    TASK, demos, root, image_size=IMAGE_SIZE, horizon=HORIZON, progress=False, **kwargs
                )
            finally:
                shutil.rmtree(root)

        return run

    return {
        "before: env.rollout loop": collect(before_collect),
        "after: Collector": collect(after_collect),
        f"after: MultiAsyncCollector, {workers} workers": collect(after_collect, workers=workers),
    }


def evaluation_variants(before_recipe, args, data_root: str) -> tuple[dict[str, object], list]:
    """The four evaluations, and the (rate, clips) each gave on its first call."""
    overrides = ["preset=cpu", f"data.root={data_root}", "data.num_demos=2", f"eval.max_steps={args.steps}"]
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    after_recipe.seed_everything(cfg.seed)
    device = torch.device("cpu")
    policy = after_recipe.make_policy(cfg, after_recipe.make_dataset(cfg), device)
    policy.modules().eval()  # as the EMA policy the recipe evaluates
    serial_env = before_recipe.make_eval_env(cfg, policy, device)  # the old recipe's env for the whole run
    results = []

    def evaluation(workers: int, before: bool):
        config = copy.deepcopy(cfg)
        config.eval.workers = workers

        def run():
            kwargs = {"seed": cfg.eval.seed, "episodes": args.episodes, "videos": args.episodes}
            if before:
                env = serial_env if workers == 1 else before_recipe.make_eval_env(config, policy, device)
                out = before_recipe.evaluate(config, env, policy, **kwargs)
            else:
                out = after_recipe.evaluate(config, policy, **kwargs)
            if len(results) < 4:
                results.append(out)

        return run

    variants = {
        "before: serial loop": evaluation(1, True),
        "after: Collector": evaluation(1, False),
        f"before: ParallelEnv, {args.workers} workers": evaluation(args.workers, True),
        f"after: MultiAsyncCollector, {args.workers} workers": evaluation(args.workers, False),
    }
    return variants, results


def check_same(results: list) -> None:
    (rate, clips), *others = results
    for other_rate, other_clips in others:
        assert other_rate == rate and all(np.array_equal(a, b) for a, b in zip(clips, other_clips, strict=True))


def report(title: str, timings, count: int, unit: str) -> None:
    print(f"\n{title} ({load_average()})\n")
    rows = [
        (name, f"{t.wall_ms / 1e3:.1f}", f"{t.cpu_ms / 1e3:.1f}", f"{60e3 * count / t.wall_ms:.1f}")
        for name, t in timings.items()
    ]
    print_table(("variant", "wall (s)", "CPU, this process (s)", f"{unit}/min (wall)"), rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--before", default=BEFORE, help="the git revision of the hand-written loops")
    parser.add_argument("--demos", type=int, default=3, help="Lift demos per collection")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per evaluation")
    parser.add_argument("--steps", type=int, default=30, help="steps per evaluation episode")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds (after one warm-up round)")
    parser.add_argument("--parts", nargs="+", choices=("demos", "evaluation"), default=["demos", "evaluation"])
    args = parser.parse_args()
    scratch = Path(tempfile.mkdtemp(prefix="dp4rl-collectors-"))
    try:
        before = load_before(args.before, scratch)
        if "demos" in args.parts:
            variants = collection_variants(before["before_collect"], args.demos, args.workers)
            timings = time_interleaved(variants, repeats=args.repeats, warmup=1)
            title = f"Demo collection: {args.demos} {TASK} demos at {IMAGE_SIZE}x{IMAGE_SIZE}"
            report(title, timings, args.demos, "demos")
        if "evaluation" not in args.parts:
            return
        variants, results = evaluation_variants(before["before_dp4_recipe_utils"], args, str(scratch / "demos"))
        timings = time_interleaved(variants, repeats=args.repeats, warmup=1)
        check_same(results)
        report(
            f"Evaluation: {args.episodes} {TASK} episodes x {args.steps} steps, cpu preset DP4 (untrained), "
            "same success rate and frames in all four",
            timings,
            args.episodes,
            "episodes",
        )
    finally:
        shutil.rmtree(scratch)


if __name__ == "__main__":
    main()
