"""``benchmarks/grid_budgets.py`` on synthetic run folders, and the grid's per-task budgets: the curves per run,
DP3's validation point nearest each budget, the refusal of runs on the evaluation seeds."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def budgets(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("grid_budgets")


def _run(root: Path, name: str, task: str, encoder: str, demos: int, curve: dict[int, float], seed=200000):
    """A recipe run folder's summary.json, with only what the report reads."""
    (root / name).mkdir(parents=True)
    config = {"task": {"name": task}, "data": {"num_demos": demos}, "eval": {"seed": seed, "max_steps": 80}}
    evaluations = [{"update": update, "success_rate": rate} for update, rate in curve.items()]
    summary = {"encoder": encoder, "updates": max(curve), "finished": True, "evaluations": evaluations,
               "wall_seconds": 600.0, "config": config}  # fmt: skip
    (root / name / "summary.json").write_text(json.dumps(summary))


def test_report_lists_the_curves_and_dp3s_point_nearest_each_grid_budget(budgets, tmp_path, monkeypatch):
    from success_grid.runner import Settings

    grid = Settings(("lift", "stack"), ("dp3",), (0,), num_demos={"lift": 10, "stack": 40},
                    updates={"lift": 1000, "stack": 3000}, eval_every=500, eval_episodes=20,
                    eval_max_steps={"lift": 80, "stack": 160})  # fmt: skip
    monkeypatch.setattr(budgets, "GRID", grid)
    _run(tmp_path, "val-lift-dp3-10d", "lift", "dp3", 10, {500: 0.2, 1000: 0.55, 1500: 0.9})
    _run(tmp_path, "val-lift-dp3-40d", "lift", "dp3", 40, {1000: 0.85})
    _run(tmp_path, "val-stack-dp3-40d", "stack", "dp3", 40, {1000: 0.05, 2000: 0.1})
    (tmp_path / "notes").mkdir()  # no summary.json: not a run
    text = budgets.report(tmp_path, tmp_path / "curves.png")
    assert "| lift | dp3 | 10 | 1500 | 80 | 500: 20, 1000: 55, 1500: 90 | 10 |" in text
    assert "| lift | 10 | 1000 | 55% at 1000 updates (val-lift-dp3-10d) |" in text
    assert "| stack | 40 | 3000 | 10% at 2000 updates (val-stack-dp3-40d), outside 30-80% |" in text
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_runs_on_the_evaluation_seeds_are_refused(budgets, tmp_path):
    _run(tmp_path, "lift-dp3", "lift", "dp3", 10, {500: 0.5}, seed=100000)
    with pytest.raises(ValueError, match="validation episodes"):
        budgets.report(tmp_path, tmp_path / "curves.png")


def test_per_task_demos_and_cadence_reach_the_cells(budgets, tmp_path):
    from success_grid.runner import Settings, make_cells

    settings = Settings(("lift", "can"), ("dp3",), (0,), num_demos={"lift": 10, "can": 40}, updates={"lift": 4, "can": 8},
                        eval_every={"lift": 2, "can": 4}, eval_episodes=1, eval_max_steps={"lift": 12, "can": 20})  # fmt: skip
    grid, _ = make_cells(settings, tmp_path)
    lift, can = grid
    assert {"data.num_demos=10", "preset.eval_every=2"} <= set(lift.overrides)
    assert {"data.num_demos=40", "preset.eval_every=4"} <= set(can.overrides)
    with pytest.raises(ValueError, match=r"num_demos has no entry for the task\(s\) \['can'\]"):
        Settings(("lift", "can"), ("dp3",), (0,), num_demos={"lift": 10}, updates={"lift": 4, "can": 8},
                 eval_every=2, eval_episodes=1, eval_max_steps={"lift": 12, "can": 20})  # fmt: skip
