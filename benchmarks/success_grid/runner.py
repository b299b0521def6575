"""A grid of recipe runs: its settings and cells, which cells to run, running and resuming them, the command line.

Every cell is one run of ``recipes/dp4_robosuite.py`` as a one-thread subprocess with the grid's
budget. A cell whose ``summary.json`` says it finished its updates is never rerun; an interrupted cell
continues from its last checkpoint (``resume=true``), so a grid resumes after any interruption. A
finished cell also leaves its result (its overrides, success curve, time and commit) in a small JSON
file meant to be committed (``benchmarks/results/<grid>/``): the report reads a cell from there once
its run folder is gone, so a grid spread over machines that do not keep ``runs/`` still adds up.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import fnmatch
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "dp4_robosuite.py"
#: The encoder of every ablation row: the rows switch DP4's world-model terms, not its encoder.
ABLATION_METHOD = "dp4"


@dataclass(frozen=True)
class Settings:
    """A grid: its tasks, methods and seeds, an optional ablation, and the budget of every cell.

    Args:
        tasks, methods (tuple of str): recipe config names (``task=...``, ``encoder=...``).
        seeds (tuple of int): the ``seed`` of each cell.
        num_demos (int or dict of str to int): demos, of every task or per task (one demo folder per
            task, shared by every method and seed).
        updates (dict of str to int): updates per task.
        eval_every (int or dict of str to int): updates between evaluations, of every task or per task.
        eval_episodes (int or dict of str to int): held-out seeded episodes per evaluation, of every
            task or per task.
        eval_max_steps (dict of str to int): the evaluation episode cap per task.
        pinned (tuple of str, optional): overrides of every cell that keep a resumed grid on one budget.
        extra (tuple of str, optional): further overrides of every cell (sizes of the smoke run).
        preset (str, optional): the recipe's preset. Defaults to ``"cpu"``.
        ablation (mapping of str to sequence of str, optional): row name -> its overrides, each row run
            with ``ABLATION_METHOD`` on every one of ``ablation_tasks`` for every seed; a row without
            overrides is the grid's own cells of that task and method when the grid has them. Defaults
            to none.
        ablation_tasks (tuple of str, optional): the tasks of the ablation. Defaults to none.
        eval_videos (int, optional): episodes recorded per evaluation. Defaults to 1.

    Examples:
        >>> settings = Settings(("lift",), ("dp3", "dp4"), (0, 1), num_demos=2, updates={"lift": 4},
        ...                     eval_every=2, eval_episodes=1, eval_max_steps={"lift": 12})
        >>> settings.preset, dict(settings.ablation)
        ('cpu', {})
    """

    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    num_demos: int | dict[str, int]
    updates: dict[str, int]
    eval_every: int | dict[str, int]
    eval_episodes: int | dict[str, int]
    eval_max_steps: dict[str, int]
    pinned: tuple[str, ...] = ()
    extra: tuple[str, ...] = ()
    preset: str = "cpu"
    ablation: Mapping[str, Sequence[str]] = field(default_factory=dict)
    ablation_tasks: tuple[str, ...] = ()
    eval_videos: int = 1

    def __post_init__(self) -> None:
        if bool(self.ablation) != bool(self.ablation_tasks):
            raise ValueError(
                f"Settings: ablation rows {list(self.ablation)} and ablation_tasks {list(self.ablation_tasks)} "
                "go together"
            )
        tasks = [*self.tasks, *self.ablation_tasks]
        for name in ("updates", "eval_max_steps", "num_demos", "eval_every", "eval_episodes"):
            value = getattr(self, name)
            missing = [task for task in tasks if isinstance(value, dict) and task not in value]
            if missing:
                raise ValueError(f"Settings: {name} has no entry for the task(s) {missing}")

    def demos(self, task: str) -> int:
        """The number of demos of ``task``."""
        return _of_task(self.num_demos, task)

    def every(self, task: str) -> int:
        """The updates between evaluations of ``task``."""
        return _of_task(self.eval_every, task)

    def episodes(self, task: str) -> int:
        """The episodes of one evaluation of ``task``."""
        return _of_task(self.eval_episodes, task)


def _of_task(value: int | dict[str, int], task: str) -> int:
    """A setting given for every task (an int) or per task (a dict)."""
    return value[task] if isinstance(value, dict) else value


@dataclass
class Cell:
    """One recipe run: a task, an encoder, a seed and the overrides of its row."""

    task: str
    method: str
    seed: int
    run_dir: Path
    updates: int
    overrides: list[str]
    #: Where the finished cell's result is kept (see :func:`run_cell`); ``None``: nowhere but ``run_dir``.
    result: Path | None = None

    @property
    def summary(self) -> Path:
        """The recipe's result file (``summary.json``), rewritten after each of its evaluations."""
        return self.run_dir / "summary.json"

    @property
    def budget(self) -> list[str]:
        """Its overrides without the paths, which differ between machines: what a kept result must match."""
        return [o for o in self.overrides if not o.startswith(("run_dir=", "data.root="))]

    def kept(self) -> dict:
        """Its kept result, if one was written for this budget (a result of other overrides is not this cell's)."""
        if self.result is None or not self.result.is_file():
            return {}
        kept = json.loads(self.result.read_text())
        return kept if kept["budget"] == self.budget else {}

    @property
    def finished(self) -> bool:
        if self.kept():
            return True
        if self.summary.is_file():
            summary = json.loads(self.summary.read_text())
            return summary["finished"] and summary["updates"] == self.updates
        # A cell run before the recipe wrote summaries kept a checkpoint per evaluation, the last one final.
        return (self.run_dir / "checkpoints" / f"step{self.updates}.pt").is_file()

    def _record(self) -> dict:
        """``cell.json``, written by :func:`run_cell` after each run of the recipe (empty before the first)."""
        record = self.run_dir / "cell.json"
        return json.loads(record.read_text()) if record.is_file() else {}

    @property
    def wall_seconds(self) -> float:
        """Wall seconds of all the runs of this cell so far (paused time included)."""
        return (self._record() or self.kept()).get("wall_seconds", 0.0)

    @property
    def cpu_seconds(self) -> float | None:
        """CPU seconds (user + system, the recipe and its worker processes) of all its runs so far;
        ``None`` for a cell whose runs predate this record."""
        return (self._record() or self.kept()).get("cpu_seconds")

    def success_rates(self) -> dict[int, float]:
        """Success rate per evaluated update; a resumed run may re-log an update, the last entry wins."""
        path = self.run_dir / "metrics" / "scalars" / "eval" / "success_rate.csv"
        if not path.is_file():
            return {int(step): rate for step, rate in self.kept().get("success_rates", {}).items()}
        with open(path) as handle:
            return {int(step): float(rate) for step, rate in csv.reader(handle)}


