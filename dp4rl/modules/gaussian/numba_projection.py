"""The EWA projection compiled, forward and backward: the ``"numba"`` backend's step 1.

:func:`project` computes what :func:`~dp4rl.modules.gaussian.projection.project_gaussians` computes
(the same formulas in the same order, in float64 whatever the input dtype, cast back to it), each
direction in one numba loop over the Gaussians instead of the ~50 small tensor operations of the
torch function and their autograd: on a CPU those cost far more in per-operation overhead than in
arithmetic at a few thousand Gaussians. The backward loop recomputes each Gaussian's projection and
applies the chain rule by hand, from the conic and the screen position back to the world centre, the
quaternion and the scales. The cameras (``world_to_cam``, ``intrinsics``) get no gradient.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from dp4rl.modules.gaussian.projection import ProjectedGaussians

__all__ = ["project"]

_QUAT_EPS = 1e-12  # quat_normalize's floor
_DET_MIN = 1e-10  # project_gaussians' floor of the 2D covariance's determinant


@numba.njit(cache=True, nogil=True, inline="always")
def _matmul(a, b, out, transpose_a=False, transpose_b=False):
    """``out = op(a) @ op(b)`` for 3 x 3 arrays (numba's ``@`` would need SciPy's BLAS)."""
    for i in range(3):
        for j in range(3):
            total = 0.0
            for k in range(3):
                total += (a[k, i] if transpose_a else a[i, k]) * (b[j, k] if transpose_b else b[k, j])
            out[i, j] = total


@numba.njit(cache=True, nogil=True, inline="always")
def _camera(world_to_cam, intrinsics, b, width, height, r):
    """Fills ``r`` with image ``b``'s rotation; its pinhole and the field-of-view clamp limits."""
    for i in range(3):
        for j in range(3):
            r[i, j] = world_to_cam[b, i, j]
    fx, fy = np.float64(intrinsics[b, 0, 0]), np.float64(intrinsics[b, 1, 1])
    cx, cy = np.float64(intrinsics[b, 0, 2]), np.float64(intrinsics[b, 1, 2])
    lim_x_pos = (width - cx) / fx + 0.15 * width / fx
    lim_x_neg = cx / fx + 0.15 * width / fx
    lim_y_pos = (height - cy) / fy + 0.15 * height / fy
    lim_y_neg = cy / fy + 0.15 * height / fy
    return fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg


