"""Contact-GraspNet (optional extra 'cgn'): the pure-torch graph operators against brute force, the grasp
frame conversion against the package's own pose construction, and the real checkpoint on a box and on a
synthetic tabletop scene (grasps on objects, valid GraspGroup rows, exact-mesh AP).

The operator tests need only torch; the network tests skip with the reason when cgn_pytorch (or one of the
packages it imports) is not installed."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from mg_factor.grasping import contact_graspnet as cg
from mg_factor.grasping.gripper import below_plane, check_against_points

WHY = cg.unavailable_reason()
needs_cgn = pytest.mark.skipif(WHY is not None, reason=f"cgn extra not installed: {WHY}")


# --------------------------------------------------------------------------- operators (torch only)
def _two_batches(n=(700, 500), seed=0):
    rng = np.random.default_rng(seed)
    P = np.concatenate([rng.normal(size=(n[0], 3)) * 0.05, rng.normal(size=(n[1], 3)) * 0.05 + 0.02])
    return P.astype(np.float32), np.repeat([0, 1], n)


def test_radius_returns_the_first_neighbours_in_index_order():
    X, bx = _two_batches()
    qy = np.r_[np.arange(0, 700, 7), np.arange(700, 1200, 5)]
    Y, by = X[qy], bx[qy]
    r, K = 0.05, 32
    e = cg.radius(torch.from_numpy(X), torch.from_numpy(Y), r, torch.from_numpy(bx), torch.from_numpy(by),
                  max_num_neighbors=K).numpy()
    ref_rows, ref_cols, full, nearest_differs = [], [], 0, 0
    for i in range(len(Y)):
        d = np.linalg.norm(X.astype(np.float64) - Y[i], axis=1)
        inside = np.flatnonzero((d < r) & (bx == by[i]))      # ascending index order
        full += len(inside) > K
        first = inside[:K]
        nearest = inside[np.argsort(d[inside], kind="stable")][:K]
        nearest_differs += set(first) != set(nearest)
        ref_rows += [i] * len(first)
        ref_cols += first.tolist()
    np.testing.assert_array_equal(e, np.array([ref_rows, ref_cols]))
    # the cap bites on many balls, and there the first-by-index set is not the nearest-64 set
    assert full > 40 and nearest_differs > 40, (full, nearest_differs)


def test_fps_picks_farthest_points_and_covers_the_cloud():
    X, bx = _two_batches((300, 200), seed=1)
    idx = cg.fps(torch.from_numpy(X), torch.from_numpy(bx), ratio=0.1, random_start=False).numpy()
    assert len(idx) == 30 + 20 and np.all(bx[idx[:30]] == 0) and np.all(bx[idx[30:]] == 1)
    for b, sel in ((0, idx[:30]), (1, idx[30:])):
        P = X[bx == b].astype(np.float64)
        off = np.flatnonzero(bx == b)[0]
        # brute force greedy k-centre: start at the example's first point, then the farthest from those chosen
        ref = [0]
        for _ in range(len(sel) - 1):
            ref.append(int(np.argmax(np.min(np.linalg.norm(P[:, None] - P[ref][None], axis=2), axis=1))))
        np.testing.assert_array_equal(sel - off, ref)
        S = P[sel - off]
        cover = np.max(np.min(np.linalg.norm(P[:, None] - S[None], axis=2), axis=1))
        pair = np.linalg.norm(S[:, None] - S[None], axis=2)
        assert cover <= np.min(pair[np.triu_indices(len(S), 1)]) + 1e-6   # FPS's k-centre property
        rnd = P[np.random.default_rng(0).choice(len(P), len(S), replace=False)]
        assert cover < np.max(np.min(np.linalg.norm(P[:, None] - rnd[None], axis=2), axis=1))
    # random start: torch's generator decides the first point, the rest follows deterministically
    torch.manual_seed(3)
    a = cg.fps(torch.from_numpy(X), torch.from_numpy(bx), ratio=0.1)
    torch.manual_seed(3)
    np.testing.assert_array_equal(a.numpy(), cg.fps(torch.from_numpy(X), torch.from_numpy(bx), ratio=0.1).numpy())


def test_knn_interpolate_equals_brute_force():
    X, bx = _two_batches((200, 150), seed=2)
    rng = np.random.default_rng(5)
    Y = np.concatenate([X[:200] + rng.normal(size=(200, 3)).astype(np.float32) * 0.01,
                        X[200:] + rng.normal(size=(150, 3)).astype(np.float32) * 0.01])[::3]
    by = np.r_[np.zeros(200, int), np.ones(150, int)][::3]
    F = rng.normal(size=(len(X), 5)).astype(np.float32)
    out = cg.knn_interpolate(torch.from_numpy(F), torch.from_numpy(X), torch.from_numpy(Y), torch.from_numpy(bx),
                             torch.from_numpy(by), k=3).numpy()
    ref = np.zeros((len(Y), 5))
    for i in range(len(Y)):
        cand = np.flatnonzero(bx == by[i])
        d2 = np.sum((X[cand].astype(np.float64) - Y[i]) ** 2, axis=1)
        nn = np.argsort(d2)[:3]
        w = 1.0 / np.maximum(d2[nn], 1e-16)
        ref[i] = (F[cand[nn]] * w[:, None]).sum(0) / w.sum()
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)
    # a query on a source point returns that point's features
    same = cg.knn_interpolate(torch.from_numpy(F), torch.from_numpy(X), torch.from_numpy(X[:10]), k=3).numpy()
    np.testing.assert_allclose(same, F[:10], rtol=1e-5, atol=1e-5)


def test_graspnet_rotation_is_the_cyclic_permutation():
    a = np.array([[0.0, 0.0, -1.0]])                      # approach straight down
    b = np.array([[1.0, 0.0, 0.1]])                       # baseline, not quite orthogonal
    R = cg.graspnet_rotation(a, b)[0]
    np.testing.assert_allclose(R[:, 0], [0, 0, -1])
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], np.cross(R[:, 0], R[:, 1]))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    U = cg.up_rotation(np.array([0.3, -0.2, 0.9]))
    np.testing.assert_allclose(U @ (np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])), [0, 0, 1],
                               atol=1e-12)
    np.testing.assert_allclose(cg.up_rotation(np.array([0, 0, -2.0])) @ [0, 0, -1], [0, 0, 1])


# --------------------------------------------------------------------------- the network
@needs_cgn
def test_conversion_matches_the_packages_pose_construction():
    """cgn_pytorch builds its gripper pose from contact c, baseline b, approach a and width w as
    [b, a x b, a | c + w/2 b - d a]; in graspnetAPI terms the fingertip line's centre is pose_t + d a and
    R = [a, b, a x b]."""
    model = cg.load_model()
    rng = np.random.default_rng(0)
    c = torch.from_numpy(rng.normal(size=(6, 3)).astype(np.float32))
    z1 = torch.from_numpy(rng.normal(size=(6, 3)).astype(np.float32))
    z2 = torch.from_numpy(rng.normal(size=(6, 3)).astype(np.float32))
    z1 = z1 / z1.norm(dim=1, keepdim=True)
    z2 = z2 - (z1 * z2).sum(1, keepdim=True) * z1
    z2 = z2 / z2.norm(dim=1, keepdim=True)
    w = torch.full((6,), 0.03)
    with torch.inference_mode():
        pose = model.build_6d_grasps(c, z1, z2, w, cg.PANDA_DEPTH_M).numpy().astype(np.float64)
    R = cg.graspnet_rotation(pose[:, :3, 2], pose[:, :3, 0])
    np.testing.assert_allclose(R[:, :, 0], z2.numpy(), atol=1e-5)          # approach
    np.testing.assert_allclose(R[:, :, 1], z1.numpy(), atol=1e-5)          # closing = baseline
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    centre = pose[:, :3, 3] + cg.PANDA_DEPTH_M * pose[:, :3, 2]
    np.testing.assert_allclose(centre, c.numpy() + 0.015 * z1.numpy(), atol=1e-5)  # between the fingers


BOX = np.array([0.05, 0.07, 0.06])
PLANE = np.array([0.0, 0.0, 1.0, 0.0])


def box_on_table(spacing=0.003):
    """Points on the top and four sides of the box [-2.5, 2.5] x [-3.5, 3.5] x [0, 6] cm, and the table
    z = 0 around it (4 mm grid, 40 x 40 cm)."""
    h = BOX / 2

    def grid(u, v):
        a, b = np.meshgrid(np.arange(-u, u + 1e-9, spacing), np.arange(-v, v + 1e-9, spacing), indexing="ij")
        return a.ravel(), b.ravel()
    a, b = grid(h[0], h[1])
    faces = [np.stack([a, b, np.full_like(a, BOX[2])], 1)]
    for ax in (0, 1):
        u, w = grid(h[1 - ax], h[2])
        for sgn in (-1, 1):
            f = np.zeros((len(u), 3))
            f[:, ax], f[:, 1 - ax], f[:, 2] = sgn * h[ax], u, w + h[2]
            faces.append(f)
    t = np.arange(-0.2, 0.2 + 1e-9, 0.004)
    X, Y = [m.ravel() for m in np.meshgrid(t, t)]
    out = (np.abs(X) > h[0]) | (np.abs(Y) > h[1])
    return np.concatenate(faces), np.stack([X[out], Y[out], 0 * X[out]], 1)


def _slab(c, d, lo, hi):
    """Entry and exit parameters of the line c + s d through the box [lo, hi] (nan when it misses)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - c) / d, (hi - c) / d
    s0, s1 = np.nanmax(np.minimum(t1, t2)), np.nanmin(np.maximum(t1, t2))
    return (s0, s1) if s0 <= s1 else (np.nan, np.nan)