Ablations = dict[str, dict[str, list[Cell]]]


def make_cells(settings: Settings, root: Path, results: Path | None = None) -> tuple[list[Cell], Ablations]:
    """The grid's cells under ``root`` and, per ablation task and row, that row's cells (one per seed).

    Grid cells are ``<task>-<method>-seed<seed>``, ablation cells ``ablation/<task>-<row>-seed<seed>``;
    with ``results``, each cell keeps its result there as ``<name>.json`` once it finishes.

    Examples:
        >>> settings = Settings(("lift",), ("dp3", "dp4"), (0, 1), num_demos=2, updates={"lift": 4, "door": 6},
        ...                     eval_every=2, eval_episodes=1, eval_max_steps={"lift": 12, "door": 12},
        ...                     ablation={"base": ["encoder.world_model=false"], "full": []},
        ...                     ablation_tasks=("lift", "door"))
        >>> grid, ablations = make_cells(settings, Path("runs"))
        >>> [cell.run_dir.name for cell in grid]
        ['lift-dp3-seed0', 'lift-dp3-seed1', 'lift-dp4-seed0', 'lift-dp4-seed1']
        >>> [str(cell.run_dir) for cell in ablations["lift"]["base"]], ablations["lift"]["full"] == grid[2:]
        (['runs/ablation/lift-base-seed0', 'runs/ablation/lift-base-seed1'], True)
        >>> [str(cell.run_dir) for cell in ablations["door"]["full"]]  # not in the grid: run as a row of its own
        ['runs/ablation/door-full-seed0', 'runs/ablation/door-full-seed1']
    """

    def cell(task: str, method: str, seed: int, name: str, row: Sequence[str]) -> Cell:
        overrides = [
            f"task={task}",
            f"encoder={method}",
            f"seed={seed}",
            f"preset={settings.preset}",
            f"run_dir={root / name}",
            f"data.root={root / 'demos' / task}",
            f"data.num_demos={settings.demos(task)}",
            f"preset.num_updates={settings.updates[task]}",
            f"preset.eval_every={settings.every(task)}",
            f"preset.eval_episodes={settings.episodes(task)}",
            f"eval.max_steps={settings.eval_max_steps[task]}",
            f"eval.videos={settings.eval_videos}",
            *settings.pinned,
            *settings.extra,
            *row,
        ]
        result = results / f"{name}.json" if results else None
        return Cell(task, method, seed, root / name, settings.updates[task], overrides, result)

    grid = [
        cell(task, method, seed, f"{task}-{method}-seed{seed}", [])
        for task in settings.tasks
        for method in settings.methods
        for seed in settings.seeds
    ]
    ablations = {}
    for task in settings.ablation_tasks:
        own = [c for c in grid if (c.task, c.method) == (task, ABLATION_METHOD)]
        rows = ablations[task] = {}
        for row, overrides in settings.ablation.items():
            if not overrides and own:  # the unablated row is the grid's own cells: not run twice
                rows[row] = own
                continue
            slug = row.strip("+").replace("+", "-").lower()
            rows[row] = [
                cell(task, ABLATION_METHOD, seed, f"ablation/{task}-{slug}-seed{seed}", overrides)
                for seed in settings.seeds
            ]
    return grid, ablations


