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


# --------------------------------------------------------------------------- error families
from scipy.stats import kurtosis, t as student_t  # noqa: E402

from mg_factor.frontends.simulator import FAMILIES, FamilyRanges, family_config  # noqa: E402

DRAWN = [f for f in FAMILIES if f not in ("smooth", "pixel_noise")]
RANGES = FamilyRanges()


def _family_sims(scene, name, seed):
    _, cfg = family_config(name, seed)
    return cfg, simulate_predictions_with_truth(scene, all_ordered_pairs(3), replace(cfg, descriptors=False), seed)


def _noise_residual(scene, pred, t):
    """Per-pixel log-depth noise / difficulty, off flying and bleeding pixels (exact truth)."""
    log_ratio = np.log(pred.X_ii[..., 2] / scene.views[pred.i].depth / t.scale)
    ok = ~t.flying_ii & ~t.bleed_ii
    return (log_ratio - t.log_distortion_ii)[ok] / np.exp(t.log_difficulty_ii[ok])


def test_family_parameters_are_drawn_per_scene_inside_their_ranges():
    for name in DRAWN:
        cfgs = [family_config(name, s)[1] for s in range(12)]
        assert family_config(name, 3) == family_config(name, 3)  # seeded
        scales = np.exp([c.scale_log_mean for c in cfgs])
        assert np.all((scales >= 0.5) & (scales <= 2.0)) and scales.min() < 0.8 and scales.max() > 1.25
        assert len({c.scale_log_mean for c in cfgs}) == 12  # a new draw per scene
    for c in (family_config("flat_descriptors", s)[1] for s in range(12)):
        assert RANGES.descriptor_cell_m[0] <= c.descriptor_cell_m <= RANGES.descriptor_cell_m[1]
        snr = 1 / (c.descriptor_noise_sigma * np.sqrt(c.descriptor_dim))
        assert RANGES.descriptor_snr[0] - 1e-9 <= snr <= RANGES.descriptor_snr[1] + 1e-9
    for c in (family_config("heavy_tail", s)[1] for s in range(12)):
        assert 2 <= c.pixel_noise_dof <= 5 and RANGES.noise_log_sigma[0] <= c.pixel_noise_log_sigma <= RANGES.noise_log_sigma[1]
    assert {family_config("edge_bleed", s)[1].edge_bleed_px for s in range(30)} == {1, 2, 3, 4, 5}
    # presets draw nothing; 'random' draws a family per seed and reports which
    assert family_config("smooth", 7) == ("smooth", SimulatorConfig())
    drawn = {family_config("random", s)[0] for s in range(30)}
    assert drawn <= set(DRAWN) and len(drawn) >= 4
    name, cfg = family_config("random", 5)
    assert family_config(name, 5) == (name, cfg)
    with pytest.raises(InputError, match="unknown simulator family 'bogus'"):
        family_config("bogus", 0)


@pytest.mark.parametrize("name", DRAWN)
def test_scene_scale_lies_in_range_on_top_of_the_pair_spread(scene, name):
    """The measured scale of every pair's X_ii (against exact depth) is the scene scale times s_ij's spread."""
    for seed in (0, 1):
        cfg, sims = _family_sims(scene, name, seed)
        measured = np.array([1.0 / true_scale(p.X_ii[..., 2], scene.views[p.i].depth) for p, _ in sims])
        truth = np.array([t.scale for _, t in sims])
        # zero-median errors: true_scale still recovers s_ij (to 1 %: heavy tails and bleeding move the median)
        assert np.allclose(measured, truth, rtol=1e-2)
        scene_scale = np.exp(np.mean(np.log(measured)))
        # geometric mean of 6 pairs: within 3 sigma of the pair spread around the drawn scene scale
        assert abs(np.log(scene_scale) - cfg.scale_log_mean) < 3 * cfg.scale_log_sigma / np.sqrt(len(sims))
        assert 0.5 * np.exp(-0.2) < scene_scale < 2.0 * np.exp(0.2)


