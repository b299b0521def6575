import importlib.util
import os
import sys
from pathlib import Path

import pytest

# Two torch threads on a 2-core machine stall 10-100x at random (measured); one is steady.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def benchmark_script(monkeypatch):
    """``benchmark_script(name)``: ``benchmarks/<name>.py`` imported as a module, as when it is run.

    Its folder goes first on ``sys.path`` (the scripts import their siblings, e.g. ``success_grid``, as
    top-level modules) and the module into ``sys.modules`` (dataclasses resolve annotations there).
    """
    monkeypatch.syspath_prepend(str(BENCHMARKS))

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, module)
        spec.loader.exec_module(module)
        return module

    return load
