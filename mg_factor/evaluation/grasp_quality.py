"""Grasp quality and AP on scenes with exact meshes, by GraspNet-1Billion's procedure.

This re-implements (without depending on graspnetAPI) ``graspnetAPI.utils.eval_utils.eval_grasp`` and the
dex-net functions it calls, on world-frame meshes (the synthetic scenes' exact geometry):

1. Widths are clipped to [0, 0.1] m; NMS (0.03 m, 30 degrees, ``mg_factor.grasping.gripper.nms``).
2. Object model points: each mesh sampled on its surface, voxel-downsampled at 8 mm (GraspNet samples its
   model clouds the same way); the table is graspnetAPI's ``create_table_points(1, 1, 0.05, -0.5, -0.5, -0.05,
   0.008)`` block under the table top z = 0 (the synthetic world is the table frame).
3. Every grasp goes to the object of the model point nearest its translation; per object the 10 best by score
   are kept; all kept grasps are sorted by score and the first ``top_k`` (50) are evaluated.
4. A grasp scores -1 when the gripper's fingers or palm hold a model or table point (graspnetAPI's boxes,
   cropped to the object's bounding box +- 5 cm) or fewer than 10 of its object's model points lie between
   the fingers.
5. Otherwise dex-net's jaws close on the object's signed distance field: a grid of ``sdf_dim`` cells along
   the longest side with ``sdf_padding`` cells of margin (SDFGen's layout, GraspNet: 100 and 5), node values
   from Open3D's ``RaycastingScene.compute_signed_distance`` (computed lazily, only at the nodes the jaws
   visit), trilinear interpolation, surface = |sdf| < resolution / sqrt(2); each jaw steps from its open
   position (``t + depth x -+ width/2 y``) towards the centre at ``width / resolution`` samples and stops at
   the first surface sample, refined by dex-net's quadratic zero crossing; the contact normal is the plane
   fit of the surface samples on a sphere of 1.5 cells around it, turned outwards.
6. Antipodal force closure (dex-net ``PointGraspMetrics3D.force_closure``): for each contact, the angle
   between its inward normal and the line to the other contact must not exceed arctan(mu). The score is the
   smallest mu of (1.2, 1.0, 0.8, 0.6, 0.4, 0.2) that still closes, -1 if none does.
7. AP (``GraspNetEval.eval_scene``): precision@k for k = 1..50 with success = 0 < score <= mu, for each mu in
   (0.2, ..., 1.2); a list shorter than k counts its successes over k. AP = mean over k and mu, in percent.

Difference from GraspNet: the SDF grid is aligned with the world axes, not the object model's axes (the
synthetic meshes are stored in the world frame), and points outside the grid get Open3D's exact distance.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from mg_factor.errors import InputError
from mg_factor.grasping.gripper import GripperGeometry, nms, region_masks, rotations, to_gripper

FRICTION_COEFS = (1.2, 1.0, 0.8, 0.6, 0.4, 0.2)
"""graspnetAPI ``eval_grasp``'s fc_list (tested from the largest down)."""
AP_FRICTIONS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
"""graspnetAPI ``eval_scene``'s list_coe_of_friction (AP thresholds)."""


