"""Writing a grid's report: Markdown tables, the lines every report states about its run, the success plot."""

from __future__ import annotations

import statistics
from collections import Counter
from pathlib import Path

from success_grid.runner import REPO, Cell, Settings, git, recipe_config
from success_grid.stats import binomial_error, top5_of_finished

#: The columns of a per-method (or per-row) success table, after its label column.
SUCCESS_HEADERS = ["final success (%)", "top-5 mean success (%)", "seeds done"]


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A Markdown table.

    Examples:
        >>> print(markdown_table(["method", "success"], [["dp3", "50.0"]]))
        | method | success |
        |---|---|
        | dp3 | 50.0 |
    """
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def mean_std(values: list[float]) -> str:
    """Success rates (one per seed) as ``mean +- sample std`` in %; one seed has no spread, none is ``-``.

    Examples:
        >>> mean_std([0.5, 0.6, 0.7]), mean_std([0.45]), mean_std([])
        ('60.0 +- 10.0', '45.0', '-')
    """
    if len(values) < 2:
        return f"{100 * values[0]:.1f}" if values else "-"
    return f"{100 * statistics.mean(values):.1f} +- {100 * statistics.stdev(values):.1f}"


def summary_row(label: str, cells: list[Cell]) -> list[str]:
    """A row of :data:`SUCCESS_HEADERS` for ``cells`` (the seeds of one method or ablation row)."""
    done = [c for c in cells if c.finished]
    finals = [curve[max(curve)] for curve in (c.success_rates() for c in done)]
    return [label, mean_std(finals), mean_std(top5_of_finished(done)), f"{len(done)}/{len(cells)}"]


def duration(seconds: float) -> str:
    """Hours from one hour on, minutes below."""
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def git_commit(outputs: list[Path]) -> str:
    """HEAD, and whether the tree differs from it (besides ``outputs``, which the report rewrites itself)."""
    commit = git("rev-parse", "HEAD") or "unknown"
    # A pathspec outside the repository is an error to git: only the outputs inside it are excluded.
    excluded = [f":(exclude){path.resolve()}" for path in outputs if path.resolve().is_relative_to(REPO)]
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", str(REPO), *excluded)
    return commit + (" (with uncommitted changes)" if dirty else "")


def cell_commits(cells: list[Cell]) -> list[str]:
    """The report line on the commits the finished cells ran at, as their kept results record them.

    A grid resumed on another machine can hold cells of several commits; a cell whose result is not kept
    (no results folder) counts as ``not recorded``.
    """
    commits = Counter(c.kept().get("commit", "not recorded") for c in cells if c.finished)
    if not commits:
        return []
    parts = [f"`{commit[:10]}` ({count})" for commit, count in commits.most_common()]
    return [f"- finished cells ran at: {', '.join(parts)}"]


def wall_time(cells: list[Cell], wall: float, workers: int) -> str:
    """The report line on time: all recipe runs of ``cells`` so far, and this invocation's ``wall`` seconds.

    Wall time counts the minutes a run was paused; CPU time does not, and is given for the cells that
    record it (cells run before :func:`~success_grid.runner.run_cell` recorded it have none).
    """
    ran = [c for c in cells if c.wall_seconds]
    timed = [seconds for seconds in (c.cpu_seconds for c in ran) if seconds is not None]
    cpu = f", {duration(sum(timed))} of CPU time over the {len(timed)} of {len(ran)} cells that record it" if timed else ""
    return (
        f"- wall time: {duration(sum(c.wall_seconds for c in cells))} of recipe runs in total{cpu} "
        f"(this invocation: {duration(wall)}, {workers} cell(s) at a time); one torch thread per run"
    )


def binomial_note(settings: Settings) -> str:
    """The report line on how coarse one evaluation is, for each evaluation size the grid's tasks use.

    Examples:
        >>> grid = Settings(("lift", "can"), ("dp3",), (0,), num_demos=2, updates={"lift": 4, "can": 4},
        ...                 eval_every=2, eval_episodes={"lift": 40, "can": 20}, eval_max_steps={"lift": 9, "can": 9})
        >>> binomial_note(grid)
        '- one evaluation has a binomial standard error of up to 8 points at 40 episodes (lift), 11 at 20 episodes (can)'
    """
    by_size = {}
    for task in dict.fromkeys([*settings.tasks, *settings.ablation_tasks]):
        by_size.setdefault(settings.episodes(task), []).append(task)
    parts = [
        f"{100 * binomial_error(0.5, episodes, 1):.0f}" + (" points" if i == 0 else "")
        + f" at {episodes} episodes ({', '.join(tasks)})"
        for i, (episodes, tasks) in enumerate(sorted(by_size.items(), reverse=True))
    ]
    return "- one evaluation has a binomial standard error of up to " + ", ".join(parts)


def overrides(settings: Settings) -> list[str]:
    """The report line on the overrides every cell shares, if any."""
    shared = settings.pinned + settings.extra
    return [f"- overrides of every cell: `{' '.join(shared)}`"] if shared else []


def incomplete(cells: list[Cell], holds: str) -> list[str]:
    """The report line on unfinished cells, if any; ``holds`` says where the finished ones are shown."""
    missing = [c for c in cells if not c.finished]
    if not missing:
        return []
    return [
        f"- **incomplete**: {len(missing)} of {len(cells)} cells have not finished; {holds}, and a rerun of "
        "the grid continues with the rest"
    ]


def world_model_settings(grid: list[Cell]) -> str:
    """DP4's world-model settings in this grid, read from the composed config of a DP4 cell."""
    cell = next((c for c in grid if c.method == "dp4"), None)
    if cell is None:
        return "no DP4 cells"
    cfg = recipe_config(cell)
    wm = cfg.preset.world_model
    return (
        f"lambda_3d {cfg.encoder.lambda_3d}, lambda_4d {cfg.encoder.lambda_4d}, deformation frozen for the first "
        f"{wm.warmup_steps} updates, {wm.num_gaussians} Gaussians per frame, {wm.render_size}x{wm.render_size} "
        f"renders of {wm.max_frames} frames per batch, workspace pixels only: {wm.workspace_only}, voxel grid "
        f"{cfg.preset.encoder.voxel_resolution}^3 with a {cfg.preset.encoder.volume_channels}-channel feature volume"
    )


