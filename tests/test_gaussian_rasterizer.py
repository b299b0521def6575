"""GaussianRasterizer on both CPU backends (numba, torch): a brute-force dense reference, gradcheck, a known
peak, degenerate Gaussians, both depth modes; the two backends draw the same pairs."""

import importlib.util
import math

import pytest
import torch

from dp4rl.geometry import invert_rigid, quat_to_rotmat
from dp4rl.modules.gaussian import GaussianRasterizer, Gaussians
from dp4rl.modules.gaussian.numba_compositing import composite, composite_forward, footprints
from dp4rl.modules.gaussian.projection import project_gaussians
from dp4rl.modules.gaussian.rasterizer import _composite_torch, _footprints, _sigma_limit, _sorted_pairs

BACKENDS = ["numba", "torch"]
DEPTH_MODES = ["accumulated", "expected"]
LEAVES = ("means", "colors", "quats", "scales", "opacities")


def render_dense_reference(
    gaussians,
    intrinsics,
    cam_to_world,
    height,
    width,
    background=(0.0, 0.0, 0.0),
    near=0.01,
    eps2d=0.3,
    alpha_max=0.99,
    alpha_min=1 / 255,
    eps=1e-6,
    depth_mode="accumulated",
):
    """Every pixel against every Gaussian, for one camera: ``[G]`` Gaussians -> ``[H, W, *]`` maps.

    The 3DGS recipe written out plainly (depth as ``depth_mode`` says); benchmarks/rasterizer.py times it
    as the dense baseline.
    """
    world_to_cam = invert_rigid(cam_to_world)
    rot, trans = world_to_cam[:3, :3], world_to_cam[:3, 3]
    means = gaussians.means @ rot.T + trans
    x, y, z = means.unbind(-1)
    m = quat_to_rotmat(gaussians.quats) * gaussians.scales[:, None, :]
    cov = rot @ m @ m.transpose(1, 2) @ rot.T
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    visible = z > near
    z_safe = torch.where(visible, z, torch.ones_like(z))
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z_safe * (x / z_safe).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = z_safe * (y / z_safe).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    jac = torch.zeros(len(z), 2, 3, dtype=means.dtype)
    jac[:, 0, 0], jac[:, 0, 2] = fx / z_safe, -fx * tx / z_safe**2
    jac[:, 1, 1], jac[:, 1, 2] = fy / z_safe, -fy * ty / z_safe**2
    cov2d = jac @ cov @ jac.transpose(1, 2) + eps2d * torch.eye(2, dtype=means.dtype)
    conic = torch.linalg.inv(cov2d)
    center = torch.stack((fx * x / z_safe + cx, fy * y / z_safe + cy), -1)

    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack((u, v), -1).reshape(-1, 1, 2).to(means.dtype)
    d = pixels - center  # [P, G, 2]
    sigma = 0.5 * torch.einsum("pgi,gij,pgj->pg", d, conic, d)
    alpha = (gaussians.opacities[:, 0] * torch.exp(-sigma)).clamp(max=alpha_max)
    alpha = torch.where(visible & (sigma <= 4.5) & (alpha >= alpha_min), alpha, torch.zeros_like(alpha))
    order = torch.argsort(torch.where(visible, z, math.inf))
    alpha, z_sorted, colors = alpha[:, order], z[order], gaussians.colors[order]
    ones = torch.ones_like(alpha[:, :1])
    transmittance = torch.cumprod(torch.cat((ones, 1 - alpha[:, :-1]), 1), 1)
    w = alpha * transmittance
    acc = w.sum(1, keepdim=True)
    rgb = w @ colors + (1 - acc) * torch.as_tensor(background, dtype=means.dtype)
    depth = w @ z_sorted[:, None]
    if depth_mode == "expected":
        depth = depth / acc.clamp_min(eps)
    return tuple(t.reshape(height, width, -1) for t in (rgb, depth, acc))


def look_at(eye, target, dtype=torch.float64):
    """OpenCV cam_to_world looking from ``eye`` at ``target`` (world z up)."""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    forward = torch.nn.functional.normalize(target - eye, dim=0)
    right = torch.nn.functional.normalize(
        torch.linalg.cross(forward, torch.tensor([0, 0, 1.0], dtype=dtype)), dim=0
    )
    down = torch.linalg.cross(forward, right)
    pose = torch.eye(4, dtype=dtype)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def intrinsics(height, width, fovy_deg=50.0, dtype=torch.float64):
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=dtype)