@dataclass(frozen=True)
class GraspEvalConfig:
    """GraspNet evaluation settings (graspnetAPI's values as defaults)."""

    sdf_dim: int = 100
    """SDF cells along the mesh's longest side, padding included (GraspNet's dex models: 100)."""
    sdf_padding: int = 5
    """SDF padding cells on each side (GraspNet: 5)."""
    model_voxel_m: float = 0.008
    """Voxel of the model point clouds used for assignment, collision and the empty test (GraspNet: 0.008)."""
    model_sample_m: float = 0.002
    """Spacing of the surface samples taken before that voxelisation, metres (default 0.002)."""
    empty_thresh: int = 10
    """Fewer model points than this between the fingers: an empty grasp (-1) (GraspNet: 10)."""
    outlier_m: float = 0.05
    """Collision workspace: the object's bounding box +- this (GraspNet: 0.05)."""
    max_per_object: int = 10
    """Grasps kept per object after NMS (GraspNet: 10)."""
    top_k: int = 50
    """Grasps scored per scene and the largest k of precision@k (GraspNet: 50)."""
    nms_translation_m: float = 0.03
    """NMS translation threshold (GraspNet: 0.03)."""
    nms_rotation_deg: float = 30.0
    """NMS rotation threshold (GraspNet: 30)."""
    table: bool = True
    """Add GraspNet's table block under z = 0 (default True)."""
    friction_coefs: tuple[float, ...] = FRICTION_COEFS
    """Friction coefficients tested."""
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    """Collision geometry (graspnetAPI's height 0.02, finger width 0.01, depth base 0.02)."""


# --------------------------------------------------------------------------- signed distance field
class ObjectSdf:
    """A lazily evaluated SDF grid of one closed mesh, with dex-net's ``Sdf3D`` lookups.

    Grid coordinates g map to world points ``origin + resolution * g``; node values come from Open3D's
    exact signed distance (negative inside) when first needed."""

    def __init__(self, mesh: o3d.geometry.TriangleMesh, dim: int = 100, padding: int = 5):
        if dim <= 2 * padding + 1:
            raise InputError(f"ObjectSdf: dim ({dim}) must exceed 2 * padding + 1 ({2 * padding + 1})")
        V = np.asarray(mesh.vertices)
        if len(V) == 0 or len(mesh.triangles) == 0:
            raise InputError("ObjectSdf: empty mesh")
        lo, hi = V.min(axis=0), V.max(axis=0)
        self.resolution = float((hi - lo).max()) / (dim - 2 * padding)
        self.origin = lo - padding * self.resolution
        self.dims = np.ceil((hi - lo) / self.resolution - 1e-9).astype(np.int64) + 2 * padding
        self.surface_thresh = self.resolution * np.sqrt(2) / 2
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        self._data = np.full(tuple(self.dims), np.nan, np.float64)

    def to_grid(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - self.origin) / self.resolution

    def to_world(self, g: np.ndarray) -> np.ndarray:
        return self.origin + self.resolution * np.asarray(g, float)

    def exact(self, p_world: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(p_world, np.float32).reshape(-1, 3))
        return self._scene.compute_signed_distance(q).numpy().astype(np.float64)

    def _nodes(self, idx: np.ndarray) -> np.ndarray:
        """Values at integer nodes (M x 3, in bounds), computing missing ones."""
        flat = np.ravel_multi_index(idx.T, self.dims)
        vals = self._data.reshape(-1)[flat]
        miss = np.isnan(vals)
        if miss.any():
            u = np.unique(flat[miss])
            self._data.reshape(-1)[u] = self.exact(self.to_world(np.stack(np.unravel_index(u, self.dims), 1)))
            vals = self._data.reshape(-1)[flat]
        return vals

    def __call__(self, g: np.ndarray) -> np.ndarray:
        """Trilinear SDF at grid coordinates (M x 3), as dex-net: coordinates clamped to the grid, corner
        nodes beyond it contribute 0; points outside the grid get the exact distance."""
        g = np.atleast_2d(np.asarray(g, float))
        out = np.empty(len(g))
        oob = np.any(g < 0, axis=1) | np.any(g >= self.dims, axis=1)
        if oob.any():
            out[oob] = self.exact(self.to_world(g[oob]))
        gi = g[~oob]
        if len(gi):
            c = np.clip(gi, 0, self.dims - 1)
            base = np.floor(c)
            corners = np.array(list(np.ndindex(2, 2, 2)), float)            # 8 x 3
            p = base[:, None, :] + corners[None]                                # M x 8 x 3
            w = np.prod(1 - np.abs(p - c[:, None, :]), axis=2)
            inb = np.all(p < self.dims, axis=2)
            v = np.zeros(inb.shape)
            v[inb] = self._nodes(p[inb].astype(np.int64))
            out[~oob] = np.sum(w * v, axis=1)
        return out

    def surface_normal(self, g: np.ndarray, delta: float = 1.5) -> Optional[np.ndarray]:
        """dex-net ``Sdf3D.surface_normal``: plane through the surface samples on a sphere of ``delta`` cells
        around ``g`` (3x3x3 directions), oriented so the SDF grows along it; None off the surface."""
        g = np.asarray(g, float)
        if abs(self(g[None])[0]) >= self.surface_thresh:
            return None
        d = np.array(list(np.ndindex(3, 3, 3)), float) - 1
        nrm = np.linalg.norm(d, axis=1)
        d[nrm > 0] = delta * d[nrm > 0] / nrm[nrm > 0, None]
        pts = g + d
        vals = self(pts)
        X = pts[np.abs(vals) < self.surface_thresh]
        if len(X) < 3:
            return None
        U, _, _ = np.linalg.svd((X - X.mean(axis=0)).T)
        n = U[:, 2]
        if self(g[None] + n * 0.01)[0] < self(g[None])[0]:
            n = -n
        return n


