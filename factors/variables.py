"""Depth-variable parameterisations of the refinement graph, behind one interface.

* :class:`PixelVariables` -- the paper's formulation: one z-depth variable (metres) per matched pixel. A
  correspondence endpoint at float pixel (u, v) uses the variable of the nearest pixel of its view, so
  correspondences that land on the same pixel share it (tracks); the ray is the one through the float (u, v),
  i.e. the variable is the depth of the surface point that pixel sees. Variables are numbered by connected
  component of the correspondence graph so that ``factors.linear`` can pack whole tracks into GTSAM keys.
* :class:`SuperpixelVariables` -- one log-scale correction ``theta`` per image region (SLIC superpixel or grid
  cell), applied to the scaled initial depth: ``Z(p) = Z_tilde(p) exp(theta_region(p))``. Fine detail of the
  prediction survives; per-pixel noise does not get corrected.

Both expose ``var_a``/``var_b`` (variable of each endpoint), ``theta0``, ``depth(theta, side)`` returning z
and dz/dtheta for every endpoint, ``depth_maps(theta)`` and ``describe(var)`` for messages.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, reverse_cuthill_mckee

from mg_factor.errors import InputError
from mg_factor.factors.consistency import rays
from mg_factor.types import Correspondences, Scene


@dataclass
class Observations:
    """Deduplicated correspondences, canonical order view_a < view_b, grouped by view pair.

    Attributes:
        view_a, view_b: (M,) view indices; uv_a, uv_b: (M, 2) float pixels; q: (M,) confidences Q;
        pix_a, pix_b: (M,) flat index ``v * W + u`` of the nearest pixel; ray_a, ray_b: (M, 3) rays K^-1 (u,v,1);
        pairs: list of (i, j, slice) -- the rows of each view pair; n_in: correspondences before deduplication.
    """

    view_a: np.ndarray
    view_b: np.ndarray
    uv_a: np.ndarray
    uv_b: np.ndarray
    q: np.ndarray
    pix_a: np.ndarray
    pix_b: np.ndarray
    ray_a: np.ndarray
    ray_b: np.ndarray
    pairs: list
    n_in: int

    def __len__(self) -> int:
        return len(self.q)

    def subset(self, keep: np.ndarray, scene: Scene) -> "Observations":
        return _make(scene, self.view_a[keep], self.view_b[keep], self.uv_a[keep], self.uv_b[keep],
                     self.q[keep], self.n_in)


def _nearest_pix(uv: np.ndarray, H: int, W: int):
    u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return v * W + u, inside


def _make(scene, va, vb, uva, uvb, q, n_in) -> Observations:
    H, W = scene.hw
    order = np.argsort(va * len(scene) + vb, kind="stable")        # by pair, each pair's rows in order
    va, vb, uva, uvb, q = va[order], vb[order], uva[order], uvb[order], q[order]
    pa, _ = _nearest_pix(uva, H, W)
    pb, _ = _nearest_pix(uvb, H, W)
    ra, rb = np.empty((len(q), 3)), np.empty((len(q), 3))
    pairs = []
    if len(q):
        code = va * len(scene) + vb
        starts = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])
        ends = np.r_[starts[1:], len(q)]
        for s, e in zip(starts, ends):
            i, j = int(va[s]), int(vb[s])
            ra[s:e] = rays(uva[s:e], scene.views[i].K)
            rb[s:e] = rays(uvb[s:e], scene.views[j].K)
            pairs.append((i, j, slice(int(s), int(e))))
    return Observations(va, vb, uva, uvb, q, pa, pb, ra, rb, pairs, n_in)


def _best_of_each(code: np.ndarray, q: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Of the entries ``idx``, one per distinct ``code``: the highest ``q``, ties to the lowest index (what the
    first of each code in ``lexsort((-q, code))`` is). A stable sort by code alone, which the matchers' nearly
    sorted codes make fast, then a segment maximum: 51 -> 13 ms for the 330k matches of 9 views."""
    c = code[idx]
    o = np.argsort(c, kind="stable")
    cs, qs = c[o], q[idx][o]
    new = np.r_[True, cs[1:] != cs[:-1]] if len(cs) else np.zeros(0, bool)
    starts = np.flatnonzero(new)
    group = np.cumsum(new) - 1
    pos = np.flatnonzero(qs == np.maximum.reduceat(qs, starts)[group]) if len(cs) else starts
    first = pos[np.r_[True, group[pos[1:]] != group[pos[:-1]]]] if len(pos) else pos
    if len(first) != len(starts):                     # NaN confidences: no maximum to match
        o = idx[np.lexsort((-q[idx], c))]
        return o[np.flatnonzero(np.r_[True, code[o][1:] != code[o][:-1]])] if len(o) else o
    return idx[o[first]]


