"""``benchmarks/success.py``: the grid's cells and their run order, and ``--smoke``, the grid's pipeline end to end
(tiny sizes, two cells at a time). The verdict rule's tests are in ``test_success_stats.py``."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"


@pytest.fixture
def success(benchmark_script):
    """``benchmarks/success.py`` as a module."""
    return benchmark_script("success")


def test_cells_run_pattern_by_pattern_then_seed_by_seed(success, tmp_path):
    grid, ablations = success.runner.make_cells(success.GRID, tmp_path)
    cells = success.runner.all_cells(grid, ablations)
    names = lambda chosen: [str(c.run_dir.relative_to(tmp_path)) for c in chosen]  # noqa: E731

    everything = names(success.runner.select_cells(cells, ["*"], tmp_path))
    assert len(everything) == len(cells) == 60  # 36 main cells, 12 ablation cells on Lift and on Door
    seeds = [int(name.rsplit("seed", 1)[1]) for name in everything]
    assert seeds == sorted(seeds)  # whole seeds first
    assert everything[:3] == ["lift-dp-seed0", "lift-dp3-seed0", "lift-dp4-seed0"]
    # +dynamics is the full DP4 cell: the grid's own, not run twice
    assert ablations["lift"]["+dynamics"] == [c for c in grid if (c.task, c.method) == ("lift", "dp4")]

    patterns = ["door-*seed1", "ablation/*-base-*", "door-dp-*"]
    chosen = names(success.runner.select_cells(cells, patterns, tmp_path))
    assert chosen == [
        "door-dp-seed1", "door-dp3-seed1", "door-dp4-seed1",
        "ablation/lift-base-seed0", "ablation/door-base-seed0", "ablation/lift-base-seed1",
        "ablation/door-base-seed1", "ablation/lift-base-seed2", "ablation/door-base-seed2",
        "door-dp-seed0", "door-dp-seed2",
    ]  # fmt: skip


def test_a_second_ablation_task_adds_its_rows_and_leaves_the_grid_as_it_was(success, tmp_path):
    import dataclasses

    lift_only = dataclasses.replace(success.GRID, ablation_tasks=("lift",))  # the grid before Door joined
    grid, ablations = success.runner.make_cells(lift_only, tmp_path)
    assert success.GRID.ablation_tasks == ("lift", "door")
    grid2, ablations2 = success.runner.make_cells(success.GRID, tmp_path)
    old = {c.run_dir: c.overrides for c in success.runner.all_cells(grid, ablations)}
    new = {c.run_dir: c.overrides for c in success.runner.all_cells(grid2, ablations2)}
    added = sorted(str(path.relative_to(tmp_path)) for path in new.keys() - old.keys())
    assert all(new[path] == overrides for path, overrides in old.items())  # finished cells stay finished
    assert added == sorted(f"ablation/door-{row}-seed{seed}" for row in ("base", "rgb", "depth", "rgb-depth")
                           for seed in (0, 1, 2))  # fmt: skip
    assert ablations2["door"]["+dynamics"] == [c for c in grid2 if (c.task, c.method) == ("door", "dp4")]
    assert "preset.num_updates=600" in new[tmp_path / "ablation/door-base-seed0"]  # the task's own budget
    with pytest.raises(ValueError, match="go together"):
        dataclasses.replace(success.GRID, ablation_tasks=())


def test_the_time_line_gives_cpu_time_for_the_cells_that_record_it(success, tmp_path):
    grid, _ = success.runner.make_cells(success.GRID, tmp_path)
    records = [
        {"wall_seconds": 600.0, "cpu_seconds": 240.0},  # paused for 6 of its 10 minutes
        {"wall_seconds": 300.0},  # an older runner's record: wall time only
    ]
    for cell, record in zip(grid[:2], records, strict=True):
        cell.run_dir.mkdir(parents=True)
        (cell.run_dir / "cell.json").write_text(json.dumps(record))
    line = success.report.wall_time(grid, 60.0, 2)
    assert line.startswith("- wall time: 15.0 min of recipe runs in total, 4.0 min of CPU time over the 1 of 2")
    assert "(this invocation: 1.0 min, 2 cell(s) at a time)" in line
    assert "CPU time" not in success.report.wall_time(grid[1:], 0.0, 1)


def test_smoke_grid_runs_every_method_and_writes_the_report(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, str(BENCHMARKS / "success.py"), "--smoke", "--workers", "2"]
    result = subprocess.run(
        [*command, "--root", str(tmp_path)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=900
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = (tmp_path / "results.md").read_text()
    for method in ("dp", "dp3", "dp4"):
        assert re.search(rf"^\| {method} \| \d+\.\d \| \d+\.\d \| 1/1 \|$", report, re.MULTILINE), method
    assert "## DP4 against DP3 and DP" in report and "- lift: DP4 top-5 mean" in report
    assert "| base |" in report and "| +dynamics |" in report and "incomplete" not in report
    assert "of CPU time over the 4 of 4 cells that record it" in report  # wait4's record of each run
    assert (tmp_path / "results_success.png").stat().st_size > 0
    # Finished cells are not rerun.
    again = subprocess.run(
        [*command, "--root", str(tmp_path)], capture_output=True, text=True, env=env, cwd=ROOT
    )
    assert (
        again.returncode == 0 and "4 cells in" in again.stdout and "4 finished, 0 to run now" in again.stdout
    )
    # Each finished cell kept its result: the report reads them once the run folders are gone.
    kept = sorted(path.name for path in (tmp_path / "results").rglob("*.json"))
    assert len(kept) == 4 and "lift-dp4-seed0.json" in kept
    for path in tmp_path.iterdir():
        if path.is_dir() and path.name not in ("results", "demos"):
            shutil.rmtree(path)
    before = report
    gone = subprocess.run(
        [*command, "--root", str(tmp_path), "--report-only"], capture_output=True, text=True, env=env, cwd=ROOT
    )
    assert gone.returncode == 0 and "4 finished, 0 to run now" in gone.stdout, gone.stdout[-2000:] + gone.stderr
    tables = lambda text: [line for line in text.splitlines() if line.startswith("| ")]  # noqa: E731
    assert tables((tmp_path / "results.md").read_text()) == tables(before)
