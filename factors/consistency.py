"""Stage I (3D consistency) and Stage II (symmetric reprojection) factors of paper §III-C.

Two implementations of the same residuals and analytic Jacobians:

* **Bulk** (``stage1_linearize`` / ``stage2_linearize``): numpy over all correspondences of one view pair at
  once; the refinement's fast path turns their output into GTSAM ``HessianFactor``s (``factors.linear``).
* **GTSAM ``CustomFactor``** (``make_stage1_factor`` / ``make_stage2_factors``), with module-level error
  functions ``stage1_error`` / ``stage2_error`` as in GTSAM's Python examples: the naive baseline of the
  benchmark and the reference the bulk path is tested against.

Variables. A depth endpoint's z-depth is ``z = theta`` (per-pixel mode, ``log_scale=False``) or
``z = z0 * exp(theta)`` (superpixel mode: ``theta`` is the log-scale correction of the region, ``z0`` the
scaled initial depth Z_tilde at the pixel). Poses ``T_world_cam`` are ``gtsam.Pose3`` with GTSAM's right
perturbation ``T exp(xi)``, ``xi = (omega, v)``; when poses are held fixed they are constants of the factor.

Residuals (``d`` = ``K^-1 (u, v, 1)``, the ray with unit z):

* Stage I: ``e = T_i (z_a d_a) - T_j (z_b d_b)`` in metres, loss ``Q rho_{delta_3d}(||e||)`` (eq. 9).
* Stage II: for each direction separately ``e = pi(K_t, T_t^-1 T_s (z d)) - x_t`` in pixels, loss
  ``Q rho_{delta_2d}(||e||)``; the symmetric factor is the two halves (eq. 12), each with its own Huber.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Optional

import gtsam
import numpy as np

from mg_factor.factors.robust import gtsam_huber_model
from mg_factor.geometry import pixel_rays


# --------------------------------------------------------------------------- small geometry helpers
def skew(p: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [p]x."""
    S = np.zeros(p.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -p[..., 2], p[..., 1]
    S[..., 1, 0], S[..., 1, 2] = p[..., 2], -p[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -p[..., 1], p[..., 0]
    return S


rays = pixel_rays
"""Pixels (N, 2) -> rays (N, 3) with unit z: K^-1 (u, v, 1) (``mg_factor.geometry.pixel_rays``)."""


def project_jac(p: np.ndarray, K: np.ndarray):
    """Pinhole projection of camera points (N, 3): pixels (N, 2) and d pixel / d p (N, 2, 3)."""
    z = p[:, 2]
    iz = 1.0 / z
    x, y = p[:, 0] * iz, p[:, 1] * iz
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    uv = np.stack([fx * x + s * y + cx, fy * y + cy], axis=1)
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 1] = s * iz
    J[:, 0, 2] = -(fx * x + s * y) * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * y * iz
    return uv, J


def point_pose_jac(R: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """d (T p_cam) / d xi for right perturbation T exp(xi): [-R [p]x, R], (N, 3, 6)."""
    J = np.empty((len(p_cam), 3, 6))
    J[:, :, :3] = -R @ skew(p_cam)
    J[:, :, 3:] = R
    return J


# --------------------------------------------------------------------------- bulk residuals
@dataclass
class Linearized:
    """Residual blocks of one kind with their Jacobians, for ``n`` correspondences (or halves).

    Attributes:
        r: (n, m) residuals (metres for Stage I, pixels for Stage II), unweighted.
        J_theta: (n, m, nt) Jacobians w.r.t. the ``nt`` depth variables of each block (already chained
            through the parameterisation, i.e. d r / d theta).
        J_pose: (n, m, npo, 6) Jacobians w.r.t. the block's poses (None when poses are fixed).
    """

    r: np.ndarray
    J_theta: np.ndarray
    J_pose: Optional[np.ndarray] = None


def stage1_residual(z_a, d_a, T_a, z_b, d_b, T_b) -> np.ndarray:
    """Stage I residual ``T_a (z_a d_a) - T_b (z_b d_b)`` (n, 3) for one view pair (T_a, T_b 4x4 arrays)."""
    pa, pb = d_a * z_a[:, None], d_b * z_b[:, None]
    return (pa @ T_a[:3, :3].T + T_a[:3, 3]) - (pb @ T_b[:3, :3].T + T_b[:3, 3])


def stage1_linearize(z_a, dz_a, d_a, T_a, z_b, dz_b, d_b, T_b, with_pose: bool = False) -> Linearized:
    """Stage I residual ``T_a (z_a d_a) - T_b (z_b d_b)`` for one view pair (T_a, T_b fixed 4x4 arrays).

    ``dz_*`` are d z / d theta of the parameterisation. Returns r (n, 3), J_theta (n, 3, 2), J_pose (n, 3, 2, 6).
    """
    Ra, Rb = T_a[:3, :3], T_b[:3, :3]
    pa, pb = d_a * z_a[:, None], d_b * z_b[:, None]
    r = stage1_residual(z_a, d_a, T_a, z_b, d_b, T_b)
    Jt = np.empty((len(r), 3, 2))
    Jt[:, :, 0] = (d_a @ Ra.T) * dz_a[:, None]
    Jt[:, :, 1] = -(d_b @ Rb.T) * dz_b[:, None]
    Jp = None
    if with_pose:
        Jp = np.empty((len(r), 3, 2, 6))
        Jp[:, :, 0] = point_pose_jac(Ra, pa)
        Jp[:, :, 1] = -point_pose_jac(Rb, pb)
    return Linearized(r, Jt, Jp)


def stage2_linearize(z, dz, d, T_s, K_t, T_t, x_t, with_pose: bool = False, jac: bool = True):
    """Stage II half: project the source point ``T_s (z d)`` into target view t, minus the observed x_t.

    Returns (Linearized with r (n, 2), J_theta (n, 2, 1), J_pose (n, 2, 2, 6) [source, target]),
    and the target-frame depth (n,) so callers can reject points behind the camera. ``jac=False`` skips
    the Jacobians (J_theta None).
    """
    Rs, ts, Rt, tt = T_s[:3, :3], T_s[:3, 3], T_t[:3, :3], T_t[:3, 3]
    M = Rt.T @ Rs                              # d p_t / d p_s
    q = d @ M.T                                # d p_t / d z
    p_t = q * z[:, None] + (ts - tt) @ Rt      # R_t^T (R_s z d + t_s - t_t)
    X, Y, Z = p_t[:, 0], p_t[:, 1], p_t[:, 2]
    iz = 1.0 / np.where(np.abs(Z) < 1e-12, 1e-12, Z)
    fx, sk, cx, fy, cy = K_t[0, 0], K_t[0, 1], K_t[0, 2], K_t[1, 1], K_t[1, 2]
    a = (fx * X + sk * Y) * iz
    b = fy * Y * iz
    r = np.stack([a + cx - x_t[:, 0], b + cy - x_t[:, 1]], axis=1)
    if not jac:
        return Linearized(r, None, None), Z
    Jt = np.empty((len(r), 2, 1))
    Jt[:, 0, 0] = ((fx * q[:, 0] + sk * q[:, 1]) - a * q[:, 2]) * iz * dz
    Jt[:, 1, 0] = (fy * q[:, 1] - b * q[:, 2]) * iz * dz
    Jp = None
    if with_pose:
        _, Jpi = project_jac(p_t, K_t)
        p_s = d * z[:, None]
        Jp = np.empty((len(r), 2, 2, 6))
        Jp[:, :, 0] = Jpi @ (Rt.T @ point_pose_jac(Rs, p_s))
        Jt_pose = np.empty((len(r), 3, 6))    # d (T_t^-1 p_w) / d xi_t = [[p_t]x, -I]
        Jt_pose[:, :, :3] = skew(p_t)
        Jt_pose[:, :, 3:] = -np.eye(3)
        Jp[:, :, 1] = Jpi @ Jt_pose
    return Linearized(r, Jt, Jp), Z


# --------------------------------------------------------------------------- GTSAM CustomFactor versions
@dataclass(frozen=True)
class Endpoint:
    """One side of a correspondence for the CustomFactor path.

    Attributes:
        ray: (3,) ``K^-1 (u, v, 1)``.
        z0: Z_tilde at the pixel (used only when ``log_scale``), metres.
        log_scale: True for the superpixel parameterisation ``z = z0 exp(theta)``; False for ``z = theta``.
        T_world_cam: fixed 4x4 pose, used when the factor has no pose key for this view.
    """

    ray: np.ndarray
    z0: float = 1.0
    log_scale: bool = False
    T_world_cam: Optional[np.ndarray] = None


def _depth(ep: Endpoint, theta: float) -> tuple[float, float]:
    if ep.log_scale:
        z = ep.z0 * np.exp(theta)
        return z, z
    return theta, 1.0


def _pose(values: gtsam.Values, keys, slot: int, ep: Endpoint) -> gtsam.Pose3:
    if len(keys) > slot:
        return values.atPose3(keys[slot])
    return gtsam.Pose3(ep.T_world_cam)


def stage1_error(a: Endpoint, b: Endpoint, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """Stage I error ``T_a (z_a d_a) - T_b (z_b d_b)``; keys [theta_a, theta_b] or [theta_a, theta_b, T_a, T_b]."""
    keys = this.keys()
    za, dza = _depth(a, values.atVector(keys[0])[0])
    zb, dzb = _depth(b, values.atVector(keys[1])[0])
    Ta, Tb = _pose(values, keys, 2, a), _pose(values, keys, 3, b)
    pa, pb = a.ray * za, b.ray * zb
    Ha, Hb = np.zeros((3, 6), order="F"), np.zeros((3, 6), order="F")
    wa = Ta.transformFrom(pa, Ha)
    wb = Tb.transformFrom(pb, Hb)
    if H is not None:
        H[0] = (Ta.rotation().matrix() @ a.ray * dza).reshape(3, 1)
        H[1] = -(Tb.rotation().matrix() @ b.ray * dzb).reshape(3, 1)
        if len(keys) > 2:
            H[2] = Ha
            H[3] = -Hb
    return wa - wb


def stage2_error(src: Endpoint, K_t: np.ndarray, x_t: np.ndarray, T_t_fixed: Optional[np.ndarray],
                 this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """Stage II half error ``pi(K_t, T_t^-1 T_s (z d)) - x_t``; keys [theta] or [theta, T_s, T_t]."""
    keys = this.keys()
    z, dz = _depth(src, values.atVector(keys[0])[0])
    Ts = _pose(values, keys, 1, src)
    Tt = values.atPose3(keys[2]) if len(keys) > 2 else gtsam.Pose3(T_t_fixed)
    p_s = src.ray * z
    Hs = np.zeros((3, 6), order="F")
    p_w = Ts.transformFrom(p_s, Hs)
    Ht, Hp = np.zeros((3, 6), order="F"), np.zeros((3, 3), order="F")
    p_t = Tt.transformTo(p_w, Ht, Hp)
    uv, Jpi = project_jac(p_t[None], K_t)
    if H is not None:
        H[0] = (Jpi[0] @ Hp @ Ts.rotation().matrix() @ src.ray * dz).reshape(2, 1)
        if len(keys) > 2:
            H[1] = Jpi[0] @ Hp @ Hs
            H[2] = Jpi[0] @ Ht
    return uv[0] - x_t


def make_stage1_factor(key_a: int, key_b: int, a: Endpoint, b: Endpoint, q: float, delta_3d_m: float,
                       pose_keys: Optional[tuple[int, int]] = None) -> gtsam.CustomFactor:
    """Stage I ``CustomFactor`` with GTSAM's Robust Huber model equal to ``q * rho_delta(||e||)``."""
    keys = [key_a, key_b] + (list(pose_keys) if pose_keys else [])
    return gtsam.CustomFactor(gtsam_huber_model(3, q, delta_3d_m), keys, partial(stage1_error, a, b))


def make_stage2_factors(key_a: int, key_b: int, a: Endpoint, b: Endpoint, K_a: np.ndarray, K_b: np.ndarray,
                        uv_a: np.ndarray, uv_b: np.ndarray, q: float, delta_2d_px: float,
                        pose_keys: Optional[tuple[int, int]] = None) -> list[gtsam.CustomFactor]:
    """The symmetric Stage II factor as its two halves (a -> b and b -> a), each with its own Huber."""
    model = gtsam_huber_model(2, q, delta_2d_px)
    ka = [key_a] + ([pose_keys[0], pose_keys[1]] if pose_keys else [])
    kb = [key_b] + ([pose_keys[1], pose_keys[0]] if pose_keys else [])
    f_ab = gtsam.CustomFactor(model, ka, partial(stage2_error, a, K_b, np.asarray(uv_b, float), b.T_world_cam))
    f_ba = gtsam.CustomFactor(model, kb, partial(stage2_error, b, K_a, np.asarray(uv_a, float), a.T_world_cam))
    return [f_ab, f_ba]