def build_observations(scene: Scene, depth: Sequence[np.ndarray], matches: Sequence[Correspondences]):
    """Canonicalise (i < j), drop endpoints outside the image or without initial depth, deduplicate.

    Duplicates are correspondences of the same view pair whose endpoints round to the same two pixels (e.g.
    the (i, j) and (j, i) matchings of one surface point); the one with the highest Q is kept.
    Returns (Observations, info dict with the counts dropped).
    """
    n, (H, W) = len(scene), scene.hw
    va, vb, uva, uvb, q = [], [], [], [], []
    for m in matches:
        if not (0 <= m.i < n and 0 <= m.j < n):
            raise InputError(f"correspondences ({m.i}, {m.j}): view index out of range for {n} views")
        if m.i == m.j:
            raise InputError(f"correspondences ({m.i}, {m.j}): a view matched with itself")
        a, b = (m.uv_i, m.uv_j) if m.i < m.j else (m.uv_j, m.uv_i)
        va.append(np.full(len(m), min(m.i, m.j))); vb.append(np.full(len(m), max(m.i, m.j)))
        uva.append(a); uvb.append(b); q.append(m.conf)
    if not va:
        return _make(scene, *(np.zeros(0, int),) * 2, *(np.zeros((0, 2)),) * 2, np.zeros(0), 0), {}
    va, vb, uva, uvb, q = map(np.concatenate, (va, vb, uva, uvb, q))
    n_in = len(q)
    pa, ina = _nearest_pix(uva, H, W)
    pb, inb = _nearest_pix(uvb, H, W)
    keep = ina & inb
    za = np.zeros(n_in); zb = np.zeros(n_in)
    for v in range(n):
        sa, sb = keep & (va == v), keep & (vb == v)
        za[sa] = depth[v].reshape(-1)[pa[sa]]
        zb[sb] = depth[v].reshape(-1)[pb[sb]]
    has_depth = keep & (za > 0) & (zb > 0)
    info = {"outside_image": int(np.sum(~keep)), "no_initial_depth": int(np.sum(keep & ~has_depth))}
    keep = has_depth
    code = ((va * n + vb) * (H * W) + pa) * (H * W) + pb
    sel = np.zeros(n_in, bool)
    sel[_best_of_each(code, q, np.flatnonzero(keep))] = True
    info["duplicates"] = int(keep.sum() - sel.sum())
    return _make(scene, va[sel], vb[sel], uva[sel], uvb[sel], q[sel], n_in), info


# --------------------------------------------------------------------------- per-pixel
MAX_SUBPIXEL_OFFSET_REL = 0.01
"""Relative sub-pixel depth offsets larger than this (depth edges) are set to 0."""


def _subpixel_offsets(depth, view, uv, pix, hw, cache: dict) -> np.ndarray:
    """Relative offsets ``grad(Z_tilde) . ((u, v) - pixel) / Z_tilde(pixel)`` (unitless), one per endpoint."""
    import cv2
    H, W = hw
    off = np.zeros(len(view))
    du = uv[:, 0] - pix % W
    dv = uv[:, 1] - pix // W
    for v in range(len(depth)):
        s = view == v
        if not s.any() or np.all(np.abs(du[s]) + np.abs(dv[s]) < 1e-9):
            continue
        if v not in cache:
            Z = cv2.GaussianBlur(depth[v].astype(np.float32), (5, 5), 1.0)
            cache[v] = (cv2.Sobel(Z, cv2.CV_32F, 0, 1, ksize=1, scale=0.5).astype(np.float64),
                        cv2.Sobel(Z, cv2.CV_32F, 1, 0, ksize=1, scale=0.5).astype(np.float64))
        gv, gu = cache[v]
        o = gu.reshape(-1)[pix[s]] * du[s] + gv.reshape(-1)[pix[s]] * dv[s]
        z = depth[v].reshape(-1)[pix[s]]
        o = o / np.maximum(z, 1e-12)
        o[np.abs(o) > MAX_SUBPIXEL_OFFSET_REL] = 0.0
        off[s] = o
    return off


