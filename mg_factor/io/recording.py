"""A Rerun recording (``.rrd``) of one run, written headless (no viewer is started; open it with
``rerun FILE.rrd``).

Entity layout (``<view>`` = the view's name, made path-safe)::

    world                                   view coordinates (z up for table-frame scenes)
    world/cameras/<view>                    Transform3D = T_world_cam, Pinhole = K (image W x H)
    world/cameras/<view>/rgb                Image
    world/cameras/<view>/segmentation       SegmentationImage (instance ids; 0 = table / background)
    world/cameras/<view>/depth/<stage>      DepthImage, metres: aggregated (Z_hat, up to scale), scaled,
                                            stage1, refined; reference (ground truth / sensor) when known
    world/cameras/<view>/confidence         Tensor: aggregated confidence C_hat
    world/cameras/<view>/sigma              Tensor: refined sigma along the ray (m, 0 = unknown)
    world/cameras/<view>/matches/<other>    Points2D: a subsample of the matched pixels with <other>, coloured by Q
    world/scale_points/<i>_<j>              Points3D: the gated triangulated points of scale recovery
    world/cloud                             Points3D: fused cloud coloured by sigma (blue low .. red high, grey unknown)
    world/reference_cloud                   Points3D: ground-truth (or sensor) depth back-projected, subsampled
    world/grasps/kept, world/grasps/rejected   LineStrips3D: gripper outlines (rejected: failed the sigma filter)
    summary                                 TextDocument: counts, legend

The file carries a default blueprint (:func:`default_blueprint`): the 3D scene (cloud by sigma, cameras with
their images, grasps; the per-stage depth images are left out of it because each would be drawn as a
back-projected point cloud), the fused cloud against the reference, one tab per camera with its RGB and
matches, one with its refined depth, and the summary. Every entity stays selectable in the viewer.

The file is written to a temporary name and renamed when complete.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.geometry import pixel_rays
from mg_factor.io.atomic import atomic_path

MATCHES_PER_PAIR = 300
"""Matched pixels recorded per ordered pair (a random subsample, fixed seed)."""
REFERENCE_POINTS = 100_000
"""At most this many reference-cloud points (evenly subsampled)."""
SIGMA_RANGE_M = (0.0, 0.01)
"""Sigma colour scale of the cloud: blue at 0, red at 10 mm and above."""


def _path_part(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", str(name)) or "_"


def sigma_colors(sigma: np.ndarray, lo: float = SIGMA_RANGE_M[0], hi: float = SIGMA_RANGE_M[1]) -> np.ndarray:
    """N x 3 uint8: blue -> cyan -> yellow -> red over [lo, hi]; grey where sigma is unknown (<= 0 or NaN)."""
    s = np.asarray(sigma, np.float64)
    t = np.clip((np.nan_to_num(s) - lo) / max(hi - lo, 1e-12), 0, 1)
    anchors = np.array([[40, 60, 220], [0, 200, 220], [240, 220, 0], [220, 30, 30]], np.float64)
    x = np.linspace(0, 1, len(anchors))
    rgb = np.stack([np.interp(t, x, anchors[:, c]) for c in range(3)], 1)
    rgb[~(s > 0)] = 150
    return rgb.astype(np.uint8)


def _backproject_world(depth: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int = 1) -> np.ndarray:
    H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok].astype(np.float64)
    pc = pixel_rays(np.stack([u, v], 1), K) * z[:, None]
    return pc @ T[:3, :3].T + T[:3, 3]


class _Recorder:
    def __init__(self, application: str = "mg-factor", recording_id: Optional[str] = None):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application, recording_id=recording_id)

    def log(self, path: str, *what) -> None:
        self.rec.log(path, *what, static=True)

    def camera(self, name: str, K: np.ndarray, T_world_cam: np.ndarray, hw) -> str:
        rr = self.rr
        base = f"world/cameras/{_path_part(name)}"
        self.log(base, rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]),
                 rr.Pinhole(image_from_camera=K, resolution=[hw[1], hw[0]], camera_xyz=rr.ViewCoordinates.RDF,
                            image_plane_distance=0.05))
        return base

    def depth(self, base: str, stage: str, depth: np.ndarray) -> None:
        d = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        self.log(f"{base}/depth/{stage}", self.rr.DepthImage(d, meter=1.0))

    def grasps(self, grasps: np.ndarray, keep: np.ndarray) -> None:
        from mg_factor.grasping.gripper import box_corners

        rr = self.rr
        for label, sel, color in (("kept", keep, (40, 200, 60)), ("rejected", ~keep, (230, 40, 40))):
            strips = []
            for g in grasps[sel]:
                c = box_corners(float(g[1]), float(g[3]))           # 3 boxes x 8 corners, gripper frame
                pts = c @ g[4:13].reshape(3, 3).T + g[13:16]
                for b in range(3):
                    q = pts[8 * b:8 * b + 8]                       # corner order: x (2) x y (2) x z (2)
                    strips.append(q[[0, 2, 6, 4, 0, 1, 3, 7, 5, 1]])
                    strips += [q[[2, 3]], q[[6, 7]], q[[4, 5]]]
            self.log(f"world/grasps/{label}", rr.LineStrips3D(strips, colors=[color]))

    def save(self, path, blueprint=None) -> None:
        with atomic_path(path) as tmp:
            self.rec.save(str(tmp), default_blueprint=blueprint)
            self.rec.flush()
            self._body()
            self.rec.flush()
            self.rec.disconnect()


def _eye(T_world_cams: Sequence[np.ndarray], points: Optional[np.ndarray], up: Sequence[float]):
    """3D-view eye looking at the cloud's median from the cameras' mean direction, 1.3x their mean distance
    away (the scene roughly as the cameras see it, all of it in view); None without cameras or points."""
    import rerun.blueprint as rrb

    if not len(T_world_cams) or points is None or not len(points):
        return None
    centres = np.array([np.asarray(T)[:3, 3] for T in T_world_cams], np.float64)
    target = np.median(np.asarray(points, np.float64), axis=0)
    away = centres.mean(0) - target
    # the mean of cameras on an arc sits closer than any of them: keep the direction, take their distance
    pos = target + away / max(np.linalg.norm(away), 1e-9) * 1.3 * np.linalg.norm(centres - target, axis=1).mean()
    return rrb.archetypes.EyeControls3D(position=pos, look_target=target, eye_up=list(up))


def default_blueprint(view_names: Sequence[str], eye=None):
    """The viewer layout written into the recording (see the module docstring); ``eye``: the 3D view's
    ``EyeControls3D`` (None: the viewer's default)."""
    import rerun.blueprint as rrb

    bases = [f"/world/cameras/{_path_part(n)}" for n in view_names]
    scene3d = rrb.Spatial3DView(origin="/world", name="cloud by sigma, cameras, grasps", eye_controls=eye,
                                contents=["+ /world/**", "- /world/reference_cloud",
                                          *(f"- {b}/{part}" for b in bases  # (no mid-path wildcards in Rerun)
                                            for part in ("depth/**", "segmentation", "matches/**"))])
    versus = rrb.Spatial3DView(origin="/world", name="cloud vs reference", eye_controls=eye,
                               contents=["+ /world/cloud", "+ /world/reference_cloud"])
    rgb = [rrb.Spatial2DView(origin=b, name=f"{n}: rgb + matches", contents=["+ $origin/rgb", "+ $origin/matches/**"])
           for b, n in zip(bases, view_names)]
    depth = [rrb.Spatial2DView(origin=b, name=f"{n}: refined depth", contents=["+ $origin/depth/refined"])
             for b, n in zip(bases, view_names)]
    return rrb.Blueprint(rrb.Horizontal(rrb.Tabs(scene3d, versus),
                                        rrb.Vertical(rrb.Tabs(*rgb), rrb.Tabs(*depth),
                                                     rrb.TextDocumentView(origin="/summary", name="summary"),
                                                     row_shares=[2, 2, 1]),
                                        column_shares=[3, 2]),
                         collapse_panels=True)


def write_recording(result, path, grasps: Optional[np.ndarray] = None, grasp_keep: Optional[np.ndarray] = None,
                    seed: int = 0) -> Path:
    """Record a ``PipelineResult`` (see the module docstring); ``grasps`` N x 17 (world frame) with ``grasp_keep``
    (default: ``mg_factor.grasps.filter_grasps`` against the result's cloud). Returns ``path``."""
    r = _Recorder(recording_id=f"mg-factor-{result.scene.name}")

    def body():
        _record_result(r, result, seed)
        _record_grasps(r, grasps, grasp_keep, result.cloud)

    r._body = body
    views = (result.scene_refined or result.scene).views
    up = (0, 0, 1) if _table_frame(result) else (0, -1, 0)
    eye = _eye([v.T_world_cam for v in views], None if result.cloud is None else result.cloud.points, up)
    r.save(path, default_blueprint([v.name for v in views], eye))
    return Path(path)


def write_folder_recording(folder, path) -> Path:
    """Record an output folder (fused.npz, depth/<view>.npz, grasps.npy when present): cameras, refined depth
    with sigma and confidence, the cloud by sigma, grasps kept vs rejected. For ``mg-factor grasps``."""
    from mg_factor.grasping.files import load_run_folder

    folder = Path(folder)
    cloud, recs = load_run_folder(folder)
    g = folder / "grasps.npy"
    grasps = np.load(g, allow_pickle=False) if g.is_file() else None
    r = _Recorder(recording_id=f"mg-factor-{folder.name}")

    def body():
        rr = r.rr
        r.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        for rec in recs:
            base = r.camera(rec.get("name", "view"), rec["K"], rec["T_world_cam"], rec["depth"].shape)
            r.depth(base, "refined", rec["depth"])
            r.log(f"{base}/sigma", rr.Tensor(rec["sigma"].astype(np.float32)))
            if "conf" in rec:
                r.log(f"{base}/confidence", rr.Tensor(rec["conf"].astype(np.float32)))
            if rec.get("instance_ids") is not None:
                r.log(f"{base}/segmentation", rr.SegmentationImage(np.asarray(rec["instance_ids"]).astype(np.uint16)))
        r.log("world/cloud", rr.Points3D(cloud.points, colors=sigma_colors(cloud.sigma), radii=0.0015))
        _record_grasps(r, grasps, None, cloud)
        r.log("summary", rr.TextDocument(f"{len(recs)} views, {len(cloud.points)} cloud points, "
                                         f"{0 if grasps is None else len(grasps)} grasps", media_type="text/markdown"))

    r._body = body
    eye = _eye([rec["T_world_cam"] for rec in recs], cloud.points, (0, 0, 1))
    r.save(path, default_blueprint([rec.get("name", "view") for rec in recs], eye))
    return Path(path)


def _record_grasps(r: _Recorder, grasps, keep, cloud) -> None:
    if grasps is None or not len(grasps):
        return
    grasps = np.asarray(grasps, np.float64).reshape(-1, 17)
    if keep is None:
        from mg_factor.grasps import filter_grasps

        keep = filter_grasps(grasps, cloud).keep
    r.grasps(grasps, np.asarray(keep, bool))


def _table_frame(result) -> bool:
    return result.scene.source.startswith("synthetic") or "table" in str(result.report.get("capture", {}))


def _record_result(r: _Recorder, result, seed: int) -> None:
    rr = r.rr
    scene = result.scene
    r.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP if _table_frame(result) else rr.ViewCoordinates.RDF)
    stages = {"aggregated": result.depth_hat, **result.depth_stages()}
    views = (result.scene_refined or scene).views
    bases = []
    for k, v in enumerate(views):
        base = r.camera(v.name, v.K, v.T_world_cam, v.hw)
        bases.append(base)
        r.log(f"{base}/rgb", rr.Image(v.rgb))
        seg = v.instance_ids if v.instance_ids is not None else (
            result.segmentation[k] if result.segmentation is not None else None)
        if seg is not None:
            r.log(f"{base}/segmentation", rr.SegmentationImage(np.asarray(seg).astype(np.uint16)))
        for name, dm in stages.items():
            if dm is not None:
                r.depth(base, name, dm.depth[k])
        if scene.views[k].depth is not None:
            r.depth(base, "reference", scene.views[k].depth)
        r.log(f"{base}/confidence", rr.Tensor(np.asarray(result.depth_hat.conf[k], np.float32)))
        if result.depth_refined is not None and result.depth_refined.sigma is not None:
            r.log(f"{base}/sigma", rr.Tensor(np.asarray(result.depth_refined.sigma[k], np.float32)))
    rng = np.random.default_rng(seed)
    n_matches = 0
    for m in result.matches:
        if not len(m):
            continue
        take = rng.choice(len(m), size=min(len(m), MATCHES_PER_PAIR), replace=False)
        col = sigma_colors(1.0 / np.maximum(np.asarray(m.conf)[take], 1e-6), 0, 1.0 / 3.0)  # high Q blue, Q <= 3 red
        r.log(f"{bases[m.i]}/matches/{_path_part(scene.views[m.j].name)}",
              rr.Points2D(np.asarray(m.uv_i)[take], colors=col, radii=1.0))
        n_matches += len(take)
    n_scale = _record_scale_points(r, result)
    if result.cloud is not None:
        r.log("world/cloud", rr.Points3D(result.cloud.points, colors=sigma_colors(result.cloud.sigma), radii=0.0015))
    n_ref = _record_reference(r, scene)
    counts = {"views": len(views), "stages": list(stages), "matches_recorded": n_matches, "scale_points": n_scale,
              "cloud_points": 0 if result.cloud is None else len(result.cloud.points), "reference_points": n_ref}
    r.log("summary", rr.TextDocument(
        "\n".join(f"- **{k}**: {v}" for k, v in counts.items())
        + f"\n\nCloud colour: sigma from {SIGMA_RANGE_M[0] * 1000:g} mm (blue) to {SIGMA_RANGE_M[1] * 1000:g} mm "
          "(red), grey = unknown. Matches: high Q blue, low Q red.", media_type="text/markdown"))


