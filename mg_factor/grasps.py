"""Uncertainty-aware filtering of parallel-jaw grasps against a fused cloud (``mg-factor filter-grasps``).

Grasps use graspnetAPI's ``GraspGroup`` array layout, one row of 17 values per grasp::

    [score, width, height, depth, R (3x3, row-major), t (3), object_id]

``R`` maps gripper coordinates to the cloud's frame and ``t`` is the grasp point. Gripper frame (graspnetAPI):
x = approach direction, y = closing direction (fingers at y = -+width/2), z = height. The fingertips are at
x = depth and the palm at x = -depth_base (graspnetAPI ``depth_base`` = 0.02 m), so the *closing region* --
the volume the fingers sweep when they close -- is graspnetAPI's ``inner_mask`` of its collision check
(``graspnetAPI.utils.eval_utils.collision_detection``)::

    -depth_base < x < depth,   -width/2 <= y <= width/2,   -height/2 < z < height/2

A grasp is removed when

* fewer than ``min_points`` cloud points lie in its closing region (``too_few_points``: empty space or a
  poorly observed surface; graspnetAPI's "empty grasp"), or
* its contacts are uncertain (``uncertain_contacts``): the points a finger meets first are those within
  ``contact_band_m`` of the extreme closing coordinate on each side (smallest y for the left finger, largest y
  for the right); the contact sigma of a side is the median sigma of its patch, and the grasp's is the larger
  of the two sides. It must not exceed ``max_contact_sigma_m`` (default 0.1 m, a sanity bound only: every
  tighter threshold measured, 5-50 mm, lowered grasp AP on some simulator family, see the field).

Points with sigma = 0 (unknown) are ignored for the sigma statistic; a grasp whose contact patches have no
known sigma is marked ``sigma_unknown`` and kept unless ``reject_unknown_sigma``.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from mg_factor.errors import InputError
from mg_factor.fuse import FusedCloud
from mg_factor.io.atomic import atomic_write

GRASP_ARRAY_LEN = 17
REASONS = ("kept", "sigma_unknown", "too_few_points", "uncertain_contacts")


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class GraspFilterConfig:
    """Grasp filter thresholds."""

    min_points: int = 20
    """Minimum number of cloud points inside the closing region (default 20). graspnetAPI calls a grasp empty
    below 10 points on its 5-8 mm voxelised cloud; the default fused cloud (2 mm merge voxel) is denser, and
    20 points is about 0.8 cm^2 of observed surface."""
    max_contact_sigma_m: float = 0.1
    """Largest allowed contact sigma (median sigma of a finger's contact patch, worse side), metres (default
    0.1, the gripper's largest opening: a contact known no better than that says nothing about where the
    finger lands). Not tighter because contact sigma does not predict failure: contact patches lie at the
    objects' silhouettes, where the calibrated sigma spans the depth jump, yet the jaws still close on the
    surface. Measured on the AB cloud (``bench/measure_grasps.py``, 8 simulator families, seeds 0-2, 5 views):
    5 mm lowered AP by 42.6 points on pixel_noise, 20 mm by 5.1 on weak_conf, 50 mm by 1.1 on weak_conf.
    Use ``mg_factor.grasping.selection.rank_by_sigma`` (support weighted by sigma) instead."""
    contact_band_m: float = 0.005
    """Thickness of each finger's contact patch along the closing direction y, metres (default 0.005)."""
    depth_base_m: float = 0.02
    """Distance from the grasp point back to the palm along -x, metres (graspnetAPI ``depth_base``, 0.02)."""
    height_m: Optional[float] = None
    """Closing-region height along z, metres; None (default) uses each grasp's ``height`` column
    (graspnet-baseline writes 0.02, the fixed height graspnetAPI's evaluation uses)."""
    reject_unknown_sigma: bool = False
    """Remove grasps whose contact patches have no known sigma (default False: keep them, reason
    'sigma_unknown'), e.g. for clouds fused without uncertainty."""
    rotation_tol: float = 1e-3
    """Tolerance on |R^T R - I| and det(R) - 1 for a row's rotation (float32 arrays carry ~1e-7 error)."""


