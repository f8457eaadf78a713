"""Aggregation and triangulation-based scale recovery against exact ground truth."""
import numpy as np
import pytest

from mg_factor.aggregate import aggregate_depths, filter_correspondences
from mg_factor.errors import DegenerateError, InputError
from mg_factor.evaluation.metrics import true_scales
from mg_factor.scale import ScaleConfig, pose_alignment_scales, recover_scales, select_pairs, triangulate_pair, \
    umeyama_similarity
from mg_factor.types import Correspondences, PairPrediction, Scene, View

from fixtures import exact_matches, plane_scene, scaled_prediction


@pytest.fixture(scope="module")
def scene():
    return plane_scene(3)


def all_matches(scene):
    return [exact_matches(scene, i, j) for i in range(len(scene)) for j in range(len(scene)) if i != j]


def test_aggregation_brings_pairs_to_common_scale(scene):
    # View 0 predicted by pairs at scales 0.8 and 1.25: the common scale is their geometric mean (1.0).
    preds = [scaled_prediction(scene, 0, 1, 0.8), scaled_prediction(scene, 0, 2, 1.25),
             scaled_prediction(scene, 1, 0, 2.0), scaled_prediction(scene, 2, 0, 0.5)]
    agg = aggregate_depths(preds, 3)
    np.testing.assert_allclose(agg.depth.depth[0], scene.views[0].depth, rtol=1e-5)
    np.testing.assert_allclose(agg.depth.depth[1], scene.views[1].depth * 2.0, rtol=1e-5)
    assert agg.pair_log_offset[(0, 1)] == pytest.approx(np.log(0.8), abs=1e-6)


def test_aggregation_weights_are_confidence_proportional(scene):
    H, W = scene.hw
    c1, c2 = np.full((H, W), 3.0), np.full((H, W), 1.0)
    p1, p2 = scaled_prediction(scene, 0, 1, 1.0, c1), scaled_prediction(scene, 0, 2, 1.0, c2)
    # Perturb one pixel of pair 2 only: the average moves by its weight 1/4.
    X = p2.X_ii.copy()
    X[10, 10, 2] += 0.04
    p2 = PairPrediction(0, 2, X, p2.X_ij, c2, p2.C_ij, p2.Q_ii, p2.Q_ij)
    agg = aggregate_depths([p1, p2, scaled_prediction(scene, 1, 0, 1), scaled_prediction(scene, 2, 0, 1)], 3)
    assert agg.weights[(0, 1)][10, 10] == pytest.approx(0.75)
    assert agg.depth.depth[0][10, 10] - scene.views[0].depth[10, 10] == pytest.approx(0.01, rel=1e-3)
    assert agg.depth.conf[0][10, 10] == pytest.approx(2.0)


def test_triangulated_depth_matches_truth(scene):
    m = exact_matches(scene, 0, 1)
    idx, zi, zj = triangulate_pair(scene, m, ScaleConfig(), np.random.default_rng(0))
    assert len(idx) > 0.9 * min(len(m), 1000)
    ui = np.rint(m.uv_i[idx]).astype(int)
    truth = scene.views[0].depth[ui[:, 1], ui[:, 0]]
    assert np.max(np.abs(zi - truth)) < 1e-5


@pytest.mark.parametrize("estimator", ["median", "ratio_of_sums"])
def test_scale_recovery_exact(scene, estimator):
    preds = [scaled_prediction(scene, i, j, s) for (i, j), s in
             zip([(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)], [0.7, 0.9, 1.3, 1.1, 0.8, 0.6])]
    agg = aggregate_depths(preds, 3)
    res = recover_scales(scene, agg.depth, all_matches(scene), ScaleConfig(estimator=estimator))
    truth = true_scales(scene, agg.depth)
    np.testing.assert_allclose(res.scales, truth, rtol=1e-4)