@needs_cgn
def test_box_grasps_close_across_the_box_from_outside():
    P, table = box_on_table()
    gs = cg.detect_grasps(P, np.ones(len(P), np.int64), PLANE, background=table)
    g = gs.grasps
    assert len(g) >= 5, (gs.messages, gs.stats)
    # almost nothing on the table (measured 282 of 285 confident contacts on the box)
    assert gs.stats["n_confident_on_objects"] >= 0.95 * gs.stats["n_confident"]
    lo, hi = np.array([-BOX[0] / 2, -BOX[1] / 2, 0.0]), np.array([BOX[0] / 2, BOX[1] / 2, BOX[2]])
    R = g[:, 4:13].reshape(-1, 3, 3)
    for k in range(len(g)):
        x, y = R[k][:, 0], R[k][:, 1]
        c = g[k, 13:16] + g[k, 3] * x                       # where graspnetAPI closes the jaws
        assert np.all(c > lo - 1e-3) and np.all(c < hi + 1e-3)
        palm = g[k, 13:16] - 0.02 * x
        assert not (np.all(palm > lo) and np.all(palm < hi))  # the palm is outside ...
        assert x @ (c - palm) > 0                           # ... and the approach points into the box
        s0, s1 = _slab(c, y, lo, hi)
        # the closing line crosses the box, both faces between the open fingers, with clearance
        assert s0 < 0 < s1 and -g[k, 1] / 2 + 0.002 < s0 and s1 < g[k, 1] / 2 - 0.002
    # the box's 5 cm side is the one a 10 cm gripper grasps best; most grasps close across a box axis
    assert np.mean(np.max(np.abs(R[:, :, 1]), axis=1) > np.cos(np.deg2rad(20))) >= 0.6
    n_col, n_in = check_against_points(g, np.concatenate([P, table]))
    assert np.all(n_col == 0) and np.all(n_in >= 10)
    assert not below_plane(g, PLANE, margin=-0.003).any()


