"""``benchmarks/lambda_analysis.py``: the paper's loss-weight rows on validation episodes at the grid's Lift budget,
and its pipeline end to end (tiny sizes)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"


@pytest.fixture
def lambdas(benchmark_script):
    return benchmark_script("lambda_analysis")


def test_rows_are_the_papers_weights_on_validation_episodes_at_the_grids_budget(lambdas, tmp_path):
    import success

    _, ablations = lambdas.runner.make_cells(lambdas.GRID, tmp_path)
    rows = ablations["lift"]
    weights = {}
    for row, cells in rows.items():
        assert [cell.seed for cell in cells] == list(lambdas.SEEDS)
        for cell in cells:
            assert "eval.seed=200000" in cell.overrides  # validation episodes, never the grid's evaluation seeds
            assert f"preset.num_updates={success.UPDATES['lift']}" in cell.overrides
            assert f"data.num_demos={success.NUM_DEMOS['lift']}" in cell.overrides
            values = dict(o.split("=", 1) for o in cell.overrides if o.startswith("encoder."))
            weights[row] = (float(values["encoder.lambda_3d"]), float(values["encoder.lambda_4d"]))
            assert (values.get("encoder.world_model") == "false") == (row == "base")
    assert sorted(weights.values()) == sorted(
        [(0, 0), (0, 0.01), (0.01, 0.01), (0.1, 0.01), (1, 0.01), (0.1, 0), (0.1, 0.1)]
    )


def test_smoke_run_writes_the_report(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, str(BENCHMARKS / "lambda_analysis.py"), "--smoke", "--workers", "2", "--root", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = (tmp_path / "results_lambdas.md").read_text()
    for row in ("base", "lambda_3d_1"):
        assert re.search(rf"^\| {row} \| \d+\.\d \| \d+\.\d \| 1/1 \|$", report, re.MULTILINE), row
    assert "**validation** episodes (`eval.seed=200000`)" in report