def _zero_crossing(x1, y1, x2, y2, x3, y3) -> Optional[np.ndarray]:
    """dex-net ``find_zero_crossing_quadratic``: quadratic through three samples along a line; its last real
    root with 0 <= t <= 10 (grid units from x1), else its vertex."""
    v = x2 - x1
    v = v / np.linalg.norm(v)
    nz = v != 0
    t2 = ((x2 - x1)[nz] / v[nz])[0]
    t3 = ((x3 - x1)[nz] / v[nz])[0]
    A = np.array([[0.0, 0.0, 1.0], [t2 ** 2, t2, 1.0], [t3 ** 2, t3, 1.0]])
    try:
        w = np.linalg.solve(A, np.array([y1, y2, y3]))
    except np.linalg.LinAlgError:
        return None
    t_zc = None
    for r in np.roots(w):
        if np.isreal(r) and 0 <= r.real <= 10:
            t_zc = float(r.real)
    if t_zc is None:
        if w[0] == 0:
            return None
        t_zc = -w[1] / (2 * w[0])
    return x1 + t_zc * v


def find_contact(sdf: ObjectSdf, line: np.ndarray):
    """dex-net ``ParallelJawPtGrasp3D.find_contact`` on a line of grid points -> (point_world, normal) or None."""
    vals = sdf(line)
    n = len(line)
    for i in range(n):
        if abs(vals[i]) >= sdf.surface_thresh:
            continue
        if i == 0:
            pz = _zero_crossing(line[0], vals[0], line[1], vals[1], line[2], vals[2])
            if pz is None or abs(vals[1]) < abs(vals[0]):
                continue
        elif i == n - 1:
            pz = _zero_crossing(line[i - 2], vals[i - 2], line[i - 1], vals[i - 1], line[i], vals[i])
            if pz is None:
                continue
        else:
            pz = _zero_crossing(line[i - 1], vals[i - 1], line[i], vals[i], line[i + 1], vals[i + 1])
            if pz is None or abs(vals[i + 1]) < abs(vals[i]):
                continue
        in_dir = line[-1] - line[0]
        in_dir = in_dir / np.linalg.norm(in_dir)
        # Contact3D: normal at the contact (None off the surface), flipped to face against the closing motion
        normal = sdf.surface_normal(pz)
        if normal is None:
            return None
        if np.dot(in_dir, normal) > 0:
            normal = -normal
        return sdf.to_world(pz), normal
    return None


