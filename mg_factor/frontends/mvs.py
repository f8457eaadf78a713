"""Weight-free multi-view stereo front end: coarse-to-fine plane sweep with NCC, in torch (CPU or CUDA).

Per reference view, depth comes from all of its selected neighbours at once
(:func:`mg_factor.datasets.sampling.select_neighbours`: triangulation angle and overlap from the known poses;
pairs too narrow to triangulate or too wide to match are excluded with the reason). Steps:

1. **Plane sweep at the coarsest level** (long side ``coarse_long_side_px``): planes uniform in inverse depth
   over ``depth_range_m``, fronto-parallel plus planes tilted by ``tilt_deg`` about the camera's x and y axes
   (slanted surfaces such as a table seen at 45 degrees). A plane induces a homography, so the source image is
   warped per plane and a box-window zero-mean NCC against the reference image is exactly NCC over patches
   warped by the plane homography: it is invariant to gain and offset and survives the foreshortening of wide
   baselines on slanted planes. Per hypothesis the cost of the neighbours is ``1 - NCC`` aggregated as the mean
   of the ``best_k`` smallest (occlusion: a pixel hidden in one neighbour is still matched in the others).
   Winner-take-all, parabolic sub-plane refinement, and the matching uniqueness ratio (best cost over the best
   cost of hypotheses more than ``uniqueness_gap_steps`` planes away).
2. **Finer levels** (factor 2 each, up to the input resolution): the inverse depth is upsampled and searched
   per pixel over ``2 * search_radius + 1`` offsets of one pixel of motion in the widest neighbour, plus the
   upsampled values of the four pixels ``propagation_px`` away (recovers depth edges the coarse level blurred);
   the box window then follows each pixel's own hypothesis, i.e. a smooth (slanted) surface. Parabolic refinement
   on the offsets.
3. **Geometric consistency** at the input resolution: a pixel's point is projected into each neighbour, the
   neighbour's depth there is projected back; the neighbour agrees when the round trip lands within
   ``consistency_px`` and the depths differ by less than ``consistency_rel_depth``. Pixels with fewer than
   ``min_consistent_views`` agreeing neighbours, an NCC below ``min_ncc`` or a uniqueness ratio above
   ``max_uniqueness_ratio`` get no depth.

Outputs, in the form the pipeline already consumes (so it cannot tell which front end ran):

* ``PairPrediction`` per ordered pair (i, j) of neighbours: ``X_ii`` from i's verified depth (holes filled by
  the nearest valid depth with ``C = 0``: a pointmap needs z > 0 everywhere), ``X_ij`` from j's depth in camera
  i's frame. Confidence (MASt3R's scale, >= 1 where valid): ``C = 1 + (conf_max - 1) * q`` with
  ``q = (ncc_term * uniqueness_term * agreement)^(1/3)`` where ``ncc_term = (NCC - min_ncc) / (1 - min_ncc)``,
  ``uniqueness_term = (max_ratio - ratio) / (max_ratio - 0.5)`` (clipped to [0, 1]) and ``agreement`` the
  number of agreeing neighbours over min(2, neighbours), clipped to 1; ``Q = C``, no descriptors.
* ``Correspondences`` per ordered pair: pixels of i on a ``match_stride_px`` grid whose depth agrees with j,
  matched to their reprojection into j (sub-pixel), ``conf`` = sqrt(C_i C_j). These come from the verified depth,
  so triangulating them returns that depth (metric, because the poses are): scale recovery finds s_i ~ 1 and
  the refinement enforces consistency between the views' depths where they disagree slightly.

Pixel conventions: OpenCV (pixel centres at integers), as in :mod:`mg_factor.types`; torch ``grid_sample`` and
``interpolate`` use ``align_corners=False``, whose convention matches :func:`rescale_intrinsics` of each level.

Speed on the CPU: the sweep's warps are one homography per plane (``cv2.warpPerspective``), the finer levels'
per-pixel warps ``cv2.remap``; views run in threads and each sweep's normals in a second pool (torch and OpenCV
release the GIL). On CUDA the same steps run as torch ``grid_sample`` (``_warped_grid``). ``bench/bench_frontend.py``
times it beside SGBM.
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from mg_factor.datasets.sampling import NeighbourConfig, NeighbourSelection, select_neighbours
from mg_factor.datasets.synthetic import rescale_intrinsics
from mg_factor.errors import DegenerateError, InputError
from mg_factor.types import Correspondences, PairPrediction, Scene, backproject, pixel_grid, transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MVSConfig:
    """Plane-sweep multi-view stereo front end."""

    depth_range_m: tuple[float, float] = (0.15, 2.0)
    """Depths searched, metres (default 0.15-2.0: tabletop captures, as the stereo front end)."""
    neighbours: NeighbourConfig = field(default_factory=NeighbourConfig)
    """Neighbour selection by triangulation angle and overlap (``mg_factor.datasets.sampling``)."""
    best_k: int = 3
    """Per hypothesis, the cost is the mean of the best_k smallest neighbour costs (default 3; fewer when a
    view has fewer neighbours). Measured on tabletop_box, 5 views at 512x384: median error of the verified
    depth against sensor depth 5.7 mm at 3 vs 6.5 mm at 2, with 27 % vs 25 % of the pixels."""
    sweep_neighbours: int = 3
    """The coarse plane sweep aggregates the costs of the view's first this many neighbours (best first); the
    finer levels use all of them (default 3). Measured on tabletop_box, 5 views at 640x480, against 4: front
    end 7.9 vs 9.4 s, median error of the verified depth 5.18 vs 5.34 mm, 22.6 vs 24.2 % of the pixels."""
    coarse_long_side_px: int = 160
    """Long side of the coarsest level, where the full plane sweep runs, pixels (default 160); the levels
    double from there up to the input resolution."""
    max_planes: int = 192
    """Most planes per normal in the coarse sweep (default 192). The count is chosen so that one plane step
    moves the widest neighbour's pixels by ``plane_step_px``, capped here."""
    plane_step_px: float = 1.0
    """Image motion in the widest neighbour per plane step of the coarse sweep, coarse pixels (default 1)."""
    tilt_deg: float = 40.0
    """Tilt of the slanted plane normals about the camera x and y axes, degrees (default 40; 0 = fronto-parallel only)."""
    tilt_axes: tuple[str, ...] = ("x",)
    """Camera axes the slanted planes are tilted about, each both ways (default ('x',): surfaces receding
    upwards / downwards in the image, like a table; add 'y' for walls)."""
    window_px: int = 7
    """NCC window, pixels of each level (odd; default 7)."""
    search_radius: int = 2
    """Finer levels: offsets searched each side of the upsampled inverse depth, in steps of one pixel of motion
    in the widest neighbour (default 2; more right above a coarse sweep whose plane step exceeds a pixel)."""
    propagation_px: int = 3
    """Finer levels: also try the upsampled depths of the 4 pixels this far away (default 3; 0 = off)."""
    min_ncc: float = 0.3
    """Pixels whose aggregated NCC is below this get no depth (default 0.3)."""
    max_uniqueness_ratio: float = 0.95
    """Pixels whose coarse best cost exceeds this share of the best cost of a distinct depth get no depth
    (ambiguous, e.g. repetitive texture; default 0.95)."""
    uniqueness_gap_steps: int = 3
    """Hypotheses more than this many plane steps from the winner count as a distinct depth (default 3)."""
    consistency_px: float = 1.0
    """Geometric consistency: largest round-trip reprojection error, input pixels (default 1)."""
    consistency_rel_depth: float = 0.01
    """Geometric consistency: largest relative depth difference of the round trip (default 0.01)."""
    min_consistent_views: int = 1
    """Neighbours that must agree for a pixel to keep its depth (default 1)."""
    average_agreeing: bool = True
    """Output depth = mean of the pixel's own depth and the agreeing neighbours' depths brought back into its
    camera (independent estimates: less noise; default True)."""
    min_texture: float = 1.5
    """Reference pixels whose grey-level std in the window is below this (0-255 scale) get no depth: NCC is
    undefined on flat patches (default 1.5)."""
    conf_max: float = 10.0
    """C (and Q) of a perfect pixel; C ranges over [1, conf_max] where valid (default 10, as the stereo front end)."""
    match_neighbours: int = 2
    """Correspondences and predictions are emitted for each view's first this many neighbours (default 2:
    every view's best two; more multiply the refinement's work for little gain)."""
    match_stride_px: int = 2
    """Stride of the correspondence grid in the reference image, pixels (default 2)."""
    matches: str = "depth"
    """Where the correspondences come from. 'depth' (default): reprojections of the verified depth, so the
    refinement only reconciles the views' depths. 'flow': DIS optical flow on every pair of views that
    rectified stereo accepts (:func:`mg_factor.frontends.stereo.flow_correspondences`, no SGBM), independent
    of the MVS depth, so the refinement gets new evidence; a view without such a pair keeps its depth-derived
    matches. Measured at 512 px, refined median against sensor depth, matched / fused pixels: tabletop_box
    5 views 4.85 / 5.28 mm with 'depth', 4.67 / 4.49 mm with 'flow'; GraspNet (both cameras) 5.33 / 4.74 vs
    4.00 / 3.04 mm. The flow costs about 2 s per pair on one core."""
    max_matches_per_pair: int = 20000
    """Correspondence budget per ordered pair: a seeded random subset when more agree (default 20000; 0 = no cap)."""
    thin_support_fraction: float = 0.05
    """A view whose share of pixels with a verified depth is below this is reported as thinly supported
    (default 0.05)."""
    chunk_hypotheses: int = 48
    """Hypotheses warped at once per neighbour (memory vs overhead; default 48)."""
    device: str = "cpu"
    """torch device: 'cpu' (default) or 'cuda' / 'cuda:N'."""
    num_threads: int = 1
    """torch CPU intra-op threads while running (restored afterwards; 0 = leave torch's setting). Default 1:
    views run concurrently instead (``workers``), which scales better than torch's intra-op threads on these
    small tensors (2 cores, 5 views at 640x480: 2 intra-op threads gained 1.2x, 2 view threads 1.6-1.8x)."""
    workers: int = 0
    """Views whose depth is computed concurrently, in threads (torch and OpenCV release the GIL; 0 = one per
    CPU core available to this process, default; 1 = serial). OpenCV's own threads are off meanwhile: its
    box filter ran slower threaded on these tensor shapes."""

    def __post_init__(self):
        bad = lambda f, why: InputError(f"MVSConfig: field '{f}' {why}")  # noqa: E731
        lo, hi = self.depth_range_m
        if not 0 < lo < hi:
            raise bad("depth_range_m", f"must be 0 < near < far, got {self.depth_range_m}")
        if self.window_px < 3 or self.window_px % 2 == 0:
            raise bad("window_px", f"must be odd and >= 3, got {self.window_px}")
        if self.best_k < 1 or self.match_neighbours < 1 or self.min_consistent_views < 1 or self.sweep_neighbours < 1:
            raise bad("best_k / match_neighbours / min_consistent_views / sweep_neighbours", "must be >= 1")
        if self.coarse_long_side_px < 32 or self.max_planes < 8:
            raise bad("coarse_long_side_px / max_planes", "must be >= 32 / >= 8")
        if any(a not in ("x", "y") for a in self.tilt_axes):
            raise bad("tilt_axes", f"must name 'x' and/or 'y', got {self.tilt_axes}")
        if self.workers < 0 or self.num_threads < 0:
            raise bad("workers / num_threads", "must be >= 0")
        if self.match_stride_px < 1 or self.max_matches_per_pair < 0:
            raise bad("match_stride_px / max_matches_per_pair", "must be >= 1 / >= 0")
        if self.matches not in ("depth", "flow"):
            raise bad("matches", f"must be 'depth' or 'flow', got {self.matches!r}")


