"""RGB-D sequence loader on the real tabletop_box capture (../shared/data/tabletop_box)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mg_factor.datasets.base import LoaderConfig, resize_nearest
from mg_factor.datasets.rgbd_sequence import RGBDSequenceConfig, RGBDSequenceLoader
from mg_factor.errors import InputError
from mg_factor.types import depth_to_world, invert_rigid, project

from fixtures import reprojection_error

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tabletop_box"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"tabletop_box capture not found at {DATA}")


def test_resize_nearest_uses_pixel_centres():
    img = np.arange(10)[None, :].repeat(2, 0)
    # 10 -> 4 columns: destination centre u' maps to source (u' + 0.5) * 2.5 - 0.5 = 0.75, 3.25, 5.75, 8.25
    assert resize_nearest(img, (2, 4))[0].tolist() == [1, 3, 6, 8]


@needs_data
@pytest.mark.realdata
def test_views_poses_and_depth_reprojection():
    L = RGBDSequenceLoader(DATA)
    ids = L.view_ids()
    assert len(ids) == 50 and ids[0] == 15 and ids[-1] == 113
    assert np.allclose(L.T_world_cam(15), np.eye(4))
    scene = L.load([15, 25, 45])
    assert scene.hw == (384, 512) and [v.name for v in scene.views] == ["000015", "000025", "000045"]
    a, b, c = scene.views
    for vb in (b, c):
        err = reprojection_error(a, vb, a.T_world_cam, vb.T_world_cam)
        assert len(err) > 10000 and np.median(err) < 0.005
        # pose.txt read the other way round (world -> camera) must not agree.
        wrong = reprojection_error(a, vb, invert_rigid(a.T_world_cam), invert_rigid(vb.T_world_cam))
        assert len(wrong) == 0 or np.median(wrong) > 0.015
    assert a.depth_is_exact is False and a.instance_ids is None


@needs_data
@pytest.mark.realdata
def test_intrinsics_rescaling():
    native = RGBDSequenceLoader(DATA, RGBDSequenceConfig(loader=LoaderConfig(long_side_px=None))).load_view(45)
    small = RGBDSequenceLoader(DATA).load_view(45)
    assert native.hw == (480, 640)
    P = depth_to_world(native.depth, native.K, np.eye(4))[native.depth > 0][::501]
    uv_n, _ = project(P, native.K)
    uv_s, _ = project(P, small.K)
    assert np.allclose((uv_s + 0.5) / [512, 384], (uv_n + 0.5) / [640, 480], atol=1e-9)
    assert np.isclose(small.K[1, 2], (native.K[1, 2] + 0.5) * 0.8 - 0.5)


@needs_data
@pytest.mark.realdata
def test_clear_errors(tmp_path):
    with pytest.raises(InputError, match="is not an RGB-D sequence"):
        RGBDSequenceLoader(tmp_path)
    for name in ("frame-000015.color.png", "frame-000015.pose.txt", "frame-000017.pose.txt"):
        shutil.copy(DATA / name, tmp_path / name)
    with pytest.raises(InputError, match=r"missing intrinsics: .*intrinsics\.K\.txt"):
        RGBDSequenceLoader(tmp_path)
    shutil.copy(DATA / "intrinsics.K.txt", tmp_path / "intrinsics.K.txt")
    L = RGBDSequenceLoader(tmp_path)
    assert L.view_ids() == [15]  # frame 17 has a pose but no colour image
    with pytest.raises(InputError, match="have no images; views with images: 15"):
        L.load([15, 17])