@numba.njit(cache=True, nogil=True, inline="always")
def _gaussian(means, quats, scales, world_to_cam, b, g, r, fx, fy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg,
              near, eps2d, rq, m, sigma, cov, tmp):
    """Gaussian ``(b, g)`` projected in float64, as ``project_gaussians`` computes it, with every
    intermediate the backward pass needs (``rq``, ``m``, ``cov`` are filled in place)."""
    q0, q1 = np.float64(quats[b, g, 0]), np.float64(quats[b, g, 1])
    q2, q3 = np.float64(quats[b, g, 2]), np.float64(quats[b, g, 3])
    q_norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q_scale = max(q_norm, _QUAT_EPS)
    w, x, y, z = q0 / q_scale, q1 / q_scale, q2 / q_scale, q3 / q_scale
    rq[0, 0], rq[0, 1], rq[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    rq[1, 0], rq[1, 1], rq[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    rq[2, 0], rq[2, 1], rq[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    for i in range(3):
        for j in range(3):
            m[i, j] = rq[i, j] * np.float64(scales[b, g, j])
    _matmul(m, m, sigma, transpose_b=True)
    _matmul(r, sigma, tmp)
    _matmul(tmp, r, cov, transpose_b=True)  # the camera-frame covariance
    px, py, pz = np.float64(means[b, g, 0]), np.float64(means[b, g, 1]), np.float64(means[b, g, 2])
    mx = r[0, 0] * px + r[0, 1] * py + r[0, 2] * pz + np.float64(world_to_cam[b, 0, 3])
    my = r[1, 0] * px + r[1, 1] * py + r[1, 2] * pz + np.float64(world_to_cam[b, 1, 3])
    mz = r[2, 0] * px + r[2, 1] * py + r[2, 2] * pz + np.float64(world_to_cam[b, 2, 3])
    visible = mz > near
    zz = mz if visible else 1.0
    rx, ry = mx / zz, my / zz
    cx_ = max(min(rx, lim_x_pos), -lim_x_neg)
    cy_ = max(min(ry, lim_y_pos), -lim_y_neg)
    tx, ty = zz * cx_, zz * cy_
    j00, j02 = fx / zz, -fx * tx / (zz * zz)
    j11, j12 = fy / zz, -fy * ty / (zz * zz)
    # P = J cov (2 x 3), cov2d = P J^T
    p00 = j00 * cov[0, 0] + j02 * cov[2, 0]
    p01 = j00 * cov[0, 1] + j02 * cov[2, 1]
    p02 = j00 * cov[0, 2] + j02 * cov[2, 2]
    p10 = j11 * cov[1, 0] + j12 * cov[2, 0]
    p11 = j11 * cov[1, 1] + j12 * cov[2, 1]
    p12 = j11 * cov[1, 2] + j12 * cov[2, 2]
    a = p00 * j00 + p02 * j02 + eps2d
    bb = 0.5 * ((p01 * j11 + p02 * j12) + (p10 * j00 + p12 * j02))
    c = p11 * j11 + p12 * j12 + eps2d
    det_raw = a * c - bb * bb
    return (w, x, y, z, q_norm, q_scale, mx, my, mz, visible, zz, rx, ry, cx_, cy_, tx, ty, j00, j02, j11, j12,
            p00, p01, p02, p10, p11, p12, a, bb, c, det_raw, max(det_raw, _DET_MIN))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _forward_kernel(means, quats, scales, world_to_cam, intrinsics, width, height, near, eps2d, means2d, conics,
                    radii, depths, visible):
    batch, num = means.shape[0], means.shape[1]
    r, rq, m, sigma = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    cov, tmp = np.empty((3, 3)), np.empty((3, 3))
    for b in range(batch):
        fx, fy, cx, cy, lxp, lxn, lyp, lyn = _camera(world_to_cam, intrinsics, b, width, height, r)
        for g in range(num):
            (_, _, _, _, _, _, mx, my, mz, seen, zz, _, _, _, _, _, _, _, _, _, _,
             _, _, _, _, _, _, a, bb, c, _, det) = _gaussian(
                means, quats, scales, world_to_cam, b, g, r, fx, fy, lxp, lxn, lyp, lyn, near, eps2d,
                rq, m, sigma, cov, tmp)
            means2d[b, g, 0], means2d[b, g, 1] = fx * mx / zz + cx, fy * my / zz + cy
            conics[b, g, 0], conics[b, g, 1], conics[b, g, 2] = c / det, -bb / det, a / det
            radii[b, g, 0], radii[b, g, 1] = 3.0 * math.sqrt(a), 3.0 * math.sqrt(c)
            depths[b, g], visible[b, g] = mz, seen


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _backward_kernel(means, quats, scales, world_to_cam, intrinsics, grad_means2d, grad_conics, grad_depths,
                     width, height, near, eps2d, grad_means, grad_quats, grad_scales):
    batch, num = means.shape[0], means.shape[1]
    r, rq, m, sigma = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    cov, tmp = np.empty((3, 3)), np.empty((3, 3))
    g_cov, g_sigma, g_m, g_rq = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for b in range(batch):
        fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg = _camera(
            world_to_cam, intrinsics, b, width, height, r)
        for g in range(num):
            (w, x, y, z, q_norm, q_scale, mx, my, mz, visible, zz, rx, ry, cx_, cy_, tx, ty, j00, j02, j11, j12,
             p00, p01, p02, p10, p11, p12, a, bb, c, det_raw, det) = _gaussian(
                means, quats, scales, world_to_cam, b, g, r, fx, fy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg,
                near, eps2d, rq, m, sigma, cov, tmp)

            # --- conics (c, -b, a) / det -> a, b, c ---
            g_ca, g_cb, g_cc = np.float64(grad_conics[b, g, 0]), np.float64(grad_conics[b, g, 1]), np.float64(grad_conics[b, g, 2])
            g_a, g_b, g_c = g_cc / det, -g_cb / det, g_ca / det
            if det_raw >= _DET_MIN:
                g_det = -(g_ca * c - g_cb * bb + g_cc * a) / (det * det)
                g_a += g_det * c
                g_b -= 2.0 * g_det * bb
                g_c += g_det * a
            # --- cov2d = J cov J^T: G2 = [[g_a, g_b / 2], [g_b / 2, g_c]] ---
            h = 0.5 * g_b
            # d J = 2 G2 J cov = 2 G2 P (the four entries J depends on)
            g_j00 = 2.0 * (g_a * p00 + h * p10)
            g_j02 = 2.0 * (g_a * p02 + h * p12)
            g_j11 = 2.0 * (h * p01 + g_c * p11)
            g_j12 = 2.0 * (h * p02 + g_c * p12)
            # d cov = J^T G2 J, with Q = G2 J
            q00, q01, q02 = g_a * j00, h * j11, g_a * j02 + h * j12
            q10, q11, q12 = h * j00, g_c * j11, h * j02 + g_c * j12
            g_cov[0, 0], g_cov[0, 1], g_cov[0, 2] = j00 * q00, j00 * q01, j00 * q02
            g_cov[1, 0], g_cov[1, 1], g_cov[1, 2] = j11 * q10, j11 * q11, j11 * q12
            g_cov[2, 0] = j02 * q00 + j12 * q10
            g_cov[2, 1] = j02 * q01 + j12 * q11
            g_cov[2, 2] = j02 * q02 + j12 * q12
            # --- cov = R sigma R^T, sigma = M M^T, M = Rq diag(s) ---
            _matmul(r, g_cov, tmp, transpose_a=True)
            _matmul(tmp, r, g_sigma)
            for i in range(3):
                for j in range(i):
                    symmetric = g_sigma[i, j] + g_sigma[j, i]
                    g_sigma[i, j] = g_sigma[j, i] = symmetric
                g_sigma[i, i] *= 2.0
            _matmul(g_sigma, m, g_m)
            for j in range(3):
                grad_scales[b, g, j] = g_m[0, j] * rq[0, j] + g_m[1, j] * rq[1, j] + g_m[2, j] * rq[2, j]
                for i in range(3):
                    g_rq[i, j] = g_m[i, j] * np.float64(scales[b, g, j])
            g_r00, g_r01, g_r02 = g_rq[0, 0], g_rq[0, 1], g_rq[0, 2]
            g_r10, g_r11, g_r12 = g_rq[1, 0], g_rq[1, 1], g_rq[1, 2]
            g_r20, g_r21, g_r22 = g_rq[2, 0], g_rq[2, 1], g_rq[2, 2]
            # rotation matrix -> the normalized quaternion -> the raw one
            g_w = 2.0 * (-z * g_r01 + y * g_r02 + z * g_r10 - x * g_r12 - y * g_r20 + x * g_r21)
            g_x = 2.0 * (y * g_r01 + z * g_r02 + y * g_r10 - 2 * x * g_r11 - w * g_r12 + z * g_r20 + w * g_r21
                         - 2 * x * g_r22)
            g_y = 2.0 * (-2 * y * g_r00 + x * g_r01 + w * g_r02 + x * g_r10 + z * g_r12 - w * g_r20 + z * g_r21
                         - 2 * y * g_r22)
            g_z = 2.0 * (-2 * z * g_r00 - w * g_r01 + x * g_r02 + w * g_r10 - 2 * z * g_r11 + y * g_r12
                         + x * g_r20 + y * g_r21)
            if q_norm >= _QUAT_EPS:
                along = w * g_w + x * g_x + y * g_y + z * g_z
                g_w, g_x, g_y, g_z = g_w - w * along, g_x - x * along, g_y - y * along, g_z - z * along
            grad_quats[b, g, 0], grad_quats[b, g, 1] = g_w / q_scale, g_x / q_scale
            grad_quats[b, g, 2], grad_quats[b, g, 3] = g_y / q_scale, g_z / q_scale

            # --- J and the screen position -> the camera-frame centre ---
            g_zz = (-fx * g_j00 + 2.0 * fx * tx * g_j02 / zz - fy * g_j11 + 2.0 * fy * ty * g_j12 / zz) / (zz * zz)
            g_tx, g_ty = -fx * g_j02 / (zz * zz), -fy * g_j12 / (zz * zz)
            g_mx, g_my = 0.0, 0.0
            # t = z clamp(m / z): inside the clamp t = m; outside, t = z * limit.
            g_zz += g_tx * cx_ + g_ty * cy_
            if -lim_x_neg < rx < lim_x_pos:
                g_mx += g_tx
                g_zz -= g_tx * rx
            if -lim_y_neg < ry < lim_y_pos:
                g_my += g_ty
                g_zz -= g_ty * ry
            g_u, g_v = np.float64(grad_means2d[b, g, 0]), np.float64(grad_means2d[b, g, 1])
            g_mx += g_u * fx / zz
            g_my += g_v * fy / zz
            g_zz -= (g_u * fx * mx + g_v * fy * my) / (zz * zz)
            g_mz = np.float64(grad_depths[b, g]) + (g_zz if visible else 0.0)
            for k in range(3):
                grad_means[b, g, k] = r[0, k] * g_mx + r[1, k] * g_my + r[2, k] * g_mz


def _flat(tensor: torch.Tensor, trailing) -> np.ndarray:
    """``tensor [..., *trailing]`` as a contiguous ``[N, *trailing]`` NumPy view (a copy only when needed)."""
    return tensor.detach().reshape(-1, *trailing).contiguous().numpy()


def _flat_inputs(means, quats, scales, world_to_cam, intrinsics) -> list[np.ndarray]:
    """The kernels' inputs over the flattened batch; the cameras broadcast to the Gaussians' batch dims."""
    batch_shape, num = means.shape[:-2], means.shape[-2]
    return [
        _flat(means, (num, 3)), _flat(quats.to(means.dtype), (num, 4)), _flat(scales.to(means.dtype), (num, 3)),
        _flat(world_to_cam.to(means.dtype).expand(*batch_shape, 4, 4), (4, 4)),
        _flat(intrinsics.to(means.dtype).expand(*batch_shape, 3, 3), (3, 3)),
    ]  # fmt: skip


def _project_arrays(flat, width, height, near, eps2d) -> list[np.ndarray]:
    """The forward kernel on :func:`_flat_inputs`: ``[means2d, conics, radii, depths, visible]`` arrays."""
    batch, num, dtype = flat[0].shape[0], flat[0].shape[1], flat[0].dtype
    outputs = [np.empty((batch, num, k), dtype=dtype) for k in (2, 3, 2)]
    depths, visible = np.empty((batch, num), dtype=dtype), np.empty((batch, num), dtype=np.bool_)
    _forward_kernel(*flat, float(width), float(height), float(near), float(eps2d), *outputs, depths, visible)
    return [*outputs, depths, visible]


def _project_backward_arrays(flat, upstream, width, height, near, eps2d) -> list[np.ndarray]:
    """The backward kernel: float64 gradients ``[means, quats, scales]`` from the gradients of
    ``means2d``, ``conics`` and ``depths`` (contiguous arrays of any float dtype)."""
    outputs = [np.zeros((flat[0].shape[0], flat[0].shape[1], k)) for k in (3, 4, 3)]
    _backward_kernel(*flat, *upstream, float(width), float(height), float(near), float(eps2d), *outputs)
    return outputs


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, world_to_cam, intrinsics, width, height, near, eps2d):
        # The tensors are saved for autograd's in-place checks; the kernels read their NumPy views.
        ctx.save_for_backward(means, quats, scales, world_to_cam, intrinsics)
        ctx.size = (width, height, near, eps2d)
        batch_shape, num = means.shape[:-2], means.shape[-2]
        flat = ctx.flat = _flat_inputs(means, quats, scales, world_to_cam, intrinsics)
        *outputs, depths, visible = _project_arrays(flat, width, height, near, eps2d)
        means2d, conics, radii = (torch.from_numpy(out).reshape(*batch_shape, num, -1) for out in outputs)
        depths, visible = (torch.from_numpy(out).reshape(*batch_shape, num) for out in (depths, visible))
        ctx.mark_non_differentiable(radii, visible)
        return means2d, conics, radii, depths, visible

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_means2d, grad_conics, _grad_radii, grad_depths, _grad_visible):
        means = ctx.saved_tensors[0]  # unpacking checks that no saved input was changed in place
        width, height, near, eps2d = ctx.size
        batch_shape, num = means.shape[:-2], means.shape[-2]
        flat = ctx.flat
        upstream = [_flat(grad, grad.shape[len(batch_shape):]) for grad in (grad_means2d, grad_conics, grad_depths)]
        outputs = _project_backward_arrays(flat, upstream, width, height, near, eps2d)
        grads = [torch.from_numpy(out).to(means.dtype).reshape(*batch_shape, num, -1) for out in outputs]
        return (*grads, None, None, None, None, None, None)


def project(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    world_to_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    width: int,
    height: int,
    *,
    near: float = 0.01,
    eps2d: float = 0.3,
) -> ProjectedGaussians:
    """:func:`~dp4rl.modules.gaussian.projection.project_gaussians`, compiled.

    Same arguments and outputs (equal to rounding: float64 inside); CPU tensors, with the cameras broadcastable to the
    Gaussians' batch dims (``world_to_cam [..., 4, 4]``, ``intrinsics [..., 3, 3]``). Gradients reach
    ``means``, ``quats`` and ``scales``; where a camera itself requires a gradient, use
    ``project_gaussians``.

    Examples:
        >>> import torch
        >>> from dp4rl.modules.gaussian.projection import project_gaussians
        >>> means = torch.tensor([[[0.1, -0.05, 1.0]]], dtype=torch.float64, requires_grad=True)
        >>> quats = torch.tensor([[[1.0, 0.2, 0.0, 0.1]]], dtype=torch.float64, requires_grad=True)
        >>> scales = torch.tensor([[[0.02, 0.03, 0.01]]], dtype=torch.float64, requires_grad=True)
        >>> k = torch.tensor([[[40.0, 0.0, 16.0], [0.0, 40.0, 16.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
        >>> pose = torch.eye(4, dtype=torch.float64)[None]
        >>> fast = project(means, quats, scales, pose, k, 32, 32)
        >>> fast.conics.sum().backward()
        >>> reference = project_gaussians(means, quats, scales, pose, k, 32, 32)
        >>> torch.autograd.grad(reference.conics.sum(), means)[0].allclose(means.grad)
        True
    """
    if world_to_cam.requires_grad or intrinsics.requires_grad:
        raise ValueError("project: the cameras get no gradient here; use project_gaussians")
    return ProjectedGaussians(
        *_Project.apply(means, quats, scales, world_to_cam, intrinsics, width, height, near, eps2d)
    )
