"""GraspNet-1Billion loader on the real sample scene (../shared/data/graspnet: views 16 and 135)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mg_factor.datasets.graspnet import GraspNetConfig, GraspNetLoader, graspnet_split, split_of_scene
from mg_factor.datasets.base import LoaderConfig
from mg_factor.errors import InputError
from mg_factor.types import depth_to_world, invert_rigid, project

from fixtures import reprojection_error

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "graspnet"
SCENE = DATA / "scenes" / "scene_0000"
needs_data = pytest.mark.skipif(not SCENE.is_dir(), reason=f"GraspNet sample not found at {SCENE}")


def test_official_splits():
    assert graspnet_split("train") == list(range(100))
    assert graspnet_split("test_seen") == list(range(100, 130))
    assert graspnet_split("test_similar") == list(range(130, 160))
    assert graspnet_split("test_novel") == list(range(160, 190))
    assert graspnet_split("test") == list(range(100, 190))
    assert [split_of_scene(s) for s in (0, 99, 100, 129, 130, 159, 160, 189)] == \
        ["train", "train", "test_seen", "test_seen", "test_similar", "test_similar", "test_novel", "test_novel"]
    with pytest.raises(InputError):
        split_of_scene(190)
    with pytest.raises(InputError, match="unknown GraspNet split"):
        graspnet_split("val")


@needs_data
@pytest.mark.realdata
@pytest.mark.parametrize("camera", ["realsense", "kinect"])
def test_pose_direction_by_depth_reprojection(camera):
    gl = GraspNetLoader(DATA, GraspNetConfig(camera=camera))
    assert gl.view_ids() == [16, 135]
    scene = gl.load()
    assert scene.hw == (288, 512) and [v.name for v in scene.views] == ["0016", "0135"]
    a, b = scene.views
    err = reprojection_error(a, b)
    assert len(err) > 20000
    assert np.median(err) < 0.008 and np.mean(err < 0.01) > 0.55
    # Reading camera_poses the other way round (camera 0 -> camera i) must be clearly worse.
    cf = gl.cams[camera]
    wrong = [cf.T_table_cam0 @ invert_rigid(cf.T_cam0_cam[i]) for i in (16, 135)]
    assert np.median(reprojection_error(a, b, *wrong)) > 0.05
    # Table frame: z up, table top at z ~ 0, cameras above it.
    assert a.center_world[2] > 0.2 and b.center_world[2] > 0.2


@needs_data
@pytest.mark.realdata
def test_both_cameras_share_the_table_frame():
    gl = GraspNetLoader(SCENE, GraspNetConfig(camera="both"))
    scene = gl.load([16, 135])
    assert [v.name for v in scene.views] == ["realsense_0016", "kinect_0016", "realsense_0135", "kinect_0135"]
    assert scene.hw == (288, 512)
    assert not np.allclose(scene.views[0].K, scene.views[1].K)  # each camera keeps its own intrinsics
    rs = GraspNetLoader(SCENE, GraspNetConfig(camera="realsense"))
    for i in (16, 135):
        D = invert_rigid(gl.T_world_cam(("realsense", i))) @ rs.T_world_cam(i)
        assert np.linalg.norm(D[:3, 3]) < 1e-3  # rs_wrt_kn agrees with the RealSense calibration (< 1 mm)
    err = reprojection_error(scene.views[0], scene.views[1])  # RealSense depth into the Kinect view
    assert np.median(err) < 0.008


@needs_data
@pytest.mark.realdata
def test_intrinsics_rescaling_keeps_relative_image_location():
    native = GraspNetLoader(SCENE, GraspNetConfig(loader=LoaderConfig(long_side_px=None))).load_view(16)
    small = GraspNetLoader(SCENE).load_view(16)
    assert native.hw == (720, 1280) and small.hw == (288, 512)
    assert np.allclose(small.K[0, 0], native.K[0, 0] * 0.4)
    assert np.isclose(small.K[0, 2], (native.K[0, 2] + 0.5) * 0.4 - 0.5)
    P = depth_to_world(native.depth, native.K, np.eye(4))[native.depth > 0][::997]
    uv_n, _ = project(P, native.K)
    uv_s, _ = project(P, small.K)
    # Continuous image coordinates (pixel centre + 0.5) scale exactly with the image size.
    assert np.allclose((uv_s + 0.5) / [512, 288], (uv_n + 0.5) / [1280, 720], atol=1e-9)
    # Nearest-neighbour resampling: every small depth value is a native sensor value (no blending).
    assert np.isin(np.unique(small.depth), np.unique(native.depth)).all()
    assert small.depth_is_exact is False


@needs_data
@pytest.mark.realdata
def test_label_ids_match_object_list():
    gl = GraspNetLoader(SCENE)
    want = {0} | {i + 1 for i in gl.object_ids()}
    for v in gl.load().views:
        assert set(np.unique(v.instance_ids).tolist()) == want


@needs_data
@pytest.mark.realdata
def test_clear_errors(tmp_path):
    with pytest.raises(InputError, match="is not a GraspNet-1Billion scene"):
        GraspNetLoader(tmp_path)
    with pytest.raises(InputError, match="have no images.*0016, 0135"):
        GraspNetLoader(SCENE).load([16, 17])
    broken = tmp_path / "scene_0000"
    shutil.copytree(SCENE / "realsense", broken / "realsense", ignore=shutil.ignore_patterns("rectangle_grasp"))
    (broken / "realsense" / "camera_poses.npy").unlink()
    with pytest.raises(InputError, match=r"missing camera poses: .*camera_poses\.npy"):
        GraspNetLoader(broken)
    with pytest.raises(InputError, match="no kinect/ folder"):
        GraspNetLoader(broken, GraspNetConfig(camera="kinect"))


@needs_data
@pytest.mark.realdata
def test_reconstruct_cli_reports_one_clear_line(tmp_path, capsys):
    from mg_factor.cli import main

    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is neither a GraspNet-1Billion scene" in err[0] and str(tmp_path) in err[0]
    broken = tmp_path / "scene_0000"
    shutil.copytree(SCENE / "kinect", broken / "kinect", ignore=shutil.ignore_patterns("rectangle_grasp", "meta"))
    (broken / "kinect" / "camera_poses.npy").unlink()
    assert main(["reconstruct", str(broken), "--camera", "kinect", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing camera poses" in err[0] and "camera_poses.npy" in err[0]
    assert main(["reconstruct", str(SCENE), "--view-ids", "16,20", "--out", str(tmp_path / "out")]) == 2
    assert "views with images -- realsense: 0016, 0135" in capsys.readouterr().err


@needs_data
@pytest.mark.realdata
@pytest.mark.slow
def test_reconstruct_cli_end_to_end(tmp_path):
    import json

    from mg_factor.cli import main

    out = tmp_path / "out"
    assert main(["reconstruct", str(DATA), "--camera", "both", "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["frontend"]["pairs"]) == 2 and len(rep["frontend"]["dropped_pairs"]) == 4
    assert all(abs(s - 1) < 0.01 for s in rep["scale"]["per_view"])  # stereo on metric poses is metric
    scaled = rep["metrics"]["scaled"]["matched"]
    assert scaled["median_abs_mm"] < 8 and scaled["acc_1cm"] > 0.6
