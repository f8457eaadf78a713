"""Grasp-aware fusion (paper §III-C, eq. 13-15): valid-pixel mask, unprojection, duplicate merging, radius filter.

``V_i = M_i & (C_hat_i > tau_C) & S_i``:

* ``M_i``: the pixel takes part in a (tau_Q-filtered) correspondence with some other view (rounded pixel;
  optionally dilated by ``match_dilate_px`` when the matcher queries a strided grid);
* ``C_hat_i > tau_C``: aggregated pointmap confidence;
* ``S_i``: segmentation, see ``FuseConfig.segmentation``.

V_i pixels of the refined depth are unprojected to the world frame. Several views (and neighbouring pixels of
one view) see the same surface, so points are merged on a ``merge_voxel_m`` grid: inside a voxel the position
and colour are averaged with inverse-variance weights (uniform when sigma is unknown), and the merged sigma is
combined as ``FuseConfig.sigma_merge`` says. Finally the radius outlier filter keeps points with at least
``n_min`` other points within ``radius_m`` (paper eq. 15; identical to Open3D's ``remove_radius_outlier``,
computed with a cell pre-pass and bounded k-NN queries because Open3D's version takes seconds on dense clouds).

Segmentation default ("auto"): foreground objects (``instance_ids > 0``) whenever every view carries instance
labels (synthetic scenes, GraspNet label images), otherwise everything. The paper removes the background with
MobileSAM because the grasp detector wants object points only; ground-truth cloud metrics
(``gt_cloud``) are computed under the same mask, so they measure exactly the geometry handed to the detector.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.errors import DegenerateError, InputError
from mg_factor.geometry import cell_keys, column_bounds
from mg_factor.types import Correspondences, DepthMaps, Scene, backproject, pixel_grid, transform

SEGMENTATION_MODES = ("auto", "objects", "all", "masks", "mobilesam")
SIGMA_MERGE_MODES = ("bound", "inverse_variance")


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class FuseConfig:
    """Fusion settings (paper defaults for GraspNet / synthetic; the real robot used r = 0.05, n_min = 300)."""

    tau_c: float = 3.0
    """Pointmap confidence threshold: keep pixels with C_hat > tau_c (paper: 3.0; 1.0 on the real robot)."""
    radius_m: float = 0.03
    """Radius r of the outlier filter, metres (paper: 0.03)."""
    n_min: int = 60
    """Minimum number of *other* points within ``radius_m`` for a point to survive (paper: 60). Counted on
    the unmerged observations of all views (``filter_before_merge``), like the paper's concatenated cloud.
    At 512x288 a surface 0.5 m away imaged per pixel gives ~2000 observations per view in a 3 cm disc, and
    even the 4 px matching grid ~150, so 60 removes isolated clusters and thin slivers only."""
    free_space_tol_m: float = 0.0
    """Drop the fused points that another view sees through by more than this, metres (0 = off, the
    default; ``mg_factor.geometry.seen_through``, 3 x 3 window): flying pixels, bled edges and heavy-tailed
    errors in front of a surface. The last step, on the merged points (on the unmerged observations, before
    the radius filter, smooth seed 0 gave Chamfer 1.76 mm instead of 1.69). Measured with 5 mm on the AB
    clouds of eight families, seeds 0-4, and on a real capture (docs/fusion.md); off by default: on the real
    capture it trades completeness for precision, and the figures pinned in the tests were measured without it."""
    merge_voxel_m: float = 0.002
    """Edge of the voxel grid on which duplicate observations of one surface are merged, metres (default
    0.002, about two pixel footprints at 512x288 and 0.5 m). 0 disables merging (plain concatenation)."""
    sigma_merge: str = "bound"
    """How the sigmas of the points merged into one voxel combine. 'bound' (default): sum_k w_k sigma_k, the
    exact standard deviation of the weighted mean when the errors are fully correlated and an upper bound
    for any correlation; per-pixel sigmas are marginals of one joint posterior, so the views' errors are
    correlated and the independent formula would double count evidence. 'inverse_variance':
    1 / sqrt(sum_k 1 / sigma_k^2), exact for independent errors."""
    filter_before_merge: bool = True
    """Run the radius filter on the unmerged observations (default True), so ``n_min`` counts unprojected
    pixels of all views as in the paper, independent of ``merge_voxel_m``; merging first would make a
    well-aligned (refined) cloud sparser than a misaligned one -- its duplicates collapse into fewer voxels --
    and the filter would then erode it more. False: merge, then filter the merged cloud."""
    match_dilate_px: int = 4
    """Dilate the correspondence mask M_i by this many pixels (square). Default 4 = the matcher's stride, so
    the strided grid covers its cells and the matched surface up to one grid step beyond its last match.
    The added pixels carry no refinement variable: the refinement propagates its (smooth) correction to
    them (``RefineConfig.propagate_px``, same default) and ``mg_factor.uncertainty`` gives them a sigma
    (those it could not correct keep Z_tilde and the sigma of an unrefined depth). When the depth has
    sigma maps, an added pixel without any estimate (sigma 0) is left out; depth without sigma maps (the
    unrefined cloud) keeps all added pixels. 0: only matched pixels (the paper's M_i). Measured on the demo
    (dense matcher, seeds 0-4, both presets): with 0 the refined cloud, whose views agree, covers no more
    of the surface than its grid and loses F-score at 5 mm to the misaligned unrefined cloud, whose depth
    errors scatter points into the gaps between grid samples (perfect depth at the same pixels covers less
    than the unrefined cloud does)."""
    segmentation: str = "auto"
    """S_i: 'auto' (default: 'objects' when every view has instance_ids, else 'all'), 'objects'
    (instance_ids > 0; the table is background), 'all' (no segmentation), 'masks' (user masks, see
    ``mask_dir``), 'mobilesam' (MobileSAM, needs the ``mobile_sam`` package and ``mobilesam_checkpoint``)."""
    mask_dir: Optional[str] = None
    """Folder of user masks for segmentation='masks': ``<view name>.png`` (non-zero = keep) or
    ``<view name>.npy`` (bool / int, H x W). Default None."""
    mobilesam_checkpoint: Optional[str] = None
    """Local MobileSAM ViT-T checkpoint (``mobile_sam.pt``) for segmentation='mobilesam'; never downloaded."""
    mobilesam_max_area: float = 0.2
    """MobileSAM: segments covering more than this fraction of the image are background (table, walls)."""
    min_depth_m: float = 1e-6
    """Pixels with depth at or below this are treated as 'no estimate', metres."""


# --------------------------------------------------------------------------- record
@dataclass(frozen=True)
class FusedCloud:
    """A fused point cloud with per-point uncertainty, in the world frame.

    Attributes:
        points: N x 3 float64 world coordinates, metres.
        colors: N x 3 uint8 RGB.
        sigma: N float64 standard deviation of the point along its viewing ray, metres (0 = unknown).
        view: N int32 index of the source view (the merged observation with the largest weight).
        pixel: N x 2 int32 (u, v) pixel of that observation in its source view.
        view_names: names of the views that ``view`` indexes (may be empty).
    """

    points: np.ndarray
    colors: np.ndarray
    sigma: np.ndarray
    view: np.ndarray
    pixel: np.ndarray
    view_names: tuple[str, ...] = ()

    def __post_init__(self):
        owner = "FusedCloud"
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"{owner}: field 'points' has shape {p.shape}, expected N x 3")
        n = p.shape[0]
        if not np.all(np.isfinite(p)):
            raise InputError(f"{owner}: field 'points' contains non-finite values")
        c = np.asarray(self.colors)
        if c.shape != (n, 3):
            raise InputError(f"{owner}: field 'colors' has shape {c.shape}, expected {n} x 3")
        s = np.asarray(self.sigma, dtype=np.float64)
        if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise InputError(f"{owner}: field 'sigma' must be {n} finite values >= 0 (got shape {s.shape})")
        v = np.asarray(self.view)
        if v.shape != (n,):
            raise InputError(f"{owner}: field 'view' has shape {v.shape}, expected ({n},)")
        px = np.asarray(self.pixel)
        if px.shape != (n, 2):
            raise InputError(f"{owner}: field 'pixel' has shape {px.shape}, expected {n} x 2")
        names = tuple(str(x) for x in self.view_names)
        if names and n and (v.min() < 0 or v.max() >= len(names)):
            raise InputError(f"{owner}: field 'view' indexes {int(v.max()) + 1} views but view_names has {len(names)}")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "colors", np.clip(c, 0, 255).astype(np.uint8))
        object.__setattr__(self, "sigma", s)
        object.__setattr__(self, "view", v.astype(np.int32))
        object.__setattr__(self, "pixel", px.astype(np.int32))
        object.__setattr__(self, "view_names", names)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, mask: np.ndarray) -> "FusedCloud":
        """The points selected by a boolean mask or an index array."""
        mask = np.asarray(mask)
        if mask.dtype == bool and mask.shape != (len(self),):
            raise InputError(f"FusedCloud.subset: mask has shape {mask.shape}, expected ({len(self)},)")
        idx = np.flatnonzero(mask) if mask.dtype == bool else mask
        # a subset of a checked cloud is valid: skip __post_init__ (its checks cost ~10 ms per 10^5 points)
        out = object.__new__(FusedCloud)
        for name in ("points", "colors", "sigma", "view", "pixel"):
            object.__setattr__(out, name, getattr(self, name)[idx])
        object.__setattr__(out, "view_names", self.view_names)
        return out


def _check_config(c: FuseConfig) -> None:
    if c.segmentation not in SEGMENTATION_MODES:
        raise InputError(f"FuseConfig.segmentation is '{c.segmentation}', choose from {SEGMENTATION_MODES}")
    if c.sigma_merge not in SIGMA_MERGE_MODES:
        raise InputError(f"FuseConfig.sigma_merge is '{c.sigma_merge}', choose from {SIGMA_MERGE_MODES}")
    if not c.radius_m > 0:
        raise InputError(f"FuseConfig.radius_m must be > 0, got {c.radius_m}")
    if c.n_min < 0 or c.merge_voxel_m < 0 or c.match_dilate_px < 0 or not c.free_space_tol_m >= 0:
        raise InputError("FuseConfig: n_min, merge_voxel_m, match_dilate_px and free_space_tol_m must be >= 0")


# --------------------------------------------------------------------------- masks
def correspondence_masks(matches: Sequence[Correspondences], n_views: int, hw: tuple[int, int],
                         dilate_px: int = 0) -> list[np.ndarray]:
    """M_i: pixels (rounded) that take part in at least one correspondence, per view (paper eq. 13)."""
    H, W = hw
    masks = [np.zeros((H, W), bool) for _ in range(n_views)]
    for m in matches:
        for k, uv in ((m.i, m.uv_i), (m.j, m.uv_j)):
            if not 0 <= k < n_views:
                raise InputError(f"correspondences ({m.i}, {m.j}): view index {k} outside the scene's {n_views} views")
            u = np.rint(uv[:, 0]).astype(np.int64)
            v = np.rint(uv[:, 1]).astype(np.int64)
            ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            masks[k][v[ok], u[ok]] = True
    if dilate_px > 0:
        import cv2

        kernel = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)
        masks = [cv2.dilate(m.astype(np.uint8), kernel).astype(bool) for m in masks]
    return masks


def resolve_segmentation(scene: Scene, config: FuseConfig) -> str:
    """The segmentation mode actually used ('auto' resolved against the scene's labels)."""
    if config.segmentation != "auto":
        return config.segmentation
    return "objects" if all(v.instance_ids is not None for v in scene.views) else "all"


def load_masks(folder, scene: Scene) -> list[np.ndarray]:
    """User masks ``<folder>/<view name>.png|.npy`` (non-zero = keep), one per view, checked against the views."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"mask folder '{folder}' does not exist")
    out = []
    for v in scene.views:
        npy, png = folder / f"{v.name}.npy", folder / f"{v.name}.png"
        if npy.exists():
            m = np.load(npy, allow_pickle=False)
            path = npy
        elif png.exists():
            import cv2

            m = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            if m is None:
                raise InputError(f"mask '{png}' could not be read as an image")
            m = m if m.ndim == 2 else m[..., :3].max(axis=-1)
            path = png
        else:
            raise InputError(f"no mask for view '{v.name}' in '{folder}' (expected {v.name}.png or {v.name}.npy)")
        if m.shape != v.hw:
            raise InputError(f"mask '{path}' is {m.shape}, view '{v.name}' is {v.hw}")
        out.append(np.asarray(m) != 0)
    return out


def mobilesam_masks(scene: Scene, checkpoint: Optional[str], max_area: float = 0.2) -> list[np.ndarray]:
    """Foreground masks from MobileSAM's automatic mask generator (optional; never downloads weights).

    Segments larger than ``max_area`` of the image are treated as background (table, walls); the union of
    the rest is the foreground.
    """
    try:
        from mobile_sam import SamAutomaticMaskGenerator, sam_model_registry  # type: ignore
    except ImportError as e:
        raise InputError("segmentation='mobilesam' needs the optional 'mobile_sam' package "
                         "(pip install git+https://github.com/ChaoningZhang/MobileSAM) and a local checkpoint; "
                         "use segmentation='objects', 'masks' or 'all' otherwise") from e
    if not checkpoint or not Path(checkpoint).is_file():
        raise InputError(f"segmentation='mobilesam': checkpoint '{checkpoint}' is not a local file "
                         "(mg-factor never downloads weights; pass FuseConfig.mobilesam_checkpoint)")
    model = sam_model_registry["vit_t"](checkpoint=str(checkpoint))
    model.eval()
    gen = SamAutomaticMaskGenerator(model)
    out = []
    for v in scene.views:
        H, W = v.hw
        fg = np.zeros((H, W), bool)
        for seg in gen.generate(v.rgb):
            if seg["area"] <= max_area * H * W:
                fg |= seg["segmentation"].astype(bool)
        out.append(fg)
    return out


def segmentation_masks(scene: Scene, config: FuseConfig = FuseConfig(),
                       masks: Optional[Sequence[np.ndarray]] = None) -> list[np.ndarray]:
    """S_i per view. ``masks`` (H x W each, non-zero = keep) overrides the configured mode."""
    if masks is not None:
        masks = list(masks)
        if len(masks) != len(scene):
            raise InputError(f"segmentation masks: got {len(masks)} masks for {len(scene)} views")
        for v, m in zip(scene.views, masks):
            if np.shape(m) != v.hw:
                raise InputError(f"segmentation mask of view '{v.name}' is {np.shape(m)}, expected {v.hw}")
        return [np.asarray(m) != 0 for m in masks]
    mode = resolve_segmentation(scene, config)
    if mode == "all":
        return [np.ones(v.hw, bool) for v in scene.views]
    if mode == "objects":
        missing = [v.name for v in scene.views if v.instance_ids is None]
        if missing:
            raise InputError(f"segmentation='objects' needs instance_ids, missing in views {missing}; "
                             "use 'masks', 'mobilesam' or 'all'")
        return [v.instance_ids > 0 for v in scene.views]
    if mode == "masks":
        if config.mask_dir is None:
            raise InputError("segmentation='masks' needs FuseConfig.mask_dir")
        return load_masks(config.mask_dir, scene)
    return mobilesam_masks(scene, config.mobilesam_checkpoint, config.mobilesam_max_area)


def valid_masks(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences],
                config: FuseConfig = FuseConfig(), seg: Optional[Sequence[np.ndarray]] = None) -> list[np.ndarray]:
    """V_i = M_i & (C_hat_i > tau_C) & S_i & (depth > 0), per view (paper eq. 14).

    With ``match_dilate_px`` > 0 and sigma maps, dilated pixels need sigma > 0 (see ``FuseConfig``)."""
    _check_config(config)
    _check_inputs(scene, depth)
    M = correspondence_masks(matches, len(scene), scene.hw, config.match_dilate_px)
    if config.match_dilate_px > 0 and depth.sigma is not None:
        M0 = correspondence_masks(matches, len(scene), scene.hw, 0)
        M = [m0 | (m & (np.asarray(depth.sigma[k]) > 0)) for k, (m0, m) in enumerate(zip(M0, M))]
    S = segmentation_masks(scene, config, seg)
    return [M[k] & (depth.conf[k] > config.tau_c) & S[k] & (depth.depth[k] > config.min_depth_m)
            for k in range(len(scene))]


def _check_inputs(scene: Scene, depth: DepthMaps) -> None:
    if len(depth) != len(scene):
        raise InputError(f"fusion: {len(depth)} depth maps for {len(scene)} views of scene '{scene.name}'")
    for k, v in enumerate(scene.views):
        if depth.depth[k].shape != v.hw:
            raise InputError(f"fusion: depth map of view '{v.name}' is {depth.depth[k].shape}, image is {v.hw}")
        if depth.sigma is not None:
            s = np.asarray(depth.sigma[k])
            if s.shape != v.hw or not np.all(np.isfinite(s)) or np.any(s < 0):
                raise InputError(f"fusion: sigma map of view '{v.name}' must be {v.hw}, finite and >= 0")


# --------------------------------------------------------------------------- unprojection and merging
def unproject_views(scene: Scene, depth: DepthMaps, masks: Sequence[np.ndarray]) -> FusedCloud:
    """Unproject the masked pixels of every view into one (unmerged, unfiltered) world-frame cloud."""
    pts, cols, sig, view, pix = [], [], [], [], []
    grid = pixel_grid(*scene.hw)
    for k, v in enumerate(scene.views):
        m = np.asarray(masks[k], bool) & (depth.depth[k] > 0)
        uv = grid[m]
        z = depth.depth[k][m].astype(np.float64)
        pts.append(transform(v.T_world_cam, backproject(uv, z, v.K)))
        cols.append(v.rgb[m])
        sig.append(np.asarray(depth.sigma[k], np.float64)[m] if depth.sigma is not None else np.zeros(len(z)))
        view.append(np.full(len(z), k, np.int32))
        pix.append(uv.astype(np.int32))
    return FusedCloud(np.concatenate(pts), np.concatenate(cols), np.concatenate(sig), np.concatenate(view),
                      np.concatenate(pix), tuple(v.name for v in scene.views))


def merge_duplicates(cloud: FusedCloud, voxel_m: float, sigma_merge: str = "bound") -> FusedCloud:
    """Merge all points falling into one voxel of edge ``voxel_m``.

    Weights: inverse variance when every point of the voxel has a known sigma (> 0), otherwise uniform.
    Position and colour are weighted means; sigma is combined per ``sigma_merge`` (see ``FuseConfig``);
    view and pixel come from the point with the largest weight (ties: the first). Open3D's
    ``voxel_down_sample`` averages only positions and colours, so the grouping is done here with numpy.
    """
    n = len(cloud)
    if voxel_m <= 0 or n == 0:
        return cloud
    lin = cell_keys(cloud.points, voxel_m)
    order = np.argsort(lin, kind="stable")
    lin_s = lin[order]
    starts = np.flatnonzero(np.r_[True, lin_s[1:] != lin_s[:-1]])
    group = np.empty(n, np.int64)
    group[order] = np.cumsum(np.r_[True, lin_s[1:] != lin_s[:-1]]) - 1
    G = len(starts)

    s = cloud.sigma
    known = s > 0
    all_known = np.bincount(group, weights=(~known).astype(float), minlength=G) == 0
    w_raw = np.where(all_known[group], 1.0 / np.where(known, s, 1.0) ** 2, 1.0)
    w = w_raw / np.bincount(group, weights=w_raw, minlength=G)[group]

    def wsum(x):
        return np.bincount(group, weights=w * x, minlength=G)

    points = np.stack([wsum(cloud.points[:, a]) for a in range(3)], axis=1)
    colors = np.stack([wsum(cloud.colors[:, a].astype(float)) for a in range(3)], axis=1)
    if sigma_merge == "inverse_variance":
        sigma = np.sqrt(wsum(w * s ** 2))          # = 1 / sqrt(sum 1/sigma^2) for inverse-variance weights
    else:
        sigma = wsum(s)
    # Unknown sigma anywhere in a voxel makes the merged sigma unknown (0) rather than falsely small.
    sigma = np.where(all_known, sigma, 0.0)

    # Representative observation: largest weight in the group, ties to the lowest index (``order`` lists each
    # group's points by index: a stable sort), as a segment maximum instead of a lexsort (4x faster)
    w_s = w[order]
    at_max = w_s == np.maximum.reduceat(w_s, starts)[group[order]]
    pos = np.flatnonzero(at_max)
    rep = order[pos[np.r_[True, group[order][pos[1:]] != group[order][pos[:-1]]]]]
    if len(rep) != G:                              # NaN weights: no maximum to match
        rep_order = np.lexsort((-w, group))
        rep = rep_order[np.flatnonzero(np.r_[True, group[rep_order][1:] != group[rep_order][:-1]])]
    return FusedCloud(points, np.rint(colors).astype(np.uint8), sigma, cloud.view[rep], cloud.pixel[rep],
                      cloud.view_names)


def radius_outlier_mask(points: np.ndarray, radius_m: float, n_min: int) -> np.ndarray:
    """True for points with at least ``n_min`` *other* points within ``radius_m`` (paper eq. 15).

    Same result as Open3D's ``remove_radius_outlier(nb_points=n_min, radius=radius_m)`` (which counts the
    point itself and keeps counts > nb_points), but fast on dense clouds, where Open3D enumerates every
    neighbour (~700 per point at 2 mm spacing: ~3 s for 30k points on 2 cores): points whose grid cell of
    edge r / sqrt(3) (diagonal r) holds more than n_min points pass at once; the rest scan the 27 cells of
    edge r around them until n_min + 1 are found (``_has_neighbours``; on the demo scene 4.5k of 196k points,
    where a cKDTree over the cloud took 130 ms).
    """
    n = len(points)
    if n_min <= 0 or n == 0:
        return np.ones(n, bool)
    _, inv, cnt = np.unique(cell_keys(points, radius_m / np.sqrt(3.0)), return_inverse=True, return_counts=True)
    keep = cnt[inv.reshape(-1)] >= n_min + 1
    rest = np.flatnonzero(~keep)
    if len(rest) and n > n_min:
        keep[rest] = _has_neighbours(points, rest, radius_m, n_min + 1)
    return keep


def _has_neighbours(points: np.ndarray, idx: np.ndarray, radius_m: float, need: int) -> np.ndarray:
    """Whether at least ``need`` points (itself included) lie within ``radius_m`` of each ``points[idx]``: a
    compiled scan of the 27 grid cells of edge ``radius_m`` around it (``kernels.has_neighbours``), or the
    (``need``)-th nearest neighbour in a cKDTree when the grid's keys would overflow (absurd extents)."""
    P = np.ascontiguousarray(points, np.float64)
    origin = column_bounds(P)[0]
    ijk = np.floor((P - origin) / radius_m).astype(np.int64)
    dims = column_bounds(ijk)[1] + 1
    if float(np.prod(dims.astype(float))) >= 2.0 ** 62:
        from scipy.spatial import cKDTree
        d, _ = cKDTree(P).query(P[idx], k=[need], distance_upper_bound=radius_m, workers=-1)
        return np.isfinite(d[:, 0])
    from mg_factor.kernels import NEAR_FIRST_OFFSETS, has_neighbours
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    out = np.zeros(len(idx), bool)
    has_neighbours(np.ascontiguousarray(P[order]), np.ascontiguousarray(P[idx]), np.ascontiguousarray(ijk[idx]),
                   np.asarray(origin, np.float64), dims.astype(np.int64), key[order], float(radius_m), int(need),
                   NEAR_FIRST_OFFSETS, out)
    return out


def radius_filter(cloud: FusedCloud, radius_m: float, n_min: int) -> FusedCloud:
    """Keep points with at least ``n_min`` other points within ``radius_m`` (see ``radius_outlier_mask``)."""
    if n_min <= 0 or len(cloud) == 0:
        return cloud
    return cloud.subset(radius_outlier_mask(cloud.points, radius_m, n_min))


# --------------------------------------------------------------------------- entry points
def fuse(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences],
         config: FuseConfig = FuseConfig(), seg: Optional[Sequence[np.ndarray]] = None) -> FusedCloud:
    """Fuse the views' depth (refined Z* or any other DepthMaps) into one filtered world-frame cloud.

    Args:
        scene: the views (poses, intrinsics, colours, optional instance labels).
        depth: per-view depth in metres, ``conf`` = C_hat, optional ``sigma`` (m along the ray, 0 = unknown).
        matches: tau_Q-filtered correspondences (define M_i).
        config: fusion settings.
        seg: optional per-view segmentation masks overriding ``config.segmentation``.
    Raises:
        DegenerateError: when no pixel passes V_i.
    """
    V = valid_masks(scene, depth, matches, config, seg)
    n_valid = int(sum(m.sum() for m in V))
    if n_valid == 0:
        raise DegenerateError(f"scene '{scene.name}': no pixel passes the fusion mask V_i (matched, C_hat > "
                              f"tau_C = {config.tau_c}, segmentation '{resolve_segmentation(scene, config)}')")
    cloud = unproject_views(scene, depth, V)
    if config.filter_before_merge:
        cloud = radius_filter(cloud, config.radius_m, config.n_min)
        cloud = merge_duplicates(cloud, config.merge_voxel_m, config.sigma_merge)
    else:
        cloud = radius_filter(merge_duplicates(cloud, config.merge_voxel_m, config.sigma_merge), config.radius_m,
                              config.n_min)
    if config.free_space_tol_m > 0:
        from mg_factor.geometry import seen_through

        seen = seen_through(cloud.points, depth.depth, [v.K for v in scene.views],
                            [v.T_world_cam for v in scene.views], config.free_space_tol_m)
        cloud = cloud.subset(seen == 0)
    return cloud


