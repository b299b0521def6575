"""Success rates of DP, DP3 and DP4 on four robosuite tasks, and DP4's component ablation; writes docs/results.md.

Every cell is one run of the recipe, ``python recipes/dp4_robosuite.py task=... encoder=... seed=...``,
as a subprocess with its task's budget, the same for every method and seed: ``preset=cpu``, the task's
``NUM_DEMOS`` demos (one demo folder per task), ``UPDATES`` updates, and an evaluation of the EMA
policy on ``EVAL_EPISODES`` held-out seeded episodes (the recipe's ``eval.seed``, disjoint from the
demo seeds) every ``EVAL_EVERY`` updates. Per cell it reads the success rates the recipe logged
(``<run_dir>/metrics/scalars/eval/success_rate.csv``) and reports the final evaluation and the paper's
mean of the five best evaluations, as mean +- sample std over the seeds.

The grid is resumable: a cell whose ``summary.json`` says it finished its ``UPDATES`` updates is not
rerun; an interrupted cell continues from its last checkpoint (``resume=true``).
Nothing here is tuned on the evaluation seeds. This file is the grid and its report; running cells,
the statistics and the verdict rule, and the report's tables and plot are in ``success_grid/``
(``runner``, ``stats``, ``report``), shared with ``success_metaworld.py``.

Budgets per task, chosen on validation episodes (``benchmarks/grid_budgets.py`` reports the DP3
curves behind them in docs/results_budgets.md; never on the evaluation seeds) so that DP3 lands where
a 10-point gap shows, about 30-80%: Lift with 10 demos at 600 updates (DP3 45% on validation), Door
with 5 demos at 600 (80-85% from 250 updates on: Door cannot be brought lower by budget), Stack with
40 demos at 3000 (5-10% from 1000 to 4000 updates: flat) and PickPlaceCan with 40 demos at 2000 (0%
through 4000): Stack and Can cannot reach the range on this machine, so they get the largest budget the
grid's ~12 h of cell time leaves. Lift and Door evaluate twice, on 40 episodes (a binomial error of
up to 8 points, against 11 at 20), Stack twice and Can once (at the end) on 20: failing episodes run
to ``EVAL_MAX_STEPS`` and are most of those cells. Estimated from the validation runs' update and
evaluation times with two cells at a time (one thread each): a Lift cell ~8 min, Door ~12, Stack
~15, Can ~16; the grid with its Lift ablation (48 cells) ~9-10 h of cell time, ~5 h of wall time at
two workers, plus ~15 min to collect the demo sets. The ablation runs on Lift and on Door, the task
where DP4 gained most over DP3 once Lift's and Door's main cells were in (top-5: -1.7 points on Lift,
+2.5 on Door; Stack and Can were still running, and at 5-20% their gaps are noise): 12 more cells,
~1 h at two workers.

    OMP_NUM_THREADS=1 python benchmarks/success.py            # the grid; writes docs/results.md + PNG
    python benchmarks/success.py --workers 2                  # two cells at a time (one core each)
    python benchmarks/success.py --cells 'lift-*' 'door-*'    # a subset of the unfinished cells, in this order
    python benchmarks/success.py --report-only                # tables from the finished cells only
    python benchmarks/success.py --smoke                      # tiny end-to-end check in a temp folder
"""

from __future__ import annotations

import datetime
import os
import platform
import time
from pathlib import Path

from success_grid import report, runner
from success_grid.runner import Cell, Settings
from success_grid.stats import ablation_verdict, verdict

# The grid. Task names are the recipe's config names (recipes/config/task).
TASKS = ("lift", "stack", "door", "can")
METHODS = ("dp", "dp3", "dp4")
SEEDS = (0, 1, 2)
NUM_DEMOS = {"lift": 10, "stack": 40, "door": 5, "can": 40}
UPDATES = {"lift": 600, "stack": 3000, "door": 600, "can": 2000}
EVAL_EVERY = {"lift": 300, "stack": 1500, "door": 300, "can": 2000}
EVAL_EPISODES = {"lift": 40, "stack": 20, "door": 40, "can": 20}
# Evaluation episode caps: ~1.5x the scripted expert's longest demo (44, 105, 119, 187 steps); a policy
# slower than that counts as failing. The task configs' caps (150, 300, 300, 500) would double the cost.
EVAL_MAX_STEPS = {"lift": 80, "stack": 160, "door": 180, "can": 280}
# Pinned here rather than read from the preset, so that a preset change cannot split a resumed grid
# into two budgets. The deformation warm-up is the preset's share (a quarter) of the shortest run, a
# smaller share of the longer ones (the paper's 500 iterations are a small part of its training).
# eval.workers=1: the grid runs its cells side by side, one core each.
PINNED = ["optim.lr=1e-4", "preset.batch_size=16", "preset.world_model.warmup_steps=150", "eval.workers=1"]

# The project's goal, judged on the grid's tasks: DP4's top-5 mean at least this many points above DP3's,
# averaged over the tasks.
GOAL_POINTS = 10.0

