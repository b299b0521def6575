"""``benchmarks/success_metaworld.py``: the gap to DP3's published numbers read from learning curves, and its
``--smoke`` pipeline end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "success_metaworld.py"


@pytest.fixture
def bench(benchmark_script):
    return benchmark_script("success_metaworld")


def finish(cells, task, method, curve):
    """Marks the cells of ``task``/``method`` finished with the success rate ``curve`` (one per evaluation)."""
    for cell in (c for c in cells if (c.task, c.method) == (task, method)):
        (cell.run_dir / "metrics" / "scalars" / "eval").mkdir(parents=True)
        rows = "".join(f"{300 * (i + 1)},{rate}\n" for i, rate in enumerate(curve))
        (cell.run_dir / "metrics" / "scalars" / "eval" / "success_rate.csv").write_text(rows)
        # What the recipe leaves behind a finished run: its summary and (older recipes) its final checkpoint.
        (cell.run_dir / "summary.json").write_text(json.dumps({"finished": True, "updates": cell.updates}))
        (cell.run_dir / "checkpoints").mkdir()
        (cell.run_dir / "checkpoints" / f"step{cell.updates}.pt").touch()
        assert cell.finished


def test_the_published_gap_is_read_from_the_learning_curves(bench, tmp_path):
    grid, _ = bench.runner.make_cells(bench.GRID, tmp_path)
    finish(grid, "mw_hammer", "dp3", [0.1, 0.2, 0.3, 0.45, 0.6])  # 33 vs 76 published, still rising
    finish(grid, "mw_assembly", "dp3", [0.4, 0.5, 0.5, 0.5, 0.5])  # 48 vs 99, flat
    # a last step within the error, after a clear rise: rising (the last two against the two before)
    finish(grid, "mw_stick_push", "dp3", [0.05, 0.15, 0.35, 0.65, 0.7])
    finish(grid, "mw_button_press", "dp3", [1.0, 1.0, 1.0, 1.0, 1.0])  # 100 vs 100
    lines = {line.split(":")[0].strip("- "): line for line in bench.published_gap(bench.GRID, grid)}
    assert set(lines) == {"mw_hammer", "mw_assembly", "mw_button_press", "mw_stick_push"}  # unfinished: left out
    assert "our DP3 33.0 vs published 76 (-43.0 points; 3 seed(s))" in lines["mw_hammer"]
    assert "the smaller budget is the likely gap" in lines["mw_hammer"]
    assert "best at update 1500 of 1500, still rising" in lines["mw_hammer"]
    assert "does not rise beyond its error: the budget is not shown to be the gap" in lines["mw_assembly"]
    assert "not rising beyond its binomial error" in lines["mw_assembly"]
    # where the curve does not explain the gap, the report points to the failure reading instead
    assert "benchmarks/failures.py" in lines["mw_assembly"]
    assert "failures.py" not in lines["mw_hammer"]
    assert "within twice the binomial error" in lines["mw_button_press"]
    assert "still rising (its last 2 evaluation(s) above the 2 before)" in lines["mw_stick_push"]


def test_smoke_runs_both_methods_and_writes_the_report(tmp_path):
    pytest.importorskip("metaworld", reason="the MetaWorld grid needs the optional extra `metaworld`")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--smoke", "--root", str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = (tmp_path / "results_metaworld.md").read_text()
    assert "| mw_button_press (`button-press-v3`) | Easy | 100 +- 0 |" in report  # the published row
    assert report.count("| 2/2 |") == 1 and "incomplete" not in report  # both cells finished
    assert "arXiv:2403.03954 v7, Table XVIII" in report and "- mw_button_press: our DP3" in report
    assert "| button-press-v3 | 5/5 (100%) |" in report  # the experts, measured by the script
    assert (tmp_path / "results_metaworld_success.png").stat().st_size > 0