def random_scene(num, generator, dtype=torch.float64, batch=()):
    """Gaussians around the origin, seen from ~1.2 m by :func:`look_at` cameras."""
    shape = (*batch, num)
    return Gaussians(
        means=(torch.rand(*shape, 3, generator=generator, dtype=dtype) - 0.5) * 0.6,
        colors=torch.rand(*shape, 3, generator=generator, dtype=dtype),
        quats=torch.randn(*shape, 4, generator=generator, dtype=dtype),
        scales=torch.exp(
            torch.empty(*shape, 3, dtype=dtype).uniform_(math.log(0.01), math.log(0.08), generator=generator)
        ),
        opacities=torch.empty(*shape, 1, dtype=dtype).uniform_(0.05, 0.97, generator=generator),
        batch_size=list(shape),
    )


CAMERA = look_at((1.0, -0.6, 0.5), (0.0, 0.0, 0.0))


def assert_matches(ours, ref, tolerance, msg):
    """``|ours - ref| <= tolerance * (|ref| + max |ref|)``: relative to each entry and to the tensor's scale."""
    torch.testing.assert_close(
        ours.double(), ref, rtol=tolerance, atol=tolerance * max(ref.abs().max().item(), 1e-12), msg=msg
    )


def leaves_of(scene):
    for name in LEAVES:
        getattr(scene, name).requires_grad_(True)
    return [getattr(scene, name) for name in LEAVES]


@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float64, 1e-9), (torch.float32, 1e-5)])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_dense_reference(seed, backend, dtype, tolerance, depth_mode):
    """Outputs and the gradients of every Gaussian parameter; the reference runs in float64 on the same values."""
    gen = torch.Generator().manual_seed(seed)
    height, width = 24, 31  # non-square, to catch a u/v swap
    k = intrinsics(height, width)
    scene = random_scene(40, gen).to(dtype)
    reference_scene = scene.to(torch.float64)
    background = (0.25, 0.5, 0.875)  # exact in float32, so a float64 render sees the reference's background
    raster = GaussianRasterizer(height, width, background=background, depth_mode=depth_mode, backend=backend)
    leaves, reference_leaves = leaves_of(scene), leaves_of(reference_scene)
    ours = raster(scene, k.to(dtype), CAMERA.to(dtype))
    ref = render_dense_reference(
        reference_scene, k, CAMERA, height, width, background=background, depth_mode=depth_mode
    )
    assert all(o.dtype == dtype for o in ours)
    assert ours[2].max() > 0.5, "scene should cover the image substantially"
    probes = [torch.randn(t.shape, generator=gen, dtype=t.dtype) for t in ref]
    grads_ours = torch.autograd.grad(
        sum((o * p.to(dtype)).sum() for o, p in zip(ours, probes, strict=True)), leaves
    )
    grads_ref = torch.autograd.grad(
        sum((r * p).sum() for r, p in zip(ref, probes, strict=True)), reference_leaves
    )
    for name, o, r in zip(("rgb", "depth", "alpha"), ours, ref, strict=True):
        assert_matches(o, r, tolerance, name)
    for name, o, r in zip(LEAVES, grads_ours, grads_ref, strict=True):
        assert_matches(o, r, tolerance, name)