def test_flat_descriptors_are_flat_around_the_true_match(full_res_scene):
    """Locally flat: 1-2 px off the true match the cosine is (nearly) the cosine at the match, unlike smooth."""
    sc = full_res_scene
    H, W = sc.hw
    uv = pixel_grid(H, W)[4:-4:3, 4:-4:3].reshape(-1, 2)
    uv_j, _, vis = true_correspondence(sc, 0, 1, uv)
    uv, uv_j = uv[vis], uv_j[vis]
    ang = np.random.default_rng(1).uniform(0, 2 * np.pi, len(uv))
    direction = np.stack([np.cos(ang), np.sin(ang)], 1)

    def shares(cfg):
        (p01, _), (p10, _) = simulate_predictions_with_truth(sc, [(0, 1), (1, 0)], cfg, 0)
        Di = p01.D_ii[uv[:, 1].astype(int), uv[:, 0].astype(int)]

        def cos(shift):
            Dj = sample_bilinear(p10.D_ii, uv_j + shift * direction)
            return np.sum(Di * Dj, 1) / np.linalg.norm(Dj, axis=1)
        c0 = cos(0)
        return [np.mean(cos(s) > c0 - 0.05) for s in (1, 2, 3)], np.median(c0 - cos(1))

    smooth, _ = shares(CFG)
    assert smooth[0] < 0.15 and smooth[1] < 0.05  # smooth: the cosine peaks sharply at the match
    for seed in (0, 1, 2):
        cfg = family_config("flat_descriptors", seed)[1]
        (s1, s2, s3), gap1 = shares(cfg)
        # measured 0.55-0.73 / 0.37-0.58 / 0.26-0.46 over seeds 0-4 (cells 9-19 mm, SNR 2.1-4.6)
        assert s1 > 0.5 and s2 > 0.3 and s3 > 0.2 and gap1 < 0.05, (seed, s1, s2, s3, gap1)


@pytest.mark.parametrize("seed", [0, 1])
def test_heavy_tail_noise_is_student_t(scene, seed):
    cfg, sims = _family_sims(scene, "heavy_tail", seed)
    for pred, t in sims:
        r = _noise_residual(scene, pred, t) / cfg.pixel_noise_log_sigma
        # excess kurtosis: Gaussian 0, Student-t with 2-5 dof >= 6 (infinite <= 4); measured 10-18
        assert kurtosis(r) > 5
        # the scale is the configured one: the median |r| is the t quantile
        assert abs(np.median(np.abs(r)) / student_t.ppf(0.75, cfg.pixel_noise_dof) - 1) < 0.05
    for pred, t in _family_sims(scene, "smooth", seed)[1]:
        assert abs(kurtosis(_noise_residual(scene, pred, t))) < 0.3