class PixelVariables:
    """One z-depth variable (metres) per matched pixel; see module docstring."""

    mode = "pixel"
    log_scale = False

    def __init__(self, scene: Scene, depth: Sequence[np.ndarray], obs: Observations):
        self.scene, self.hw = scene, scene.hw
        self.init_depth = [np.asarray(d, np.float64) for d in depth]
        HW = self.hw[0] * self.hw[1]
        code_a = obs.view_a * HW + obs.pix_a
        code_b = obs.view_b * HW + obs.pix_b
        uniq, inv = np.unique(np.r_[code_a, code_b], return_inverse=True)
        M = len(obs)
        ia, ib = inv[:M], inv[M:]
        nv = len(uniq)
        g = sp.coo_matrix((np.ones(M), (ia, ib)), shape=(nv, nv))
        self.n_components, comp = connected_components(g, directed=False)
        # Number variables track by track (reverse Cuthill-McKee visits one component at a time and keeps
        # a large component banded), so GTSAM keys of D consecutive variables hold whole small tracks.
        sizes = np.bincount(comp)
        if sizes.max() > 32:
            order = np.asarray(reverse_cuthill_mckee((g + g.T).tocsr(), symmetric_mode=True), np.int64)
            order = order[np.argsort(comp[order], kind="stable")]
        else:
            order = np.argsort(comp, kind="stable")
        rank = np.empty(nv, np.int64)
        rank[order] = np.arange(nv)
        self.var_a, self.var_b = rank[ia], rank[ib]
        code = uniq[order]
        self.view_of_var = code // HW
        self.pix_of_var = code % HW
        self.component = comp[order]
        self.n_vars = nv
        self.theta0 = self._gather(self.init_depth)
        self.z0_a = self.z0_b = None
        self.max_component = int(np.bincount(self.component).max()) if nv else 0
        # Sub-pixel offsets: the variable is the depth at the pixel centre; an endpoint at float (u, v)
        # sees theta (1 + off), off = grad(Z_tilde) . ((u, v) - pixel) / Z_tilde(pixel), the local plane of
        # the (smoothed) initial depth. Relative, not additive in metres: z then scales with theta, so a
        # global scaling of depths and translations leaves Stage II unchanged (an exact gauge); an additive
        # metric offset breaks that symmetry and, with free poses, drags the whole reconstruction's scale.
        grads = {}
        self.off_a = _subpixel_offsets(self.init_depth, obs.view_a, obs.uv_a, obs.pix_a, self.hw, grads)
        self.off_b = _subpixel_offsets(self.init_depth, obs.view_b, obs.uv_b, obs.pix_b, self.hw, grads)

    def _gather(self, maps):
        flat = np.concatenate([np.asarray(m, np.float64).reshape(-1) for m in maps])   # one gather, not a mask per view
        return flat[self.view_of_var * (self.hw[0] * self.hw[1]) + self.pix_of_var]

    def depth(self, theta: np.ndarray, var: np.ndarray, off: np.ndarray = None):
        """Endpoint depths z = theta[var] (1 + off) and dz/dtheta = 1 + off (off: relative sub-pixel offsets)."""
        if off is None:
            z = theta[var]
            return z, np.ones_like(z)
        g = 1.0 + off
        return theta[var] * g, g

    def depth_maps(self, theta: np.ndarray) -> list[np.ndarray]:
        out = [d.copy() for d in self.init_depth]
        for v in range(len(out)):
            s = self.view_of_var == v
            out[v].reshape(-1)[self.pix_of_var[s]] = theta[s]
        return out

    def var_maps(self, values: np.ndarray, fill: float = 0.0) -> list[np.ndarray]:
        """Scatter one value per variable into H x W maps (``fill`` elsewhere)."""
        H, W = self.hw
        out = [np.full(H * W, fill, np.float64) for _ in self.init_depth]
        for v in range(len(out)):
            s = self.view_of_var == v
            out[v][self.pix_of_var[s]] = values[s]
        return [o.reshape(H, W) for o in out]

    def describe(self, var: int) -> str:
        W = self.hw[1]
        p = int(self.pix_of_var[var])
        return f"depth of view '{self.scene.views[int(self.view_of_var[var])].name}' pixel (u={p % W}, v={p // W})"


