"""Dense MASt3R-SLAM-style matching, checked against exact correspondences of analytic scenes.

Fixture: a tilted plane (optionally with a floating square occluder in front of it) seen by two cameras;
pointmaps come from the exact depth (optionally with a smooth lateral error of a few pixels, like a
network's), descriptors are a fixed random-Fourier-feature function of the world point (identical for
the same surface point in both views).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mg_factor.errors import InputError
from mg_factor.frontends import matching as mt
from mg_factor.frontends.matching import MatchingConfig, match_errors_px, match_pair, match_predictions
from mg_factor.types import (Correspondences, PairPrediction, Scene, View, backproject, invert_rigid, pixel_grid,
                             sample_bilinear, transform)


# --------------------------------------------------------------------------- analytic fixture
def _rot_y(deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


PLANE_N = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0])


def _depth(K, T_world_cam, H, W, occluder: bool):
    """z-depth of the plane PLANE_N . p = 1 and, optionally, a square z = 0.6, |x|, |y| < 0.08 in front."""
    rc = backproject(pixel_grid(H, W), np.ones((H, W)), K)
    rw = rc @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    t = (1.0 - PLANE_N @ c) / (rw @ PLANE_N)
    if occluder:
        t2 = (0.6 - c[2]) / rw[..., 2]
        hit = c + t2[..., None] * rw
        inside = (np.abs(hit[..., 0] - 0.02) < 0.08) & (np.abs(hit[..., 1]) < 0.08) & (t2 > 0)
        t = np.where(inside & (t2 < t), t2, t)
    return t


def _scene(H=96, W=128, f=110.0, occluder=False):
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    views = []
    for k, (tx, ang) in enumerate(((0.0, 0.0), (0.12, -6.0))):
        T = np.eye(4)
        T[:3, :3] = _rot_y(ang)
        T[:3, 3] = [tx, 0.02, 0.0]
        views.append(View(str(k), np.zeros((H, W, 3), np.uint8), K, T, depth=_depth(K, T, H, W, occluder),
                          depth_is_exact=True))
    return Scene("plane", tuple(views))


def _descriptors(p_world, dim=24, freq=40.0):
    rng = np.random.default_rng(0)
    D = np.sin(p_world @ (rng.normal(size=(3, dim)) * freq) + rng.uniform(0, 2 * np.pi, dim))
    return D / np.linalg.norm(D, axis=-1, keepdims=True)


def _prediction(scene, i=0, j=1, noise_px=0.0, Q=None):
    vi, vj = scene.views[i], scene.views[j]
    H, W = vi.hw
    uv = pixel_grid(H, W)
    P_i = backproject(uv, vi.depth.astype(np.float64), vi.K)
    P_j = backproject(uv, vj.depth.astype(np.float64), vj.K)
    X_ij = transform(invert_rigid(vi.T_world_cam) @ vj.T_world_cam, P_j)
    if noise_px:  # smooth lateral error of up to noise_px pixels, as a network's pointmap would have
        v, u = np.mgrid[0:H, 0:W]
        du = noise_px * np.sin(u / 9.0 + 1.0) * np.cos(v / 7.0)
        dv = noise_px * np.cos(u / 11.0) * np.sin(v / 8.0 + 0.5)
        X_ij = X_ij + np.stack([du, dv, 0 * du], -1) * (X_ij[..., 2:3] / vi.K[0, 0])
    one = np.ones((H, W))
    Q_ii, Q_ij = (5 * one, 5 * one) if Q is None else Q
    return PairPrediction(i, j, P_i, X_ij, 2 * one, 2 * one, Q_ii, Q_ij,
                          _descriptors(transform(vi.T_world_cam, P_i)), _descriptors(transform(vj.T_world_cam, P_j)))


EXACT = MatchingConfig(stride_px=2, keep_subpixel=True)


# --------------------------------------------------------------------------- accuracy
def test_exact_pointmaps_give_subpixel_matches():
    scene = _scene()
    corr = match_pair(_prediction(scene), EXACT)
    err = match_errors_px(corr, scene)
    # ~70 % of the 64x48 query grid overlaps image i on this pair.
    assert len(corr) > 0.6 * 64 * 48
    assert np.median(err) < 0.01 and np.mean(err <= 0.75) > 0.99 and np.all(err <= 2.0)


@pytest.mark.parametrize("windows", [None, ((3, 2), (2, 1))])  # auto at 128x96 = ((3, 1),); pooled coarse + fine
def test_descriptor_refinement_corrects_pointmap_error(windows):
    scene = _scene()
    pred = _prediction(scene, noise_px=3.0)
    proj_only = match_errors_px(match_pair(pred, MatchingConfig(stride_px=2, refine_windows=())), scene)
    refined = match_errors_px(match_pair(pred, MatchingConfig(stride_px=2, refine_windows=windows)), scene)
    assert np.mean(proj_only <= 2.0) < 0.7 and np.median(proj_only) > 1.5
    assert np.mean(refined <= 2.0) > 0.98 and np.median(refined) < 0.6


def test_3d_check_rejects_occluded_pixels():
    scene = _scene(occluder=True)
    pred = _prediction(scene)
    kept = mt.matching_accuracy(match_predictions([pred], EXACT), scene)
    loose = mt.matching_accuracy(match_predictions([pred], MatchingConfig(stride_px=2, max_dist_rel=1e3,
                                                                          min_descriptor_score=-1)), scene)
    # Without the check (and without the descriptor check, which catches most of these too), background pixels of j hidden behind the square in i are matched to the square.
    assert loose["no_true_match"] > 0.01
    assert kept["no_true_match"] < 0.001 and kept["within_2px"] > 0.99
    assert kept["n_matches"] < loose["n_matches"]


def test_confidence_is_geometric_mean_and_filtered():
    scene = _scene()
    H, W = scene.hw
    v, u = np.mgrid[0:H, 0:W]
    Q_ii, Q_ij = 1.0 + u / 20.0, 1.0 + v / 10.0
    pred = _prediction(scene, Q=(Q_ii, Q_ij))
    all_ = match_pair(pred, MatchingConfig(stride_px=2, tau_Q=0.0))
    want = np.sqrt(Q_ii[np.round(all_.uv_i[:, 1]).astype(int), np.round(all_.uv_i[:, 0]).astype(int)]
                   * sample_bilinear(Q_ij, all_.uv_j))
    np.testing.assert_allclose(all_.conf, want, rtol=1e-5)
    kept = match_pair(pred, MatchingConfig(stride_px=2, tau_Q=3.0))
    assert len(kept) == int(np.sum(want > 3.0)) and np.all(kept.conf > 3.0)


def test_lm_converges_from_offset_start():
    scene = _scene()
    pred = _prediction(scene)
    corr = match_pair(pred, MatchingConfig(stride_px=4, refine_windows=()))
    truth, ok = mt.true_correspondence(scene, 0, 1, corr.uv_j)
    rays = mt._ray_stack(torch.from_numpy(pred.X_ii)[None])
    q = mt._unit(torch.from_numpy(pred.X_ij[corr.uv_j[:, 1].astype(int), corr.uv_j[:, 0].astype(int)])[None])
    start = torch.from_numpy(truth + [4.0, -3.0]).float()[None]
    p, resid = mt._lm_rays(rays, q, start, iters=6, lam0=1e-3)
    err = np.linalg.norm(p[0].numpy() - truth, axis=1)[ok]
    assert np.median(err) < 0.01 and np.mean(err < 0.1) > 0.97


def test_batching_pairs_changes_nothing():
    scene = _scene(occluder=True)
    preds = [_prediction(scene, 0, 1, noise_px=2.0), _prediction(scene, 1, 0, noise_px=1.0)]
    a = match_predictions(preds, MatchingConfig(pairs_per_batch=1))
    b = match_predictions(preds, MatchingConfig(pairs_per_batch=8))
    for x, y in zip(a, b):
        assert (x.i, x.j) == (y.i, y.j)
        np.testing.assert_allclose(x.uv_i, y.uv_i, atol=1e-4)
        np.testing.assert_array_equal(x.uv_j, y.uv_j)


def test_reverse_pair_is_accurate_too():
    scene = _scene(occluder=True)
    acc = mt.matching_accuracy([match_pair(_prediction(scene, 1, 0, noise_px=2.0), EXACT)], scene)
    assert acc["within_2px"] > 0.97 and acc["n_matches"] > 1500


# --------------------------------------------------------------------------- scorer and input checks
def test_scorer_counts_true_and_shifted_matches():
    scene = _scene()
    uv_j = pixel_grid(*scene.hw)[10:80:5, 10:110:5].reshape(-1, 2)
    uv_i, ok = mt.true_correspondence(scene, 0, 1, uv_j)
    good = Correspondences(0, 1, uv_i[ok], uv_j[ok], np.ones(ok.sum()))
    shifted = Correspondences(0, 1, uv_i[ok] + [2.5, 0.0], uv_j[ok], np.ones(ok.sum()))
    assert mt.matching_accuracy([good], scene)["within_2px"] == 1.0
    assert mt.matching_accuracy([shifted], scene)["within_2px"] == 0.0
    assert mt.matching_accuracy([good, shifted], scene)["n_matches"] == 2 * ok.sum()


def test_bad_input_rejected():
    scene = _scene()
    small = _scene(H=48, W=64)
    with pytest.raises(InputError, match="all pairs must share one working resolution"):
        match_predictions([_prediction(scene), _prediction(small)])
    with pytest.raises(InputError, match="no pair predictions"):
        match_predictions([])
    with pytest.raises(InputError, match="stride_px must be >= 1"):
        match_predictions([_prediction(small)], MatchingConfig(stride_px=0))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    scene = _scene(occluder=True)
    pred = _prediction(scene, noise_px=2.0)
    a = match_pair(pred, MatchingConfig(device="cpu"))
    b = match_pair(pred, MatchingConfig(device="cuda"))
    assert abs(len(a) - len(b)) <= 0.002 * len(a)
    assert mt.matching_accuracy([b], scene)["within_2px"] > 0.97


# --------------------------------------------------------------------------- synthetic tabletop + simulator
def test_synthetic_tabletop_at_512x288_meets_the_2px_bar():
    from dataclasses import replace

    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    from mg_factor.frontends.simulator import all_ordered_pairs, simulate_predictions

    scene = make_tabletop_scene(1, replace(SyntheticSceneConfig(), n_views=3)).scene
    assert scene.hw == (288, 512)
    preds = simulate_predictions(scene, all_ordered_pairs(3), seed=1)
    acc = mt.matching_accuracy(match_predictions(preds), scene)
    proj = mt.matching_accuracy(match_predictions(preds, MatchingConfig(refine_windows=())), scene)
    assert acc["within_2px"] >= 0.9 and acc["n_matches"] > 6 * 2000 and acc["median_error_px"] < 0.6
    assert proj["within_2px"] < acc["within_2px"] - 0.3  # the simulator's pointmap error needs the descriptors


def _tabletop(preset: str, seed: int, n_views: int):
    from dataclasses import replace

    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    from mg_factor.demo import simulator_preset
    from mg_factor.frontends.simulator import all_ordered_pairs, simulate_predictions

    scene = make_tabletop_scene(seed, replace(SyntheticSceneConfig(), n_views=n_views)).scene
    return scene, simulate_predictions(scene, all_ordered_pairs(n_views), simulator_preset(preset), seed)


def test_descriptor_check_removes_false_matches_not_true_ones():
    # Where the projective step lands beyond the refinement's reach of the true match (flying pixels /
    # misaligned layers of X_ij), the window argmax is a low-similarity spurious peak: the check drops it.
    scene, preds = _tabletop("pixel_noise", 1, 3)
    err = {s: np.concatenate([match_errors_px(c, scene)
                              for c in match_predictions(preds, MatchingConfig(min_descriptor_score=s))])
           for s in (-1.0, MatchingConfig().min_descriptor_score)}
    off, on = err[-1.0], err[MatchingConfig().min_descriptor_score]
    assert np.sum(on > 2) < 0.4 * np.sum(off > 2)          # most matches > 2 px off (or occluded) are gone
    assert np.sum(on <= 2) > 0.95 * np.sum(off <= 2)       # true matches stay (measured 96.5 %)
    assert np.mean(on <= 2) > 0.97


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["pixel_noise", "smooth"])
def test_demo_with_dense_matcher_is_within_20_percent_of_ground_truth_matches(preset):
    # Issue 6 bar, seed 0: the refined depth error with the real matcher vs the simulator's correspondences.
    from mg_factor.demo import DemoConfig, run_demo

    m = {k: run_demo(DemoConfig(seed=0, preset=preset, matcher=k)).report["metrics"]
         for k in ("dense", "ground_truth")}
    for key in ("abs_rel", "median_abs_mm"):
        assert m["dense"]["refined"]["matched"][key] <= 1.2 * m["ground_truth"]["refined"]["matched"][key]
    assert m["dense"]["fused"]["chamfer_mm"] <= 1.2 * m["ground_truth"]["fused"]["chamfer_mm"]


def test_matching_from_a_prediction_file_with_float16_descriptors(tmp_path):
    from mg_factor.frontends.mast3r import PredictionSet, ResizeSpec, load_predictions, write_predictions

    scene = _scene(occluder=True)
    preds = (_prediction(scene, 0, 1, noise_px=2.0), _prediction(scene, 1, 0, noise_px=2.0))
    K = np.stack([v.K for v in scene.views])
    spec = ResizeSpec(scene.hw, scene.hw, (1.0, 1.0), (0.0, 0.0))
    path = write_predictions(tmp_path / "p.npz", PredictionSet(preds, spec, K, K, ("0", "1")))
    loaded = load_predictions(path, scene).predictions
    a = mt.matching_accuracy(match_predictions(preds), scene)
    b = mt.matching_accuracy(match_predictions(loaded), scene)
    assert b["within_2px"] > 0.97 and abs(a["n_matches"] - b["n_matches"]) <= 0.01 * a["n_matches"]


def test_thread_setting_is_restored():
    before = torch.get_num_threads()
    match_pair(_prediction(_scene(H=48, W=64)), MatchingConfig(num_threads=1))
    assert torch.get_num_threads() == before


def test_refine_margin_keeps_projective_matches_where_descriptors_are_flat():
    """Descriptors constant over 5 cm world cells plus noise: the window argmax is noise, so without the
    margin the exact projective matches are moved off; with it twice as many are kept (a fixed margin is
    beaten by the maximum of ~50 noisy candidates often, so most still move: partial fix). Where the
    pointmaps are off by a few pixels and descriptors are informative, the descriptor step still corrects."""
    from dataclasses import replace
    scene = _scene()
    pred = _prediction(scene)
    rng = np.random.default_rng(5)

    def flat(view, P_cam):
        cell = np.floor(transform(view.T_world_cam, P_cam) / 0.05).astype(np.int64)
        code = (cell[..., 0] * 73856093) ^ (cell[..., 1] * 19349663) ^ (cell[..., 2] * 83492791)
        base = np.random.default_rng(1).normal(size=(4096, 16))[code % 4096]
        D = base / np.linalg.norm(base, axis=-1, keepdims=True) + 0.5 * rng.normal(size=base.shape) / 4.0
        return D / np.linalg.norm(D, axis=-1, keepdims=True)
    vi, vj = scene.views
    P_j = backproject(pixel_grid(*vj.hw), vj.depth.astype(np.float64), vj.K)
    flat_pred = replace(pred, D_ii=flat(vi, pred.X_ii).astype(np.float32), D_ij=flat(vj, P_j).astype(np.float32))
    acc = {m: np.mean(match_errors_px(match_pair(flat_pred, MatchingConfig(stride_px=2, refine_margin=m,
                                                                           min_descriptor_score=-1)), scene) <= 1.0)
           for m in (0.0, MatchingConfig().refine_margin)}
    assert acc[MatchingConfig().refine_margin] > 1.8 * acc[0.0], acc    # measured 0.14 -> 0.30
    off = _prediction(scene, noise_px=3.0)
    e_on = match_errors_px(match_pair(off, MatchingConfig(stride_px=2)), scene)
    e_proj = match_errors_px(match_pair(off, MatchingConfig(stride_px=2, refine_windows=())), scene)
    assert np.mean(e_on <= 1.0) > np.mean(e_proj <= 1.0) + 0.3