def test_warp_bias_adds_an_affine_offset_and_a_radial_warp(scene):
    """The extra log distortion of warp_bias is exactly log(1 + b medZ / Z) + k r^2 (+ const) per pair image."""
    cfg, sims = _family_sims(scene, "warp_bias", 0)
    base = replace(cfg, affine_offset_rel_sigma=0.0, radial_warp_log_sigma=0.0, descriptors=False)
    plain = simulate_predictions_with_truth(scene, all_ordered_pairs(3), base, 0)
    H, W = scene.hw
    vv, uu = np.mgrid[0:H, 0:W]
    r2 = ((uu - (W - 1) / 2) ** 2 + (vv - (H - 1) / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    bs, ks, rms_w, rms_p = [], [], [], []
    for (_, t), (_, t0) in zip(sims, plain):
        Z = scene.views[t.i].depth.astype(np.float64)
        extra = (t.log_distortion_ii - t0.log_distortion_ii).astype(np.float64).ravel()
        A = np.stack([np.ones(Z.size), np.median(Z) / Z.ravel(), r2.ravel()], 1)
        # log(1 + b x) is nearly b x for |b| of a few %; fit and check the residual is second order
        coef, *_ = np.linalg.lstsq(A, extra, rcond=None)
        assert np.sqrt(np.mean((A @ coef - extra) ** 2)) < 0.1 * np.sqrt(np.mean((extra - extra.mean()) ** 2)) + 1e-5
        bs.append(coef[1])
        ks.append(coef[2])
        rms_w.append(np.sqrt(np.mean(t.log_distortion_ii ** 2)))
        rms_p.append(np.sqrt(np.mean(t0.log_distortion_ii ** 2)))
    assert 0.2 * cfg.affine_offset_rel_sigma < np.sqrt(np.mean(np.square(bs))) < 3 * cfg.affine_offset_rel_sigma
    assert 0.2 * cfg.radial_warp_log_sigma < np.sqrt(np.mean(np.square(ks))) < 3 * cfg.radial_warp_log_sigma
    assert np.mean(rms_w) > 1.1 * np.mean(rms_p)  # measured 1.54 % vs 1.22 %


def test_edge_bleeding_gives_background_pixels_the_foreground_depth(scene):
    for seed in (0, 1):
        cfg, sims = _family_sims(scene, "edge_bleed", seed)
        w = cfg.edge_bleed_px
        for pred, t in sims:
            Z = scene.views[pred.i].depth
            fg = cv2.erode(Z, np.ones((2 * w + 1,) * 2, np.uint8))
            b = t.bleed_ii
            assert 0.005 < b.mean() < 0.15  # measured 3-7 % at 256x144
            assert np.all(Z[b] > fg[b] * np.exp(cfg.edge_log_jump))  # on the far side of an edge
            z = pred.X_ii[..., 2][b] / t.scale / np.exp(t.log_distortion_ii[b])
            noise = 6 * cfg.pixel_noise_log_sigma * np.exp(cfg.difficulty_log_max)
            assert np.all(np.abs(np.log(z / fg[b])) < noise)  # took the foreground depth
            assert np.median(np.abs(np.log(z / Z[b]))) > 0.04  # far from its own depth
            # confidently wrong: C of bleeding pixels passes tau_C = 3 like an interior pixel's (smooth: ~3 there);
            # Q stays lower (background near an edge is often occluded in the other view): measured 2.6-7
            assert np.median(pred.C_ii[b]) > 5 and np.median(pred.Q_ii[b]) > 2
    assert not _family_sims(scene, "smooth", 0)[1][0][1].bleed_ii.any()


def _conf_error_rho(scene, sims):
    rho = []
    for pred, t in sims:
        err = np.abs(np.log(pred.X_ii[..., 2] / scene.views[pred.i].depth / t.scale) - t.log_distortion_ii)
        rho.append(spearmanr(pred.C_ii.ravel(), err.ravel())[0])
    return np.array(rho)


def test_weak_confidences_barely_follow_the_error(scene):
    assert np.all(_conf_error_rho(scene, _family_sims(scene, "smooth", 0)[1]) < -0.3)  # measured -0.44
    for seed in (0, 1, 2):
        rho = _conf_error_rho(scene, _family_sims(scene, "weak_conf", seed)[1])
        assert np.all(rho > -0.2) and np.all(rho < 0.05), rho  # measured -0.06 .. -0.12


def test_mixed_carries_every_error_kind(scene):
    cfg, sims = _family_sims(scene, "mixed", 0)
    assert cfg.descriptor_cell_m > 0 and np.isfinite(cfg.pixel_noise_dof) and cfg.edge_bleed_px >= 1
    assert cfg.affine_offset_rel_sigma > 0 and cfg.radial_warp_log_sigma > 0 and cfg.conf_gain < 0.5
    assert all(t.bleed_ii.any() for _, t in sims)
    assert all(kurtosis(_noise_residual(scene, p, t)) > 5 for p, t in sims)
    assert np.all(_conf_error_rho(scene, sims) > -0.2)


def test_defaults_are_unchanged_by_the_family_fields(scene):
    """New error kinds are off by default and draw after the original terms: smooth is bit-identical to a
    config that spells the old fields out."""
    a = simulate_predictions(scene, [(0, 1)], NODESC, 3)[0]
    b = simulate_predictions(scene, [(0, 1)], replace(NODESC, affine_offset_rel_sigma=0.0, edge_bleed_px=0,
                                                      pixel_noise_dof=float("inf")), 3)[0]
    assert np.array_equal(a.X_ii, b.X_ii) and np.array_equal(a.C_ii, b.C_ii)
