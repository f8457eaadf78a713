"""Typed records passed between pipeline stages, validated on construction.

Conventions used everywhere inside mg-factor:

* Camera frames are OpenCV style: x right, y down, z forward. Depth is z-depth in metres.
* Pixels are (u, v) = (column, row), float, with the centre of the top-left pixel at (0, 0)
  (OpenCV convention; COLMAP uses (0.5, 0.5) and the COLMAP I/O module converts).
* Poses are named by direction: ``T_world_cam`` maps camera coordinates to world coordinates,
  ``p_world = T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]``.
* Images are H x W (rows x columns); arrays indexed ``[v, u]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from mg_factor.errors import InputError
from mg_factor.geometry import pixel_rays


# --------------------------------------------------------------------------- checks
def _where(owner: str, name: str) -> str:
    return f"{owner}: field '{name}'"


def check_array(a, name: str, owner: str, shape: Sequence[Optional[int]], finite: bool = True) -> np.ndarray:
    """Check ``a`` is an array of the given shape (None = any size); return it as ndarray."""
    if a is None:
        raise InputError(f"{_where(owner, name)} is missing")
    a = np.asarray(a)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "x".join("*" if s is None else str(s) for s in shape)
        raise InputError(f"{_where(owner, name)} has shape {a.shape}, expected {want}")
    if finite and np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        n = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise InputError(f"{_where(owner, name)} contains {n} non-finite values (NaN/inf)")
    return a


def check_intrinsics(K, owner: str) -> np.ndarray:
    K = check_array(K, "K", owner, (3, 3)).astype(np.float64)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
        raise InputError(f"{_where(owner, 'K')} is not a pinhole intrinsics matrix "
                         f"[[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
    return K


RIGID_TOL = 1e-3
"""Largest max |R^T R - I| of a pose's rotation block that is accepted (and re-orthonormalised). Poses of public
RGB-D datasets (7-Scenes, 3DMatch, TransCG's camera-to-camera transform) are orthonormal only to 1.2-1.6e-4
(printed with few digits); beyond 1e-3 the block is not a rounded rotation but a wrong matrix."""
_RIGID_NOTE = 1e-6  # above float32 storage noise (~1e-7): worth a logged note when re-orthonormalised


def check_rigid(T, name: str, owner: str, tol: float = RIGID_TOL) -> np.ndarray:
    """Check ``T`` is a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1).

    A rotation block orthonormal to within ``tol`` is replaced by its nearest rotation (SVD), with a logged
    note when the error exceeds float32 noise; beyond ``tol`` (or det < 0) InputError."""
    T = check_array(T, name, owner, (4, 4)).astype(np.float64)
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if not err <= tol or np.linalg.det(R) < 0:
        raise InputError(f"{_where(owner, name)} is not a rigid transform: rotation block is not "
                         f"orthonormal with det +1 (max |R^T R - I| = {err:.2e}, accepted up to {tol:.0e}; "
                         f"det = {np.linalg.det(R):.4f})")
    if err > _RIGID_NOTE:
        import logging
        logging.getLogger(__name__).warning("%s: rotation orthonormal only to %.1e (max |R^T R - I|); "
                                            "re-orthonormalised", _where(owner, name), err)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError(f"{_where(owner, name)} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    # Re-orthonormalise tiny drift so downstream code (GTSAM Rot3) sees an exact rotation.
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ Vt
    return T


def check_depth(Z, name: str, owner: str, shape, allow_zero: bool = True) -> np.ndarray:
    """Depth maps: finite, >= 0; 0 marks invalid pixels when ``allow_zero``."""
    Z = check_array(Z, name, owner, shape).astype(np.float32)
    if np.any(Z < 0) or (not allow_zero and np.any(Z == 0)):
        bad = int(np.count_nonzero(Z < 0)) if np.any(Z < 0) else int(np.count_nonzero(Z == 0))
        raise InputError(f"{_where(owner, name)} has {bad} negative{'' if allow_zero else ' or zero'} depths")
    return Z


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class View:
    """One posed image.

    Attributes:
        name: identifier used in messages and file names (e.g. ``"0016"``).
        rgb: H x W x 3 uint8 image.
        K: 3x3 pinhole intrinsics at this image's resolution (pixel centres at integers).
        T_world_cam: 4x4 rigid transform camera -> world.
        depth: optional H x W z-depth in metres (ground truth or sensor reference); 0 = invalid.
        instance_ids: optional H x W int32 instance labels; 0 = background/table, >0 = object.
        depth_is_exact: True when ``depth`` is exact (synthetic); False for sensor depth.
    """

    name: str
    rgb: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    depth: Optional[np.ndarray] = None
    instance_ids: Optional[np.ndarray] = None
    depth_is_exact: bool = False

    def __post_init__(self):
        owner = f"view '{self.name}'"
        rgb = check_array(self.rgb, "rgb", owner, (None, None, 3))
        if rgb.dtype != np.uint8:
            raise InputError(f"{_where(owner, 'rgb')} has dtype {rgb.dtype}, expected uint8")
        H, W = rgb.shape[:2]
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "K", check_intrinsics(self.K, owner))
        object.__setattr__(self, "T_world_cam", check_rigid(self.T_world_cam, "T_world_cam", owner))
        if self.depth is not None:
            object.__setattr__(self, "depth", check_depth(self.depth, "depth", owner, (H, W)))
        if self.instance_ids is not None:
            ids = check_array(self.instance_ids, "instance_ids", owner, (H, W))
            object.__setattr__(self, "instance_ids", ids.astype(np.int32))

    @property
    def hw(self) -> tuple[int, int]:
        return self.rgb.shape[0], self.rgb.shape[1]

    @property
    def T_cam_world(self) -> np.ndarray:
        return invert_rigid(self.T_world_cam)

    @property
    def center_world(self) -> np.ndarray:
        return self.T_world_cam[:3, 3].copy()


@dataclass(frozen=True)
class Scene:
    """A set of views sharing one world frame.

    Attributes:
        name: scene identifier.
        views: the views, all at the same resolution.
        source: where the scene came from (folder path or ``"synthetic(seed=...)"``).
    """

    name: str
    views: tuple[View, ...]
    source: str = ""

    def __post_init__(self):
        views = tuple(self.views)
        if len(views) < 2:
            raise InputError(f"scene '{self.name}': needs at least 2 views, got {len(views)}")
        hw = views[0].hw
        for v in views:
            if v.hw != hw:
                raise InputError(f"scene '{self.name}': view '{v.name}' is {v.hw}, view '{views[0].name}' is {hw}; "
                                 "all views must share one resolution")
        names = [v.name for v in views]
        if len(set(names)) != len(names):
            raise InputError(f"scene '{self.name}': duplicate view names {names}")
        object.__setattr__(self, "views", views)

    def __len__(self) -> int:
        return len(self.views)

    @property
    def hw(self) -> tuple[int, int]:
        return self.views[0].hw


@dataclass(frozen=True)
class PairPrediction:
    """Two-view prediction for the ordered pair (i, j), in MASt3R's form (paper §III-B).

    Frames: both pointmaps are expressed in camera i's frame, up to an unknown scale.

    Attributes:
        i, j: view indices into the scene.
        X_ii: H x W x 3 pointmap of image i in camera i's frame.
        X_ij: H x W x 3 pointmap of image j in camera i's frame (pixel grid of image j).
        C_ii, C_ij: H x W pointmap confidences (>= 1 in MASt3R's parameterisation, larger = better).
        D_ii, D_ij: optional H x W x d L2-normalised descriptors of images i and j.
        Q_ii, Q_ij: H x W descriptor confidences of images i and j (>= 0, larger = better).
    """

    i: int
    j: int
    X_ii: np.ndarray
    X_ij: np.ndarray
    C_ii: np.ndarray
    C_ij: np.ndarray
    Q_ii: np.ndarray
    Q_ij: np.ndarray
    D_ii: Optional[np.ndarray] = None
    D_ij: Optional[np.ndarray] = None

    def __post_init__(self):
        owner = f"prediction ({self.i}, {self.j})"
        if self.i == self.j:
            raise InputError(f"{owner}: i and j must differ")
        X = check_array(self.X_ii, "X_ii", owner, (None, None, 3)).astype(np.float32, copy=False)
        H, W = X.shape[:2]
        object.__setattr__(self, "X_ii", X)
        object.__setattr__(self, "X_ij", check_array(self.X_ij, "X_ij", owner, (H, W, 3)).astype(np.float32, copy=False))
        for name in ("C_ii", "C_ij", "Q_ii", "Q_ij"):
            a = check_array(getattr(self, name), name, owner, (H, W)).astype(np.float32, copy=False)
            if np.any(a < 0):
                raise InputError(f"{_where(owner, name)} has negative confidences")
            object.__setattr__(self, name, a)
        if self.D_ii is not None or self.D_ij is not None:
            Dii = check_array(self.D_ii, "D_ii", owner, (H, W, None)).astype(np.float32, copy=False)
            Dij = check_array(self.D_ij, "D_ij", owner, (H, W, Dii.shape[2])).astype(np.float32, copy=False)
            object.__setattr__(self, "D_ii", Dii)
            object.__setattr__(self, "D_ij", Dij)
        if np.any(X[..., 2] <= 0):
            raise InputError(f"{_where(owner, 'X_ii')} has {int(np.count_nonzero(X[..., 2] <= 0))} points "
                             "with non-positive depth (z <= 0) in camera i")

    @property
    def hw(self) -> tuple[int, int]:
        return self.X_ii.shape[0], self.X_ii.shape[1]


@dataclass(frozen=True)
class Correspondences:
    """Matched pixels between views i and j.

    Attributes:
        i, j: view indices.
        uv_i: N x 2 float pixel coordinates (u, v) in view i.
        uv_j: N x 2 float pixel coordinates in view j.
        conf: N match confidences Q_{i->j} (paper eq. 3), larger = better.
    """

    i: int
    j: int
    uv_i: np.ndarray
    uv_j: np.ndarray
    conf: np.ndarray

    def __post_init__(self):
        owner = f"correspondences ({self.i}, {self.j})"
        uv_i = check_array(self.uv_i, "uv_i", owner, (None, 2)).astype(np.float64)
        n = uv_i.shape[0]
        object.__setattr__(self, "uv_i", uv_i)
        object.__setattr__(self, "uv_j", check_array(self.uv_j, "uv_j", owner, (n, 2)).astype(np.float64))
        c = check_array(self.conf, "conf", owner, (n,)).astype(np.float64)
        if np.any(c < 0):
            raise InputError(f"{_where(owner, 'conf')} has negative confidences")
        object.__setattr__(self, "conf", c)

    def __len__(self) -> int:
        return int(self.uv_i.shape[0])

    def subset(self, mask: np.ndarray) -> "Correspondences":
        return Correspondences(self.i, self.j, self.uv_i[mask], self.uv_j[mask], self.conf[mask])

    def swapped(self) -> "Correspondences":
        return Correspondences(self.j, self.i, self.uv_j, self.uv_i, self.conf)


@dataclass(frozen=True)
class DepthMaps:
    """Per-view depth with confidence (one stage's output).

    Attributes:
        depth: tuple of H x W z-depth maps in metres (0 = no estimate).
        conf: tuple of H x W confidences (aggregated C_hat), same shapes.
        sigma: optional tuple of H x W depth standard deviations in metres (0 = unknown).
    """

    depth: tuple[np.ndarray, ...]
    conf: tuple[np.ndarray, ...]
    sigma: Optional[tuple[np.ndarray, ...]] = None

    def __post_init__(self):
        object.__setattr__(self, "depth", tuple(np.asarray(d, dtype=np.float32) for d in self.depth))
        object.__setattr__(self, "conf", tuple(np.asarray(c, dtype=np.float32) for c in self.conf))
        if len(self.depth) != len(self.conf):
            raise InputError("DepthMaps: depth and conf lists differ in length")
        for k, (d, c) in enumerate(zip(self.depth, self.conf)):
            if d.shape != c.shape:
                raise InputError(f"DepthMaps view {k}: depth {d.shape} vs conf {c.shape}")
            if not np.all(np.isfinite(d)) or np.any(d < 0):
                raise InputError(f"DepthMaps view {k}: depth has NaN/inf or negative values")

    def __len__(self) -> int:
        return len(self.depth)

    def scaled(self, scales: Sequence[float]) -> "DepthMaps":
        return DepthMaps(tuple(d * np.float32(s) for d, s in zip(self.depth, scales)), self.conf, self.sigma)


# --------------------------------------------------------------------------- geometry helpers
def invert_rigid(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def pixel_grid(H: int, W: int) -> np.ndarray:
    """H x W x 2 array of (u, v) pixel coordinates."""
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([u, v], axis=-1).astype(np.float64)


def backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) with z-depth (...) -> camera-frame points (..., 3)."""
    return pixel_rays(uv, K) * np.asarray(z)[..., None]


def project(p_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (..., 3) -> (pixels (..., 2), z (...))."""
    z = p_cam[..., 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    x, y = p_cam[..., 0] / zs, p_cam[..., 1] / zs
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return np.stack([u, v], axis=-1), z


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points (..., 3)."""
    # Flatten first: a batched (H, W, 3) @ (3, 3) matmul is ~10x slower than one 2-D product.
    flat = np.asarray(p).reshape(-1, 3)
    return (flat @ T[:3, :3].T + T[:3, 3]).reshape(np.shape(p))


def depth_to_world(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """H x W depth -> H x W x 3 world points (invalid pixels give the camera centre)."""
    H, W = depth.shape
    return transform(T_world_cam, backproject(pixel_grid(H, W), depth.astype(np.float64), K))


def sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``img`` (H x W [x C]) at float pixels (N x 2); clamps at the border."""
    H, W = img.shape[:2]
    u = np.clip(uv[:, 0], 0, W - 1.000001)
    v = np.clip(uv[:, 1], 0, H - 1.000001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    du, dv = u - u0, v - v0
    if img.ndim == 3:
        du, dv = du[:, None], dv[:, None]
    return ((1 - du) * (1 - dv) * img[v0, u0] + du * (1 - dv) * img[v0, u0 + 1]
            + (1 - du) * dv * img[v0 + 1, u0] + du * dv * img[v0 + 1, u0 + 1])