@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_tiny_scene(backend, depth_mode):
    gen = torch.Generator().manual_seed(3)
    height, width = 7, 9
    k = intrinsics(height, width, fovy_deg=40.0)
    scene = random_scene(4, gen)
    scene.scales = scene.scales * 2
    scene.opacities = scene.opacities.clamp(max=0.9)  # keep off the alpha_max kink
    raster = GaussianRasterizer(height, width, background=(0.1, 0.2, 0.3), depth_mode=depth_mode, backend=backend)

    def render(means, colors, quats, scales, opacities):
        g = Gaussians(
            means=means, colors=colors, quats=quats, scales=scales, opacities=opacities, batch_size=[4]
        )
        return raster(g, k, CAMERA)

    inputs = tuple(
        t.clone().requires_grad_(True)
        for t in (scene.means, scene.colors, scene.quats, scene.scales, scene.opacities)
    )
    assert render(*inputs)[2].sum() > 1.0
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_gaussian_peaks_at_projected_pixel(backend):
    height, width = 48, 64
    k = intrinsics(height, width, dtype=torch.float32)
    camera = look_at((0.8, 0.4, 0.6), (0.0, 0.1, 0.05), dtype=torch.float32)
    # A world point that projects to pixel (u, v) = (41, 17) at camera depth 1.1 m.
    u, v, depth = 41.0, 17.0, 1.1
    point_cam = torch.tensor([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth])
    point = camera[:3, :3] @ point_cam + camera[:3, 3]
    g = Gaussians(
        means=point[None],
        colors=torch.tensor([[0.2, 0.9, 0.4]]),
        quats=torch.tensor([[0.3, 0.1, -0.5, 0.8]]),
        scales=torch.tensor([[0.01, 0.02, 0.015]]),
        opacities=torch.tensor([[0.8]]),
        batch_size=[1],
    )
    rgb, depth_map, alpha = GaussianRasterizer(height, width, backend=backend)(g, k, camera)
    peak = divmod(int(alpha[..., 0].argmax()), width)
    assert peak == (17, 41)
    assert alpha[17, 41, 0].item() == pytest.approx(0.8, rel=1e-5)
    # Accumulated depth is alpha times the depth; the expected depth is the depth itself.
    assert depth_map[17, 41, 0].item() == pytest.approx(0.8 * 1.1, rel=1e-5)
    _, expected, _ = GaussianRasterizer(height, width, depth_mode="expected", backend=backend)(g, k, camera)
    assert expected[17, 41, 0].item() == pytest.approx(1.1, rel=1e-5)
    torch.testing.assert_close(rgb[17, 41], 0.8 * torch.tensor([0.2, 0.9, 0.4]))


@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_gaussians_give_finite_outputs_and_gradients(backend, depth_mode):
    height, width = 20, 20
    k = intrinsics(height, width, dtype=torch.float32)
    camera = torch.eye(4)
    means = torch.tensor(
        [
            [0.0, 0.0, 1.0],  # zero scale
            [0.0, 0.0, -1.0],  # behind the camera
            [0.0, 0.0, 0.01],  # exactly on the near plane
            [0.05, 0.0, 0.0105],  # just in front of the near plane, far outside the field of view
            [500.0, -300.0, 2.0],  # far off-screen
            [0.0, 0.1, 1.5],  # huge
            [0.1, 0.1, 1e6],  # very far away
            [0.02, -0.03, 0.8],  # zero opacity
        ]
    )
    scales = torch.tensor(
        [[0.0, 0.0, 0.0], [0.1] * 3, [0.1] * 3, [0.05] * 3, [0.1] * 3, [1e3] * 3, [1.0] * 3, [0.05] * 3]
    )
    g = Gaussians(
        means=means.requires_grad_(True),
        colors=torch.rand(8, 3).requires_grad_(True),
        # The one before last: a zero quaternion.
        quats=torch.tensor([[1.0, 0, 0, 0]] * 6 + [[0.0, 0, 0, 0]] + [[1.0, 0, 0, 0]]).requires_grad_(True),
        scales=scales.requires_grad_(True),
        opacities=torch.tensor([[0.7]] * 7 + [[0.0]]).requires_grad_(True),
        batch_size=[8],
    )
    outputs = GaussianRasterizer(height, width, depth_mode=depth_mode, backend=backend)(g, k, camera)
    for out in outputs:
        assert torch.isfinite(out).all()
    assert outputs[2].min() > 0.6, "the huge Gaussian should cover every pixel"
    sum(out.sum() for out in outputs).backward()
    for name in LEAVES:
        grad = getattr(g, name).grad
        assert grad is not None and torch.isfinite(grad).all(), name
    assert g.means.grad[5].abs().sum() > 0 and g.opacities.grad[0].abs().sum() > 0


