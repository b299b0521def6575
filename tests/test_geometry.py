import math

import pytest
import torch

from dp4rl.geometry import (
    farthest_point_sample,
    invert_rigid,
    project_points,
    quat_multiply,
    quat_to_rotmat,
    transform_points,
    trilinear_sample,
    unproject_depth,
    voxelize,
    zbuffer_to_metric,
)

K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 55.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
H, W = 48, 64


def random_pose(generator: torch.Generator) -> torch.Tensor:
    quat = torch.randn(4, generator=generator, dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = quat_to_rotmat(quat)
    pose[:3, 3] = torch.randn(3, generator=generator, dtype=torch.float64)
    return pose


def pixel_rays(intrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-frame ray directions with z = 1, one per pixel, written out independently of the code."""
    rays = torch.empty(H, W, 3, dtype=torch.float64)
    for v in range(H):
        for u in range(W):
            rays[v, u] = torch.tensor(
                [(u - intrinsics[0, 2]) / intrinsics[0, 0], (v - intrinsics[1, 2]) / intrinsics[1, 1], 1.0]
            )
    return rays


def test_plane_at_known_depth_unprojects_to_the_plane():
    depth = torch.full((H, W), 1.7, dtype=torch.float64)
    points = unproject_depth(depth, K)
    expected = pixel_rays(K) * 1.7
    assert (points - expected).abs().max() < 1e-5


def test_box_seen_from_a_random_pose_unprojects_onto_its_faces():
    generator = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor([-0.3, -0.2, 1.0], dtype=torch.float64), torch.tensor([0.4, 0.3, 1.5], dtype=torch.float64)
    rays = pixel_rays(K)
    # Slab-method ray/box intersection in the camera frame: depth is the entry point's z (ray z = 1).
    with torch.no_grad():
        t0, t1 = (lo - 0) / rays, (hi - 0) / rays
        t_near = torch.minimum(t0, t1).amax(-1)
        t_far = torch.maximum(t0, t1).amin(-1)
    hit = (t_near <= t_far) & (t_near > 0)
    assert hit.sum() > 100
    depth = torch.where(hit, t_near, 0.0)
    camera_points = unproject_depth(depth, K)[hit]
    inside = (camera_points >= lo - 1e-9) & (camera_points <= hi + 1e-9)
    on_face = ((camera_points - lo).abs() < 1e-9) | ((camera_points - hi).abs() < 1e-9)
    assert inside.all() and on_face.any(-1).all()

    pose = random_pose(generator)
    world = transform_points(camera_points, pose)
    back = transform_points(world, invert_rigid(pose))
    assert (back - camera_points).abs().max() < 1e-5


def test_project_inverts_unproject_and_broadcasts_over_batch():
    depth = torch.rand(3, H, W, dtype=torch.float64) + 0.5
    intrinsics = K.expand(3, 3, 3)
    points = unproject_depth(depth, intrinsics).flatten(-3, -2)
    uv, z = project_points(points, intrinsics)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    assert (uv[..., 0] - u.flatten()).abs().max() < 1e-9
    assert (uv[..., 1] - v.flatten()).abs().max() < 1e-9
    assert (z - depth.flatten(-2)).abs().max() < 1e-12


def test_zbuffer_to_metric_hits_the_clip_planes_and_is_monotonic():
    z = torch.linspace(0, 1, 11, dtype=torch.float64)
    depth = zbuffer_to_metric(z, near=0.01, far=5.0)
    assert math.isclose(depth[0], 0.01) and math.isclose(depth[-1], 5.0)
    assert (depth.diff() > 0).all()


def test_rigid_inverse_composes_to_identity():
    pose = random_pose(torch.Generator().manual_seed(3)).expand(2, 4, 4)
    assert torch.allclose(invert_rigid(pose) @ pose, torch.eye(4, dtype=torch.float64).expand(2, 4, 4), atol=1e-12)


def brute_force_fps(points: torch.Tensor, count: int, valid: torch.Tensor, start: int) -> list[int]:
    chosen = [start]
    while len(chosen) < min(count, int(valid.sum())):
        best, best_distance = None, -1.0
        for i in range(points.shape[0]):
            if not valid[i]:
                continue
            distance = min(float(((points[i] - points[j]) ** 2).sum()) for j in chosen)
            if distance > best_distance:
                best, best_distance = i, distance
        chosen.append(best)
    return chosen


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_fps_equals_brute_force_on_small_inputs(backend):
    generator = torch.Generator().manual_seed(1)
    for trial in range(5):
        points = torch.rand(60, 3, generator=generator)
        valid = torch.rand(60, generator=generator) > 0.3
        start = int(torch.nonzero(valid)[trial, 0])
        got = farthest_point_sample(points, 12, valid, start=start, backend=backend)
        assert got.tolist() == brute_force_fps(points, 12, valid, start)


def test_fps_backends_agree_on_batches_and_default_to_the_first_valid_point():
    points = torch.rand(2, 3, 500, 3, generator=torch.Generator().manual_seed(2))
    valid = torch.rand(2, 3, 500, generator=torch.Generator().manual_seed(3)) > 0.5
    a = farthest_point_sample(points, 64, valid, backend="torch")
    b = farthest_point_sample(points, 64, valid, backend="numba")
    assert a.shape == (2, 3, 64) and torch.equal(a, b)
    assert valid.gather(-1, a).all()
    assert torch.equal(a[..., 0], valid.to(torch.int8).argmax(-1))
    assert all(len(set(row.tolist())) == 64 for row in a.reshape(-1, 64))


def test_fps_pads_short_frames_by_repeating_kept_points():
    points = torch.rand(2, 50, 3)
    valid = torch.zeros(2, 50, dtype=torch.bool)
    valid[0, [4, 9, 30]] = True
    valid[1] = True
    out = farthest_point_sample(points, 8, valid)
    assert set(out[0].tolist()) == {4, 9, 30}
    assert out[0, 3:].tolist() == (out[0, :3].tolist() * 3)[:5]
    assert len(set(out[1].tolist())) == 8


def test_fps_random_start_is_reproducible_and_valid():
    points = torch.rand(4, 200, 3)
    valid = torch.rand(4, 200) > 0.5
    first = farthest_point_sample(points, 16, valid, generator=torch.Generator().manual_seed(7))
    again = farthest_point_sample(points, 16, valid, generator=torch.Generator().manual_seed(7))
    other = farthest_point_sample(points, 16, valid, generator=torch.Generator().manual_seed(8))
    assert torch.equal(first, again) and not torch.equal(first, other)
    assert valid.gather(-1, first).all()


def test_fps_rejects_empty_frames_and_invalid_starts():
    with pytest.raises(ValueError, match="no valid point"):
        farthest_point_sample(torch.rand(2, 10, 3), 4, torch.zeros(2, 10, dtype=torch.bool))
    valid = torch.ones(10, dtype=torch.bool)
    valid[0] = False
    with pytest.raises(ValueError, match="start"):
        farthest_point_sample(torch.rand(10, 3), 4, valid, start=0)


BOUNDS = ((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))


def test_voxel_occupancy_and_means_equal_brute_force():
    # Mean xyz is stored normalized to [-1, 1] over the box, like the index channels it sits beside.
    generator = torch.Generator().manual_seed(4)
    points = torch.rand(2, 400, 3, generator=generator) * 1.4 - torch.tensor([0.7, 0.7, 0.2])
    colors = torch.rand(2, 400, 3, generator=generator)
    mask = torch.rand(2, 400, generator=generator) > 0.2
    v = 6
    grid = voxelize(points, colors, mask, BOUNDS, v)
    assert grid.shape == (2, 10, v, v, v)
    for b in range(2):
        counts = torch.zeros(v, v, v)
        sums = torch.zeros(6, v, v, v)
        for p, c, keep in zip(points[b], colors[b], mask[b], strict=True):
            cell = [math.floor((float(p[i]) - BOUNDS[0][i]) / (BOUNDS[1][i] - BOUNDS[0][i]) * v) for i in range(3)]
            if keep and all(0 <= k < v for k in cell):
                counts[tuple(cell)] += 1
                normalized = 2 * (p - torch.tensor(BOUNDS[0])) / (torch.tensor(BOUNDS[1]) - torch.tensor(BOUNDS[0])) - 1
                sums[(slice(None), *cell)] += torch.cat((normalized, c))
        assert torch.equal(grid[b, 9], (counts > 0).float())
        means = sums / counts.clamp_min(1)
        assert torch.allclose(grid[b, :6], means, atol=1e-6)
    index = torch.arange(v) / (v - 1)
    assert torch.equal(grid[0, 6, :, 0, 0], index) and torch.equal(grid[0, 8, 0, 0, :], index)


def test_trilinear_sample_reads_voxel_centres_and_interpolates_linear_fields():
    v = 8
    lo, hi = torch.tensor(BOUNDS[0]), torch.tensor(BOUNDS[1])
    size = (hi - lo) / v
    centres = lo + (torch.stack(torch.meshgrid(*(torch.arange(v),) * 3, indexing="ij"), -1) + 0.5) * size
    # A linear field of world position: trilinear interpolation reproduces it exactly inside the hull.
    field = (centres @ torch.tensor([1.0, -2.0, 0.5]) + 0.3).unsqueeze(0)
    volume = torch.cat((field, torch.rand(1, v, v, v)), 0).unsqueeze(0).repeat(2, 1, 1, 1, 1)
    assert torch.allclose(trilinear_sample(volume, centres.reshape(1, -1, 3).expand(2, -1, -1), BOUNDS)[..., 1],
                          volume[:, 1].reshape(2, -1), atol=1e-6)
    inner = lo + size * 0.5 + torch.rand(2, 100, 3) * (hi - lo - size)
    sampled = trilinear_sample(volume, inner, BOUNDS)[..., 0]
    assert torch.allclose(sampled, inner @ torch.tensor([1.0, -2.0, 0.5]) + 0.3, atol=1e-5)
    outside = trilinear_sample(volume, torch.tensor([[[5.0, 5.0, 5.0]]]).expand(2, 1, 3), BOUNDS)
    assert torch.equal(outside, torch.zeros(2, 1, 2))


def test_trilinear_sample_is_differentiable_in_volume_and_points():
    volume = torch.rand(1, 4, 8, 8, 8, requires_grad=True)
    points = (torch.rand(1, 20, 3) * 0.8 - torch.tensor([0.4, 0.4, -0.1])).requires_grad_()
    trilinear_sample(volume, points, BOUNDS).sum().backward()
    assert volume.grad.abs().sum() > 0 and points.grad.abs().sum() > 0


def test_quaternions_match_rotation_matrices():
    generator = torch.Generator().manual_seed(5)
    a, b = torch.randn(2, 10, 4, generator=generator, dtype=torch.float64)
    ra, rb = quat_to_rotmat(a), quat_to_rotmat(b)
    eye = torch.eye(3, dtype=torch.float64).expand(10, 3, 3)
    assert torch.allclose(ra @ ra.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(ra), torch.ones(10, dtype=torch.float64))
    assert torch.allclose(quat_to_rotmat(quat_multiply(a, b)), ra @ rb, atol=1e-12)
    # 90 degrees about z maps x to y.
    quarter = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], dtype=torch.float64)
    assert torch.allclose(quat_to_rotmat(quarter) @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0], dtype=torch.float64), atol=1e-12)


def test_trilinear_sample_broadcasts_a_shared_volume_over_point_sets():
    g = torch.Generator().manual_seed(2)
    volume = torch.randn(3, 1, 4, 8, 8, 8, generator=g, requires_grad=True)
    points = torch.rand(3, 2, 20, 3, generator=g) * 0.8 - torch.tensor([0.4, 0.4, -0.1])
    shared = trilinear_sample(volume, points, BOUNDS)
    # the same as sampling a copy of the volume for every point set, gradients summed into the one volume
    copied = volume.detach().expand(3, 2, 4, 8, 8, 8).contiguous().requires_grad_()
    reference = trilinear_sample(copied, points, BOUNDS)
    torch.testing.assert_close(shared, reference, rtol=0, atol=0)
    shared.square().sum().backward()
    reference.square().sum().backward()
    torch.testing.assert_close(volume.grad, copied.grad.sum(1, keepdim=True))
    with pytest.raises(ValueError, match=r"batch dims \[3, 2\] must equal the points' \[3, 1\]"):
        trilinear_sample(copied, points[:, :1], BOUNDS)
    with pytest.raises(ValueError, match="batch dims"):
        trilinear_sample(volume[:, 0], points, BOUNDS)
