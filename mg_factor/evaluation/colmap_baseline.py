"""COLMAP baselines on the same posed views as mg-factor, scored with the same cloud metrics.

* ``colmap_sparse`` (CPU): SIFT extraction, exhaustive matching with COLMAP's geometric verification, and
  triangulation with the known poses held fixed (``pycolmap.triangulate_points``, COLMAP's
  ``point_triangulator``: poses and intrinsics constant, only points are estimated and bundle-adjusted).
  Two-view tracks are kept, because with 2-5 views they are most of what there is.
* ``colmap_dense`` (needs CUDA): COLMAP's standard route on top of the sparse result,
  ``undistort_images`` -> ``patch_match_stereo`` (geometric consistency) -> ``stereo_fusion``.
  Without a CUDA build of pycolmap (``pycolmap.has_cuda``) it is skipped with the reason recorded.

Scoring (:func:`score_cloud`) uses :func:`mg_factor.evaluation.cloud_metrics.cloud_metrics` against
:func:`mg_factor.fuse.gt_cloud`, i.e. the same reference (exact or sensor depth under the same
segmentation S_i) as our fused cloud. COLMAP knows nothing of S_i, so its points are first restricted to
the segment: a sparse point is kept when one of its observations (keypoint pixels) lies in S_i of that
view; a dense point when its projection into one of the views that fused it does.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pycolmap

from mg_factor.errors import DegenerateError, InputError
from mg_factor.io import colmap as cio
from mg_factor.progress import Progress
from mg_factor.types import Scene, project, transform


@dataclass(frozen=True)
class SparseBaselineConfig:
    """COLMAP sparse baseline (SIFT + matching + fixed-pose triangulation)."""

    max_num_features: int = 8192
    """SIFT features per image (COLMAP default 8192)."""
    max_ratio: float = 0.8
    """Lowe ratio test for SIFT matching (COLMAP default 0.8)."""
    min_num_inliers: int = 15
    """Geometric verification: pairs with fewer inlier matches are dropped (COLMAP default 15)."""
    min_triangulation_angle_deg: float = 1.5
    """Smallest ray angle at which a point is triangulated, degrees (COLMAP default 1.5)."""
    max_reprojection_error_px: float = 4.0
    """Reprojection error for merging / completing / keeping tracks, pixels (COLMAP default 4)."""
    ignore_two_view_tracks: bool = False
    """COLMAP's default True drops points seen by two images only; with 2-5 views that is most of them (default False)."""
    num_threads: int = -1
    """Threads for extraction and matching, -1 = all cores (default -1)."""


@dataclass(frozen=True)
class DenseBaselineConfig:
    """COLMAP dense baseline (PatchMatch stereo + fusion; needs pycolmap built with CUDA)."""

    max_image_size: int = -1
    """Longest image side PatchMatch works at, pixels, -1 = full size (default -1)."""
    window_radius: int = 5
    """PatchMatch window radius, pixels (COLMAP default 5)."""
    num_iterations: int = 5
    """PatchMatch iterations (COLMAP default 5)."""
    geom_consistency: bool = True
    """Geometric-consistency pass; fusion then reads the 'geometric' maps (COLMAP default True)."""
    fusion: cio.FusionConfig = field(default_factory=lambda: cio.FusionConfig(min_num_pixels=3))
    """Fusion gates; COLMAP's default needs 5 pixels per point, 3 suits 3-9 views (default min_num_pixels=3)."""