@dataclass
class MVSResult:
    """Output of :func:`run_mvs_frontend`.

    depth: per view H x W verified depth, metres (0 = none); conf: per view C (0 = none).
    n_consistent: per view H x W count of agreeing neighbours.
    predictions, correspondences: the records the pipeline consumes.
    selection: the neighbour selection (with excluded pairs and reasons).
    diagnostics: {'views': [...], 'pairs': [...]} (JSON-ready, see :func:`mvs_report`).
    """

    depth: list
    conf: list
    n_consistent: list
    predictions: list
    correspondences: list
    selection: NeighbourSelection
    diagnostics: dict
    seconds: dict


# --------------------------------------------------------------------------- torch helpers
@contextmanager
def _threads(n: int, dev: torch.device):
    old, old_cv = torch.get_num_threads(), cv2.getNumThreads()
    if n > 0 and dev.type == "cpu":
        torch.set_num_threads(n)
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)
        cv2.setNumThreads(old_cv)


def _n_workers(config: MVSConfig, dev: torch.device) -> int:
    if dev.type != "cpu":
        return 1  # one device queue: threads would only interleave its kernels
    w = config.workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    return max(1, w)


def _device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise InputError(f"MVSConfig: field 'device' is {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"MVSConfig: device {name!r} requested but torch sees no CUDA device "
                         f"(torch {torch.__version__}); use --device cpu")
    return dev