def all_cells(grid: list[Cell], ablations: Ablations) -> list[Cell]:
    """Every distinct cell: the grid's, then the ablations' own (a row without overrides reuses grid cells)."""
    return grid + [c for rows in ablations.values() for row in rows.values() for c in row if c not in grid]


def select_cells(cells: list[Cell], patterns: list[str], root: Path) -> list[Cell]:
    """The cells whose folder under ``root`` matches one of ``patterns``, in run order.

    Pattern by pattern (a priority list: a cell runs at its first matching pattern), and within a
    pattern seed by seed (stable: grid cells before ablation cells), so a partial grid holds whole seeds.
    """
    by_seed = sorted(cells, key=lambda c: c.seed)
    matched = (
        c
        for pattern in patterns
        for c in by_seed
        if fnmatch.fnmatch(str(c.run_dir.relative_to(root)), pattern)
    )
    return list({id(c): c for c in matched}.values())


def run_cell(cell: Cell) -> float:
    """Runs (or resumes) the cell's recipe; returns the wall seconds it took. Raises on a failed run."""
    cell.run_dir.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, str(RECIPE), *cell.overrides, "resume=true"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log_path = cell.run_dir / "recipe.log"
    started = time.perf_counter()
    with open(log_path, "a") as log:
        log.write(f"$ {' '.join(command)}\n")
        log.flush()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        # wait4 gives this child's own resource use (its waited-for workers included), which threads
        # running other cells would mix up in RUSAGE_CHILDREN; CPU time is what pauses do not inflate.
        _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - started
    returncode = os.waitstatus_to_exitcode(status)
    previous = cell._record()
    # None once a run's CPU time went unrecorded (an older runner's record): a partial sum would read as the whole.
    known = previous.get("cpu_seconds") if previous else 0.0
    cpu = None if known is None else known + usage.ru_utime + usage.ru_stime
    record = {"command": command, "wall_seconds": previous.get("wall_seconds", 0.0) + seconds, "cpu_seconds": cpu}
    (cell.run_dir / "cell.json").write_text(json.dumps(record, indent=1))
    if returncode != 0:
        raise RuntimeError(f"{cell.run_dir.name}: the recipe exited with {returncode}; see {log_path}")
    if not cell.finished:
        raise RuntimeError(
            f"{cell.run_dir.name}: the recipe ended before {cell.updates} updates ({cell.summary}); see {log_path}"
        )
    if cell.result is not None:
        keep_result(cell, record)
    return seconds


def git(*args: str) -> str:
    """``git <args>``'s output in the repository (empty outside a git checkout)."""
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def keep_result(cell: Cell, record: dict) -> None:
    """Writes the finished ``cell``'s result file: all a report reads of it, and the commit it ran at."""
    kept = {
        "budget": cell.budget,
        "updates": cell.updates,
        "success_rates": cell.success_rates(),
        "wall_seconds": record.get("wall_seconds", 0.0),
        "cpu_seconds": record.get("cpu_seconds"),
        "commit": git("rev-parse", "HEAD") or "unknown",
    }
    cell.result.parent.mkdir(parents=True, exist_ok=True)
    temporary = cell.result.with_suffix(".tmp")
    temporary.write_text(json.dumps(kept, indent=1) + "\n")
    temporary.replace(cell.result)  # a grid killed mid-write leaves no half a result