@dataclass(frozen=True)
class GraspFilterResult:
    """Per-grasp outcome of ``filter_grasps``.

    Attributes:
        keep: N bool, the grasps that pass.
        reasons: N strings from ``REASONS``.
        n_points: N int, cloud points inside each closing region.
        contact_sigma_m: N x 2 (left, right) median contact sigma, metres; NaN when no known sigma.
        grasps: the input N x 17 array (unchanged, in its own frame).
    """

    keep: np.ndarray
    reasons: tuple[str, ...]
    n_points: np.ndarray
    contact_sigma_m: np.ndarray
    grasps: np.ndarray

    @property
    def kept(self) -> np.ndarray:
        return self.grasps[self.keep]

    def counts(self) -> dict:
        return {r: int(sum(x == r for x in self.reasons)) for r in REASONS} | {"n_grasps": len(self.reasons),
                                                                               "n_kept": int(self.keep.sum())}

    def table(self) -> list[dict]:
        """One dict per grasp: index, kept, reason, n_points, contact sigma left / right (mm), score, object_id."""
        rows = []
        for k in range(len(self.reasons)):
            sl, sr = self.contact_sigma_m[k]
            rows.append({"index": k, "kept": bool(self.keep[k]), "reason": self.reasons[k],
                         "n_points": int(self.n_points[k]),
                         "contact_sigma_left_mm": "" if np.isnan(sl) else round(float(sl) * 1000, 4),
                         "contact_sigma_right_mm": "" if np.isnan(sr) else round(float(sr) * 1000, 4),
                         "score": float(self.grasps[k, 0]), "object_id": int(self.grasps[k, 16])})
        return rows


# --------------------------------------------------------------------------- validation
def check_grasp_array(grasps, name: str = "grasps", tol: float = 1e-3, max_width_m: float = 0.1) -> np.ndarray:
    """Validate a GraspGroup array (N x 17, finite, width/height/depth sane, rotations in SO(3), integer
    object ids); InputError naming the rows and the column otherwise."""
    g = np.asarray(grasps)
    if g.dtype == object or not np.issubdtype(g.dtype, np.number) or np.iscomplexobj(g):
        raise InputError(f"{name}: expected a numeric N x {GRASP_ARRAY_LEN} GraspGroup array, got dtype {g.dtype}")
    if g.ndim == 1 and g.shape[0] == GRASP_ARRAY_LEN:
        g = g[None]
    if g.ndim != 2 or g.shape[1] != GRASP_ARRAY_LEN:
        raise InputError(f"{name}: has shape {g.shape}, expected N x {GRASP_ARRAY_LEN} (graspnetAPI GraspGroup: "
                         "score, width, height, depth, rotation 3x3 row-major, translation 3, object_id)")
    g = g.astype(np.float64)
    bad = ~np.all(np.isfinite(g), axis=1)
    if bad.any():
        raise InputError(f"{name}: rows {np.flatnonzero(bad)[:10].tolist()} contain NaN/inf")
    # Column ranges of graspnetAPI grasps (widths up to its GRASP_MAX_WIDTH 0.1 m, depths 0.01-0.04 m):
    # a value outside them is a unit error (mm for m) or a wrong column order, never a real grasp.
    for col, label, hi in ((1, "width", max_width_m), (2, "height", 0.2), (3, "depth", 0.2)):
        bad = ~((g[:, col] > 0) & (g[:, col] <= hi))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"{name}: rows {np.flatnonzero(bad)[:10].tolist()} have {label} "
                             f"{'<= 0' if g[k, col] <= 0 else f'> {hi:g} m'} (row {k}: {g[k, col]:g}); column {col} "
                             f"({label}) must be in (0, {hi:g}] m")
    bad = np.abs(g[:, 13:16]).max(axis=1) > 100.0 if len(g) else np.zeros(0, bool)
    if bad.any():
        raise InputError(f"{name}: columns 13-15 (translation) exceed 100 m in rows {np.flatnonzero(bad)[:10].tolist()}")
    oid = g[:, 16]
    bad = (oid != np.round(oid)) | (oid < -1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: column 16 (object_id) must be an integer >= -1; rows "
                         f"{np.flatnonzero(bad)[:10].tolist()} are not (row {k}: {oid[k]!r})")
    R = g[:, 4:13].reshape(-1, 3, 3)
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(g) else np.zeros(0)
    det = np.linalg.det(R) if len(g) else np.zeros(0)
    bad = (err > tol) | (np.abs(det - 1) > tol)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: rows {np.flatnonzero(bad)[:10].tolist()} do not hold a rotation matrix in "
                         f"columns 4-12 (row {k}: max |R^T R - I| = {err[k]:.2e}, det = {det[k]:.4f})")
    return g


