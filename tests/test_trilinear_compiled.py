"""The compiled trilinear sampler (trilinear_sample's CPU path) against F.grid_sample, the GPU path."""

import pytest
import torch
import torch.nn.functional as F

from dp4rl.geometry import numba_trilinear, trilinear_sample

BOUNDS = ((-0.4, -0.4, 0.1), (0.4, 0.4, 0.9))


def grid_sample_reference(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """What grid_sample reads at voxel coordinates (centre of voxel i at i), ``[M, N, C]``."""
    size = torch.tensor(volume.shape[-3:], dtype=coords.dtype)
    normalized = (2 * coords + 1) / size - 1
    grid = normalized.flip(-1)[:, None, None]
    sampled = F.grid_sample(volume, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled[:, :, 0, 0].transpose(1, 2)


def leaf(tensor: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A fresh leaf copy in ``dtype``, in the tensor's memory format."""
    return tensor.detach().to(dtype, copy=True).requires_grad_()


def coordinates(generator, m, n, size):
    """Inside, on the faces, half a voxel beyond them, far outside, exactly on voxel centres."""
    inside = torch.rand(m, n, 3, generator=generator, dtype=torch.float64) * (size + 1.0) - 1.0
    inside[:, :4] = torch.tensor([[-0.5, 0.0, 3.0], [size - 0.5, 2.0, 1.0], [-0.7, size - 0.2, 2.5], [40.0, 1, 1]])
    inside[:, 4] = torch.tensor([1.0, 2.0, 3.0])
    return inside


@pytest.mark.parametrize("channels_last", [False, True], ids=["contiguous", "channels_last"])
def test_matches_grid_sample_in_float64_and_float32(channels_last):
    g = torch.Generator().manual_seed(0)
    volume = torch.randn(3, 5, 6, 7, 8, generator=g, dtype=torch.float64)
    if channels_last:
        volume = volume.to(memory_format=torch.channels_last_3d)
    coords = coordinates(g, 3, 200, 6.0)
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        v, c = leaf(volume, dtype), leaf(coords, dtype)
        v_ref, c_ref = leaf(volume.contiguous(), dtype), leaf(coords, dtype)
        out, ref = numba_trilinear.sample(v, c), grid_sample_reference(v_ref, c_ref)
        torch.testing.assert_close(out, ref, rtol=0, atol=tol)
        weights = torch.randn(out.shape, generator=g, dtype=torch.float64).to(dtype)
        (out * weights).sum().backward()
        (ref * weights).sum().backward()
        torch.testing.assert_close(v.grad, v_ref.grad, rtol=0, atol=tol)
        # At an integer coordinate (a kink of the interpolant) the two pick different one-sided slopes.
        smooth = (coords.frac() != 0).all(-1)
        assert (~smooth).sum() >= 3
        torch.testing.assert_close(c.grad[smooth], c_ref.grad[smooth], rtol=0, atol=tol * 10)
    assert v.grad.is_contiguous(memory_format=torch.channels_last_3d) == channels_last


def test_gradcheck_and_only_the_asked_gradients():
    g = torch.Generator().manual_seed(1)
    volume = torch.randn(2, 3, 4, 4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    # away from integer coordinates, where trilinear interpolation is not differentiable
    coords = (torch.rand(2, 10, 3, generator=g, dtype=torch.float64) * 4.6 - 0.8).requires_grad_()
    coords.data += (coords.data.frac().abs() < 0.01) * 0.05
    assert torch.autograd.gradcheck(numba_trilinear.sample, (volume, coords))
    frozen = coords.detach()
    numba_trilinear.sample(volume, frozen).sum().backward()
    assert frozen.grad is None and volume.grad.abs().sum() > 0


def test_far_and_non_finite_points_read_zeros_with_zero_gradients():
    volume = torch.ones(1, 2, 4, 4, 4, requires_grad=True)
    coords = torch.tensor([[[1e9, 0.0, 0.0], [float("nan"), 1.0, 1.0], [1.0, float("inf"), 1.0], [-4.0, 1, 1]]])
    coords.requires_grad_()
    out = numba_trilinear.sample(volume, coords)
    assert torch.equal(out, torch.zeros(1, 4, 2))
    out.sum().backward()
    assert torch.equal(volume.grad, torch.zeros_like(volume)) and torch.equal(coords.grad, torch.zeros_like(coords))


def test_trilinear_sample_takes_the_compiled_path_on_cpu_and_agrees_with_grid_sample():
    g = torch.Generator().manual_seed(3)
    volume = torch.randn(2, 1, 4, 8, 8, 8, generator=g)
    points = torch.rand(2, 2, 30, 3, generator=g) * 1.0 - torch.tensor([0.5, 0.5, -0.05])
    sampled = trilinear_sample(volume, points, BOUNDS)
    lo, hi = torch.tensor(BOUNDS)
    coords = ((points - lo) / (hi - lo) * 8 - 0.5).reshape(2, -1, 3)
    expected = grid_sample_reference(volume[:, 0], coords).reshape(2, 2, 30, 4)
    torch.testing.assert_close(sampled, expected, rtol=0, atol=1e-5)


def test_bad_inputs_are_refused():
    volume = torch.zeros(1, 2, 4, 4, 4)
    with pytest.raises(ValueError, match=r"volume \[M, C, X, Y, Z\] and coords \[M, N, 3\]"):
        numba_trilinear.sample(volume, torch.zeros(2, 5, 3))
    with pytest.raises(TypeError, match="one dtype"):
        numba_trilinear.sample(volume, torch.zeros(1, 5, 3, dtype=torch.float64))
