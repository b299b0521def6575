"""``benchmarks/success_grid/stats.py``: the rule that calls a gap clear, and the verdicts it gives on synthetic
finished cells (a clear gap; not clear for the seeds' spread; not clear for twice the binomial error; one seed)."""

from __future__ import annotations

import doctest
import importlib
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
TASKS = ("lift", "stack", "door", "can")
ABLATION = {
    "base": ["encoder.world_model=false"],
    "+RGB": ["encoder.use_depth=false"],
    "+depth": ["encoder.use_rgb=false"],
    "+dynamics": [],
}


@pytest.fixture
def grid(monkeypatch):
    """The ``success_grid`` package, imported from ``benchmarks/`` as the grid scripts import it."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("success_grid")


@pytest.fixture
def settings(grid):
    """Three methods on four tasks, three seeds, 20 episodes an evaluation; an ablation on lift."""
    from success_grid.runner import Settings

    return Settings(
        TASKS, ("dp", "dp3", "dp4"), (0, 1, 2), num_demos=2, updates=dict.fromkeys(TASKS, 600), eval_every=200,
        eval_episodes=20, eval_max_steps=dict.fromkeys(TASKS, 80), ablation=ABLATION, ablation_tasks=("lift",),
    )  # fmt: skip


def finish(cells, task, method, top5_by_seed):
    """Finishes the first cells of ``task``/``method``, one per rate, each evaluating at that rate throughout.

    The other cells of the pair stay unfinished (no ``summary.json``), as a grid still running leaves them.
    """
    chosen = [c for c in cells if (c.task, c.method) == (task, method)]
    for cell, rate in zip(chosen, top5_by_seed, strict=False):
        (cell.run_dir / "metrics" / "scalars" / "eval").mkdir(parents=True)
        rows = "".join(f"{step},{rate}\n" for step in (200, 400, 600))
        (cell.run_dir / "metrics" / "scalars" / "eval" / "success_rate.csv").write_text(rows)
        cell.summary.write_text(json.dumps({"finished": True, "updates": cell.updates}))
        assert cell.finished


def test_a_gap_is_clear_only_beyond_both_the_seeds_spread_and_twice_the_binomial_error(grid):
    from success_grid.stats import Gap, binomial_error, gap

    clear = gap([0.9, 0.85, 0.9], [0.3, 0.35, 0.3], episodes=20)
    assert clear.points == pytest.approx(56.667, abs=1e-3) and clear.clear
    spread = gap([1.0, 0.2, 0.9], [0.3, 0.35, 0.3], episodes=20)  # 38 points, seeds 80 points apart
    assert spread.binomial < spread.points < spread.spread and not spread.clear
    binomial = gap([0.85, 0.85, 0.85], [0.73, 0.73, 0.73], episodes=20)  # the seeds agree exactly
    assert binomial.spread == 0 < binomial.points < binomial.binomial and not binomial.clear
    # twice the error of the difference: each side's binomial error over its seeds, in quadrature
    expected = 200 * (binomial_error(0.85, 20, 3) ** 2 + binomial_error(0.73, 20, 3) ** 2) ** 0.5
    assert binomial.binomial == pytest.approx(expected)
    # more episodes an evaluation shrink the error, and the same 12 points become clear
    assert gap([0.85, 0.85, 0.85], [0.73, 0.73, 0.73], episodes=200).clear
    one = gap([0.5], [0.2, 0.25], episodes=20)  # 27.5 points, but one seed of DP4
    assert one.spread is None and not one.clear and one.reason == "one seed: no spread to judge by"
    # the bar is strict, and a clear loss is as clear as a clear win
    assert not Gap(10.0, 10.0, 4.0).clear and Gap(10.1, 10.0, 4.0).clear and Gap(-30.0, 5.0, 15.0).clear


def test_verdict_judges_each_task_from_its_finished_cells(grid, settings, tmp_path):
    from success_grid.runner import make_cells
    from success_grid.stats import verdict

    cells, _ = make_cells(settings, tmp_path)
    assert verdict(settings, cells) == ["- no task has finished DP3 and DP4 cells yet"]
    finish(cells, "lift", "dp4", [0.9, 0.85, 0.9])
    finish(cells, "lift", "dp3", [0.3, 0.35, 0.3])  # a 57-point gap: beyond both
    finish(cells, "lift", "dp", [0.1, 0.15, 0.1])
    finish(cells, "stack", "dp4", [1.0, 0.2, 0.9])
    finish(cells, "stack", "dp3", [0.3, 0.35, 0.3])  # 38 points, within the seeds' spread of 46
    finish(cells, "door", "dp4", [0.85, 0.85])  # two of three seeds finished so far
    finish(cells, "door", "dp3", [0.73, 0.73, 0.73])  # 12 points, no spread, within 2 x binomial error
    finish(cells, "can", "dp4", [0.5])
    finish(cells, "can", "dp3", [0.2])  # one seed each
    lines = verdict(settings, cells)
    assert lines[:4] == [
        "- lift: DP4 top-5 mean +56.7 points vs dp3 (clear: seeds' spread 5.8, 2 x binomial error 14.6), "
        "+76.7 points vs dp (clear: seeds' spread 5.8, 2 x binomial error 11.7); 3 seed(s) of each",
        "- stack: DP4 top-5 mean +38.3 points vs dp3 (not clear: seeds' spread 46.5, 2 x binomial error 16.9); "
        "3 seed(s) of each",
        "- door: DP4 top-5 mean +12.0 points vs dp3 (not clear: seeds' spread 0.0, 2 x binomial error 16.1); "
        "2 and 3 seeds",
        "- can: DP4 top-5 mean +30.0 points vs dp3 (one seed: no spread to judge by); 1 seed(s) of each",
    ]  # DP is compared where it has finished cells only
    assert lines[4] == (
        "- **DP4's top-5 mean is above DP3's on 4 of 4 task(s), clearly (beyond the seeds' spread and twice "
        "the binomial error) on 1.** Elsewhere this grid does not show DP4 beating DP3."
    )
    assert len(lines) == 5  # no goal asked for
    # the four gaps above, unrounded (56.67 + 38.33 + 12.0 + 30.0), over 4: 34.25 points
    assert verdict(settings, cells, goal=40)[5] == (
        "- averaged over the tasks, DP4's top-5 mean is +34.2 points vs DP3's; the goal is +40: not met"
    )
    assert verdict(settings, cells, goal=10)[5].endswith("the goal is +10: met")


def test_verdict_tallies_only_gains_over_dp3(grid, settings, tmp_path):
    from success_grid.runner import make_cells
    from success_grid.stats import verdict

    cells, _ = make_cells(settings, tmp_path)
    finish(cells, "lift", "dp4", [0.3, 0.35, 0.3])
    finish(cells, "lift", "dp3", [0.9, 0.85, 0.9])  # a clear loss: neither a gain nor a clear one
    finish(cells, "door", "dp4", [0.9, 0.85, 0.9])
    finish(cells, "door", "dp3", [0.3, 0.35, 0.3])
    finish(cells, "stack", "dp4", [0.5, 0.5])  # no DP3 cell finished: stack is not compared
    lines = verdict(settings, cells)
    assert [line.split(":")[0] for line in lines[:2]] == ["- lift", "- door"] and "(clear: " in lines[0]
    assert lines[2].startswith("- **DP4's top-5 mean is above DP3's on 1 of 2 task(s), clearly") and (
        "on 1.** Elsewhere" in lines[2]
    )
    # The clear loss and the clear gain cancel: (-56.7 + 56.7) / 2, and only 2 of the 4 tasks so far
    assert verdict(settings, cells, goal=10)[3] == (
        "- averaged over the tasks (so far: 2 of 4 tasks), DP4's top-5 mean is +0.0 points vs DP3's; the goal "
        "is +10: not met"
    )


def test_ablation_rows_are_judged_against_base(grid, settings, tmp_path):
    from success_grid.runner import make_cells
    from success_grid.stats import ablation_verdict

    cells, ablations = make_cells(settings, tmp_path)
    ablation = ablations["lift"]
    assert ablation_verdict(settings, "lift", ablation) == ["- base has no finished seed yet"]
    finish(ablation["base"], "lift", "dp4", [0.4, 0.45])
    finish(ablation["+RGB"], "lift", "dp4", [0.45])
    finish(cells, "lift", "dp4", [0.9, 0.85, 0.9])  # +dynamics is the grid's own DP4 cells
    assert ablation_verdict(settings, "lift", ablation) == [
        "- +RGB: top-5 mean +2.5 points vs base (one seed: no spread to judge by); 1 and 2 seeds",
        "- +dynamics: top-5 mean +45.8 points vs base (clear: seeds' spread 6.4, 2 x binomial error 17.7); "
        "3 and 2 seeds",
    ]  # +depth has no finished seed: no line


@pytest.mark.parametrize("module", ["stats", "report", "runner"])
def test_examples_in_the_docstrings_run(grid, module):
    results = doctest.testmod(importlib.import_module(f"success_grid.{module}"))
    assert results.attempted > 0 and results.failed == 0


def test_a_finished_cell_is_read_from_its_kept_result_once_its_run_folder_is_gone(grid, settings, tmp_path):
    import dataclasses
    import shutil

    from success_grid.report import cell_commits
    from success_grid.runner import keep_result, make_cells

    results = tmp_path / "results"
    cells, _ = make_cells(settings, tmp_path / "machine-a", results)
    finish(cells, "lift", "dp3", [0.3, 0.35])
    for cell in cells[3:5]:  # lift-dp3 seeds 0 and 1
        keep_result(cell, {"wall_seconds": 600.0, "cpu_seconds": 240.0})
    shutil.rmtree(tmp_path / "machine-a")  # the machine that ran them is gone

    again, _ = make_cells(settings, tmp_path / "machine-b", results)
    assert [c.run_dir.name for c in again if c.finished] == ["lift-dp3-seed0", "lift-dp3-seed1"]
    assert again[3].success_rates() == {200: 0.3, 400: 0.3, 600: 0.3}
    assert (again[4].wall_seconds, again[4].cpu_seconds) == (600.0, 240.0)
    assert len(cell_commits(again)) == 1 and cell_commits(again)[0].endswith(" (2)")
    # A kept result of another budget is not this cell's: a grid with more updates reruns it.
    longer = dataclasses.replace(settings, updates=dict.fromkeys(TASKS, 800))
    rerun, _ = make_cells(longer, tmp_path / "machine-b", results)
    assert not any(c.finished for c in rerun) and rerun[3].success_rates() == {}
