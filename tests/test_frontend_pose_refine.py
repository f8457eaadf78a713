"""Pose refinement by feature bundle adjustment: recovers perturbed poses of a synthetic scene, leaves exact ones
(nearly) alone, refuses to move views that no match connects, and on the real tabletop capture lowers the
epipolar error of the supplied poses."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.errors import InputError
from mg_factor.frontends.pose_refine import PoseRefineConfig, refine_poses, with_refined_poses
from mg_factor.geometry import epipolar_distance, fundamental_from_poses
from mg_factor.types import Scene

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# Four views on a 45-degree arc: enough SIFT texture at 512 x 288 for ~2,000 tracks.
ARC = SyntheticSceneConfig(n_views=4, width=512, height=288, azimuth_spread_deg=45.0, azimuth_jitter_deg=0.0,
                           elevation_range_deg=(40.0, 45.0), distance_range_m=(0.5, 0.6))


@pytest.fixture(scope="module")
def arc_scene() -> Scene:
    return make_tabletop_scene(0, ARC).scene


def _perturbed(T: np.ndarray, rng, rot_deg: float, trans_m: float) -> np.ndarray:
    w = rng.normal(size=3)
    t = rng.normal(size=3)
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(w / np.linalg.norm(w) * np.radians(rot_deg))[0]
    D[:3, 3] = t / np.linalg.norm(t) * trans_m
    return T @ D


def _relative_errors(Ts, Ts_true):
    """Max over view pairs of the relative pose error: rotation (deg), translation (m)."""
    rot, trans = [], []
    for i in range(len(Ts)):
        for j in range(i + 1, len(Ts)):
            D = np.linalg.inv(np.linalg.inv(Ts_true[i]) @ Ts_true[j]) @ (np.linalg.inv(Ts[i]) @ Ts[j])
            rot.append(np.degrees(np.linalg.norm(cv2.Rodrigues(D[:3, :3])[0])))
            trans.append(np.linalg.norm(D[:3, 3]))
    return max(rot), max(trans)


def test_epipolar_distance_of_a_projected_point_is_zero_and_grows_across_the_line(arc_scene):
    a, b = arc_scene.views[0], arc_scene.views[1]
    X = np.array([0.01, -0.02, 0.03, 1.0])                      # a point near the table centre (world)
    uv = []
    for v in (a, b):
        p = v.K @ (np.linalg.inv(v.T_world_cam) @ X)[:3]
        uv.append(p[:2] / p[2])
    F = fundamental_from_poses(a.K, a.T_world_cam, b.K, b.T_world_cam)
    assert epipolar_distance(F, uv[0][None], uv[1][None])[0] < 1e-6
    line = F @ np.r_[uv[0], 1.0]
    normal = line[:2] / np.linalg.norm(line[:2])
    assert epipolar_distance(F, uv[0][None], (uv[1] + 3.0 * normal)[None])[0] == pytest.approx(3.0, abs=1e-6)


def test_bundle_adjustment_recovers_perturbed_poses(arc_scene):
    """Measured: relative error 0.97 deg / 5.0 mm -> 0.04 deg / 1.2 mm; reprojection 1.93 -> 0.064 px."""
    rng = np.random.default_rng(0)
    T_true = [v.T_world_cam for v in arc_scene.views]
    noisy = replace(arc_scene, views=tuple(replace(v, T_world_cam=_perturbed(v.T_world_cam, rng, 0.5, 0.003))
                                            for v in arc_scene.views))
    rot0, trans0 = _relative_errors([v.T_world_cam for v in noisy.views], T_true)
    res = refine_poses(noisy)
    assert res.applied, res.reason
    rot1, trans1 = _relative_errors(list(res.T_world_cam), T_true)
    assert rot0 > 0.5 and rot1 < 0.15, (rot0, rot1)
    assert trans1 < 0.4 * trans0 and trans1 < 0.002, (trans0, trans1)
    assert res.reproj_before_px > 1.0 and res.reproj_after_px < 0.15
    assert max(res.epipolar_after_px.values()) < 0.3 < min(res.epipolar_before_px.values())
    moved = with_refined_poses(noisy, res)
    assert np.allclose(moved.views[2].T_world_cam, res.T_world_cam[2])


def test_exact_poses_stay_where_they_are(arc_scene):
    """Measured: the relative poses move by at most 0.03 deg / 0.2 mm (SIFT's own noise)."""
    res = refine_poses(arc_scene)
    rot, trans = _relative_errors(list(res.T_world_cam), [v.T_world_cam for v in arc_scene.views])
    assert rot < 0.12 and trans < 0.001, (rot, trans)


def test_views_no_match_connects_keep_their_poses(arc_scene):
    blank = replace(arc_scene.views[3], rgb=np.full_like(arc_scene.views[3].rgb, 128))
    scene = replace(arc_scene, views=arc_scene.views[:3] + (blank,))
    res = refine_poses(scene)
    assert not res.applied and "2 groups" in res.reason and "0003" in res.reason, res.reason
    assert all(np.array_equal(T, v.T_world_cam) for T, v in zip(res.T_world_cam, scene.views))
    assert with_refined_poses(scene, res) is scene


def test_bad_settings_are_clear_errors():
    with pytest.raises(InputError, match="prior_trans_m' must be > 0"):
        PoseRefineConfig(prior_trans_m=0.0)
    with pytest.raises(InputError, match="ratio"):
        PoseRefineConfig(ratio=1.5)


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box is absent")
def test_tabletop_box_poses_are_off_by_pixels_and_refinement_fixes_it():
    """Measured (5 sampled views, 640 x 480): the supplied poses put verified SIFT matches a median 0.33-2.51 px
    from their epipolar lines, per pair; refined 0.25-0.43 px."""
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids

    loader = open_capture(str(DATA / "tabletop_box"), "auto", "realsense", LoaderConfig(long_side_px=640))
    scene = loader.load(choose_view_ids(loader, None, 5, 0))
    res = refine_poses(scene)
    assert res.applied, res.reason
    assert max(res.epipolar_before_px.values()) > 1.5
    assert max(res.epipolar_after_px.values()) < 0.5  # measured 0.43
    assert res.reproj_after_px < 0.5 * res.reproj_before_px
    assert max(res.translation_change_m) < 0.01 and max(res.rotation_change_deg) < 1.5


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "graspnet").is_dir(), reason="../shared/data/graspnet is absent")
def test_graspnet_views_of_two_time_steps_are_not_connected_and_keep_their_poses():
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids

    loader = open_capture(str(DATA / "graspnet"), "auto", "both", LoaderConfig(long_side_px=640))
    scene = loader.load(choose_view_ids(loader, None, 4, 0))
    res = refine_poses(scene)
    assert not res.applied and "2 groups" in res.reason, res.reason