GT_VOXEL_M = 0.002
"""Voxel on which ``gt_cloud`` merges the reference points (fixed, so metrics compare across fusion settings)."""


def gt_cloud(scene: Scene, config: FuseConfig = FuseConfig(), seg: Optional[Sequence[np.ndarray]] = None,
             require_exact: bool = False, voxel_m: float = GT_VOXEL_M) -> np.ndarray:
    """Reference cloud (N x 3, world): every view's reference depth under the same S_i, merged on a voxel.

    Uses ``View.depth`` (exact on synthetic scenes; sensor depth elsewhere unless ``require_exact``).
    No correspondence/confidence mask and no radius filter: the reference is the whole segmented surface
    seen by the views, so completeness measures what the fusion recovered of it. Merging on ``voxel_m``
    (default 2 mm, independent of the fusion's own voxel) makes the reference uniform per surface area
    rather than per pixel, so close, densely imaged surfaces do not dominate the metrics.
    """
    _check_config(config)
    missing = [v.name for v in scene.views if v.depth is None or (require_exact and not v.depth_is_exact)]
    if missing:
        raise InputError(f"gt_cloud: views {missing} have no {'exact ' if require_exact else ''}reference depth")
    S = segmentation_masks(scene, config, seg)
    ref = DepthMaps(tuple(v.depth for v in scene.views), tuple(np.ones(v.hw, np.float32) for v in scene.views))
    cloud = unproject_views(scene, ref, [S[k] & (v.depth > config.min_depth_m) for k, v in enumerate(scene.views)])
    return merge_duplicates(cloud, voxel_m).points
