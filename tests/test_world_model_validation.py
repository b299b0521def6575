"""``benchmarks/world_model_validation.py`` on synthetic run folders: the success table (per seed and the mean at
each evaluation), the world-model terms' first and last values, the volume gate, the plot."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def validation(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("world_model_validation")


def _run(root: Path, name: str, success: dict[int, float], terms: dict[str, list] | None = None, gate=None):
    """A recipe run folder as the CSV logger and the checkpointing leave it (only what the report reads)."""
    scalars = root / name / "metrics" / "scalars"
    (scalars / "eval").mkdir(parents=True)
    (scalars / "eval" / "success_rate.csv").write_text("".join(f"{s},{v}\n" for s, v in success.items()))
    if terms:
        (scalars / "train").mkdir()
        for term, rows in terms.items():
            (scalars / "train" / f"{term}.csv").write_text("".join(f"{s},{v}\n" for s, v in rows))
    if gate is not None:
        (root / name / "checkpoints").mkdir()
        ema = {"encoder.local.volume_gate": torch.tensor(gate), "actor.weight": torch.ones(3)}
        torch.save({"ema": ema}, root / name / "checkpoints" / "last.pt")


def test_report_averages_seeds_per_evaluation_and_reads_the_terms_and_gate(validation, tmp_path):
    # the training action loss: the last quarter of the steps (1500-2000) counts, 0.002 and 0.004 -> 0.003
    _run(tmp_path, "lift-dp3-s0", {1000: 0.9, 2000: 0.9}, {"loss_action": [(100, 0.5), (1500, 0.003), (2000, 0.001)]})
    _run(tmp_path, "lift-dp3-s1", {1000: 0.8, 2000: 1.0}, {"loss_action": [(1000, 0.5), (2000, 0.004)]})
    depth = [(50, 0.03), (1000, 0.01), (2000, 0.005)]
    _run(tmp_path, "lift-dp4full-s0", {1000: 0.95}, {"unweighted_loss_3d_depth": depth}, gate=[0.01, -0.03])
    # a resumed run logs its resumed step again: the last value wins
    (tmp_path / "lift-dp4full-s0" / "metrics" / "scalars" / "eval" / "success_rate.csv").write_text(
        "1000,0.5\n1000,0.95\n"
    )
    (tmp_path / "notes").mkdir()  # not a run folder: ignored
    text = validation.report(tmp_path, tmp_path / "curves.png")
    assert "| lift | dp3 | 2 | 1000: 90/80 -> 85; 2000: 90/100 -> 95 | 95 | 0.003 |" in text
    assert "| lift | dp4full | 1 | 1000: 95 -> 95 | 95 | - |" in text
    terms_row = next(line for line in text.splitlines() if line.startswith("| lift | dp4full | 0 |"))
    cells = [cell.strip() for cell in terms_row.strip("|").split("|")]
    assert cells[3:] == ["-", "0.03 -> 0.005", "-", "-", "-", "-", "0.02"]
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_report_without_run_folders_says_what_it_expects(validation, tmp_path):
    with pytest.raises(SystemExit, match="no run folders named <task>-<method>-s<seed>"):
        validation.report(tmp_path, None)