# The paper's component ablation (its Table 5): the DP4 encoder (points + voxels + state) throughout, the
# world-model terms switched on one group at a time. "+dynamics" is the full DP4 cell (no overrides: the
# grid's own DP4 cells of the task). Door joined a running grid (its cells added, the finished ones
# untouched): see the docstring for why Door.
ABLATION_TASKS = ("lift", "door")
NO_DYNAMICS = ["encoder.use_dynamics=false", "encoder.lambda_4d=0"]
ABLATION = {
    "base": ["encoder.world_model=false", "encoder.lambda_3d=0", "encoder.lambda_4d=0"],
    "+RGB": ["encoder.use_rgb=true", "encoder.use_depth=false", *NO_DYNAMICS],
    "+depth": ["encoder.use_rgb=false", "encoder.use_depth=true", *NO_DYNAMICS],
    "+RGB+depth": ["encoder.use_rgb=true", "encoder.use_depth=true", *NO_DYNAMICS],
    "+dynamics": [],
}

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
    ablation=ABLATION,
    ablation_tasks=ABLATION_TASKS,
)
# --smoke: the pipeline end to end with the `tiny` preset (recipes/config/preset/tiny.yaml).
SMOKE = Settings(
    ("lift",),
    ("dp", "dp3", "dp4"),
    (0,),
    num_demos=2,
    updates={"lift": 4},
    eval_every=2,
    eval_episodes=1,
    eval_max_steps={"lift": 12},
    extra=("task.max_steps=40", "logger.log_every=1"),
    preset="tiny",
    ablation={row: ABLATION[row] for row in ("base", "+dynamics")},
    ablation_tasks=("lift",),
)


def write_report(
    settings: Settings,
    grid: list[Cell],
    ablations: runner.Ablations,
    out: Path,
    plot: Path,
    smoke: bool,
    wall: float,
    workers: int,
) -> None:
    """docs/results.md: the budget, a success table per task, the plot, the verdict, the ablations."""
    cells = runner.all_cells(grid, ablations)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    title = (
        "Smoke run of benchmarks/success.py (tiny sizes: not results)"
        if smoke
        else "Results: DP vs DP3 vs DP4"
    )
    lines = [
        f"# {title}",
        "",
        "Generated by `benchmarks/success.py`; do not edit by hand.",
        "",
        f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}; load average at the end: {load}",
        f"- commit: {report.git_commit([out, plot])}",
        *report.cell_commits(cells),
        report.wall_time(cells, wall, workers),
        f"- budget per cell: preset `{settings.preset}`, demos {settings.num_demos} (one demo set per task, shared "
        f"by every method and seed), updates {settings.updates}, evaluation every {settings.eval_every} "
        f"updates on {settings.eval_episodes} held-out seeded episodes (capped at {settings.eval_max_steps} "
        f"steps), seeds {list(settings.seeds)}",
        "- the budgets were chosen on validation episodes (seeds 200000+), from DP3's curves in "
        "[results_budgets.md](results_budgets.md)",
        f"- DP4's world model: {report.world_model_settings(grid)}; these are the paper's lambdas and the preset's "
        "sizes, not tuned (nothing here is tuned on the evaluation seeds)",
        report.binomial_note(settings) + ", so single-seed differences of that size are noise",
        "- final = the last evaluation; top-5 mean = the mean of the five best evaluations of a run (the "
        "paper's metric; of all of them when a run has fewer); mean +- sample std over the finished seeds",
        *report.overrides(settings),
        *report.incomplete(cells, "the tables hold the finished ones (see the seeds-done column)"),
    ]
    headers = ["method", *report.SUCCESS_HEADERS]
    for task in settings.tasks:
        rows = [
            report.summary_row(m, [c for c in grid if c.task == task and c.method == m])
            for m in settings.methods
        ]
        lines += ["", f"## {task}", "", report.markdown_table(headers, rows)]
    lines += [
        "",
        f"![success vs updates]({plot.name})",
        "",
        "## DP4 against DP3 and DP",
        "",
        *verdict(settings, grid, goal=GOAL_POINTS),
        "- what was tried to bring DP4's global branch level with DP3, and what its world model does to the "
        "policy, measured on validation episodes: [world_model.md](world_model.md#does-the-policy-gain-from-it-the-validation-comparison), "
        "[world_model_validation.md](world_model_validation.md), [results_lambdas.md](results_lambdas.md) (its loss weights)",
    ]
    for task, ablation in ablations.items():
        lines += [
            "",
            f"## Component ablation ({task}, DP4 encoder)",
            "",
            "`base` has no world model (lambdas 0); `+RGB`, `+depth`, `+RGB+depth` add `loss_3d` with those "
            "image terms and no dynamics; `+dynamics` is full DP4 (`loss_3d` with RGB and depth, and `loss_4d`).",
            "",
            report.markdown_table(
                ["row", *report.SUCCESS_HEADERS], [report.summary_row(row, c) for row, c in ablation.items()]
            ),
            "",
            *ablation_verdict(settings, task, ablation),
        ]
    out.write_text("\n".join([*lines, ""]))


def main() -> None:
    args = runner.grid_arguments(__doc__.splitlines()[0], "runs/success", "docs/results.md").parse_args()
    settings = SMOKE if args.smoke else GRID
    root, out, plot, results = runner.report_paths(args, "runs/success", "docs/results.md")
    grid, ablations = runner.make_cells(settings, root, results)
    started = time.perf_counter()
    failed = runner.run_cells(runner.all_cells(grid, ablations), root, args, tag="success")
    report.plot_curves(settings, grid, plot)
    workers = 0 if args.report_only else args.workers
    write_report(settings, grid, ablations, out, plot, args.smoke, time.perf_counter() - started, workers)
    runner.conclude(out, plot, failed, tag="success")


if __name__ == "__main__":
    main()
