"""EWA projection: against gsplat's pure-torch reference (when installed) and closed-form cases."""

import math

import pytest
import torch

from dp4rl.geometry import invert_rigid
from dp4rl.modules.gaussian import gaussian_covariance, project_gaussians


def scene(num=200, seed=0):
    gen = torch.Generator().manual_seed(seed)
    # Many Gaussians outside the 50-degree field of view, so the 1.3 tan(fov) clamp is exercised.
    means = (torch.rand(num, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor(
        [3.0, 3.0, 2.0], dtype=torch.float64
    )
    means[:, 2] += 1.0
    quats = torch.randn(num, 4, generator=gen, dtype=torch.float64)
    scales = torch.exp(torch.empty(num, 3, dtype=torch.float64).uniform_(-6, -1, generator=gen))
    pose = torch.eye(4, dtype=torch.float64)
    angle = 0.3
    pose[:3, :3] = torch.tensor(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]],
        dtype=torch.float64,
    )
    pose[:3, 3] = torch.tensor([0.1, -0.2, -0.3])
    k = torch.tensor(
        [[60.0, 0, 40.0], [0, 55.0, 27.0], [0, 0, 1]], dtype=torch.float64
    )  # off-centre, fx != fy
    return means, quats, scales, invert_rigid(pose), k


def test_matches_gsplat_torch_reference():
    torch_impl = pytest.importorskip("gsplat.cuda._torch_impl")
    means, quats, scales, world_to_cam, k = scene()
    width, height = 84, 60
    ours = project_gaussians(means, quats, scales, world_to_cam, k, width, height)
    covars, _ = torch_impl._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    torch.testing.assert_close(gaussian_covariance(quats, scales), covars)
    _, means2d, depths, conics, _ = torch_impl._fully_fused_projection(
        means, covars, world_to_cam[None], k[None], width, height, eps2d=0.3, near_plane=0.01
    )
    visible = ours.visible
    assert 20 < int(visible.sum()) < len(means), (
        "the scene should have Gaussians on both sides of the near plane"
    )
    torch.testing.assert_close(ours.depths, depths[0])
    torch.testing.assert_close(ours.means2d[visible], means2d[0][visible])
    torch.testing.assert_close(ours.conics[visible], conics[0][visible])


def test_conics_invert_the_filtered_covariance():
    means, quats, scales, world_to_cam, k = scene(seed=1)
    proj = project_gaussians(means, quats, scales, world_to_cam, k, 84, 60)
    a, b, c = proj.conics[proj.visible].unbind(-1)
    conic = torch.stack((a, b, b, c), -1).unflatten(-1, (2, 2))
    cov2d = torch.linalg.inv(conic)
    assert (cov2d.diagonal(dim1=-2, dim2=-1) >= 0.3 - 1e-9).all()
    torch.testing.assert_close(proj.radii[proj.visible], 3 * cov2d.diagonal(dim1=-2, dim2=-1).sqrt())


def test_isotropic_gaussian_on_axis():
    # A sphere of radius s at depth z straight ahead projects to variance (f s / z)^2 + 0.3 on each axis.
    s, z, f = 0.05, 2.0, 100.0
    k = torch.tensor([[f, 0, 32.0], [0, f, 24.0], [0, 0, 1]])
    proj = project_gaussians(
        torch.tensor([[0.0, 0.0, z]]),
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1, 3), s),
        torch.eye(4),
        k,
        64,
        48,
    )
    variance = (f * s / z) ** 2 + 0.3
    torch.testing.assert_close(proj.means2d, torch.tensor([[32.0, 24.0]]))
    torch.testing.assert_close(proj.conics, torch.tensor([[1 / variance, 0.0, 1 / variance]]))


def _with_degenerate_gaussians(means, quats, scales):
    """``scene()`` plus a zero scale, a zero quaternion, one behind the camera and one far off-screen."""
    means, quats, scales = means.clone(), quats.clone(), scales.clone()
    scales[0] = 0.0
    quats[1] = 0.0
    means[2] = torch.tensor([0.0, 0.0, -1.0], dtype=means.dtype)
    means[3] = torch.tensor([40.0, -30.0, 2.0], dtype=means.dtype)
    return means, quats, scales


def _projection_gradients(fn, means, quats, scales, world_to_cam, k, upstream):
    leaves = [t.detach().requires_grad_() for t in (means, quats, scales)]
    proj = fn(*leaves, world_to_cam, k, 84, 60)
    loss = sum((out * g).sum() for out, g in zip((proj.means2d, proj.conics, proj.depths), upstream, strict=True))
    return proj, torch.autograd.grad(loss, leaves)


def test_compiled_projection_equals_the_torch_one_and_its_autograd():
    from dp4rl.modules.gaussian.numba_projection import project

    means, quats, scales, world_to_cam, k = scene(seed=2)
    means, quats, scales = _with_degenerate_gaussians(means, quats, scales)
    gen = torch.Generator().manual_seed(3)
    upstream = [torch.randn(len(means), n, generator=gen, dtype=torch.float64) for n in (2, 3)]
    upstream.append(torch.randn(len(means), generator=gen, dtype=torch.float64))
    reference, expected = _projection_gradients(project_gaussians, means, quats, scales, world_to_cam, k, upstream)
    # float64: the same outputs and gradients to rounding
    proj, grads = _projection_gradients(project, means, quats, scales, world_to_cam, k, upstream)
    assert torch.equal(proj.visible, reference.visible)
    for ours, theirs in zip(proj[:4], reference[:4], strict=True):
        assert ours.dtype == torch.float64
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12 * float(theirs.detach().abs().max()))
    for ours, theirs in zip(grads, expected, strict=True):
        assert bool(torch.isfinite(ours).all())
        torch.testing.assert_close(ours, theirs, rtol=1e-9, atol=1e-9 * float(theirs.abs().max()))
    # float32 inputs: float64 arithmetic inside, so within float32 rounding of the float64 gradients
    single = [t.float() for t in (means, quats, scales, world_to_cam, k)]
    proj32, grads32 = _projection_gradients(project, *single, [g.float() for g in upstream])
    reference32, expected32 = _projection_gradients(project_gaussians, *(t.double() for t in single), upstream)
    for ours, theirs in zip(proj32[:4], reference32[:4], strict=True):
        assert ours.dtype == torch.float32
        torch.testing.assert_close(ours.double(), theirs, rtol=1e-6, atol=1e-7 * float(theirs.detach().abs().max()))
    for ours, theirs in zip(grads32, expected32, strict=True):
        assert ours.dtype == torch.float32
        torch.testing.assert_close(ours.double(), theirs, rtol=1e-5, atol=1e-6 * float(theirs.abs().max()))


def test_compiled_projection_passes_gradcheck_over_batched_cameras():
    from dp4rl.modules.gaussian.numba_projection import project

    means, quats, scales, world_to_cam, k = scene(num=12, seed=4)
    batch = [t.expand(2, *t.shape).clone() for t in (means, quats, scales)]
    cameras = world_to_cam.expand(2, 4, 4).clone()
    cameras[1, :3, 3] += torch.tensor([0.05, 0.0, 0.2], dtype=torch.float64)
    inputs = [t.requires_grad_() for t in batch]

    def outputs(*gaussians):
        proj = project(*gaussians, cameras, k.expand(2, 3, 3), 84, 60)
        return proj.means2d, proj.conics, proj.depths

    assert torch.autograd.gradcheck(outputs, inputs)
    with pytest.raises(ValueError, match="the cameras get no gradient here"):
        project(*batch, cameras.requires_grad_(), k.expand(2, 3, 3), 84, 60)