def plot_curves(
    settings: Settings, grid: list[Cell], path: Path, references: dict[str, tuple[float, str]] | None = None
) -> None:
    """Success vs updates, one panel per task, one line per method: the mean over seeds, band = min..max;
    ``references`` draws a dashed level per task, ``{task: (success in %, label)}`` (a published number)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(settings.tasks), figsize=(4 * len(settings.tasks), 3.2), squeeze=False)
    for axis, task in zip(axes[0], settings.tasks, strict=True):
        for method in settings.methods:
            curves = [c.success_rates() for c in grid if c.task == task and c.method == method and c.finished]
            if not curves:
                continue
            steps = sorted(set.intersection(*(set(curve) for curve in curves)))
            values = [[100 * curve[s] for curve in curves] for s in steps]
            axis.plot(
                steps,
                [statistics.mean(v) for v in values],
                marker="o",
                label=f"{method} ({len(curves)} seeds)",
            )
            axis.fill_between(steps, [min(v) for v in values], [max(v) for v in values], alpha=0.2)
        if references and task in references and axis.has_data():
            level, label = references[task]
            axis.axhline(level, color="black", linestyle="--", linewidth=1, label=label)
        axis.set(title=task, xlabel="updates", ylabel="success (%)", ylim=(-5, 105))
        axis.grid(alpha=0.3)
        if axis.has_data():
            # Where the curves are not: a task solved from the first evaluation has them along the top.
            axis.legend(fontsize=8, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