def close_jaws(sdf: ObjectSdf, center: np.ndarray, axis: np.ndarray, width: float):
    """dex-net ``close_fingers`` (no approach check): the two contacts, or None when a jaw finds none."""
    n = max(int(2 * (width / sdf.resolution) / 2), 3)
    ts = np.linspace(0.0, width / 2, n)
    g1, g2 = center - width / 2 * axis, center + width / 2 * axis
    c1 = find_contact(sdf, sdf.to_grid(g1 + ts[:, None] * axis))
    c2 = find_contact(sdf, sdf.to_grid(g2 - ts[:, None] * axis))
    if c1 is None or c2 is None:
        return None
    return c1, c2


def force_closure(c1, c2, mu: float) -> bool:
    """dex-net ``PointGraspMetrics3D.force_closure`` (absolute normal projection)."""
    (p1, n1), (p2, n2) = c1, c2
    if np.all(p1 == p2):
        return False
    for normal, p, other in ((-n1, p1, p2), (-n2, p2, p1)):
        diff = other - p
        proj = abs(normal @ diff) / np.linalg.norm(normal)
        alpha = np.arccos(np.clip(proj / np.linalg.norm(diff), -1, 1))
        if alpha > np.arctan(mu):
            return False
    return True


def grasp_score(sdf: ObjectSdf, grasp: np.ndarray, friction_coefs: Sequence[float] = FRICTION_COEFS) -> float:
    """graspnetAPI ``get_grasp_score`` of one grasp row on one object (ignores collision): the smallest
    friction coefficient that still closes, -1 when the largest does not (or the jaws find no contacts)."""
    R = grasp[4:13].reshape(3, 3)
    center = grasp[13:16] + grasp[3] * R[:, 0]
    contacts = close_jaws(sdf, center, R[:, 1], float(grasp[1]))
    if contacts is None:
        return -1.0
    quality = -1.0
    for mu in sorted(friction_coefs, reverse=True):
        if not force_closure(*contacts, mu):
            break
        quality = round(float(mu), 2)
    return quality


# --------------------------------------------------------------------------- scene evaluation
def sample_surface(mesh: o3d.geometry.TriangleMesh, spacing: float, seed: int = 0) -> np.ndarray:
    """Deterministic area-uniform surface samples, about one per ``spacing``^2."""
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = max(int(area.sum() / spacing ** 2), 10)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(T), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.uniform(size=n)), rng.uniform(size=n)
    return (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]