@pytest.fixture(scope="module")
def scene_folder(tmp_path_factory):
    """A labelled output folder of synthetic tabletop seed 0 (5 views, exact depth, the ground-truth depth
    cloud as fused.npz), and `mg-factor grasps --detector contact-graspnet` run on it."""
    from mg_factor.cli import main
    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig
    from mg_factor.evaluation.grasp_ap import gt_depth_cloud
    from mg_factor.io.atomic import write_npz
    from mg_factor.io.outputs import write_cloud_npz

    syn = make_tabletop_scene(0, replace(DemoConfig().scene, n_views=5))
    out = tmp_path_factory.mktemp("cgn_scene")
    cloud = gt_depth_cloud(syn.scene)
    write_cloud_npz(out / "fused.npz", cloud)
    for v in syn.scene.views:
        z = np.zeros(v.hw, np.float32)
        write_npz(out / "depth" / f"{v.name}.npz", depth=v.depth.astype(np.float32), sigma=z, valid=v.instance_ids > 0,
                  conf=z + 1, K=v.K, T_world_cam=v.T_world_cam, name=np.array(v.name), instance_ids=v.instance_ids)
    assert main(["grasps", str(out), "--detector", "contact-graspnet"]) == 0
    return syn, out


@needs_cgn
def test_cli_contact_graspnet_grasps_lie_on_objects_and_score_on_the_meshes(scene_folder):
    from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator
    from mg_factor.grasps import load_grasps

    syn, out = scene_folder
    info = json.loads((out / "grasps.json").read_text())
    st = info["stats"]
    assert st["detector"] == "contact-graspnet" and "Contact-GraspNet" in info["conventions"]
    # the network's confident grasps (before any filtering of ours) have their contact on an object,
    # not on the table: measured 242 / 244 on this scene (with the nearest-64 radius 459 / 876, slow test below)
    assert st["n_confident"] >= 100
    assert st["n_confident_on_objects"] / st["n_confident"] >= 0.9
    g = load_grasps(out / "grasps.npy")                     # graspnetAPI rows, validated
    assert len(g) >= 10 and len(g) == info["n_grasps"]
    assert np.all(np.diff(g[:, 0]) <= 0) and np.all((g[:, 0] >= 0.23) & (g[:, 0] <= 1))
    assert np.all(np.isin(np.round(g[:, 3], 3), [0.01, 0.02, 0.03, 0.04])) and np.all(g[:, 1] <= 0.1)
    assert set(np.unique(g[:, 16]).astype(int)) <= set(syn.object_ids)
    # fingertip centres (where the jaws close) above the table, inside the object they are labelled with
    # (a few grasps across a curved side end within 1 cm outside it)
    R = g[:, 4:13].reshape(-1, 3, 3)
    c = g[:, 13:16] + g[:, 3:4] * R[:, :, 0]
    assert np.all(c[:, 2] > 0.003)
    import open3d as o3d

    sd = np.zeros(len(g))
    for k in range(len(g)):
        m = syn.object_meshes[syn.object_ids.index(int(g[k, 16]))]
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        sd[k] = rs.compute_signed_distance(o3d.core.Tensor(c[k:k + 1].astype(np.float32))).numpy()[0]
    assert np.mean(sd < 0) >= 0.9 and np.all(sd < 0.01), np.round(sd, 4)
    # GraspNet-1Billion AP on the exact meshes: measured 55.3 (antipodal on the same cloud: 100.0)
    r = SceneGraspEvaluator(syn.object_meshes).evaluate(g)
    assert r["ap"] > 40, r["ap"]


