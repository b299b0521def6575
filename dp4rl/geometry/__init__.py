"""Pure tensor geometry: cameras, farthest point sampling, voxel grids, quaternions (torch only)."""

from dp4rl.geometry.camera import (
    invert_rigid,
    pixel_grid,
    project_points,
    transform_points,
    unproject_depth,
    zbuffer_to_metric,
)
from dp4rl.geometry.quaternion import quat_multiply, quat_normalize, quat_to_rotmat
from dp4rl.geometry.sampling import farthest_point_sample
from dp4rl.geometry.voxels import (
    VOXEL_CHANNELS,
    VOXEL_INDEX_CHANNELS,
    as_bounds,
    normalize_to_bounds,
    trilinear_sample,
    voxelize,
)

__all__ = [
    "VOXEL_CHANNELS",
    "VOXEL_INDEX_CHANNELS",
    "as_bounds",
    "farthest_point_sample",
    "invert_rigid",
    "normalize_to_bounds",
    "pixel_grid",
    "project_points",
    "quat_multiply",
    "quat_normalize",
    "quat_to_rotmat",
    "transform_points",
    "trilinear_sample",
    "unproject_depth",
    "voxelize",
    "zbuffer_to_metric",
]