@dataclass(frozen=True)
class BaselineCloud:
    """A COLMAP baseline's point cloud with per-point observations (for segmentation) and timings.

    Attributes:
        method: 'colmap_sparse' or 'colmap_dense'.
        points: N x 3 world points, metres.
        colors: N x 3 uint8 RGB.
        obs_point, obs_view, obs_uv: flat observation lists: point index, view index (scene order),
            pixel (u, v) in our convention (centre of the top-left pixel at (0, 0)).
        timings: seconds per stage (extraction, matching, triangulation, [undistortion, patch_match, fusion]).
        stats: counts (keypoints, verified pairs, inlier matches, ...).
        skipped: empty when the baseline ran, else why it did not.
    """

    method: str
    points: np.ndarray
    colors: np.ndarray
    obs_point: np.ndarray
    obs_view: np.ndarray
    obs_uv: np.ndarray
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    skipped: str = ""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def runtime_s(self) -> float:
        return float(sum(self.timings.values()))

    def subset(self, keep: np.ndarray) -> "BaselineCloud":
        keep = np.asarray(keep, bool)
        new_idx = np.cumsum(keep) - 1
        ko = keep[self.obs_point]
        return BaselineCloud(self.method, self.points[keep], self.colors[keep], new_idx[self.obs_point[ko]],
                             self.obs_view[ko], self.obs_uv[ko], dict(self.timings), dict(self.stats), self.skipped)


def _empty(method: str, reason: str) -> BaselineCloud:
    z = np.zeros((0, 3))
    return BaselineCloud(method, z, np.zeros((0, 3), np.uint8), np.zeros(0, int), np.zeros(0, int),
                         np.zeros((0, 2)), skipped=reason)