def _box(x: torch.Tensor, r: int, inplace: bool = False) -> torch.Tensor:
    """Box mean over (2r+1)^2 of each B x h x w slice (edge-replicated); ``inplace`` overwrites x.

    On the CPU OpenCV's SIMD box filter on the tensor's shared memory, all slices in one call as one tall image
    (7x faster than torch's pooling, which dominated the run time; only the r rows at the top and bottom image
    border mix neighbouring slices); on CUDA a summed-area table."""
    k = 2 * r + 1
    if x.device.type == "cpu":
        B, h, w = x.shape
        a = x.contiguous().numpy().reshape(B * h, w)
        if inplace and x.is_contiguous():
            cv2.blur(a, (k, k), dst=a, borderType=cv2.BORDER_REPLICATE)
            return x
        return torch.from_numpy(cv2.blur(a, (k, k), borderType=cv2.BORDER_REPLICATE).reshape(B, h, w))
    y = F.pad(x[:, None], (r + 1, r, r + 1, r), mode="replicate")[:, 0]
    c = y.cumsum(2)
    c = c[:, :, k:] - c[:, :, :-k]
    c = c.cumsum(1)
    return (c[:, k:] - c[:, :-k]) / (k * k)


@dataclass
class _Level:
    """One pyramid level: grey images (torch, [0, 1]) and intrinsics of every view."""

    hw: tuple[int, int]
    grey: list
    K: list
    rays: torch.Tensor  # 3 x h x w homogeneous pixels (u, v, 1), shared by all views


def _pyramid(scene: Scene, config: MVSConfig, dev: torch.device) -> list[_Level]:
    H, W = scene.hw
    n = 0
    while max(H, W) / 2 ** (n + 1) >= config.coarse_long_side_px * 0.75:
        n += 1
    greys = [cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0 for v in scene.views]
    levels = []
    for s in range(n, -1, -1):
        h, w = int(round(H / 2 ** s)), int(round(W / 2 ** s))
        imgs = [g if s == 0 else cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA) for g in greys]
        Ks = [v.K if s == 0 else rescale_intrinsics(v.K, (W, H), (w, h)) for v in scene.views]
        vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                indexing="ij")
        rays = torch.stack([uu, vv, torch.ones_like(uu)]).to(dev)
        levels.append(_Level((h, w), [torch.from_numpy(im).to(dev) for im in imgs], Ks, rays))
    return levels


@dataclass
class _Warp:
    """Homogeneous source pixel of reference pixel p at inverse depth rho: A p + rho b (src = K_s (R K_r^-1 p + t rho)).

    ``Ax``/``Ay``/``Az`` and ``bn``: the same with the first two rows mapped to grid_sample's normalised
    coordinates, as contiguous planes and Python floats (scalar-tensor broadcasting made the grid the front
    end's most expensive step)."""

    Ap: torch.Tensor  # 3 x h x w
    b: torch.Tensor   # 3
    Ax: torch.Tensor  # h x w
    Ay: torch.Tensor  # h x w
    Az: torch.Tensor  # h x w
    bn: tuple         # 3 floats
    src: int
    src_hw: tuple
    A: np.ndarray     # 3 x 3, pixels (plane homographies, CPU maps)
    b_np: np.ndarray  # 3


@dataclass
class _Planes:
    """Plane hypotheses of the sweep: inverse depth ``rho_c[d] * fac(p)``, planes with one normal n, where
    ``fac(p) = n . K_r^-1 p / n_z``; ``n_row = n^T K_r^-1 / n_z`` gives each plane's homography
    ``A + rho_c b n_row`` (the source pixel of reference pixel p is ``A p + rho(p) b``)."""

    rho_c: torch.Tensor  # D
    fac: torch.Tensor    # h x w
    n_row: np.ndarray    # 3

    @property
    def shape(self):
        return (len(self.rho_c), *self.fac.shape)

    def __getitem__(self, sl: slice) -> "_Planes":
        return _Planes(self.rho_c[sl], self.fac, self.n_row)

    def dense(self) -> torch.Tensor:
        return self.rho_c[:, None, None] * self.fac[None]


def _warps(scene: Scene, lev: _Level, ref: int, nbrs, dev) -> list[_Warp]:
    out = []
    Kr_inv = np.linalg.inv(lev.K[ref])
    hs, ws = lev.hw
    # x_norm = (2 u + 1) / w - 1 (align_corners=False): a projective map of the homogeneous pixel.
    N = np.array([[2.0 / ws, 0, 1.0 / ws - 1], [0, 2.0 / hs, 1.0 / hs - 1], [0, 0, 1]])
    for j in nbrs:
        T = scene.views[j].T_cam_world @ scene.views[ref].T_world_cam  # ref camera -> src camera
        A = lev.K[j] @ T[:3, :3] @ Kr_inv
        b = lev.K[j] @ T[:3, 3]
        t = lambda M: torch.from_numpy(np.ascontiguousarray(M, dtype=np.float32)).to(dev)  # noqa: E731
        An = torch.einsum("ij,jhw->ihw", t(N @ A), lev.rays)
        out.append(_Warp(torch.einsum("ij,jhw->ihw", t(A), lev.rays), t(b), An[0].contiguous(), An[1].contiguous(),
                         An[2].contiguous(), tuple(float(x) for x in N @ b), j, lev.hw, A, b))
    return out


def _project(wp: _Warp, rho: torch.Tensor):
    """Source pixels (u, v) and validity (in front) of hypotheses rho (B x h x w)."""
    z = torch.addcmul(wp.Ap[2], rho, wp.b[2])
    front = z > 1e-9
    zs = z.clamp(min=1e-9)
    return torch.addcmul(wp.Ap[0], rho, wp.b[0]).div_(zs), torch.addcmul(wp.Ap[1], rho, wp.b[1]).div_(zs), front


def _warped(lev: _Level, wp: _Warp, rho: torch.Tensor):
    """Source image warped onto the reference grid under hypotheses rho (B x h x w), and validity."""
    return _warped_remap(lev, wp, rho) if rho.device.type == "cpu" else _warped_grid(lev, wp, rho)


