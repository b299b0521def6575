"""GroupNormReLU and its compiled CPU kernels against torch's ``relu(group_norm(x))``."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dp4rl.modules.encoders import numba_group_norm
from dp4rl.modules.encoders.group_norm import GroupNormReLU

CHANNELS_LAST = torch.channels_last_3d

# (shape, groups): rows of 8 channels laid two voxels side by side, 4 channels with an odd voxel count
# (no side-by-side fold), 16 and 32 channels (rows long enough), one group, one channel a group.
SHAPES = [
    ((3, 8, 5, 4, 6), 2),
    ((2, 4, 3, 3, 5), 1),
    ((2, 16, 4, 3, 3), 4),
    ((2, 32, 2, 3, 2), 32),
]


def reference(x, groups, weight, bias, eps=1e-5):
    return torch.relu(F.group_norm(x, groups, weight, bias, eps))


def inputs(shape, dtype, seed=0):
    """A channels-last input away from zero mean, with an affine that sends part of it below the ReLU."""
    g = torch.Generator().manual_seed(seed)
    x = (3 + 2 * torch.randn(shape, generator=g, dtype=dtype)).contiguous(memory_format=CHANNELS_LAST)
    weight = 0.5 + torch.rand(shape[1], generator=g, dtype=dtype)
    bias = torch.rand(shape[1], generator=g, dtype=dtype) - 0.5
    return [t.requires_grad_() for t in (x, weight, bias)]


@pytest.mark.parametrize("dtype, tolerance", [(torch.float64, 1e-12), (torch.float32, 1e-5)], ids=["f64", "f32"])
@pytest.mark.parametrize("shape, groups", SHAPES, ids=[str(s) for s, _ in SHAPES])
def test_equals_relu_of_group_norm_with_its_gradients(shape, groups, dtype, tolerance):
    x, weight, bias = inputs(shape, dtype)
    out = numba_group_norm.group_norm_relu(x, groups, weight, bias)
    expected = reference(x, groups, weight, bias)
    assert out.is_contiguous(memory_format=CHANNELS_LAST) and out.dtype == dtype
    assert 0 < (expected > 0).float().mean() < 1  # both sides of the ReLU are exercised
    torch.testing.assert_close(out, expected, rtol=tolerance, atol=tolerance)
    grad_out = torch.randn(shape, dtype=dtype, generator=torch.Generator().manual_seed(1))
    got = torch.autograd.grad(out, (x, weight, bias), grad_out)
    want = torch.autograd.grad(expected, (x, weight, bias), grad_out)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=tolerance, atol=tolerance * max(1.0, b.abs().max().item()))


def test_gradcheck():
    x, weight, bias = inputs((2, 8, 3, 2, 3), torch.float64)
    assert torch.autograd.gradcheck(lambda *a: numba_group_norm.group_norm_relu(a[0], 2, a[1], a[2]), (x, weight, bias))


def test_degenerate_inputs_stay_finite():
    # A constant group has no variance: it normalizes to zero (bias only), as torch's does.
    x = torch.full((2, 8, 2, 2, 2), 3.0, dtype=torch.float64).contiguous(memory_format=CHANNELS_LAST)
    weight, bias = torch.ones(8, dtype=torch.float64), torch.linspace(-1, 1, 8, dtype=torch.float64)
    x, weight, bias = (t.requires_grad_() for t in (x, weight, bias))
    out = numba_group_norm.group_norm_relu(x, 2, weight, bias)
    torch.testing.assert_close(out, reference(x, 2, weight, bias))
    grads = torch.autograd.grad(out.sum(), (x, weight, bias))
    assert all(torch.isfinite(g).all() for g in grads)
    # Everything below the ReLU: no gradient reaches x or the affine.
    x2, w2, b2 = inputs((2, 8, 2, 2, 2), torch.float64)
    dead = numba_group_norm.group_norm_relu(x2, 2, w2, (b2 - 10).detach().requires_grad_())
    assert (dead == 0).all()


def test_bad_inputs_are_refused():
    x = torch.randn(2, 8, 2, 2, 2)
    with pytest.raises(ValueError, match="divisible"):
        numba_group_norm.group_norm_relu(x, 3, torch.ones(8), torch.zeros(8))
    with pytest.raises(ValueError, match=r"\[N, C, X, Y, Z\]"):
        numba_group_norm.group_norm_relu(x[0], 2, torch.ones(8), torch.zeros(8))
    with pytest.raises(TypeError, match="one dtype"):
        numba_group_norm.group_norm_relu(x, 2, torch.ones(8, dtype=torch.float64), torch.zeros(8))


def test_the_layer_takes_the_kernels_only_where_they_apply(monkeypatch):
    calls = []
    compiled = numba_group_norm.group_norm_relu
    monkeypatch.setattr(numba_group_norm, "group_norm_relu", lambda *a, **k: calls.append(1) or compiled(*a, **k))
    layer = GroupNormReLU(2, 8)
    with torch.no_grad():
        layer.weight.uniform_(0.5, 1.5)
        layer.bias.uniform_(-0.5, 0.5)
    torch_path = nn.Sequential(nn.GroupNorm(2, 8), nn.ReLU())
    torch_path.load_state_dict({f"0.{k}": v for k, v in layer.state_dict().items()})  # same parameters, keys
    big = torch.randn(4, 8, 16, 16, 9).contiguous(memory_format=CHANNELS_LAST)  # 73728 values
    cases = [
        (big, 1),
        (big.contiguous(), 0),  # channels-first: torch's ops
        (big[:, :, :4], 0),  # 18432 values: below _MIN_VALUES
    ]
    for x, expected_calls in cases:
        calls.clear()
        out = layer(x)
        assert len(calls) == expected_calls
        torch.testing.assert_close(out, torch_path(x), rtol=1e-5, atol=1e-5)
    calls.clear()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        layer(big)
    assert not calls  # autocast: torch's ops, in the dtype autocast picks