def load_grasps(path) -> np.ndarray:
    """Load and validate a GraspGroup ``.npy`` (``GraspGroup.save_npy``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"grasp file '{path}' does not exist")
    from mg_factor.io.safe_load import load_npy

    g = load_npy(path, "grasp file")
    return check_grasp_array(g, f"grasp file '{path}'")


# --------------------------------------------------------------------------- filter
def _contact_sigma(y: np.ndarray, s: np.ndarray, band: float) -> tuple[float, float]:
    left = y <= y.min() + band
    right = y >= y.max() - band
    out = []
    for m in (left, right):
        known = s[m][s[m] > 0]
        out.append(float(np.median(known)) if len(known) else float("nan"))
    return out[0], out[1]


def patch_angle(q: np.ndarray, band: float) -> float:
    """The worse finger's contact angle measured on the cloud: per finger, the points within ``band`` of the
    extreme closing coordinate (gripper coordinates ``q``, y = closing axis), a least-squares plane through
    them, and the angle between its normal and the closing axis; pi / 2 for a finger with fewer than 4
    points. NaN for a closing region with fewer than 6 points."""
    if len(q) < 6:
        return float("nan")
    worst = 0.0
    for m in (q[:, 1] <= q[:, 1].min() + band, q[:, 1] >= q[:, 1].max() - band):
        p = q[m]
        if len(p) < 4:
            worst = np.pi / 2
            continue
        c = p - p.mean(axis=0)
        normal = np.linalg.eigh(c.T @ c)[1][:, 0]
        worst = max(worst, float(np.arccos(min(1.0, abs(normal[1])))))
    return worst


def contact_patch_angles(grasps: np.ndarray, cloud: FusedCloud,
                         config: GraspFilterConfig = GraspFilterConfig()) -> np.ndarray:
    """``patch_angle`` of every grasp's closing region (contact band ``config.contact_band_m``), radians."""
    g = check_grasp_array(grasps, tol=config.rotation_tol, max_width_m=1.0)
    _check_config(config)
    return np.array([patch_angle(q, config.contact_band_m) for _, q in _closing_regions(g, cloud, config)], float)


def _check_config(config: GraspFilterConfig) -> None:
    # Written so that NaN fails every test (NaN < 0 is False and would pass a plain "< 0" check).
    checks = {"min_points": config.min_points >= 0, "max_contact_sigma_m": 0 < config.max_contact_sigma_m < np.inf,
              "contact_band_m": 0 <= config.contact_band_m < np.inf, "depth_base_m": 0 <= config.depth_base_m < 1,
              "height_m": config.height_m is None or 0 < config.height_m < 1}
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise InputError(f"GraspFilterConfig: field(s) {', '.join(f'{k} = {getattr(config, k)!r}' for k in bad)} out of "
                         "range (min_points >= 0, 0 < max_contact_sigma_m, 0 <= contact_band_m, all finite)")


