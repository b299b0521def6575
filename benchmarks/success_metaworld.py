"""DP3 and DP4 on five MetaWorld tasks beside DP3's published numbers; writes docs/results_metaworld.md.

The yardstick is DP3's own paper: Ze et al., *3D Diffusion Policy: Generalizable Visuomotor Policy
Learning via Simple 3D Representations*, RSS 2024, arXiv:2403.03954 (v7), Table XVIII (per-task success
on 72 simulated tasks; MetaWorld's difficulty groups follow Seo et al., 2022). The five tasks span DP3's
groups (Easy, Medium, Hard, Very Hard) and its range of success (12 % to 100 %), and each has a
MetaWorld scripted policy that solves at least 48 of 50 seeded episodes here.

Every cell is one run of the recipe with ``success_grid``'s runner, as in ``benchmarks/success.py`` (the
same ``Cell``, resumable grid, ``--cells``/``--workers``/``--report-only``/``--smoke``, and the same
verdict rule), on DP3's data and protocol where this machine allows: the same ``NUM_DEMOS`` (10)
demonstrations of the task from MetaWorld's scripted policy (one demo folder per task, shared by both
methods and all seeds), evaluation on ``EVAL_EPISODES`` (20) held-out seeded episodes of at most 200 steps, DP3's top-5 mean,
seeds 0, 1, 2. What differs is the training budget (the ``cpu`` preset's batch of 16 for ``UPDATES``
updates, against DP3's ~15 000 updates of 128), which the report states beside each number, and the
learning curves say whether the budget explains the gap.

Budget, measured on the 2-core development machine (load average ~7 from other jobs; one thread per
run) on hammer-v3: the 10 demos collect in 23 s; an update of the ``cpu`` preset at batch 16 takes
0.29 s for DP3 and 0.75 s for DP4; an evaluation episode takes 10 s (DP3) or 13 s (DP4) when it fails
(200 steps), about half when it succeeds (60-100 steps). A cell of 1500 updates and 5 evaluations of
20 episodes is then 7 min of training and 8-17 min of evaluation for DP3 (15-24 min), 19 + 11-22 min
for DP4 (30-40 min): the 30 cells are ~11-16 h of cell time, ~6-8 h of wall time at ``--workers 2``
on two free cores. Evaluation of failing episodes is most of it wherever DP3 is weak.

    OMP_NUM_THREADS=1 python benchmarks/success_metaworld.py --workers 2    # the grid; docs/results_metaworld.md
    python benchmarks/success_metaworld.py --cells 'mw_hammer-*'            # a subset, in this order
    python benchmarks/success_metaworld.py --report-only                    # tables from finished cells
    python benchmarks/success_metaworld.py --smoke                          # tiny end-to-end check
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import envs as env_bench
from success_grid import report, runner
from success_grid.runner import Cell, Settings
from success_grid.stats import binomial_error, top5_mean, verdict


@dataclass(frozen=True)
class Published:
    """DP3's published success on a task: mean +- std over seeds 0, 1, 2 of the top-5 mean, in %."""

    env_name: str
    group: str
    mean: float
    std: float


# arXiv:2403.03954 v7, Table XVIII, DP3's row. Keys are the recipe's task configs (recipes/config/task).
PUBLISHED = {
    "mw_button_press": Published("button-press-v3", "Easy", 100, 0),
    "mw_hammer": Published("hammer-v3", "Medium", 76, 4),
    "mw_assembly": Published("assembly-v3", "Hard", 99, 1),
    "mw_pick_place": Published("pick-place-v3", "Hard", 12, 4),
    "mw_stick_push": Published("stick-push-v3", "Very Hard", 97, 4),
}
PUBLISHED_BUDGET = (
    "10 demonstrations per task from MetaWorld's scripted policies (each a whole 200-step episode, kept if "
    "it succeeds on at least 5 steps), 84x84 depth from one camera, 512 points; 1000 epochs for MetaWorld "
    "at batch 128 (the paper's implementation details; DP3's loader holds one of the 10 demos out for "
    "validation, so an epoch is 9 x 200 windows in 15 batches: ~15 000 updates, ~1.8 M windows; the paper "
    "also says 3000 epochs for every algorithm, the repository's dp3.yaml defaults to 3000); 20 episodes "
    "every 200 epochs (5 evaluations in 1000 epochs, so the top-5 mean is the mean of all of them, as in "
    "our 5 evaluations a run), the mean of the 5 best evaluations, seeds 0, 1, 2"
)

TASKS = tuple(PUBLISHED)
METHODS = ("dp3", "dp4")
SEEDS = (0, 1, 2)
NUM_DEMOS = 10  # DP3's
# Five evaluations a run, as DP3 has in its 1000 MetaWorld epochs (one every 200), so both top-5 means
# average every evaluation.
UPDATES = dict.fromkeys(TASKS, 1500)
EVAL_EVERY = 300
EVAL_EPISODES = 20  # DP3's
EVAL_MAX_STEPS = dict.fromkeys(TASKS, 200)  # DP3's MetaWorld episode length
# As in success.py: pinned here so a preset change cannot split a resumed grid into two budgets; the
# deformation warm-up keeps the cpu preset's share of a run (500 of 1200 updates).
PINNED = ["optim.lr=1e-4", "preset.batch_size=16", "preset.world_model.warmup_steps=625", "eval.workers=1"]