def _warped_grid(lev: _Level, wp: _Warp, rho: torch.Tensor):
    """:func:`_warped` by torch's grid_sample (any device; used on CUDA)."""
    B, h, w = rho.shape
    bx, by, bz = wp.bn
    z = torch.mul(rho, bz).add_(wp.Az)
    ok = (z > 1e-9) & (rho > 0)
    zi = z.clamp_(min=1e-9).reciprocal_()
    # Written straight into grid_sample's interleaved layout (a stack of x and y costs a copy).
    grid = torch.empty((B, h, w, 2), device=rho.device)
    gx, gy = grid[..., 0], grid[..., 1]
    torch.mul(rho, bx, out=gx)
    gx.add_(wp.Ax).mul_(zi)
    torch.mul(rho, by, out=gy)
    gy.add_(wp.Ay).mul_(zi)
    # No inside test: grid_sample's zero padding gives a flat patch outside the image, whose NCC is 0 (cost 1).
    S = F.grid_sample(lev.grey[wp.src][None, None], grid.reshape(1, B * h, w, 2), mode="bilinear",
                      padding_mode="zeros", align_corners=False)
    return S.reshape(B, h, w), ok


def _warped_remap(lev: _Level, wp: _Warp, rho: torch.Tensor):
    """CPU version of :func:`_warped`: pixel maps in contiguous planes and OpenCV's SIMD remap (2.3x faster
    than the interleaved grid and grid_sample at 640x480; bilinear weights in 1/32 pixel, as every OpenCV warp)."""
    bx, by, bz = (float(x) for x in wp.b_np)
    z = torch.mul(rho, bz).add_(wp.Ap[2])
    ok = (z > 1e-9) & (rho > 0)
    zi = z.clamp_(min=1e-9).reciprocal_()
    mx = torch.mul(rho, bx).add_(wp.Ap[0]).mul_(zi).numpy()
    my = torch.mul(rho, by).add_(wp.Ap[1]).mul_(zi).numpy()
    src = lev.grey[wp.src].numpy()
    out = np.empty(rho.shape, np.float32)
    for d in range(rho.shape[0]):
        # No inside test: the zero border gives a flat patch outside the image, whose NCC is 0 (cost 1).
        cv2.remap(src, mx[d], my[d], cv2.INTER_LINEAR, dst=out[d], borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return torch.from_numpy(out), ok


def _warped_planes(lev: _Level, wp: _Warp, planes: _Planes):
    """Source image warped onto the reference grid by each plane's homography (OpenCV's SIMD warp: on the CPU
    3-4x faster than building a per-pixel grid for grid_sample), and validity (None = all valid)."""
    h, w = lev.hw
    src = lev.grey[wp.src].numpy()
    out = np.empty((len(planes.rho_c), h, w), np.float32)
    corners = np.array([[0, w - 1, 0, w - 1], [0, 0, h - 1, h - 1], [1, 1, 1, 1]], float)
    ok = None
    behind = bool((planes.fac <= 0).any())
    for d, rc in enumerate(planes.rho_c.tolist()):
        H = wp.A + rc * np.outer(wp.b_np, planes.n_row)
        cv2.warpPerspective(src, H, (w, h), dst=out[d], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # z of the source point is affine in p: positive at the 4 corners means positive everywhere.
        if behind or ((H[2] @ corners) <= 1e-9).any():
            if ok is None:
                ok = torch.ones(out.shape, dtype=torch.bool)
            z = H[2, 0] * lev.rays[0] + H[2, 1] * lev.rays[1] + H[2, 2]
            ok[d] = (z > 1e-9) & (planes.fac * rc > 0)
    return torch.from_numpy(out), ok


class _RefStats:
    """Window mean / std of the reference image at one level."""

    def __init__(self, I: torch.Tensor, r: int):
        self.I, self.r = I, r
        self.mu = _box(I[None], r)[0]
        self.var = torch.clamp(_box((I * I)[None], r)[0] - self.mu ** 2, min=0.0)
        self.sd = torch.sqrt(self.var)


def _ncc(lev: _Level, stats: _RefStats, wp: _Warp, rho: torch.Tensor) -> torch.Tensor:
    """Zero-mean NCC of the reference window against the warped source window (B x h x w); -1 where invalid.

    In place where possible: each B x h x w temporary is a fresh allocation otherwise."""
    if isinstance(rho, _Planes):
        S, ok = _warped_planes(lev, wp, rho) if rho.fac.device.type == "cpu" else _warped(lev, wp, rho.dense())
    else:
        S, ok = _warped(lev, wp, rho)
    r = stats.r
    cov = _box(S * stats.I, r, inplace=True)
    mu_S = _box(S, r)
    var_S = _box(S.mul_(S), r, inplace=True)
    cov.addcmul_(mu_S, stats.mu, value=-1.0)
    var_S.addcmul_(mu_S, mu_S, value=-1.0).clamp_(min=0.0).mul_(stats.var).add_(1e-8).rsqrt_()
    ncc = cov.mul_(var_S).clamp_(-1.0, 1.0)
    return ncc if ok is None else ncc.masked_fill_(~ok, -1.0)


def _costs(lev: _Level, stats: _RefStats, warps: list[_Warp], rho, best_k: int, chunk: int) -> torch.Tensor:
    """Aggregated cost (B x h x w): mean of the best_k smallest ``1 - NCC`` over the neighbours; invalid = 2.

    ``rho``: per-pixel hypotheses (B x h x w) or sweep planes (:class:`_Planes`), evaluated ``chunk`` at a
    time. The best k are kept by running elementwise max/min (k == n: a sum; k == n - 1: the sum less the
    worst), never by stacking the neighbours and calling topk, which took a quarter of the front end's time."""
    out = []
    n = len(warps)
    k = min(best_k, n)
    for s in range(0, rho.shape[0], chunk):
        rc = rho[s:s + chunk]
        if k >= n - 1:
            acc = worst = None
            for wp in warps:
                x = _ncc(lev, stats, wp, rc)
                if acc is None:
                    acc, worst = x.clone(), x
                else:
                    acc.add_(x)
                    worst = torch.minimum(worst, x)
            if k == n - 1:
                acc.sub_(worst)
        else:  # running sorted top k (slot 0 = best), by insertion
            top = []
            for wp in warps:
                x = _ncc(lev, stats, wp, rc)
                for q in range(len(top)):
                    hi = torch.maximum(top[q], x)
                    x = torch.minimum(top[q], x)
                    top[q] = hi
                if len(top) < k:
                    top.append(x)
            acc = top[0].clone()
            for t in top[1:]:
                acc.add_(t)
        out.append(acc.div_(-k).add_(1.0))
    return torch.cat(out)


def _pixel_rate(lev: _Level, warps: list[_Warp], rho: float) -> float:
    """Largest image motion in any neighbour per unit inverse depth near the reference image centre, pixels * m."""
    h, w = lev.hw
    best = 1e-6
    for wp in warps:
        Ap = wp.Ap[:, h // 4:3 * h // 4:max(1, h // 8), w // 4:3 * w // 4:max(1, w // 8)]
        sub = replace(wp, Ap=Ap)  # _project reads only Ap and b
        r = torch.full((1, *Ap.shape[1:]), rho, device=Ap.device)
        u0, v0, f0 = _project(sub, r)
        u1, v1, f1 = _project(sub, r * 1.01)
        d = torch.sqrt((u1 - u0) ** 2 + (v1 - v0) ** 2) / (0.01 * rho)
        d = d[f0 & f1]
        if d.numel():
            best = max(best, float(d.max()))
    return best


def _normals(config: MVSConfig) -> list[np.ndarray]:
    out = [np.array([0.0, 0.0, 1.0])]
    t = np.deg2rad(config.tilt_deg)
    if config.tilt_deg > 0:
        for ax in config.tilt_axes:
            for sgn in (1, -1):
                n = np.array([0.0, sgn * np.sin(t), np.cos(t)]) if ax == "x" else np.array([sgn * np.sin(t), 0.0, np.cos(t)])
                out.append(n)
    return out


def _parabola(cm: torch.Tensor, c0: torch.Tensor, cp: torch.Tensor) -> torch.Tensor:
    """Sub-step offset of the minimum of the parabola through (-1, cm), (0, c0), (1, cp), in [-0.5, 0.5]."""
    den = cm - 2 * c0 + cp
    off = torch.where(den > 1e-6, 0.5 * (cm - cp) / den.clamp(min=1e-6), torch.zeros_like(den))
    return off.clamp(-0.5, 0.5)


def _sweep(lev: _Level, stats: _RefStats, warps, ref: int, config: MVSConfig, dev, pool=None):
    """Coarse plane sweep -> (inverse depth h x w, best cost, uniqueness ratio, inverse-depth step).

    The normals' cost volumes are independent: ``pool`` (if given) computes them concurrently."""
    lo, hi = 1.0 / config.depth_range_m[1], 1.0 / config.depth_range_m[0]
    rate = _pixel_rate(lev, warps, float(np.sqrt(lo * hi)))
    D = int(np.clip(np.ceil((hi - lo) * rate / config.plane_step_px) + 1, 8, config.max_planes))
    rho_c = torch.linspace(lo, hi, D, device=dev)
    step = (hi - lo) / (D - 1)
    Kinv = torch.from_numpy(np.linalg.inv(lev.K[ref]).astype(np.float32)).to(dev)
    r = torch.einsum("ij,jhw->ihw", Kinv, lev.rays)  # rays with z = 1
    h, w = lev.hw
    best_c = torch.full((h, w), 3.0, device=dev)
    best_rho = torch.zeros((h, w), device=dev)
    best_rho_step = torch.full((h, w), step, device=dev)
    all_c, all_rho = [], []

    def one_normal(nrm):
        with torch.no_grad():  # grad mode is per thread
            nt = torch.from_numpy(nrm.astype(np.float32)).to(dev)
            fac = torch.einsum("i,ihw->hw", nt, r) / float(nrm[2])  # rho(p) = rho_c * n.r(p) / n_z
            planes = _Planes(rho_c, fac, nrm @ np.linalg.inv(lev.K[ref]) / float(nrm[2]))
            c = _costs(lev, stats, warps, planes, config.best_k, config.chunk_hypotheses)
            c0, k = torch.min(c, 0)  # one pass for value and index (argmin + gather took twice as long)
            cm = torch.gather(c, 0, (k - 1).clamp(min=0)[None])[0]
            cp = torch.gather(c, 0, (k + 1).clamp(max=D - 1)[None])[0]
            interior = (k > 0) & (k < D - 1)
            off = torch.where(interior, _parabola(cm, c0, cp), torch.zeros_like(c0))
            return c, planes.dense(), c0, (rho_c[k] + off * step) * fac, fac

    normals = _normals(config)
    for c, rho, c0, rho_k, fac in (pool.map(one_normal, normals) if pool is not None else map(one_normal, normals)):
        better = c0 < best_c
        best_c = torch.where(better, c0, best_c)
        best_rho = torch.where(better, rho_k, best_rho)
        best_rho_step = torch.where(better, step * fac.abs(), best_rho_step)
        all_c.append(c)
        all_rho.append(rho)
    # Uniqueness: best cost among hypotheses at a clearly different depth (any normal).
    gap = config.uniqueness_gap_steps * best_rho_step
    second = torch.full((h, w), 2.0, device=dev)
    for c, rho in zip(all_c, all_rho):
        far = (rho - best_rho[None]).abs() > gap[None]
        second = torch.minimum(second, torch.where(far, c, torch.full_like(c, 2.0)).min(0).values)
    ratio = best_c / second.clamp(min=1e-6)
    return best_rho, best_c, ratio, rate, step * rate


def _refine_level(lev: _Level, stats: _RefStats, warps, rho_up: torch.Tensor, rate: float, R: int,
                  config: MVSConfig):
    """Per-pixel search over +-R steps around the upsampled inverse depth (+ propagated neighbours' values)."""
    step = 1.0 / rate  # one pixel of motion in the widest neighbour at this level
    offs = torch.arange(-R, R + 1, device=rho_up.device, dtype=torch.float32)
    hyp = rho_up[None] + offs[:, None, None] * step
    c = _costs(lev, stats, warps, hyp, config.best_k, config.chunk_hypotheses)
    c0, k = torch.min(c, 0)
    cm = torch.gather(c, 0, (k - 1).clamp(min=0)[None])[0]
    cp = torch.gather(c, 0, (k + 1).clamp(max=2 * R)[None])[0]
    interior = (k > 0) & (k < 2 * R)
    off = torch.where(interior, _parabola(cm, c0, cp), torch.zeros_like(c0))
    best_rho = rho_up + (offs[k] + off) * step
    best_c = c0
    d = config.propagation_px
    if d > 0:
        P = F.pad(rho_up[None, None], (d, d, d, d), mode="replicate")[0, 0]
        h, w = rho_up.shape
        prop = torch.stack([P[0:h, d:d + w], P[2 * d:, d:d + w], P[d:d + h, 0:w], P[d:d + h, 2 * d:]])
        cprop = _costs(lev, stats, warps, prop, config.best_k, config.chunk_hypotheses)
        cpb, kp = torch.min(cprop, 0)
        take = cpb < best_c - 0.02  # clearly better: a depth edge the coarse level blurred
        best_rho = torch.where(take, torch.gather(prop, 0, kp[None])[0], best_rho)
        best_c = torch.where(take, cpb, best_c)
    return best_rho, best_c


def _upsample(x: torch.Tensor, hw, mode="bilinear") -> torch.Tensor:
    kw = {"align_corners": False} if mode == "bilinear" else {}
    return F.interpolate(x[None, None], size=hw, mode=mode, **kw)[0, 0]


def _depth_one_view(scene: Scene, levels: list[_Level], ref: int, nbrs, config: MVSConfig, dev, pool=None):
    """Inverse depth, aggregated NCC, uniqueness ratio and texture std of one reference view (input resolution)."""
    r = config.window_px // 2
    lev = levels[0]
    warps = _warps(scene, lev, ref, nbrs, dev)
    stats = _RefStats(lev.grey[ref], r)
    rho, cost, ratio, rate, step_px = _sweep(lev, stats, warps[:config.sweep_neighbours], ref, config, dev, pool)
    for lev_f in levels[1:]:
        scale = lev_f.hw[1] / lev.hw[1]
        rate *= scale
        # The coarser level's estimate is good to about half its step (parabola): search that, in finer pixels.
        R = max(config.search_radius, int(np.ceil(0.75 * step_px * scale)))
        lev = lev_f
        warps = _warps(scene, lev, ref, nbrs, dev)
        stats = _RefStats(lev.grey[ref], r)
        rho, cost = _refine_level(lev, stats, warps, _upsample(rho, lev.hw), rate, R, config)
        step_px = 1.0
    ratio = _upsample(ratio, lev.hw, mode="nearest")
    return rho, 1.0 - cost, ratio, stats.sd * 255.0


# --------------------------------------------------------------------------- consistency
def _consistency(scene: Scene, lev: _Level, i: int, j: int, rho_i: torch.Tensor, rho_j: torch.Tensor,
                 config: MVSConfig, dev):
    """(agrees h x w bool, source pixels u_j, v_j, j's depth brought back into camera i) of view i's depth
    against neighbour j's."""
    wp = _warps(scene, lev, i, [j], dev)[0]
    u, v, front = _project(wp, rho_i[None])
    u, v, front = u[0], v[0], front[0]
    hs, ws = lev.hw
    inside = front & (rho_i > 0) & (u >= 0) & (u <= ws - 1) & (v >= 0) & (v <= hs - 1)
    rho_j_at, uj, vj = _read_depth(rho_j, u, v, config.consistency_rel_depth)
    # Back from j: pixel (uj, vj) of j at inverse depth rho_j_at, in camera i.
    back = _warps(scene, lev, j, [i], dev)[0]
    A = torch.from_numpy(back.A.astype(np.float32)).to(dev)
    num = (torch.einsum("ij,jhw->ihw", A, torch.stack([uj, vj, torch.ones_like(uj)]))
           + rho_j_at[None] * back.b[:, None, None])
    z = num[2]
    zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    ui, vi = num[0] / zs, num[1] / zs
    h, w = lev.hw
    err = torch.sqrt((ui - lev.rays[0]) ** 2 + (vi - lev.rays[1]) ** 2)
    # z of the round-tripped point in camera i: (K_i^-1 num) z-component / rho_j_at = z / rho_j_at (K row 3 = e3).
    z_back = z / rho_j_at.clamp(min=1e-9)
    z_i = 1.0 / rho_i.clamp(min=1e-9)
    rel = (z_back - z_i).abs() / z_i
    ok = inside & (rho_j_at > 0) & (z > 0) & (err <= config.consistency_px) & (rel <= config.consistency_rel_depth)
    return ok, u, v, z_back


def _read_depth(rho: torch.Tensor, u: torch.Tensor, v: torch.Tensor, rel_tol: float):
    """rho at sub-pixel (u, v): bilinear where the 4 surrounding pixels all have a depth within ``rel_tol`` of
    each other (one surface), else the nearest pixel's (no blend across a depth edge). Returns the value and
    the position it belongs to: (u, v) for bilinear reads, the nearest pixel centre otherwise. A nearest read
    everywhere put the value of a point up to half a pixel away on the exact position: on a slanted table
    that is a millimetre of depth."""
    h, w = rho.shape
    u0 = torch.floor(u).clamp(0, w - 2)
    v0 = torch.floor(v).clamp(0, h - 2)
    a, b = (u - u0).clamp(0, 1), (v - v0).clamp(0, 1)
    x0, y0 = u0.long(), v0.long()
    r00, r01, r10, r11 = rho[y0, x0], rho[y0, x0 + 1], rho[y0 + 1, x0], rho[y0 + 1, x0 + 1]
    lo = torch.minimum(torch.minimum(r00, r01), torch.minimum(r10, r11))
    hi = torch.maximum(torch.maximum(r00, r01), torch.maximum(r10, r11))
    smooth = (lo > 0) & (hi - lo <= rel_tol * lo)
    bil = (1 - b) * ((1 - a) * r00 + a * r01) + b * ((1 - a) * r10 + a * r11)
    un, vn = torch.round(u).clamp(0, w - 1), torch.round(v).clamp(0, h - 1)
    near = rho[vn.long(), un.long()]
    return torch.where(smooth, bil, near), torch.where(smooth, u, un), torch.where(smooth, v, vn)


# --------------------------------------------------------------------------- records
def _fill_holes(z: np.ndarray, valid: np.ndarray, fallback: float) -> np.ndarray:
    if valid.all():
        return z
    if not valid.any():
        return np.full_like(z, fallback)
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return z[ri, ci]


def _budget(n: int, cap: int, i: int, j: int) -> np.ndarray:
    if cap <= 0 or n <= cap:
        return np.arange(n)
    return np.sort(np.random.default_rng([i, j, 15]).choice(n, cap, replace=False))


def run_mvs_frontend(scene: Scene, config: MVSConfig = MVSConfig(), progress=None) -> MVSResult:
    """Depth of every view from its neighbours, consistency-checked; predictions and correspondences.

    Raises DegenerateError naming every view left without a usable neighbour (and why)."""
    t_all = time.perf_counter()
    dev = _device(config.device)
    n = len(scene)
    sel = select_neighbours([v.T_world_cam for v in scene.views], [v.K for v in scene.views], scene.hw,
                            [v.name for v in scene.views], config.neighbours, config.depth_range_m)
    lonely = [k for k in range(n) if not sel.neighbours[k]]
    if lonely:
        why = "; ".join(r for i, j, r in sel.excluded if i in lonely or j in lonely)
        raise DegenerateError(f"mvs front end: view(s) {', '.join(scene.views[k].name for k in lonely)} have no "
                              f"usable neighbour (add views between them or relax NeighbourConfig): {why}")
    for i, j, r in sel.excluded:
        log.info("mvs: pair excluded: %s", r)
    seconds = {}
    with _threads(config.num_threads, dev), torch.no_grad():
        t = time.perf_counter()
        levels = _pyramid(scene, config, dev)
        lo, hi = 1.0 / config.depth_range_m[1], 1.0 / config.depth_range_m[0]

        workers = _n_workers(config, dev)
        sweeps = ThreadPoolExecutor(workers) if workers > 1 else None

        def one_view(i):
            with torch.no_grad():  # grad mode is per thread
                r_i, n_i, q_i, t_i = _depth_one_view(scene, levels, i, sel.neighbours[i], config, dev, sweeps)
            return torch.where((r_i >= lo) & (r_i <= hi), r_i, torch.zeros_like(r_i)), n_i, q_i, t_i

        # Views in concurrent threads, and their sweeps' normals in a second pool, so that the last views keep
        # every core busy. 2 cores, tabletop_box at 640x480, 5 views: 13.3 s serial, 8.0 s with views in
        # threads, 8.8 s with the second pool too; chunks of each cost volume in threads instead: 9.6 s.
        with ThreadPoolExecutor(workers) as pool, (sweeps or nullcontext()):
            done = pool.map(one_view, range(n))
            out = list(progress.iterate(done, "mvs view", n) if progress is not None else done)
            rho, ncc, ratio, tex = (list(x) for x in zip(*out))
            seconds["depth"] = time.perf_counter() - t
            t = time.perf_counter()
            lev = levels[-1]
            # Photometric gates first, so that the consistency check compares only credible depths.
            photo = [(rho[i] > 0) & (ncc[i] >= config.min_ncc) & (ratio[i] <= config.max_uniqueness_ratio)
                     & (tex[i] >= config.min_texture) for i in range(n)]
            rho_g = [torch.where(photo[i], rho[i], torch.zeros_like(rho[i])) for i in range(n)]
            pairs = [(i, j) for i in range(n) for j in sel.neighbours[i]]

            def check(ij):
                with torch.no_grad():
                    return _consistency(scene, lev, ij[0], ij[1], rho_g[ij[0]], rho_g[ij[1]], config, dev)

            agree, proj, back = {}, {}, {}
            for (i, j), (ok, u, v, zb) in zip(pairs, pool.map(check, pairs)):
                agree[(i, j)] = ok & photo[i]
                proj[(i, j)] = (u, v)
                back[(i, j)] = zb
            depth, conf, n_cons = [], [], []
            for i in range(n):
                cnt = sum(agree[(i, j)].int() for j in sel.neighbours[i])
                valid = photo[i] & (cnt >= config.min_consistent_views)
                ncc_term = ((ncc[i] - config.min_ncc) / (1 - config.min_ncc)).clamp(0, 1)
                uniq = ((config.max_uniqueness_ratio - ratio[i]) / (config.max_uniqueness_ratio - 0.5)).clamp(0, 1)
                agreement = (cnt.float() / min(2, len(sel.neighbours[i]))).clamp(max=1.0)
                # Geometric mean: a verified pixel weak in one term only keeps a usable confidence (> tau_C).
                q = (ncc_term * uniq * agreement).pow(1.0 / 3.0)
                C = torch.where(valid, 1.0 + (config.conf_max - 1.0) * q, torch.zeros_like(q))
                z = 1.0 / rho[i].clamp(min=1e-9)
                if config.average_agreeing:
                    num = z.clone()
                    for j in sel.neighbours[i]:
                        num += torch.where(agree[(i, j)], back[(i, j)], torch.zeros_like(z))
                    z = num / (1.0 + cnt.float())
                z = torch.where(valid, z, torch.zeros_like(q))
                depth.append(z.cpu().numpy().astype(np.float32))
                conf.append(C.cpu().numpy().astype(np.float32))
                n_cons.append(cnt.cpu().numpy().astype(np.int32))
                agree.update({(i, j): agree[(i, j)] & valid for j in sel.neighbours[i]})
            seconds["consistency"] = time.perf_counter() - t
            t = time.perf_counter()
            preds, corrs, pair_diag = _records(scene, sel, depth, conf, agree, proj, config, pool)
            seconds["records"] = time.perf_counter() - t
            if config.matches == "flow":
                t = time.perf_counter()
                corrs = _replace_with_flow_matches(scene, corrs, pair_diag, config, pool)
                seconds["flow_matches"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t_all
    views_diag = []
    for i, v in enumerate(scene.views):
        frac = float((depth[i] > 0).mean())
        d = {"view": v.name, "neighbours": [scene.views[j].name for j in sel.neighbours[i]],
             "depth_fraction": frac,
             "n_matches": int(sum(p["n_matches"] for p in pair_diag if p["views"][0] == v.name))}
        if frac < config.thin_support_fraction:
            d["warning"] = (f"view '{v.name}' is thinly supported: only {frac:.1%} of its pixels have a "
                            f"consistent depth (< {config.thin_support_fraction:.0%})")
            log.warning("mvs: %s", d["warning"])
        views_diag.append(d)
    diag = {"views": views_diag, "pairs": pair_diag}
    return MVSResult(depth, conf, n_cons, preds, corrs, sel, diag, seconds)


def _records(scene: Scene, sel: NeighbourSelection, depth, conf, agree, proj, config: MVSConfig, pool=None):
    """PairPrediction, Correspondences and diagnostics per ordered pair (pairs in ``pool``'s threads if given)."""
    n = len(scene)
    H, W = scene.hw
    grid = pixel_grid(H, W)
    run = pool.map if pool is not None else map

    def own(i):
        ok = depth[i] > 0
        fb = float(np.median(depth[i][ok])) if ok.any() else float(np.sqrt(np.prod(config.depth_range_m)))
        return backproject(grid, _fill_holes(depth[i], ok, fb).astype(np.float64), scene.views[i].K)

    X_own = list(run(own, range(n)))
    ordered = sorted({(i, j) for i in range(n) for j in sel.neighbours[i][:config.match_neighbours]}
                     | {(j, i) for i in range(n) for j in sel.neighbours[i][:config.match_neighbours]})
    s = config.match_stride_px

    def pair(ij):
        i, j = ij
        vi, vj = scene.views[i], scene.views[j]
        X_ij = transform(vi.T_cam_world @ vj.T_world_cam, X_own[j])
        C_ij = np.where(X_ij[..., 2] > 0, conf[j], 0.0)
        pred = PairPrediction(i, j, X_own[i], X_ij, conf[i], C_ij, conf[i], C_ij)
        if (i, j) in agree:
            ok = agree[(i, j)].cpu().numpy()
            u, v = (t.cpu().numpy() for t in proj[(i, j)])
        else:  # j does not list i as a neighbour: check i against j at the input resolution here
            ok, u, v = _agree_numpy(scene, i, j, depth, config)
        mask = np.zeros_like(ok)
        mask[::s, ::s] = ok[::s, ::s]
        vv, uu = np.nonzero(mask)
        keep = _budget(len(vv), config.max_matches_per_pair, i, j)
        vv, uu = vv[keep], uu[keep]
        uv_i = np.stack([uu, vv], -1).astype(np.float64)
        uv_j = np.stack([u[vv, uu], v[vv, uu]], -1).astype(np.float64)
        cj = conf[j][np.clip(np.rint(uv_j[:, 1]).astype(int), 0, H - 1), np.clip(np.rint(uv_j[:, 0]).astype(int), 0, W - 1)]
        cf = np.sqrt(conf[i][vv, uu] * cj)
        d = {"views": [vi.name, vj.name], "triangulation_angle_deg": float(sel.angle_deg[i, j]),
             "overlap": float(sel.overlap[i, j]), "n_matches": int(len(cf)), "agreeing_fraction": float(ok.mean())}
        return pred, Correspondences(i, j, uv_i, uv_j, cf), d

    out = list(run(pair, ordered))
    return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out]


def _replace_with_flow_matches(scene: Scene, depth_corrs, pair_diag, config: MVSConfig, pool=None):
    """``matches='flow'``: DIS-flow correspondences on every pair rectified stereo accepts; the depth-derived
    ones of a view only where it has no such pair. Updates ``pair_diag`` (matcher and count per pair)."""
    import itertools

    from mg_factor.frontends.stereo import StereoConfig, flow_correspondences

    scfg = StereoConfig(depth_range_m=config.depth_range_m, match_stride_px=config.match_stride_px,
                        max_matches_per_pair=config.max_matches_per_pair)
    pairs = list(itertools.combinations(range(len(scene)), 2))
    run = pool.map if pool is not None else map
    out, covered, reasons = [], set(), {}
    for (a, b), r in zip(pairs, run(lambda ab: flow_correspondences(scene, ab[0], ab[1], scfg), pairs)):
        if isinstance(r, str):
            reasons[(a, b)] = r
            continue
        out.extend(r)
        covered |= {a, b}
    kept = [c for c in depth_corrs if c.i not in covered or c.j not in covered]
    for d, c in zip(pair_diag, depth_corrs):
        if c.i in covered and c.j in covered:  # replaced: its count moves aside, so the pairs sum to the total
            d["matcher"], d["n_matches_from_depth"], d["n_matches"] = "replaced by flow", d["n_matches"], 0
        else:
            d["matcher"] = "depth"
    for c in out:
        pair_diag.append({"views": [scene.views[c.i].name, scene.views[c.j].name], "matcher": "flow",
                          "n_matches": int(len(c))})
    for (a, b), r in reasons.items():
        log.info("mvs: no flow matches for (%s, %s): %s", scene.views[a].name, scene.views[b].name, r)
    return out + kept


def _agree_numpy(scene: Scene, i: int, j: int, depth, config: MVSConfig):
    """Consistency of i's verified depth against j's when j is not one of i's neighbours (NumPy)."""
    vi, vj = scene.views[i], scene.views[j]
    H, W = scene.hw
    X = transform(vj.T_cam_world @ vi.T_world_cam, backproject(pixel_grid(H, W), depth[i].astype(np.float64), vi.K))
    z = X[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    u = vj.K[0, 0] * X[..., 0] / zs + vj.K[0, 1] * X[..., 1] / zs + vj.K[0, 2]
    v = vj.K[1, 1] * X[..., 1] / zs + vj.K[1, 2]
    inside = (depth[i] > 0) & (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    uu, vv = np.clip(np.rint(u).astype(int), 0, W - 1), np.clip(np.rint(v).astype(int), 0, H - 1)
    zj = depth[j][vv, uu].astype(np.float64)
    Xb = transform(vi.T_cam_world @ vj.T_world_cam, backproject(np.stack([uu, vv], -1).astype(np.float64), zj, vj.K))
    zb = Xb[..., 2]
    zbs = np.where(np.abs(zb) < 1e-9, 1e-9, zb)
    ub = vi.K[0, 0] * Xb[..., 0] / zbs + vi.K[0, 1] * Xb[..., 1] / zbs + vi.K[0, 2]
    vb = vi.K[1, 1] * Xb[..., 1] / zbs + vi.K[1, 2]
    g = pixel_grid(H, W)
    err = np.hypot(ub - g[..., 0], vb - g[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(zb - depth[i]) / np.where(depth[i] > 0, depth[i], 1.0)
    ok = inside & (zj > 0) & (err <= config.consistency_px) & (rel <= config.consistency_rel_depth)
    return ok, u, v


def mvs_depth_maps(scene: Scene, config: MVSConfig = MVSConfig()) -> list[np.ndarray]:
    """Verified depth of every view (0 = none), for evaluation and plots."""
    return run_mvs_frontend(scene, config).depth


def mvs_report(scene: Scene, res: MVSResult) -> dict:
    """JSON-ready summary of the front end for report.json."""
    name = lambda k: scene.views[k].name  # noqa: E731
    warnings = [v["warning"] for v in res.diagnostics["views"] if "warning" in v]
    return {"frontend": "mvs", "views": res.diagnostics["views"], "pairs": res.diagnostics["pairs"],
            "n_correspondences": int(sum(len(c) for c in res.correspondences)),
            "excluded_pairs": [{"views": [name(a), name(b)], "reason": r} for a, b, r in res.selection.excluded],
            "warnings": warnings, "seconds": res.seconds}


def add_scale_diagnostics(report: dict, scene: Scene, scale_result) -> None:
    """Add to a front-end report (``mvs_report``) the triangulated points scale recovery kept, per pair and
    per view, and a warning for every view that fewer than ``min_points`` of them support."""
    if scale_result is None:
        return
    name = lambda k: scene.views[k].name  # noqa: E731
    tri = {(name(i), name(j)): len(v[2]) for (i, j), v in scale_result.tri_depth.items()}
    for p in report.get("pairs", []):
        a, b = p["views"]
        p["n_triangulated"] = int(tri.get((a, b), tri.get((b, a), 0)))
    for k, v in enumerate(report.get("views", [])):
        v["n_triangulated"] = int(scale_result.n_points[k])
        v["scale"] = float(scale_result.scales[k])
        if scale_result.n_points[k] < 100:
            w = f"view '{v['view']}' is thinly supported: scale from only {scale_result.n_points[k]} triangulated points"
            v["warning"] = "; ".join(x for x in (v.get("warning"), w) if x)
            report.setdefault("warnings", []).append(w)
            log.warning("mvs: %s", w)
    report["scale_pairs"] = [[name(i), name(j)] for i, j in scale_result.pairs]
    report["scale_skipped_pairs"] = [[name(i), name(j), r] for i, j, r in scale_result.skipped_pairs]