def _closing_regions(g: np.ndarray, cloud: FusedCloud, config: GraspFilterConfig,
                     T_cloud_grasps: Optional[np.ndarray] = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per grasp of a checked N x 17 array: (indices of the cloud points inside its closing region, their
    gripper coordinates)."""
    from scipy.spatial import cKDTree  # here, not at import: the CLI imports this module to build its parser

    from mg_factor.types import check_rigid

    n = len(g)
    R = g[:, 4:13].reshape(-1, 3, 3)
    t = g[:, 13:16]
    if T_cloud_grasps is not None:
        T = check_rigid(T_cloud_grasps, "T_cloud_grasps", "filter_grasps")
        R = np.einsum("ij,njk->nik", T[:3, :3], R)
        t = t @ T[:3, :3].T + T[:3, 3]
    width, depth = g[:, 1], g[:, 3]
    height = g[:, 2] if config.height_m is None else np.full(n, float(config.height_m))
    x0, x1 = -config.depth_base_m, depth
    # Ball around each closing box (centre on the approach axis) to pre-select candidate points.
    centre = t + R[:, :, 0] * ((x0 + x1) / 2)[:, None]
    radius = 0.5 * np.sqrt((x1 - x0) ** 2 + width ** 2 + height ** 2) + 1e-9
    tree = cKDTree(cloud.points) if len(cloud) else None
    cand = tree.query_ball_point(centre, radius, workers=-1) if (tree is not None and n) else [[] for _ in range(n)]
    out = []
    for k in range(n):
        idx = np.asarray(cand[k], dtype=np.int64)
        q = np.zeros((0, 3))
        if len(idx):
            q = (cloud.points[idx] - t[k]) @ R[k]          # gripper coordinates (graspnetAPI: (p - t) @ R)
            inside = ((q[:, 0] > x0) & (q[:, 0] < x1[k]) & (np.abs(q[:, 1]) <= width[k] / 2)
                      & (np.abs(q[:, 2]) < height[k] / 2))
            q, idx = q[inside], idx[inside]
        out.append((idx, q))
    return out


def closing_region_points(grasps: np.ndarray, cloud: FusedCloud, config: GraspFilterConfig = GraspFilterConfig(),
                          T_cloud_grasps: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """Indices of the cloud points inside each grasp's closing region (the module docstring's box; depth
    base and height from ``config``)."""
    g = check_grasp_array(grasps, tol=config.rotation_tol, max_width_m=1.0)
    _check_config(config)
    return [idx for idx, _ in _closing_regions(g, cloud, config, T_cloud_grasps)]


def filter_grasps(grasps: np.ndarray, cloud: FusedCloud, config: GraspFilterConfig = GraspFilterConfig(),
                  T_cloud_grasps: Optional[np.ndarray] = None) -> GraspFilterResult:
    """Filter grasps by the support and uncertainty of the cloud inside their closing regions.

    Args:
        grasps: N x 17 GraspGroup array, in the cloud's frame unless ``T_cloud_grasps`` is given.
        cloud: fused cloud (points, sigma).
        config: thresholds.
        T_cloud_grasps: optional 4x4 rigid transform from the grasps' frame (e.g. a camera) to the cloud's
            (world) frame, e.g. that camera's ``T_world_cam``.
    """
    # In-memory arrays may come from other grippers: only absurd (unit-error) widths are refused here;
    # GraspGroup files (load_grasps) are held to graspnetAPI's 0.1 m.
    g = check_grasp_array(grasps, tol=config.rotation_tol, max_width_m=1.0)
    _check_config(config)
    n = len(g)
    n_points = np.zeros(n, np.int64)
    csig = np.full((n, 2), np.nan)
    reasons = []
    for k, (idx, q) in enumerate(_closing_regions(g, cloud, config, T_cloud_grasps)):
        n_points[k] = len(idx)
        if len(idx) < max(config.min_points, 1):
            reasons.append("too_few_points")
            continue
        csig[k] = _contact_sigma(q[:, 1], cloud.sigma[idx], config.contact_band_m)
        if np.all(np.isnan(csig[k])):
            reasons.append("sigma_unknown")
        elif np.nanmax(csig[k]) > config.max_contact_sigma_m:
            reasons.append("uncertain_contacts")
        else:
            reasons.append("kept")
    keep = np.array([r == "kept" or (r == "sigma_unknown" and not config.reject_unknown_sigma) for r in reasons],
                    dtype=bool)
    return GraspFilterResult(keep, tuple(reasons), n_points, csig, np.asarray(grasps).reshape(n, GRASP_ARRAY_LEN))


# --------------------------------------------------------------------------- files
def reasons_path(out_path) -> Path:
    """Where the per-grasp reason table goes: OUT.npy -> OUT.reasons.csv."""
    out_path = Path(out_path)
    return out_path.with_name(out_path.stem + ".reasons.csv")


def write_filter_outputs(out_path, result: GraspFilterResult) -> tuple[Path, Path]:
    """Write the kept rows (``.npy``, same dtype as the input) and the reason table (CSV), atomically."""
    out_path = Path(out_path)
    if out_path.suffix != ".npy":
        raise InputError(f"--out '{out_path}' must end in .npy")
    with atomic_write(out_path, "wb") as f:
        np.save(f, result.kept, allow_pickle=False)
    rows = result.table()
    buf = io.StringIO()
    fields = ["index", "kept", "reason", "n_points", "contact_sigma_left_mm", "contact_sigma_right_mm", "score",
              "object_id"]
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    rp = reasons_path(out_path)
    with atomic_write(rp, "w") as f:
        f.write(buf.getvalue())
    return out_path, rp