def test_robust_estimator_handles_confident_outliers(scene):
    preds = [scaled_prediction(scene, i, j, 1.0) for i in range(3) for j in range(3) if i != j]
    agg = aggregate_depths(preds, 3)
    rng = np.random.default_rng(1)
    matches = []
    for m in all_matches(scene):
        uv_j = m.uv_j.copy()
        bad = rng.random(len(m)) < 0.15  # 15 % outliers along the epipolar direction, high confidence
        uv_j[bad, 0] += rng.uniform(-1.5, 1.5, bad.sum())  # within the 2-px reprojection gate
        matches.append(Correspondences(m.i, m.j, m.uv_i, uv_j, np.full(len(m), 50.0)))
    med = recover_scales(scene, agg.depth, matches, ScaleConfig(estimator="median")).scales
    assert np.max(np.abs(np.array(med) - 1)) < 0.01


def test_best_neighbour_selection(scene):
    ms = [exact_matches(scene, 0, 1, conf=10), exact_matches(scene, 0, 2, conf=1), exact_matches(scene, 1, 2, conf=2)]
    pairs, _ = select_pairs(ms, 3)
    assert pairs == [(0, 1), (1, 2)]


def test_view_without_correspondences_is_a_clear_error(scene):
    preds = [scaled_prediction(scene, i, j, 1.0) for i in range(3) for j in range(3) if i != j]
    agg = aggregate_depths(preds, 3)
    with pytest.raises(DegenerateError, match="view 2 .*no usable correspondences"):
        recover_scales(scene, agg.depth, [exact_matches(scene, 0, 1)])


def test_zero_baseline_pair_is_skipped_with_reason():
    base = plane_scene(3)
    v0, v1 = base.views[0], base.views[1]
    T = v0.T_world_cam.copy()
    c, s = np.cos(0.05), np.sin(0.05)
    T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # pure rotation about the centre
    rot = View("rot", v0.rgb, v0.K, T, depth=v0.depth)
    scene = Scene("rot", (v0, rot, v1))
    pairs, skipped = select_pairs([Correspondences(0, 1, np.zeros((5, 2)), np.zeros((5, 2)), np.full(5, 99.0)),
                                   exact_matches(scene, 0, 2), exact_matches(scene, 1, 2)], 3, scene)
    assert (0, 1) not in pairs and any("pure rotation" in r for *_, r in skipped)


def test_bad_inputs_name_the_field():
    s = plane_scene(2)
    v = s.views[0]
    bad_depth = v.depth.copy()
    bad_depth[3, 3] = np.nan
    with pytest.raises(InputError, match="view 'x': field 'depth' contains 1 non-finite"):
        View("x", v.rgb, v.K, v.T_world_cam, depth=bad_depth)
    T = v.T_world_cam.copy()
    T[:3, :3] *= 1.1
    with pytest.raises(InputError, match="view 'x': field 'T_world_cam' is not a rigid transform"):
        View("x", v.rgb, v.K, T)
    p = scaled_prediction(s, 0, 1, 1.0)
    X = p.X_ii.copy()
    X[0, 0, 2] = 0
    with pytest.raises(InputError, match=r"prediction \(0, 1\).*non-positive depth"):
        PairPrediction(0, 1, X, p.X_ij, p.C_ii, p.C_ij, p.Q_ii, p.Q_ij)
    with pytest.raises(InputError, match="shape"):
        PairPrediction(0, 1, p.X_ii[:, :5], p.X_ij, p.C_ii, p.C_ij, p.Q_ii, p.Q_ij)


def test_filter_by_tau_q():
    m = Correspondences(0, 1, np.zeros((4, 2)), np.zeros((4, 2)), np.array([1.0, 3.0, 3.5, 9.0]))
    (f,) = filter_correspondences([m], 3.0)
    assert f.conf.tolist() == [3.5, 9.0]


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(6, 3))
    ang = 0.3
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    dst = 2.5 * src @ R.T + [0.1, -0.2, 0.3]
    s, R_est, t = umeyama_similarity(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [0.1, -0.2, 0.3])


def test_pose_alignment_baseline_is_exact_without_scale_disagreement(scene):
    preds = [scaled_prediction(scene, i, j, 0.5) for i in range(3) for j in range(3) if i != j]
    agg = aggregate_depths(preds, 3)
    base = pose_alignment_scales(scene, preds, agg.pair_log_offset)
    np.testing.assert_allclose(base, 2.0, rtol=2e-3)