@needs_cgn
def test_grasp_ap_evaluation_reports_both_detectors(scene_folder):
    from mg_factor.evaluation.grasp_ap import grasp_table_md, gt_grasp_metrics

    syn, _ = scene_folder
    m = gt_grasp_metrics(syn.scene, syn.object_meshes)
    # measured on this ground-truth cloud: antipodal 100.0, Contact-GraspNet 55.3 (as through the CLI)
    assert m["grasp_ap"] > 90 and 40 < m["grasp_ap_cgn"] < m["grasp_ap"]
    md = "\n".join(grasp_table_md({"AB": m}, m))
    assert "Contact-GraspNet AP" in md and f"{m['grasp_ap_cgn']:.1f}" in md


@needs_cgn
@pytest.mark.slow
def test_nearest_neighbour_radius_puts_grasps_on_the_table(scene_folder, monkeypatch):
    """Why radius keeps the first 64 by index: with the 64 nearest instead (what an unordered / sorted CPU
    kernel gives) half of the same scene's confident contacts fall on the table (measured 52 % on objects,
    AP 36.1 instead of 55.3)."""
    import cgn_pytorch.pointnet2 as pn2

    from mg_factor.grasping.files import grasps_for_folder

    def nearest_radius(x, y, r, batch_x=None, batch_y=None, max_num_neighbors=32, **kw):
        d = torch.cdist(y, x)
        d = torch.where(d < r, d, torch.full_like(d, float("inf")))
        v, j = torch.topk(d, min(max_num_neighbors, x.shape[0]), dim=1, largest=False)
        i = torch.arange(len(y))[:, None].expand_as(j)
        ok = torch.isfinite(v)
        return torch.stack([i[ok], j[ok]])

    cg.load_model()
    monkeypatch.setattr(pn2, "radius", nearest_radius)
    gs, _ = grasps_for_folder(scene_folder[1], detector="contact-graspnet")
    assert gs.stats["n_confident_on_objects"] / gs.stats["n_confident"] < 0.7