def voxel_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D ``voxel_down_sample`` (graspnetAPI's ``voxel_sample_points``)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.voxel_down_sample(voxel).points)


def table_points(grid: float = 0.008) -> np.ndarray:
    """graspnetAPI ``create_table_points(1.0, 1.0, 0.05, dx=-0.5, dy=-0.5, dz=-0.05, grid_size=grid)``."""
    xs = np.linspace(0, 1.0, int(1.0 / grid)) - 0.5
    zs = np.linspace(0, 0.05, int(0.05 / grid)) - 0.05
    X, Y, Z = np.meshgrid(xs, xs, zs, indexing="xy")
    return np.stack([X, Y, Z], -1).reshape(-1, 3)


class SceneGraspEvaluator:
    """GraspNet-style evaluation against a set of exact object meshes (world frame, table top at z = 0)."""

    def __init__(self, object_meshes: Sequence[o3d.geometry.TriangleMesh], config: GraspEvalConfig = GraspEvalConfig()):
        if len(object_meshes) == 0:
            raise InputError("SceneGraspEvaluator: no object meshes")
        self.config = config
        self.meshes = list(object_meshes)
        self.models = [voxel_sample(sample_surface(m, config.model_sample_m, k), config.model_voxel_m)
                       for k, m in enumerate(self.meshes)]
        self._sdfs: dict[int, ObjectSdf] = {}
        self._workspaces: dict[int, np.ndarray] = {}
        self.seg = np.concatenate([np.full(len(m), k) for k, m in enumerate(self.models)])
        self.scene_points = np.concatenate(self.models)
        self.tree = cKDTree(self.scene_points)
        self.obstacles = np.concatenate([self.scene_points, table_points()]) if config.table else self.scene_points

    def sdf(self, k: int) -> ObjectSdf:
        if k not in self._sdfs:
            self._sdfs[k] = ObjectSdf(self.meshes[k], self.config.sdf_dim, self.config.sdf_padding)
        return self._sdfs[k]

    def select(self, grasps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """NMS, nearest-object assignment, 10 per object, global top-k -> (grasps, object index)."""
        c = self.config
        g = np.asarray(grasps, np.float64).reshape(-1, 17).copy()
        if len(g) == 0:
            return g, np.zeros(0, np.int64)
        g[:, 1] = np.clip(g[:, 1], 0, c.gripper.max_width)
        g = g[nms(g, c.nms_translation_m, np.deg2rad(c.nms_rotation_deg))]
        _, nearest = self.tree.query(g[:, 13:16])
        obj = self.seg[nearest]
        keep = []
        for k in range(len(self.models)):
            idx = np.flatnonzero(obj == k)
            keep += list(idx[np.argsort(-g[idx, 0], kind="stable")][: c.max_per_object])
        keep = np.asarray(keep, np.int64)
        keep = keep[np.argsort(-g[keep, 0], kind="stable")][: c.top_k]
        return g[keep], obj[keep]

    def workspace(self, k: int) -> np.ndarray:
        """Obstacle points within object k's bounding box +- ``outlier_m`` (graspnetAPI's crop)."""
        if k not in self._workspaces:
            m, o = self.models[k], self.config.outlier_m
            lo, hi = m.min(axis=0) - o, m.max(axis=0) + o
            self._workspaces[k] = self.obstacles[np.all((self.obstacles > lo) & (self.obstacles < hi), axis=1)]
        return self._workspaces[k]

    def collision_and_empty(self, g: np.ndarray, k: int) -> tuple[bool, bool]:
        """graspnetAPI ``collision_detection`` for one grasp on object k."""
        c = self.config
        ws = self.workspace(k)
        q = to_gripper(ws, g[4:13].reshape(3, 3), g[13:16])
        left, right, palm, inner = region_masks(q, g[1], g[3], c.gripper)
        collide = bool(np.any(left | right | palm))
        empty = int(np.count_nonzero(inner)) < c.empty_thresh
        return collide or empty, empty

    def evaluate(self, grasps: np.ndarray) -> dict:
        """Scores of the selected grasps and the scene's AP (see the module docstring)."""
        g, obj = self.select(grasps)
        scores = np.full(len(g), -1.0)
        collision = np.zeros(len(g), bool)
        empty = np.zeros(len(g), bool)
        for i in range(len(g)):
            collision[i], empty[i] = self.collision_and_empty(g[i], int(obj[i]))
            if not collision[i]:
                scores[i] = grasp_score(self.sdf(int(obj[i])), g[i], self.config.friction_coefs)
        acc = precision_at_k(scores, self.config.top_k)
        return {"grasps": g, "object_index": obj, "scores": scores, "collision": collision, "empty": empty,
                "precision": acc, "ap": float(100 * acc.mean()),
                "precision_at_10": float(100 * acc[min(9, len(acc) - 1)].mean())}


def precision_at_k(scores: np.ndarray, top_k: int = 50, frictions: Sequence[float] = AP_FRICTIONS) -> np.ndarray:
    """top_k x len(frictions) precision (GraspNetEval.eval_scene): successes 0 < score <= mu among the first
    k + 1 scores (all of them when fewer), divided by k + 1. ``scores`` must be in descending grasp score."""
    s = np.asarray(scores, float)
    acc = np.zeros((top_k, len(frictions)))
    for f, mu in enumerate(frictions):
        ok = ((s <= mu) & (s > 0)).astype(float)
        cum = np.cumsum(ok)
        for k in range(top_k):
            acc[k, f] = (cum[min(k, len(s) - 1)] if len(s) else 0.0) / (k + 1)
    return acc
