"""Demonstrations: collection with scripted experts, the on-disk dataset, training windows, importers.

Importing this package does not import robosuite: ``collect_demos`` and ``import_robomimic`` (which
need it) are loaded on first access.
"""

import importlib

from dp4rl.data.buffer import load_demo_buffer
from dp4rl.data.dp3_zarr import import_dp3_zarr
from dp4rl.data.point_cloud import point_cloud_transform
from dp4rl.data.sampler import PaddedWindowSampler
from dp4rl.data.storage import DemoDataset, DemoWriter, FrameStorage
from dp4rl.data.window import SplitWindow, WindowStorage
from dp4rl.data.workspace import SCENE_BOUNDS, WORKSPACE_BOUNDS, scene_bounds, workspace_bounds

_NEED_ROBOSUITE = {"collect_demos": "dp4rl.data.collect", "import_robomimic": "dp4rl.data.robomimic"}

__all__ = [
    "SCENE_BOUNDS",
    "WORKSPACE_BOUNDS",
    "DemoDataset",
    "DemoWriter",
    "FrameStorage",
    "PaddedWindowSampler",
    "SplitWindow",
    "WindowStorage",
    "collect_demos",
    "import_dp3_zarr",
    "import_robomimic",
    "load_demo_buffer",
    "point_cloud_transform",
    "scene_bounds",
    "workspace_bounds",
]


def __getattr__(name: str):
    if name in _NEED_ROBOSUITE:
        return getattr(importlib.import_module(_NEED_ROBOSUITE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