@needs_cgn
@pytest.mark.slow
def test_ground_truth_cloud_ap_of_both_detectors_seeds_0_to_2():
    """docs/grasps.md's table: mean AP over synthetic seeds 0-2 (5 views, ground-truth depth clouds), measured
    antipodal 97.2, Contact-GraspNet 57.2 (re-measured; the table had 99.0 and 55.9 from an earlier state)."""
    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig
    from mg_factor.evaluation.grasp_ap import gt_grasp_metrics

    m = [gt_grasp_metrics(s.scene, s.object_meshes)
         for s in (make_tabletop_scene(k, replace(DemoConfig().scene, n_views=5)) for k in range(3))]
    ap, ap_cgn = np.mean([x["grasp_ap"] for x in m]), np.mean([x["grasp_ap_cgn"] for x in m])
    assert ap == pytest.approx(97.2, abs=1.0) and ap_cgn == pytest.approx(57.2, abs=3.0)


@needs_cgn
def test_empty_or_sparse_cloud_gives_empty_group_and_message(tmp_path, capsys):
    from mg_factor.cli import main
    from mg_factor.fuse import FusedCloud
    from mg_factor.io.atomic import write_npz
    from mg_factor.io.outputs import write_cloud_npz

    for n in (0, 5):
        P = np.random.default_rng(0).normal(size=(n, 3)) * 0.01
        gs = cg.detect_grasps(P, np.ones(n, np.int64), PLANE)
        assert gs.grasps.shape == (0, 17) and "no grasps" in gs.messages[0]
    # through the CLI: an empty cloud writes an empty GraspGroup and says why
    write_cloud_npz(tmp_path / "fused.npz", FusedCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                                                       np.zeros((0, 2)), ("0000",)))
    write_npz(tmp_path / "depth" / "0000.npz", depth=np.zeros((4, 4), np.float32), sigma=np.zeros((4, 4), np.float32),
              valid=np.zeros((4, 4), bool), conf=np.ones((4, 4), np.float32),
              K=np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]]), T_world_cam=np.eye(4), name=np.array("0000"),
              instance_ids=np.zeros((4, 4), np.int32))
    assert main(["grasps", str(tmp_path), "--detector", "contact-graspnet"]) == 0
    assert np.load(tmp_path / "grasps.npy").shape == (0, 17)
    assert "no grasps" in capsys.readouterr().err
    # points without an object label (all background): nothing to grasp, said so (before any inference)
    P, table = box_on_table()
    gs = cg.detect_grasps(P, np.zeros(len(P), np.int64), PLANE, background=table)
    assert gs.grasps.shape == (0, 17) and "no object points" in gs.messages[0]


def test_unavailable_detector_is_one_line(tmp_path, monkeypatch, capsys):
    from mg_factor.cli import main

    monkeypatch.setattr(cg, "unavailable_reason", lambda: "contact-graspnet needs the optional extra 'cgn' (test)")
    assert main(["grasps", str(tmp_path), "--detector", "contact-graspnet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "optional extra 'cgn'" in err[0]