@contextmanager
def _work_dir(work_dir):
    if work_dir is not None:
        p = Path(work_dir)
        p.mkdir(parents=True, exist_ok=True)
        yield p
        return
    tmp = Path(tempfile.mkdtemp(prefix="mgf_colmap_"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def _timed(timings: dict, name: str, progress: Progress):
    progress.log(f"colmap: {name} ...")
    t = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t


# --------------------------------------------------------------------------- sparse
def _extract_and_match(scene: Scene, work: Path, config: SparseBaselineConfig, timings: dict,
                       progress: Progress) -> tuple[Path, list[str]]:
    names = cio.write_images(scene, work / "images")
    db = work / "database.db"
    if db.exists():
        db.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = config.num_threads
    extraction.sift.max_num_features = config.max_num_features
    with _timed(timings, "extraction", progress), cio.quiet_colmap():
        pycolmap.extract_features(db, work / "images", image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    # The known intrinsics replace COLMAP's guess before matching, so verification uses the true cameras.
    by_name = {n: v for n, v in zip(names, scene.views)}
    database = pycolmap.Database.open(db)
    try:
        for im in database.read_all_images():
            v = by_name[im.name]
            cam = cio.camera_from_K(v.K, v.hw, im.camera_id, cio.SFM)
            cam.has_prior_focal_length = True
            database.update_camera(cam)
    finally:
        database.close()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    matching.sift.max_ratio = config.max_ratio
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = config.min_num_inliers
    with _timed(timings, "matching", progress), cio.quiet_colmap():
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    return db, names


def _known_pose_reconstruction(scene: Scene, db: Path, names: Sequence[str]) -> tuple[pycolmap.Reconstruction, dict]:
    """Reconstruction with the database's camera / image ids, our K (SfM convention) and poses."""
    by_name = {n: (k, v) for k, (n, v) in enumerate(zip(names, scene.views))}
    rec = pycolmap.Reconstruction()
    id_to_view = {}
    database = pycolmap.Database.open(db)
    try:
        for im in database.read_all_images():
            k, v = by_name[im.name]
            rec.add_camera_with_trivial_rig(database.read_camera(im.camera_id))
            image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
            rec.add_image_with_trivial_frame(image, cio.rigid_from_T(v.T_cam_world))
            id_to_view[im.image_id] = k
    finally:
        database.close()
    return rec, id_to_view


def _database_stats(db: Path) -> dict:
    database = pycolmap.Database.open(db)
    try:
        n_kp = [database.num_keypoints_for_image(im.image_id) for im in database.read_all_images()]
        return {"keypoints_per_view": n_kp, "verified_pairs": int(database.num_verified_image_pairs()),
                "inlier_matches": int(database.num_inlier_matches())}
    finally:
        database.close()


def _cloud_from_reconstruction(method: str, rec: pycolmap.Reconstruction, id_to_view: dict,
                               timings: dict, stats: dict) -> BaselineCloud:
    ids = sorted(rec.points3D.keys())
    pts = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    cols = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    op, ov, ouv = [], [], []
    for k, pid in enumerate(ids):
        for el in rec.points3D[pid].track.elements:
            im = rec.image(el.image_id)
            op.append(k)
            ov.append(id_to_view[el.image_id])
            ouv.append(np.asarray(im.points2D[el.point2D_idx].xy) - 0.5)  # COLMAP SfM -> our pixel centres
    return BaselineCloud(method, pts, cols, np.array(op, int), np.array(ov, int), np.array(ouv).reshape(-1, 2),
                         timings, stats)


def run_colmap_sparse(scene: Scene, config: SparseBaselineConfig = SparseBaselineConfig(), work_dir=None,
                      progress: Optional[Progress] = None) -> BaselineCloud:
    """COLMAP sparse reconstruction with the scene's known poses and intrinsics (see module doc).

    ``work_dir`` keeps the workspace (images/, database.db, sparse/); default a temporary folder.
    Raises DegenerateError when no point could be triangulated.
    """
    progress = progress or Progress(quiet=True)
    timings: dict = {}
    with _work_dir(work_dir) as work:
        db, names = _extract_and_match(scene, work, config, timings, progress)
        rec, id_to_view = _known_pose_reconstruction(scene, db, names)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.triangulation.ignore_two_view_tracks = config.ignore_two_view_tracks
        opts.triangulation.min_angle = config.min_triangulation_angle_deg
        opts.triangulation.merge_max_reproj_error = config.max_reprojection_error_px
        opts.triangulation.complete_max_reproj_error = config.max_reprojection_error_px
        opts.mapper.filter_max_reproj_error = config.max_reprojection_error_px
        opts.mapper.filter_min_tri_angle = config.min_triangulation_angle_deg
        out = work / "sparse"
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        with _timed(timings, "triangulation", progress), cio.quiet_colmap():
            rec = pycolmap.triangulate_points(rec, db, work / "images", out, options=opts)
        stats = _database_stats(db)
    stats["points"] = int(rec.num_points3D())
    if rec.num_points3D() == 0:
        raise DegenerateError(f"scene '{scene.name}': COLMAP triangulated no points ({stats['verified_pairs']} "
                              f"verified pairs, keypoints per view {stats['keypoints_per_view']})")
    progress.log(f"colmap sparse: {rec.num_points3D()} points from {stats['verified_pairs']} verified pairs "
                 f"in {sum(timings.values()):.2f}s")
    return _cloud_from_reconstruction("colmap_sparse", rec, id_to_view, timings, stats)


# --------------------------------------------------------------------------- dense
def colmap_dense_unavailable() -> str:
    """Empty string when COLMAP's PatchMatch can run here, else the reason it cannot."""
    if not getattr(pycolmap, "has_cuda", False):
        return (f"pycolmap {pycolmap.__version__} was built without CUDA and COLMAP's patch_match_stereo is "
                "CUDA-only; install pycolmap-cuda12 on a machine with an NVIDIA GPU to run the dense baseline")
    return ""


def run_colmap_dense(scene: Scene, config: DenseBaselineConfig = DenseBaselineConfig(),
                     sparse_config: SparseBaselineConfig = SparseBaselineConfig(), work_dir=None,
                     progress: Optional[Progress] = None) -> BaselineCloud:
    """COLMAP dense reconstruction (sparse baseline, then undistortion, PatchMatch, fusion).

    Returns a cloud with ``skipped`` set (and no points) when pycolmap has no CUDA.
    """
    reason = colmap_dense_unavailable()
    if reason:
        return _empty("colmap_dense", reason)
    progress = progress or Progress(quiet=True)
    timings: dict = {}
    with _work_dir(work_dir) as work:
        sparse = run_colmap_sparse(scene, sparse_config, work / "sfm", progress)
        timings.update(sparse.timings)
        dense = work / "dense"
        if dense.exists():
            shutil.rmtree(dense)
        with _timed(timings, "undistortion", progress), cio.quiet_colmap():
            pycolmap.undistort_images(str(dense), str(work / "sfm" / "sparse"), str(work / "sfm" / "images"))
        pm = pycolmap.PatchMatchOptions()
        pm.max_image_size = config.max_image_size
        pm.window_radius = config.window_radius
        pm.num_iterations = config.num_iterations
        pm.geom_consistency = config.geom_consistency
        with _timed(timings, "patch_match", progress), cio.quiet_colmap():
            pycolmap.patch_match_stereo(str(dense), options=pm)
        input_type = "geometric" if config.geom_consistency else "photometric"
        with _timed(timings, "fusion", progress):
            fused = cio.run_stereo_fusion(dense, config.fusion, input_type, scene)
    op, ov, ouv = [], [], []
    for k, vis in enumerate(fused.visibility):
        for view in vis:
            if view < 0:
                continue
            v = scene.views[view]
            uv, _ = project(transform(v.T_cam_world, fused.points[k][None]), v.K)
            op.append(k)
            ov.append(int(view))
            ouv.append(uv[0])
    stats = dict(sparse.stats, points=len(fused))
    return BaselineCloud("colmap_dense", fused.points, fused.colors, np.array(op, int), np.array(ov, int),
                         np.array(ouv).reshape(-1, 2), timings, stats)


# --------------------------------------------------------------------------- scoring
def segment_cloud(cloud: BaselineCloud, scene: Scene, masks: Sequence[np.ndarray]) -> BaselineCloud:
    """Keep the points with at least one observation inside that view's mask S_i."""
    if len(masks) != len(scene):
        raise InputError(f"segment_cloud: {len(masks)} masks for {len(scene)} views")
    if len(cloud) == 0:
        return cloud
    H, W = scene.hw
    u = np.rint(cloud.obs_uv[:, 0]).astype(int)
    v = np.rint(cloud.obs_uv[:, 1]).astype(int)
    inb = (u >= 0) & (v >= 0) & (u < W) & (v < H)
    inside = np.zeros(len(u), bool)
    stack = np.stack([np.asarray(m, bool) for m in masks])
    inside[inb] = stack[cloud.obs_view[inb], v[inb], u[inb]]
    keep = np.zeros(len(cloud), bool)
    keep[cloud.obs_point[inside]] = True
    return cloud.subset(keep)


def score_cloud(points: np.ndarray, reference: np.ndarray) -> dict:
    """The report's metrics of a cloud against a reference cloud: cloud_metrics at 5 mm plus the 1 cm
    completeness / precision / F-score (accuracy_mm is the mean distance to the reference)."""
    from mg_factor.evaluation.cloud_metrics import cloud_metrics

    m5 = cloud_metrics(points, reference, 0.005)
    m10 = cloud_metrics(points, reference, 0.01)
    out = dict(m5)
    out.update(completeness_1cm=m10["completeness_5mm"], precision_1cm=m10["precision_5mm"],
               fscore_1cm=m10["fscore_5mm"])
    if len(points):
        from mg_factor.evaluation.cloud_metrics import nn_distances
        out["median_accuracy_mm"] = float(np.median(nn_distances(np.asarray(points, float), reference)) * 1000)
    else:
        out["median_accuracy_mm"] = float("inf")
    return out


def evaluate_baseline(cloud: BaselineCloud, scene: Scene, reference: np.ndarray,
                      masks: Optional[Sequence[np.ndarray]] = None) -> dict:
    """Metrics (see :func:`score_cloud`) of a baseline restricted to ``masks``, plus runtime and counts."""
    if cloud.skipped:
        return {"skipped": cloud.skipped}
    seg = segment_cloud(cloud, scene, masks) if masks is not None else cloud
    out = score_cloud(seg.points, reference)
    out.update(runtime_s=cloud.runtime_s, timings_s=dict(cloud.timings), n_points_all=len(cloud),
               **{k: v for k, v in cloud.stats.items() if k != "points"})
    return out
