"""Rectified SGBM stereo front end: exact synthetic planes, drop reasons, and the real captures."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from mg_factor.frontends.stereo import StereoConfig, rectify_pair, stereo_predictions
from mg_factor.geometry import look_at
from mg_factor.types import Scene, View, backproject, pixel_grid, project, transform

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
K = np.array([[200.0, 0.0, 127.3], [0.0, 201.0, 96.1], [0.0, 0.0, 1.0]])
HW = (192, 256)


@pytest.fixture(scope="module")
def texture():
    t = cv2.GaussianBlur(np.random.default_rng(0).random((1024, 1024)).astype(np.float32), (0, 0), 1.5)
    return (t - t.min()) / (t.max() - t.min())


def render_table(T_world_cam, texture, ss=3):
    """Textured world plane z = 0 (1 m square texture, mirrored beyond), 3x3 supersampled at pixel
    centres; returns (rgb, exact z-depth)."""
    H, W = HW
    n = texture.shape[0]
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    acc = np.zeros(HW)
    for dy in (np.arange(ss) + 0.5) / ss - 0.5:
        for dx in (np.arange(ss) + 0.5) / ss - 0.5:
            d = backproject(pixel_grid(H, W) + [dx, dy], np.ones(HW), K) @ R.T
            P = c + (-c[2] / d[..., 2])[..., None] * d
            acc += cv2.remap(texture, ((P[..., 0] + 0.5) * n - 0.5).astype(np.float32),
                             ((P[..., 1] + 0.5) * n - 0.5).astype(np.float32), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REFLECT)
    g = (acc / ss ** 2 * 255).clip(0, 255).astype(np.uint8)
    d = backproject(pixel_grid(H, W), np.ones(HW), K) @ R.T
    depth = (-c[2] / d[..., 2]).astype(np.float32)
    return np.repeat(g[..., None], 3, 2), depth


def scene_of(centres, texture):
    views = []
    for k, c in enumerate(centres):
        T = look_at(c, (0.0, 0.0, 0.0))
        rgb, depth = render_table(T, texture)
        views.append(View(f"v{k}", rgb, K, T, depth=depth, depth_is_exact=True))
    return Scene("plane", tuple(views))


# Horizontal, "right camera first" (baseline towards -x: the second camera is SGBM's left image),
# and vertical baselines (exercise the 90-degree turn of OpenCV's vertical rectification).
LAYOUTS = {
    "horizontal": [(0.05, -0.35, 0.40), (0.14, -0.31, 0.43)],
    "reversed": [(0.14, -0.31, 0.43), (0.05, -0.35, 0.40)],
    "vertical": [(0.03, -0.36, 0.38), (0.04, -0.31, 0.47)],
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("matcher", ["flow", "disparity"])
def test_plane_depth_pointmaps_and_matches_are_metric(layout, matcher, texture):
    scene = scene_of(LAYOUTS[layout], texture)
    res = stereo_predictions(scene, config=StereoConfig(matcher=matcher, match_stride_px=4))
    assert res.dropped == [] and len(res.predictions) == 2 and len(res.correspondences) == 2
    for p in res.predictions:
        vi, vj = scene.views[p.i], scene.views[p.j]
        ok = p.C_ii > 0
        assert ok.mean() > 0.6, f"{layout}: only {ok.mean():.0%} of view {p.i} has a stereo depth"
        err = p.X_ii[..., 2][ok] - vi.depth[ok]
        # Metric without any scale fit: sub-3 mm median at ~0.55 m (0.5 %), small bias.
        assert np.median(np.abs(err)) < 0.003 and abs(np.median(err)) < 0.002, layout
        assert np.all(p.C_ii[ok] >= 1) and np.all(p.C_ii <= 10) and np.array_equal(p.Q_ii, p.C_ii)
        okj = p.C_ij > 0
        X_true = transform(vi.T_cam_world @ vj.T_world_cam, backproject(pixel_grid(*HW), vj.depth.astype(float), K))
        assert np.median(np.linalg.norm(p.X_ij[okj] - X_true[okj], axis=1)) < 0.004
    for m in res.correspondences:
        vi, vj = scene.views[m.i], scene.views[m.j]
        z = vi.depth[m.uv_i[:, 1].astype(int), m.uv_i[:, 0].astype(int)].astype(float)
        uv_true, _ = project(transform(vj.T_cam_world @ vi.T_world_cam, backproject(m.uv_i, z, K)), K)
        # Default 4 px grid in image i. Share of the grid pixels that view j sees which get a match, measured:
        # SGBM-derived ~0.7-0.9, DIS flow ~0.55 (fewer, but independent of the SGBM depth).
        g = pixel_grid(*HW)[::4, ::4].reshape(-1, 2)
        zg = vi.depth[g[:, 1].astype(int), g[:, 0].astype(int)].astype(float)
        uvg, _ = project(transform(vj.T_cam_world @ vi.T_world_cam, backproject(g, zg, K)), K)
        seen = np.sum((uvg[:, 0] >= 0) & (uvg[:, 0] <= HW[1] - 1) & (uvg[:, 1] >= 0) & (uvg[:, 1] <= HW[0] - 1))
        assert (0.45 if matcher == 'flow' else 0.6) * seen < len(m) <= seen, (len(m), seen)
        assert np.all(m.uv_i % 4 == 0)
        err = np.linalg.norm(uv_true - m.uv_j, axis=1)
        assert np.median(err) < 0.25 and np.mean(err < 1.0) > 0.95, (layout, matcher, np.median(err))  # pixels
        assert np.mean(m.conf > 3.0) > 0.8


def test_flow_matches_are_independent_of_the_sgbm_depth(texture):
    """Changing only the SGBM settings changes the depth prediction and the 'disparity' matches, but not the
    'flow' matches (they come from another matcher); the budget caps every ordered pair."""
    scene = scene_of(LAYOUTS["horizontal"], texture)
    runs = {(m, bs): stereo_predictions(scene, config=StereoConfig(matcher=m, block_size=bs))
            for m in ("flow", "disparity") for bs in (5, 9)}
    z5, z9 = (runs[("flow", bs)].predictions[0].X_ii[..., 2] for bs in (5, 9))
    assert np.abs(z5 - z9).max() > 1e-3
    for a, b in zip(runs[("flow", 5)].correspondences, runs[("flow", 9)].correspondences):
        assert np.array_equal(a.uv_i, b.uv_i) and np.array_equal(a.uv_j, b.uv_j) and np.array_equal(a.conf, b.conf)
    d5, d9 = (runs[("disparity", bs)].correspondences[0] for bs in (5, 9))
    assert len(d5) != len(d9) or not np.array_equal(d5.uv_j, d9.uv_j)
    capped = stereo_predictions(scene, config=StereoConfig(max_matches_per_pair=500, match_stride_px=2))
    full = stereo_predictions(scene, config=StereoConfig(max_matches_per_pair=0, match_stride_px=2))
    for c, f in zip(capped.correspondences, full.correspondences):
        assert len(c) == 500 < len(f) and np.isin(c.uv_i[:, 0] * 1e4 + c.uv_i[:, 1], f.uv_i[:, 0] * 1e4 + f.uv_i[:, 1]).all()


def test_pair_geometry_rectifies_rows(texture):
    scene = scene_of(LAYOUTS["vertical"], texture)
    g = rectify_pair(scene, 0, 1)
    assert not isinstance(g, str)
    # A world point lands on the same rectified row in both images, with d = f B / Z + offset.
    a, b = scene.views
    P = backproject(pixel_grid(*HW)[::17, ::17].reshape(-1, 2), a.depth[::17, ::17].ravel().astype(float), K)
    xy = {}
    for k, Pk in ((0, P), (1, transform(b.T_cam_world @ a.T_world_cam, P))):
        q = Pk @ g.R_rect_cam[k].T
        xy[k] = q[:, :2] / q[:, 2:] * g.f + g.P[k][:2, 2]
        if k == 0:
            Zr = q[:, 2]
    assert np.abs(xy[0][:, 1] - xy[1][:, 1]).max() < 1e-9
    d = xy[g.left][:, 0] - xy[g.right][:, 0]
    assert np.allclose(g.f * g.baseline_m / (d - g.disp_offset), Zr)
    assert np.all((d >= g.disp_min) & (d < g.disp_min + g.num_disp))


def test_unusable_pairs_are_dropped_with_reasons(texture, caplog):
    wide = scene_of([(0.0, -0.4, 0.4), (0.4, 0.0, 0.4)], texture)  # 60 degrees apart
    with caplog.at_level(logging.WARNING, logger="mg_factor.frontends.stereo"):
        res = stereo_predictions(wide)
    assert res.predictions == [] and len(res.dropped) == 1
    assert "viewing directions differ by 60 deg" in res.dropped[0][2] and "dropped pair (v0, v1)" in caplog.text
    tiny = scene_of([(0.05, -0.35, 0.40), (0.0505, -0.35, 0.40)], texture)  # 0.5 mm baseline
    assert "too small" in stereo_predictions(tiny).dropped[0][2]
    assert res.views_without_pairs(2) == [0, 1]


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "graspnet").is_dir(), reason="GraspNet sample not found")
def test_graspnet_both_cameras_against_sensor_depth():
    from mg_factor.datasets.graspnet import GraspNetConfig, GraspNetLoader

    scene = GraspNetLoader(DATA / "graspnet", GraspNetConfig(camera="both")).load([16, 135])
    res = stereo_predictions(scene)
    # RealSense/Kinect of the same view id are an 8 cm stereo pair; 16 vs 135 are 57 degrees apart.
    assert sorted(res.diagnostics) == [(0, 1), (2, 3)]
    assert len(res.dropped) == 4 and all("viewing directions differ by 57 deg" in r for _, _, r in res.dropped)
    err = np.concatenate([np.abs(p.X_ii[..., 2] - scene.views[p.i].depth)[(p.C_ii > 3) & (scene.views[p.i].depth > 0)]
                          for p in res.predictions])
    assert len(err) > 50000 and np.median(err) < 0.008 and np.mean(err < 0.01) > 0.6