def _record_scale_points(r: _Recorder, result) -> int:
    sres = result.scale_result
    if sres is None or not sres.tri_depth:
        return 0
    n = 0
    for (i, j), (uv_i, _uv_j, z_i, _z_j) in sres.tri_depth.items():
        v = result.scene.views[i]
        z = np.asarray(z_i, np.float64)
        uv = np.asarray(uv_i, np.float64)
        pc = np.stack([(uv[:, 0] - v.K[0, 2]) / v.K[0, 0] * z, (uv[:, 1] - v.K[1, 2]) / v.K[1, 1] * z, z], 1)
        pw = pc @ v.T_world_cam[:3, :3].T + v.T_world_cam[:3, 3]
        r.log(f"world/scale_points/{i}_{j}", r.rr.Points3D(pw, colors=[(255, 0, 255)], radii=0.001))
        n += len(pw)
    return n


def _record_reference(r: _Recorder, scene) -> int:
    views: Sequence = [v for v in scene.views if v.depth is not None]
    if not views:
        return 0
    total = sum(int(np.count_nonzero(v.depth > 0)) for v in views)
    stride = max(1, int(np.ceil(np.sqrt(total / REFERENCE_POINTS))))
    pts = np.concatenate([_backproject_world(v.depth, v.K, v.T_world_cam, stride) for v in views])
    exact = all(v.depth_is_exact for v in views)
    r.log("world/reference_cloud", r.rr.Points3D(pts, colors=[(200, 200, 200) if exact else (170, 140, 110)],
                                                  radii=0.001))
    return len(pts)