@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_single_pixel_image(backend, depth_mode):
    scene = random_scene(30, torch.Generator().manual_seed(8))
    k = torch.tensor([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    raster = GaussianRasterizer(1, 1, depth_mode=depth_mode, backend=backend)
    leaves = leaves_of(scene)
    ours = raster(scene, k, CAMERA)
    ref = render_dense_reference(scene.detach(), k, CAMERA, 1, 1, depth_mode=depth_mode)
    assert ours[2].item() > 0.1, "the pixel should see some Gaussians"
    for name, o, r in zip(("rgb", "depth", "alpha"), ours, ref, strict=True):
        assert_matches(o, r, 1e-9, name)
    grads = torch.autograd.grad(sum(out.sum() for out in ours), leaves)
    assert all(torch.isfinite(grad).all() for grad in grads)


def test_front_gradients_survive_behind_opaque_layers():
    """200 layers of alpha 0.98 take the transmittance below float64's range; the front layers still learn."""
    num = 200
    scene = Gaussians(
        means=torch.stack((torch.zeros(num), torch.zeros(num), torch.linspace(1.0, 2.0, num)), -1).double(),
        colors=torch.rand(num, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64),
        quats=torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(num, 4).clone(),
        scales=torch.full((num, 3), 0.05, dtype=torch.float64),
        opacities=torch.full((num, 1), 0.98, dtype=torch.float64),
        batch_size=[num],
    )
    k = intrinsics(4, 4)
    reference_leaves = leaves_of(reference := scene.clone())
    ref = render_dense_reference(reference, k, torch.eye(4, dtype=torch.float64), 4, 4)
    grads_ref = torch.autograd.grad(sum(r.sum() for r in ref), reference_leaves)
    assert grads_ref[1][0].abs().sum() > 0.1, "the front Gaussian's colour matters"
    for backend in BACKENDS:
        leaves = leaves_of(ours := scene.clone())
        out = GaussianRasterizer(4, 4, backend=backend)(ours, k, torch.eye(4, dtype=torch.float64))
        grads = torch.autograd.grad(sum(o.sum() for o in out), leaves)
        for name, o, r in zip(LEAVES, grads, grads_ref, strict=True):
            assert_matches(o, r, 1e-9, f"{backend} {name}")


@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_batch_dims_and_background(backend, depth_mode):
    gen = torch.Generator().manual_seed(4)
    height, width = 12, 10
    scenes = random_scene(25, gen, dtype=torch.float32, batch=(2, 3))
    scenes.means[0, 1] += 50.0  # one empty view: only background
    k = intrinsics(height, width, dtype=torch.float32).expand(2, 3, 3, 3)
    cameras = look_at((1.0, -0.6, 0.5), (0.0, 0.0, 0.0), dtype=torch.float32).expand(2, 3, 4, 4)
    raster = GaussianRasterizer(height, width, background=(1.0, 0.5, 0.0), depth_mode=depth_mode, backend=backend)
    rgb, depth, alpha = raster(scenes, k, cameras)
    assert rgb.shape == (2, 3, height, width, 3) and depth.shape == alpha.shape == (2, 3, height, width, 1)
    for i, j in [(0, 0), (1, 2)]:
        single = raster(scenes[i, j], k[i, j], cameras[i, j])
        for batched, alone in zip((rgb, depth, alpha), single, strict=True):
            torch.testing.assert_close(batched[i, j], alone)
    torch.testing.assert_close(rgb[0, 1], torch.tensor([1.0, 0.5, 0.0]).expand(height, width, 3))
    assert (depth[0, 1] == 0).all() and (alpha[0, 1] == 0).all()


def test_depth_modes_differ_by_the_alpha_normalizer():
    scene = random_scene(60, torch.Generator().manual_seed(10))
    k = intrinsics(16, 16)
    raster, expected_raster = GaussianRasterizer(16, 16), GaussianRasterizer(16, 16, depth_mode="expected")
    _, accumulated, alpha = raster(scene, k, CAMERA)
    _, expected, _ = expected_raster(scene, k, CAMERA)
    torch.testing.assert_close(accumulated, expected * alpha.clamp_min(1e-6), rtol=1e-12, atol=1e-12)
    assert (accumulated <= expected + 1e-12).all() and (alpha < 0.999).any()
    # the surface depth is the expected depth, whichever mode rendered it
    torch.testing.assert_close(raster.surface_depth(accumulated, alpha), expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(expected_raster.surface_depth(expected, alpha), expected)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_transmittance_stays_accurate_over_many_pairs(backend):
    gen = torch.Generator().manual_seed(5)
    scene = random_scene(3000, gen)
    k = intrinsics(64, 64)
    raster = GaussianRasterizer(64, 64, backend=backend)
    exact = raster(scene, k, CAMERA)
    single = raster(scene.to(torch.float32), k.float(), CAMERA.float())
    for e, s in zip(exact, single, strict=True):
        torch.testing.assert_close(s.double(), e, atol=2e-4, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_backends_draw_the_same_pairs_and_agree(dtype):
    """Thousands of overlapping Gaussians, two images: the same pair count, sums and gradients."""
    gen = torch.Generator().manual_seed(11)
    scene = random_scene(1500, gen, dtype=dtype, batch=(2,))
    height, width = 40, 52
    k = intrinsics(height, width, dtype=dtype).expand(2, 3, 3)
    world_to_cam = invert_rigid(CAMERA.to(dtype)).expand(2, 4, 4)
    proj = project_gaussians(scene.means, scene.quats, scene.scales, world_to_cam, k, width, height)
    opacities = scene.opacities[..., 0]
    footprints = _footprints(proj, _sigma_limit(opacities, 1 / 255), width, height)
    quantities = [t.detach().clone().requires_grad_(True) for t in
                  (proj.means2d, proj.conics, opacities, proj.depths, scene.colors)]
    _, pairs = composite_forward(*quantities, *footprints, width, height, 0.99)
    assert pairs == len(_sorted_pairs(proj.means2d, proj.conics, *footprints, width, height)[0]) > 100_000
    compiled = composite(*quantities, *footprints, width, height, 0.99)
    reference = _composite_torch(*quantities, *footprints, width, height, 0.99)
    tolerance = 1e-6 if dtype == torch.float32 else 1e-10
    assert_matches(compiled, reference.double(), tolerance, "sums")
    probe = torch.randn(compiled.shape, generator=gen, dtype=dtype)
    grads = torch.autograd.grad((compiled * probe).sum(), quantities)
    grads_reference = torch.autograd.grad((reference * probe).sum(), quantities)
    for name, o, r in zip(("means2d", "conics", "opacities", "depths", "colors"), grads, grads_reference,
                          strict=True):
        assert_matches(o, r.double(), 10 * tolerance, name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pairs_exactly_on_the_footprint_boundary_are_drawn_alike(dtype):
    """Each Gaussian's limit is the sigma, as the torch pair builder rounds it, of a pixel of its box: that pair
    sits exactly on the boundary, so any rounding difference between the backends' tests changes the count."""
    gen = torch.Generator().manual_seed(13)
    scene = random_scene(2000, gen, dtype=dtype, batch=(1,))
    height, width = 40, 52
    k = intrinsics(height, width, dtype=dtype)[None]
    world_to_cam = invert_rigid(CAMERA.to(dtype))[None]
    proj = project_gaussians(scene.means, scene.quats, scene.scales, world_to_cam, k, width, height)
    opacities = scene.opacities[..., 0]
    order, lo, extent, _ = _footprints(proj, _sigma_limit(opacities, 1 / 255), width, height)
    du, dv = (extent // 3).to(dtype).unbind(-1)
    rel = proj.means2d - lo.to(dtype)
    du, dv = du - rel[..., 0], dv - rel[..., 1]
    a, b, c = proj.conics.unbind(-1)
    limit = 0.5 * (a * du * du + c * dv * dv) + b * du * dv
    quantities = (proj.means2d, proj.conics, opacities, proj.depths, scene.colors)
    _, pairs = composite_forward(*quantities, order, lo, extent, limit, width, height, 0.99)
    assert pairs == len(_sorted_pairs(proj.means2d, proj.conics, order, lo, extent, limit, width, height)[0])
    assert pairs > 2000


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_footprints_equal_the_torch_rule(dtype):
    """Boxes, order and limits identical, on a scene with faint, NaN, infinite, behind-camera, off-screen and
    image-filling Gaussians, two images of different cameras."""
    gen = torch.Generator().manual_seed(17)
    scene = random_scene(3000, gen, dtype=dtype, batch=(2,))
    scene.opacities[:, :300] = torch.empty(2, 300, 1, dtype=dtype).uniform_(0.0, 3 / 255, generator=gen)
    scene.scales[:, 300:320] = 50.0
    scene.means[:, 320:340] = torch.tensor([0.0, 0.0, 1e4], dtype=dtype)
    scene.means[:, 340:345] = math.nan
    scene.scales[:, 345:350] = math.inf
    scene.means[1, 350:400, 0] = torch.linspace(-30, 30, 50, dtype=dtype)
    height, width = 40, 52
    k = intrinsics(height, width, dtype=dtype).expand(2, 3, 3)
    cameras = torch.stack((CAMERA, look_at((0.0, -0.3, 0.2), (0.0, 0.0, 0.0)))).to(dtype)
    proj = project_gaussians(scene.means, scene.quats, scene.scales, invert_rigid(cameras), k, width, height)
    limit = _sigma_limit(scene.opacities[..., 0], 1 / 255)
    compiled, reference = footprints(proj, limit, width, height), _footprints(proj, limit, width, height)
    for name, ours, ref in zip(("order", "lo", "extent", "limit"), compiled, reference, strict=True):
        assert ours.dtype == ref.dtype and torch.equal(ours, ref), name
    drawn = reference.extent.prod(-1) > 0
    assert 1000 < drawn.sum() < drawn.numel() - 300 and (reference.extent == torch.tensor([width, height])).any()


def test_bad_camera_shapes_fail_loudly():
    scene = random_scene(5, torch.Generator().manual_seed(6), dtype=torch.float32)
    raster = GaussianRasterizer(8, 8)
    with pytest.raises(ValueError, match="'intrinsics'"):
        raster(scene, torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="batch dims"):
        raster(scene, torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="backend"):
        GaussianRasterizer(8, 8, backend="cuda")
    with pytest.raises(ValueError, match="depth_mode"):
        GaussianRasterizer(8, 8, depth_mode="normalized")


def test_gsplat_backend_needs_cuda_tensors():
    scene = random_scene(5, torch.Generator().manual_seed(7), dtype=torch.float32)
    auto = GaussianRasterizer(8, 8)
    assert auto.backend_for(torch.device("cpu")) != "gsplat"
    with pytest.raises(ValueError, match="CUDA tensors only"):
        GaussianRasterizer(8, 8, backend="gsplat")(scene, torch.eye(3), torch.eye(4))


def test_auto_backend_by_device():
    auto = GaussianRasterizer(8, 8)
    assert auto.backend_for(torch.device("cpu")) == "numba"
    has_gsplat = importlib.util.find_spec("gsplat") is not None
    assert auto.backend_for(torch.device("cuda")) == ("gsplat" if has_gsplat else "torch")
    assert auto.backend_for(torch.device("mps")) == "torch"
    for backend in ("numba", "torch", "gsplat"):
        assert GaussianRasterizer(8, 8, backend=backend).backend_for(torch.device("cpu")) == backend
    scene = random_scene(5, torch.Generator().manual_seed(12), dtype=torch.float32).to("meta")
    with pytest.raises(ValueError, match="CPU tensors only"):
        GaussianRasterizer(8, 8, backend="numba")(scene, torch.eye(3, device="meta"), torch.eye(4, device="meta"))


def test_composite_rejects_boxes_outside_the_image():
    """The kernels index without bounds checks, so composite checks the boxes first."""
    one = torch.ones(1, 1, dtype=torch.float64)
    args = (torch.zeros(1, 1, 2, dtype=torch.float64), torch.ones(1, 1, 3, dtype=torch.float64), one, one,
            torch.ones(1, 1, 3, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.long))
    with pytest.raises(ValueError, match="inside the 4x4 image"):
        composite(*args, torch.tensor([[[2, 0]]]), torch.tensor([[[3, 1]]]), one, 4, 4, 0.99)
    with pytest.raises(ValueError, match="Gaussian ids"):
        composite(*args[:-1], torch.tensor([[1]]), torch.zeros(1, 1, 2, dtype=torch.long),
                  torch.ones(1, 1, 2, dtype=torch.long), one, 4, 4, 0.99)


@pytest.mark.parametrize("depth_mode", ["accumulated", "expected"])
def test_numba_render_in_one_function_equals_the_chained_steps(depth_mode):
    # Cameras without a gradient take the one-Function render; a camera with one takes the torch projection
    # and the compiled compositing: both must give the same renders and Gaussian gradients.
    gen = torch.Generator().manual_seed(8)
    height, width = 14, 12
    scene = random_scene(40, gen, batch=(2,))
    k = intrinsics(height, width).expand(2, 3, 3)
    cameras = look_at((0.9, -0.5, 0.6), (0.0, 0.0, 0.0)).expand(2, 4, 4)
    raster = GaussianRasterizer(height, width, background=(0.3, 0.6, 0.1), depth_mode=depth_mode, backend="numba")
    upstream = [torch.randn(2, height, width, c, generator=gen, dtype=torch.float64) for c in (3, 1, 1)]
    results = []
    for camera_grad in (False, True):
        leaves = scene.clone()
        for name in ("means", "quats", "scales", "opacities", "colors"):
            getattr(leaves, name).requires_grad_(True)
        camera = cameras.clone().requires_grad_(camera_grad)
        outputs = raster(leaves, k, camera)
        loss = sum((out * grad).sum() for out, grad in zip(outputs, upstream, strict=True))
        parameters = [getattr(leaves, name) for name in ("means", "quats", "scales", "opacities", "colors")]
        grads = torch.autograd.grad(loss, parameters + ([camera] if camera_grad else []))
        assert (camera_grad and grads[-1].abs().sum() > 0) or not camera_grad
        results.append((outputs, grads[:5]))
    (fused, fused_grads), (chained, chained_grads) = results
    for a, b in zip(fused, chained, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for a, b in zip(fused_grads, chained_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