# --------------------------------------------------------------------------- superpixel
def region_labels(rgb: np.ndarray, method: str, n_regions: int, compactness: float, downsample: int) -> np.ndarray:
    """H x W int labels 0..R-1: SLIC superpixels (computed at 1/downsample resolution) or a square grid."""
    H, W = rgb.shape[:2]
    if method == "grid":
        cell = max(1, int(round(np.sqrt(H * W / max(n_regions, 1)))))
        nx = -(-W // cell)
        v, u = np.mgrid[0:H, 0:W]
        return (v // cell) * nx + u // cell
    if method != "slic":
        raise InputError(f"RefineConfig: field 'superpixel_method' is {method!r}, expected 'slic' or 'grid'")
    from skimage.segmentation import slic
    small = rgb[::downsample, ::downsample]
    lab = slic(small, n_segments=n_regions, compactness=compactness, start_label=0, max_num_iter=10)
    lab = np.repeat(np.repeat(lab, downsample, axis=0), downsample, axis=1)[:H, :W]
    return lab.astype(np.int64)


class SuperpixelVariables:
    """One log-scale correction per region, ``Z = Z_tilde exp(theta)``; see module docstring."""

    mode = "superpixel"
    log_scale = True

    def __init__(self, scene: Scene, depth: Sequence[np.ndarray], obs: Observations, labels: Sequence[np.ndarray]):
        self.scene, self.hw = scene, scene.hw
        self.init_depth = [np.asarray(d, np.float64) for d in depth]
        self.labels = [np.asarray(l, np.int64) for l in labels]
        R = max(int(l.max()) + 1 for l in self.labels)
        la = np.empty(len(obs), np.int64); lb = np.empty(len(obs), np.int64)
        self.z0_a = np.empty(len(obs)); self.z0_b = np.empty(len(obs))
        for v in range(len(scene)):
            s = obs.view_a == v
            la[s] = self.labels[v].reshape(-1)[obs.pix_a[s]]
            self.z0_a[s] = self.init_depth[v].reshape(-1)[obs.pix_a[s]]
            s = obs.view_b == v
            lb[s] = self.labels[v].reshape(-1)[obs.pix_b[s]]
            self.z0_b[s] = self.init_depth[v].reshape(-1)[obs.pix_b[s]]
        code_a, code_b = obs.view_a * R + la, obs.view_b * R + lb
        uniq, inv = np.unique(np.r_[code_a, code_b], return_inverse=True)
        M = len(obs)
        self.var_a, self.var_b = inv[:M], inv[M:]
        self.view_of_var, self.region_of_var = uniq // R, uniq % R
        self.n_vars = len(uniq)
        self.n_regions = R
        self.theta0 = np.zeros(self.n_vars)
        g = sp.coo_matrix((np.ones(M), (self.var_a, self.var_b)), shape=(self.n_vars, self.n_vars))
        self.n_components, self.component = connected_components(g, directed=False)

    def depth(self, theta: np.ndarray, var: np.ndarray, z0: np.ndarray):
        z = z0 * np.exp(theta[var])
        return z, z

    def scale_maps(self, theta: np.ndarray) -> list[np.ndarray]:
        out = []
        for v, lab in enumerate(self.labels):
            per = np.zeros(self.n_regions)
            s = self.view_of_var == v
            per[self.region_of_var[s]] = theta[s]
            out.append(np.exp(per[lab]))
        return out

    def depth_maps(self, theta: np.ndarray) -> list[np.ndarray]:
        return [d * s for d, s in zip(self.init_depth, self.scale_maps(theta))]

    def var_maps(self, values: np.ndarray, fill: float = 0.0) -> list[np.ndarray]:
        out = []
        for v, lab in enumerate(self.labels):
            per = np.full(self.n_regions, fill, np.float64)
            s = self.view_of_var == v
            per[self.region_of_var[s]] = values[s]
            out.append(per[lab])
        return out

    def describe(self, var: int) -> str:
        return (f"log-scale of view '{self.scene.views[int(self.view_of_var[var])].name}' "
                f"region {int(self.region_of_var[var])}")
