"""MASt3R-like simulator: measured statistics vs. the configured error model, against exact ground truth."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.stats import spearmanr

from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.errors import InputError
from mg_factor.frontends.simulator import SimulatorConfig, all_ordered_pairs, simulate_correspondences, \
    simulate_correspondences_with_truth, simulate_predictions, simulate_predictions_with_truth, \
    true_correspondence, true_pair_scale, true_scale
from mg_factor.types import Scene, View, backproject, pixel_grid, sample_bilinear, transform

CFG = SimulatorConfig()
NODESC = replace(CFG, descriptors=False)


@pytest.fixture(scope="module")
def scene():
    return make_tabletop_scene(2, SyntheticSceneConfig(n_views=3, width=256, height=144)).scene


@pytest.fixture(scope="module")
def full_res_scene():
    return make_tabletop_scene(3, SyntheticSceneConfig(n_views=2)).scene


@pytest.fixture(scope="module")
def sims(scene):
    return {"smooth": simulate_predictions_with_truth(scene, all_ordered_pairs(3), NODESC, 5),
            "pixel_noise": simulate_predictions_with_truth(
                scene, all_ordered_pairs(3), replace(SimulatorConfig.pixel_noise(), descriptors=False), 5)}


def test_presets():
    assert SimulatorConfig() == SimulatorConfig.smooth()
    px = SimulatorConfig.pixel_noise()
    assert px.pixel_noise_log_sigma >= 4 * CFG.pixel_noise_log_sigma
    assert px.distortion_log_rms < CFG.distortion_log_rms
    assert all_ordered_pairs(3) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]


def test_pair_scale_spread_matches_config():
    s = np.log([true_pair_scale(i, j, CFG, seed) for seed in range(40) for i in range(5) for j in range(5) if i != j])
    assert len(s) == 800
    assert abs(np.std(s) - CFG.scale_log_sigma) < 0.012 and abs(np.mean(s)) < 0.015
    assert true_pair_scale(0, 1, CFG, 0) != true_pair_scale(1, 0, CFG, 0)  # each ordered pair differs


@pytest.mark.parametrize("preset", ["smooth", "pixel_noise"])
def test_true_scale_recovers_the_pair_scale(scene, sims, preset):
    """The distortion is zero-median in log depth, so exp(median log(Z_gt / Z_ii)) is exactly 1 / s_ij."""
    for pred, truth in sims[preset]:
        s_meas = 1.0 / true_scale(pred.X_ii[..., 2], scene.views[pred.i].depth)
        assert abs(s_meas / truth.scale - 1) < 1.5e-3
        assert abs(np.median(truth.log_distortion_ii)) < 1e-9 and abs(np.median(truth.log_distortion_ij)) < 1e-9


@pytest.mark.parametrize("preset", ["smooth", "pixel_noise"])
def test_noise_and_distortion_levels_match_config(scene, sims, preset):
    cfg = CFG if preset == "smooth" else SimulatorConfig.pixel_noise()
    for pred, t in sims[preset]:
        log_ratio = np.log(pred.X_ii[..., 2] / scene.views[pred.i].depth / t.scale)
        # smooth part: cosine field with the configured RMS plus a small depth warp
        rms = np.sqrt(np.mean(t.log_distortion_ii ** 2))
        assert cfg.distortion_log_rms * 0.9 < rms < cfg.distortion_log_rms * 1.6 + 3 * cfg.depth_warp_log_sigma
        # per-pixel part, normalised by the per-pixel difficulty, has the configured std
        ok = ~t.flying_ii
        r = (log_ratio - t.log_distortion_ii)[ok] / np.exp(t.log_difficulty_ii[ok])
        assert abs(np.std(r) / cfg.pixel_noise_log_sigma - 1) < 0.05
        assert abs(np.mean(r)) < 0.05 * cfg.pixel_noise_log_sigma


def test_pixel_noise_preset_is_rougher_but_smoother_errors_smaller(scene, sims):
    def hf_lf(sim):
        hf, lf = [], []
        for pred, t in sim:
            r = np.log(pred.X_ii[..., 2] / scene.views[pred.i].depth / t.scale)
            ok = ~t.flying_ii
            hf.append(np.median(np.abs(r - t.log_distortion_ii)[ok]))
            lf.append(np.sqrt(np.mean(t.log_distortion_ii ** 2)))
        return np.mean(hf), np.mean(lf)
    hf_s, lf_s = hf_lf(sims["smooth"])
    hf_p, lf_p = hf_lf(sims["pixel_noise"])
    assert hf_s < lf_s  # smooth preset: smooth error dominates
    assert hf_p > lf_p  # pixel-noise preset: per-pixel noise dominates
    assert hf_p > 3 * hf_s


def test_flying_pixels_sit_at_discontinuities(scene, sims):
    pred, t = sims["smooth"][0]
    Z = scene.views[pred.i].depth
    logZ = np.log(Z)
    jump = np.zeros(Z.shape, bool)
    dh = np.abs(np.diff(logZ, axis=1)) > CFG.edge_log_jump
    jump[:, 1:] |= dh
    jump[:, :-1] |= dh
    near = cv2.dilate(jump.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    dv = np.abs(np.diff(logZ, axis=0)) > CFG.edge_log_jump
    near |= cv2.dilate(np.pad(dv, ((0, 1), (0, 0))).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert t.flying_ii.sum() > 50 and np.all(near[t.flying_ii])
    # their depth lies between the local foreground and background (interpolated), not beyond
    zmin = cv2.erode(Z, np.ones((9, 9), np.uint8))
    zmax = cv2.dilate(Z, np.ones((9, 9), np.uint8))
    z = pred.X_ii[..., 2][t.flying_ii] / t.scale
    assert np.mean((z > zmin[t.flying_ii] * 0.97) & (z < zmax[t.flying_ii] * 1.03)) > 0.97
    moved = np.abs(z / Z[t.flying_ii] - 1) > 0.05
    assert moved.mean() > 0.2


@pytest.mark.parametrize("preset", ["smooth", "pixel_noise"])
def test_confidences_fall_where_errors_are_large(scene, sims, preset):
    for pred, t in sims[preset]:
        assert pred.C_ii.min() >= 1.0 and pred.Q_ii.min() >= 0.0
        assert 5 < np.median(pred.C_ii) < 20 and np.percentile(pred.C_ii, 99) < 40
        err = np.abs(np.log(pred.X_ii[..., 2] / scene.views[pred.i].depth / t.scale) - t.log_distortion_ii)
        assert spearmanr(pred.C_ii.ravel(), err.ravel())[0] < -0.3
        assert spearmanr(pred.Q_ii.ravel(), err.ravel())[0] < -0.2
        assert pred.C_ii[t.flying_ii].mean() < pred.C_ii[~t.flying_ii].mean() / 3
        assert np.median(pred.C_ii[t.flying_ii]) < 3.0  # tau_C = 3 removes most flying pixels


def test_X_ij_is_image_j_in_camera_i(scene, sims):
    for pred, t in sims["smooth"]:
        vi, vj = scene.views[pred.i], scene.views[pred.j]
        H, W = vj.hw
        p_true = transform(vi.T_cam_world @ vj.T_world_cam,
                           backproject(pixel_grid(H, W), vj.depth.astype(np.float64), vj.K))
        rel = np.linalg.norm(pred.X_ij / t.scale - p_true, axis=-1) / p_true[..., 2]
        assert np.median(rel) < 0.025  # distortion ~1.2 % + 0.2 deg pose error
        s_meas = 1.0 / true_scale(pred.X_ij[..., 2], p_true[..., 2])
        assert abs(s_meas / t.scale - 1) < 0.02


def test_descriptors_match_the_same_surface_point(full_res_scene):
    sc = full_res_scene
    (p01, _), (p10, _) = simulate_predictions_with_truth(sc, [(0, 1), (1, 0)], CFG, 0)
    for D in (p01.D_ii, p01.D_ij, p10.D_ii):
        assert D.shape == (*sc.hw, 24) and np.allclose(np.linalg.norm(D, axis=-1), 1, atol=1e-5)
    H, W = sc.hw
    uv = pixel_grid(H, W)[4:-4:3, 4:-4:3].reshape(-1, 2)
    uv_j, _, vis = true_correspondence(sc, 0, 1, uv)
    uv, uv_j = uv[vis], uv_j[vis]
    Di = p01.D_ii[uv[:, 1].astype(int), uv[:, 0].astype(int)]

    def sim(shift):
        Dj = sample_bilinear(p10.D_ii, uv_j + [shift, 0])
        return np.median(np.sum(Di * Dj, 1) / np.linalg.norm(Dj, axis=1))
    s0, s1, s3 = sim(0), sim(1), sim(3)
    assert s0 > 0.88 and s1 < s0 - 0.05 and s3 < 0.55
    # D_ij of pair (0, 1) describes image 1 like D_ii of pair (1, 0)
    a = p01.D_ij.reshape(-1, 24)
    b = p10.D_ii.reshape(-1, 24)
    assert np.median(np.sum(a * b, 1)) > 0.9


def test_correspondences_come_from_true_reprojection(scene):
    out = simulate_correspondences_with_truth(scene, all_ordered_pairs(3), CFG, 1)
    preds = simulate_predictions(scene, all_ordered_pairs(3), NODESC, 1)
    n_out = n_all = 0
    for (c, t), pred in zip(out, preds):
        assert len(c) > 300
        inl = ~t.is_outlier
        uv_true, _, vis = true_correspondence(scene, c.i, c.j, c.uv_i)
        assert vis.all() and np.allclose(uv_true, t.uv_j_true, atol=1e-6)
        err = c.uv_j[inl] - uv_true[inl]
        assert abs(np.std(err) / CFG.match_noise_px - 1) < 0.1 and np.abs(err).max() < 6 * CFG.match_noise_px
        d_out = np.linalg.norm(c.uv_j[t.is_outlier] - uv_true[t.is_outlier], axis=1)
        assert np.all(d_out > 1.0)  # clipped at the border at worst
        # conf = sqrt(Q_ii(x_i) Q_ij(x_j)) with the predictions' Q maps (paper eq. 3), unfiltered
        q = np.sqrt(sample_bilinear(pred.Q_ii.astype(np.float64), c.uv_i[inl])
                    * sample_bilinear(pred.Q_ij.astype(np.float64), c.uv_j[inl]))
        assert np.allclose(c.conf[inl], q, rtol=1e-5)
        assert np.mean(c.conf[inl] > 3.0) > 0.7 and np.any(c.conf < 3.0)
        n_out += int(t.is_outlier.sum())
        n_all += len(c)
    share = n_out / n_all
    assert abs(share - CFG.outlier_share) < 4 * np.sqrt(CFG.outlier_share / n_all) + 1e-3
    conf_out = np.concatenate([c.conf[t.is_outlier] for c, t in out])
    assert 0.25 < np.mean(conf_out > 3.0) < 0.75  # a share of the outliers is confidently wrong


def test_true_correspondence_round_trips(scene):
    H, W = scene.hw
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [W - 1, H - 1], (2000, 2))
    uv_j, _, vis = true_correspondence(scene, 0, 1, uv)
    back, _, vis_b = true_correspondence(scene, 1, 0, uv_j[vis])
    good = vis_b
    assert vis.mean() > 0.2 and good.mean() > 0.9
    assert np.median(np.linalg.norm(back[good] - uv[vis][good], axis=1)) < 0.01


def test_deterministic_and_independent_of_the_pair_list(scene):
    a = simulate_predictions(scene, [(0, 1)], NODESC, 3)[0]
    b = simulate_predictions(scene, [(2, 1), (0, 1)], NODESC, 3)[1]
    c = simulate_predictions(scene, [(0, 1)], NODESC, 4)[0]
    assert np.array_equal(a.X_ii, b.X_ii) and np.array_equal(a.C_ij, b.C_ij) and np.array_equal(a.Q_ii, b.Q_ii)
    assert not np.array_equal(a.X_ii, c.X_ii)
    m1 = simulate_correspondences(scene, [(0, 1)], CFG, 3)[0]
    m2 = simulate_correspondences(scene, [(1, 0), (0, 1)], CFG, 3)[1]
    assert np.array_equal(m1.uv_j, m2.uv_j) and np.array_equal(m1.conf, m2.conf)


def test_bad_input_names_the_problem(scene):
    with pytest.raises(InputError, match=r"pair \(1, 1\)"):
        simulate_predictions(scene, [(1, 1)], NODESC)
    with pytest.raises(InputError, match=r"pair \(0, 3\)"):
        simulate_correspondences(scene, [(0, 3)], CFG)
    v = scene.views[0]
    no_depth = Scene("nodepth", (View("a", v.rgb, v.K, v.T_world_cam), scene.views[1]))
    with pytest.raises(InputError, match="view 'a'.*depth"):
        simulate_predictions(no_depth, [(0, 1)], NODESC)