def recipe_config(cell: Cell):
    """The recipe's config for ``cell``, composed as the recipe composes it."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPE.parent / "config"), version_base=None):
        return compose(config_name="config", overrides=cell.overrides)


def collect_demos(cells: list[Cell]) -> None:
    """Collects each task's demo set once, the recipe's own way, before cells of that task run at once."""
    sys.path.insert(0, str(RECIPE.parent))
    from dp4_recipe_utils import make_dataset

    for cell in {cell.task: cell for cell in reversed(cells)}.values():  # the first cell of each task
        make_dataset(recipe_config(cell))


def run_cells(cells: list[Cell], root: Path, args: argparse.Namespace, tag: str) -> list[str]:
    """Runs the unfinished ``cells`` that ``--cells`` selects, ``--workers`` at a time; the failed ones' names.

    Nothing runs with ``--report-only``. Each cell is its own one-thread process: threads here only wait
    on them. A failed cell is reported at once and the others go on; the report then lists it as not
    finished.
    """
    for cell in cells:  # finished before results were kept, or killed between the two writes
        if cell.result is not None and cell.finished and not cell.kept():
            keep_result(cell, cell._record())
    unfinished = [c for c in cells if not c.finished]
    todo = select_cells(unfinished, args.cells, root)
    print(
        f"[{tag}] {len(cells)} cells in {root}: {len(cells) - len(unfinished)} finished, {len(todo)} to run now"
    )
    failed: list[str] = []
    if args.report_only:
        return failed
    if args.workers > 1:
        collect_demos(todo)
    with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
        futures = {pool.submit(run_cell, cell): cell for cell in todo}
        for future in concurrent.futures.as_completed(futures):
            cell = futures[future]
            name = cell.run_dir.relative_to(root)
            try:
                seconds = future.result()
            except RuntimeError as error:
                failed.append(str(name))
                print(f"[{tag}] FAILED {error}", flush=True)
                continue
            rates = cell.success_rates()
            print(f"[{tag}] {name}: {seconds / 60:.1f} min; success by update {rates}", flush=True)
    return failed


def grid_arguments(description: str, default_root: str, default_out: str) -> argparse.ArgumentParser:
    """The command line of a grid script: ``--smoke``, ``--root``, ``--out``, ``--report-only``, ``--workers``, ``--cells``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--smoke", action="store_true", help="a few cells at tiny sizes, in a temp folder")
    parser.add_argument(
        "--root", type=Path, help=f"run folders (default {default_root}; --smoke: a temp folder)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        help=f"the report (default {default_out}; --smoke: <root>/{Path(default_out).name})",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="write the report from finished cells only"
    )
    parser.add_argument("--workers", type=int, default=1, help="cells run at once (one core each; default 1)")
    parser.add_argument(
        "--cells",
        nargs="+",
        default=["*"],
        metavar="GLOB",
        help="run only the unfinished cells whose folder matches one of these globs, in the globs' order "
        "(a priority list), e.g. 'lift-*seed1' 'ablation/*seed1'",
    )
    return parser


def report_paths(args: argparse.Namespace, default_root: str, default_out: str) -> tuple[Path, Path, Path, Path]:
    """The run folder, the report, its plot and the kept results: ``--root``/``--out`` or the defaults.

    The default run folder ``runs/<grid>`` keeps its results in ``benchmarks/results/<grid>``, to be
    committed; any other (``--root``, or ``--smoke``'s temp folder) keeps them in ``<root>/results``.
    """
    smoke_prefix = f"dp4rl-{Path(default_root).name}-smoke-"
    root = args.root or (Path(tempfile.mkdtemp(prefix=smoke_prefix)) if args.smoke else REPO / default_root)
    out = args.out or (root / Path(default_out).name if args.smoke else REPO / default_out)
    out.parent.mkdir(parents=True, exist_ok=True)
    default = root.resolve() == (REPO / default_root).resolve()
    results = REPO / "benchmarks" / "results" / Path(default_root).name if default else root / "results"
    return root, out, out.with_name(out.stem + "_success.png"), results


def conclude(out: Path, plot: Path | None, failed: list[str], tag: str) -> None:
    """Prints the report written to ``out`` (and names its ``plot``, if any); exits naming the ``failed`` cells."""
    print(out.read_text())
    print(f"[{tag}] wrote {out}" + (f" and {plot}" if plot else ""))
    if failed:
        sys.exit(f"[{tag}] {len(failed)} cell(s) failed: {', '.join(failed)} (see their recipe.log)")