def _sensor_disagreement_mm(scene, Ts) -> float:
    """Median over ordered view pairs of the median |dz| between view b's sensor depth and view a's sensor points
    brought into b by the poses Ts (co-visible: |dz| < 3 cm)."""
    meds = []
    for a, va in enumerate(scene.views):
        v, u = np.nonzero(va.depth > 0)
        Xa = np.linalg.inv(va.K) @ np.stack([u, v, np.ones_like(u)]) * va.depth[v, u]
        for b, vb in enumerate(scene.views):
            if a == b:
                continue
            T_b_a = np.linalg.inv(Ts[b]) @ Ts[a]
            Xb = T_b_a[:3, :3] @ Xa + T_b_a[:3, 3:]
            p = vb.K @ Xb
            with np.errstate(divide="ignore", invalid="ignore"):
                ub, vb_ = np.rint(p[0] / p[2]), np.rint(p[1] / p[2])
            H, W = vb.depth.shape
            ok = (Xb[2] > 0) & (ub >= 0) & (ub < W) & (vb_ >= 0) & (vb_ < H)
            dz = vb.depth[vb_[ok].astype(int), ub[ok].astype(int)] - Xb[2][ok]
            dz = dz[(vb.depth[vb_[ok].astype(int), ub[ok].astype(int)] > 0) & (np.abs(dz) < 0.03)]
            meds.append(np.median(np.abs(dz)))
    return float(np.median(meds) * 1000)


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box is absent")
def test_tabletop_box_supplied_poses_fit_the_sensor_depth_and_refined_ones_fit_the_images():
    """Why pose refinement is not the default: measured (8 views, 512 px) sensor cross-view disagreement
    2.64 mm with the supplied poses, 2.84 mm with the refined ones, while the image matches' epipolar error
    drops from 0.35-2.59 px to 0.18-0.38 px. The sensor depth (the accuracy reference) and the colour images
    disagree in geometry by about that much, so accuracy against sensor depth cannot judge the poses alone."""
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids

    loader = open_capture(str(DATA / "tabletop_box"), "auto", "realsense", LoaderConfig(long_side_px=512))
    scene = loader.load(choose_view_ids(loader, None, 8, 0))
    res = refine_poses(scene)
    assert res.applied, res.reason
    supplied = _sensor_disagreement_mm(scene, [v.T_world_cam for v in scene.views])
    refined = _sensor_disagreement_mm(scene, list(res.T_world_cam))
    assert supplied < refined - 0.1, (supplied, refined)
    assert np.median(list(res.epipolar_after_px.values())) < 0.5 * np.median(list(res.epipolar_before_px.values()))
    assert max(res.epipolar_before_px.values()) > 1.5 and max(res.epipolar_after_px.values()) < 0.5
    assert max(res.rotation_change_deg) < 1.1 and max(res.translation_change_m) < 0.0055  # 0.96 deg, 5.0 mm


def test_cli_flag_reaches_the_configs():
    from mg_factor.cli import build_parser

    p = build_parser()
    assert p.parse_args(["reconstruct", "cap", "--out", "o", "--refine-poses"]).refine_poses
    assert not p.parse_args(["reconstruct", "cap", "--out", "o"]).refine_poses
    assert p.parse_args(["compare-colmap", "cap", "--out", "o", "--refine-poses"]).refine_poses
