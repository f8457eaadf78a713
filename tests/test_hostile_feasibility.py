"""Real-capture tolerance and pose-only feasibility: the checks that run before any heavy work."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mg_factor.errors import DegenerateError, InputError
from mg_factor.feasibility import check_pose_feasibility, ray_angle_deg
from mg_factor.frontends.stereo import StereoConfig
from mg_factor.geometry import look_at
from mg_factor.scale import ScaleConfig
from mg_factor.types import Scene, View, check_rigid


def _drifted(err: float) -> np.ndarray:
    """A pose whose rotation block is off orthonormal by about ``err`` (max |R^T R - I|), as printed poses are."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix() @ np.diag([1 + err / 2, 1, 1])
    T[:3, 3] = [0.1, 0.2, 0.3]
    return T


def test_real_capture_pose_drift_is_accepted_with_a_note(caplog):
    T = _drifted(1.4e-4)  # 7-Scenes / 3DMatch / TransCG level
    with caplog.at_level(logging.WARNING):
        out = check_rigid(T, "T_world_cam", "frame-000001.pose.txt")
    R = out[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R - T[:3, :3]).max() < 2e-4                     # the nearest rotation, not another one
    assert "re-orthonormalised" in caplog.text and "frame-000001.pose.txt" in caplog.text


def test_pose_beyond_tolerance_is_refused_naming_the_file():
    with pytest.raises(InputError, match=r"frame-000001\.pose\.txt: field 'T_world_cam' .*accepted up to 1e-03"):
        check_rigid(_drifted(3e-3), "T_world_cam", "frame-000001.pose.txt")
    with pytest.raises(InputError):
        check_rigid(np.diag([1.0, 1.0, -1.0, 1.0]), "T_world_cam", "mirror")


def _scene(centres, target=(0.0, 0.0, 0.0)) -> Scene:
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    views = tuple(View(f"v{k}", np.zeros((96, 128, 3), np.uint8), K, look_at(np.asarray(c, float), np.asarray(target)))
                  for k, c in enumerate(centres))
    return Scene("s", views)


def test_good_tabletop_ring_is_feasible():
    ang = np.radians([0, 20, 40])
    scene = _scene([(0.5 * np.sin(a), -0.5 * np.cos(a), 0.4) for a in ang])
    checks = check_pose_feasibility(scene, StereoConfig(), ScaleConfig())
    assert all(not c.problem for c in checks if abs(c.a - c.b) == 1)


def test_views_too_far_apart_name_the_view_angle_gate_and_the_option():
    ang = np.radians([0, 70])
    scene = _scene([(0.5 * np.sin(a), -0.5 * np.cos(a), 0.4) for a in ang])
    with pytest.raises(DegenerateError) as e:
        check_pose_feasibility(scene, StereoConfig(), ScaleConfig())
    msg = str(e.value)
    assert "'v0'" in msg and "'v1'" in msg and "max_view_angle_deg 50" in msg and "--max-view-angle" in msg
    assert "\n" not in msg
    # The same views pass once the option the message names is given (and the other gates hold).
    check_pose_feasibility(scene, StereoConfig(max_view_angle_deg=75), ScaleConfig())


def test_views_too_wide_for_stereo_name_the_mvs_front_end_which_accepts_them():
    ang = np.radians([0, 80])  # axes 60 deg apart (over stereo's 50), rays meeting at 53 (under the MVS 60)
    scene = _scene([(0.5 * np.sin(a), -0.5 * np.cos(a), 0.4) for a in ang])
    with pytest.raises(DegenerateError) as e:
        check_pose_feasibility(scene, StereoConfig(), ScaleConfig())
    assert "--frontend mvs" in str(e.value) and "--max-view-angle" in str(e.value)
    check_pose_feasibility(scene, StereoConfig(), ScaleConfig(), frontend="mvs")


def test_views_too_wide_for_both_front_ends_do_not_suggest_mvs():
    ang = np.radians([0, 100])  # rays meeting at 62 deg: over the MVS front end's 60 too
    scene = _scene([(0.5 * np.sin(a), -0.5 * np.cos(a), 0.4) for a in ang])
    with pytest.raises(DegenerateError) as e:
        check_pose_feasibility(scene, StereoConfig(), ScaleConfig())
    assert "--frontend mvs" not in str(e.value)
    with pytest.raises(DegenerateError, match="widest neighbour"):
        check_pose_feasibility(scene, StereoConfig(), ScaleConfig(), frontend="mvs")


def test_short_baseline_fails_the_scale_gate_before_any_matching():
    scene = _scene([(0.0, -0.6, 0.4), (0.004, -0.6, 0.4)])  # 4 mm apart at ~0.7 m: near pure rotation
    assert ray_angle_deg(scene, 0, 1, 0.7) < 1.0
    with pytest.raises(DegenerateError, match="v0.*no partner view"):
        check_pose_feasibility(scene, StereoConfig(), ScaleConfig(), frontend="mast3r")