GRID = Settings(
    TASKS,
    METHODS,
    SEEDS,
    num_demos=NUM_DEMOS,
    updates=UPDATES,
    eval_every=EVAL_EVERY,
    eval_episodes=EVAL_EPISODES,
    eval_max_steps=EVAL_MAX_STEPS,
    pinned=tuple(PINNED),
)
# --smoke: one task, both methods, the `tiny` preset; its 2 demos need episodes long enough for the expert.
SMOKE = Settings(
    ("mw_button_press",),
    METHODS,
    (0,),
    num_demos=2,
    updates={"mw_button_press": 4},
    eval_every=2,
    eval_episodes=1,
    eval_max_steps={"mw_button_press": 12},
    extra=("task.max_steps=120", "logger.log_every=1"),
    preset="tiny",
)
EXPERT_EPISODES = 50


def curve_reading(cells: list[Cell], episodes: int) -> tuple[bool, str]:
    """Whether the seeds' mean learning curve still rises at its end, and the curve in words.

    Rising: the mean of its last two evaluations is above the mean of the two before by more than the
    binomial error of that difference (one evaluation against another, over the seeds): one step of
    a curve sampled every few hundred updates is too noisy to read alone.
    """
    curves = [c.success_rates() for c in cells]
    steps = sorted(set.intersection(*(set(curve) for curve in curves)))
    means = [statistics.mean(curve[s] for curve in curves) for s in steps]
    best = steps[max(range(len(means)), key=lambda i: (means[i], i))]
    half = min(2, len(means) // 2)
    rising = False
    if half:
        late, early = means[-half:], means[-2 * half : -half]
        error = math.sqrt(2) * binomial_error(statistics.mean(late + early), episodes, len(curves))
        rising = statistics.mean(late) - statistics.mean(early) > error
    shape = (
        f"still rising (its last {half} evaluation(s) above the {half} before)"
        if rising
        else "not rising beyond its binomial error at the end"
    )
    points = ", ".join(f"{100 * m:.0f}" for m in means)
    return rising, f"best at update {best} of {steps[-1]}, {shape} ({points} % at updates {steps})"


def published_gap(settings: Settings, grid: list[Cell]) -> list[str]:
    """Our DP3's top-5 mean against the published one per task, read against its learning curve."""
    lines = []
    for task in settings.tasks:
        cells = [c for c in grid if c.task == task and c.method == "dp3" and c.finished]
        if not cells:
            continue
        ours = 100 * statistics.mean(top5_mean(list(c.success_rates().values())) for c in cells)
        published = PUBLISHED[task]
        delta = ours - published.mean
        rising, curve = curve_reading(cells, settings.episodes(task))
        if abs(delta) <= 100 * 2 * binomial_error(ours / 100, settings.episodes(task), len(cells)):
            reading = "within twice the binomial error of the published number"
        elif delta > 0:
            reading = "above the published number"
        elif rising:
            reading = "below, and the curve still rises: the smaller budget is the likely gap"
        else:
            reading = (
                "below, and the curve's end does not rise beyond its error: the budget is not shown to be the "
                "gap (where its failed episodes stop: `benchmarks/failures.py <run_dir>`, read for "
                "stick-push's seed-0 cell in [data.md](data.md#metaworld-metaworldenv-and-metaworlds-scripted-policies))"
            )
        lines.append(
            f"- {task}: our DP3 {ours:.1f} vs published {published.mean:.0f} ({delta:+.1f} points; "
            f"{len(cells)} seed(s)): {reading}; curve {curve}"
        )
    return lines or ["- no task has a finished DP3 cell yet"]


def per_task(values: dict[str, int]) -> str:
    """One number when every task has it, else ``task number`` pairs."""
    if len(set(values.values())) == 1:
        return str(next(iter(values.values())))
    return ", ".join(f"{task} {value}" for task, value in values.items())


def result_rows(settings: Settings, grid: list[Cell]) -> list[list[str]]:
    rows = []
    for task in settings.tasks:
        published = PUBLISHED[task]
        row = [
            f"{task} (`{published.env_name}`)",
            published.group,
            f"{published.mean:.0f} +- {published.std:.0f}",
        ]
        for method in settings.methods:
            done = [c for c in grid if c.task == task and c.method == method and c.finished]
            curves = [c.success_rates() for c in done]
            row.append(report.mean_std([top5_mean(list(curve.values())) for curve in curves]))
            row.append(report.mean_std([curve[max(curve)] for curve in curves]))
        done = sum(c.finished for c in grid if c.task == task)
        row.append(f"{done}/{sum(c.task == task for c in grid)}")
        rows.append(row)
    return rows


def expert_section(settings: Settings) -> list[str]:
    """The demonstrators and the env, measured now: expert success over seeded episodes, env step time."""
    tasks = [PUBLISHED[task].env_name for task in settings.tasks]
    episodes = EXPERT_EPISODES if settings is GRID else 5
    experts = env_bench.expert_success(tasks, episodes)
    speed = env_bench.env_speed(tasks[0], 200 if settings is GRID else 20)
    return [
        "## The demonstrators and the env",
        "",
        f"MetaWorld's scripted policies on seeds 0..{episodes - 1} (state-only env, episodes of at most "
        "200 steps; measured by this script, `benchmarks/envs.py`'s functions):",
        "",
        report.markdown_table(env_bench.EXPERT_HEADER, [[str(cell) for cell in row] for row in experts]),
        "",
        f"Env step time on `{tasks[0]}` with expert actions (DP3's camera at 84x84; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores):",
        "",
        report.markdown_table(env_bench.SPEED_HEADER, speed),
        "",
    ]


def write_report(
    settings: Settings, grid: list[Cell], out: Path, plot: Path, wall: float, workers: int
) -> None:
    title = (
        "Smoke run of benchmarks/success_metaworld.py (tiny sizes: not results)"
        if settings is SMOKE
        else "Results on MetaWorld: DP3 and DP4 beside DP3's published numbers"
    )
    batch = runner.recipe_config(grid[0]).preset.batch_size
    lines = [
        f"# {title}",
        "",
        "Generated by `benchmarks/success_metaworld.py`; do not edit by hand.",
        "",
        "- published: Ze et al., *3D Diffusion Policy*, RSS 2024, arXiv:2403.03954 v7, Table XVIII (DP3 row); "
        "MetaWorld v2 with mujoco-py there, MetaWorld v3 (3.1) with MuJoCo 3.3.0 here",
        f"- published budget: {PUBLISHED_BUDGET}",
        f"- our budget per cell: preset `{settings.preset}`, {settings.num_demos} demos per task (MetaWorld's "
        "scripted policies through `collect_demos`; an episode ends at its first success, so a demo holds "
        f"60-100 frames, not 200), {per_task(settings.updates)} updates of batch {batch} "
        f"({per_task({task: batch * n for task, n in settings.updates.items()})} windows), evaluation every "
        f"{settings.eval_every} updates on {settings.eval_episodes} held-out seeded episodes of at most "
        f"{per_task(settings.eval_max_steps)} steps, seeds {list(settings.seeds)}",
        "- the camera is DP3's (MetaWorld's `corner2` moved to (0.6, 0.295, 0.8), its clip planes); the crop "
        "box is `dp4rl.data.WORKSPACE_BOUNDS`; `agent_pos` is DP3's (hand and both finger pads)",
        f"- DP4's world model: {report.world_model_settings(grid)}",
        f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; machine: "
        f"{platform.platform()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; load average at "
        f"the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}",
        f"- commit: {report.git_commit([out, plot])}",
        *report.cell_commits(grid),
        report.wall_time(grid, wall, workers),
        report.binomial_note(settings),
        *report.overrides(settings),
        *report.incomplete(grid, "the table holds the finished ones"),
    ]
    headers = ["task", "DP3 group", "DP3 published (%)"]
    for method in settings.methods:
        headers += [f"{method.upper()} top-5 (%)", f"{method.upper()} final (%)"]
    lines += [
        "",
        "## Success rates",
        "",
        "Top-5 = the mean of a run's five best evaluations (DP3's metric; of all of them when a run has "
        "fewer); final = its last evaluation; mean +- sample std over the finished seeds.",
        "",
        report.markdown_table([*headers, "cells done"], result_rows(settings, grid)),
        "",
        f"![success vs updates]({plot.name})",
        "",
        "## Our DP3 against the published DP3",
        "",
        *published_gap(settings, grid),
        "",
        "## DP4 against DP3",
        "",
        *verdict(settings, grid),
        "",
        *expert_section(settings),
    ]
    out.write_text("\n".join(lines))


def main() -> None:
    args = runner.grid_arguments(
        __doc__.splitlines()[0], "runs/success_metaworld", "docs/results_metaworld.md"
    ).parse_args()
    settings = SMOKE if args.smoke else GRID
    root, out, plot, results = runner.report_paths(args, "runs/success_metaworld", "docs/results_metaworld.md")
    grid, _ = runner.make_cells(settings, root, results)
    started = time.perf_counter()
    failed = runner.run_cells(grid, root, args, tag="metaworld")
    published = {task: (PUBLISHED[task].mean, "DP3 published") for task in settings.tasks}
    report.plot_curves(settings, grid, plot, references=published)
    workers = 0 if args.report_only else args.workers
    write_report(settings, grid, out, plot, time.perf_counter() - started, workers)
    runner.conclude(out, plot, failed, tag="metaworld")


if __name__ == "__main__":
    main()
