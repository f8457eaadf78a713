"""Antipodal grasp generation: graspnetAPI conventions, known geometry, exact-mesh quality, bad input, files."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from mg_factor.errors import InputError
from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator
from mg_factor.fuse import FusedCloud
from mg_factor.geometry import look_at
from mg_factor.grasping.antipodal import AntipodalConfig, generate_grasps
from mg_factor.grasping.files import grasps_for_folder, write_graspnet_dump, write_grasps
from mg_factor.grasping.gripper import (box_corners, check_against_points, grasp_rows, nms, region_masks,
                                        rotation_angle, to_gripper)
from mg_factor.grasping.scene import cloud_object_ids, fit_support_plane
from mg_factor.io.atomic import write_npz
from mg_factor.io.outputs import write_cloud_npz

CUBE = 0.04
PLANE = np.array([0.0, 0.0, 1.0, 0.0])


def cube_points(spacing=0.002) -> np.ndarray:
    """Top and four side faces of the cube [-2, 2] x [-2, 2] x [0, 4] cm (the bottom rests on the table)."""
    s = np.arange(-CUBE / 2, CUBE / 2 + 1e-9, spacing)
    a, b = [m.ravel() for m in np.meshgrid(s, s, indexing="ij")]
    h = CUBE / 2
    faces = [np.stack([a, b, np.full_like(a, h)], 1)]
    for axis in (0, 1):
        for sign in (-1, 1):
            f = np.stack([a, b, a * 0], 1)
            f[:, axis], f[:, 1 - axis], f[:, 2] = sign * h, a, b
            faces.append(f)
    return np.unique(np.round(np.concatenate(faces), 9), axis=0) + [0, 0, h]


def cube_mesh():
    m = o3d.geometry.TriangleMesh.create_box(CUBE, CUBE, CUBE)
    m.translate((-CUBE / 2, -CUBE / 2, 0.0))
    return m


@pytest.fixture(scope="module")
def cube_grasps():
    P = cube_points()
    return P, generate_grasps(P, np.ones(len(P), np.int64), support_plane=PLANE)


def test_gripper_frame_follows_graspnetapi_definitions():
    # graspnetAPI: rows [score, width, height, depth, R row-major, t, object_id]; gripper coords (p - t) @ R
    R = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])          # x = -world z, y = world y, z = world x
    g = grasp_rows(0.7, 0.06, 0.02, R, [0.1, 0.2, 0.3], 5)[0]
    assert g[0] == 0.7 and g[1] == 0.06 and g[2] == 0.02 and g[3] == 0.02 and g[16] == 5
    np.testing.assert_array_equal(g[4:13], [0, 0, 1, 0, 1, 0, -1, 0, 0])
    t = g[13:16]
    np.testing.assert_allclose(to_gripper(t + 0.03 * R[:, 0], R, t), [0.03, 0, 0])
    np.testing.assert_allclose(to_gripper(t + 0.01 * R[:, 1], R, t), [0, 0.01, 0])
    # collision_detection's boxes for width 0.06, depth 0.02 (height 0.02, finger width 0.01, depth base 0.02)
    q = np.array([[0.01, -0.031, 0], [0.01, 0.035, 0], [-0.025, 0.0, 0], [0.0, 0.0, 0.0], [0.021, 0.0, 0.0],
                  [0.01, 0.0, 0.011], [-0.019, 0.0399, 0.0], [0.01, 0.041, 0.0]])
    left, right, palm, inner = region_masks(q, 0.06, 0.02)
    assert left.tolist() == [True, False, False, False, False, False, False, False]
    assert right.tolist() == [False, True, False, False, False, False, True, False]
    assert palm.tolist() == [False, False, True, False, False, False, False, False]
    assert inner.tolist() == [False, False, False, True, False, False, False, False]
    c = box_corners(0.06, 0.02)
    assert c[:, 0].min() == pytest.approx(-0.03) and c[:, 0].max() == pytest.approx(0.02)
    assert np.abs(c[:, 1]).max() == pytest.approx(0.04) and np.abs(c[:, 2]).max() == pytest.approx(0.01)


def test_nms_thresholds_match_graspnet():
    R0 = np.eye(3)
    def rz(deg):
        a = np.deg2rad(deg)
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    G = np.concatenate([grasp_rows(0.9, 0.05, 0.02, R0, [0, 0, 0], 1),
                        grasp_rows(0.8, 0.05, 0.02, rz(20), [0.01, 0, 0], 1),    # near, 20 deg: suppressed
                        grasp_rows(0.7, 0.05, 0.02, rz(40), [0.01, 0, 0], 1),    # near, 40 deg: kept
                        grasp_rows(0.6, 0.05, 0.02, R0, [0.04, 0, 0], 1)])      # 4 cm away: kept
    assert nms(G).tolist() == [0, 2, 3]
    assert rotation_angle(rz(20), rz(60)) == pytest.approx(np.deg2rad(40))


def test_nms_equals_the_greedy_definition_on_random_clusters():
    """``nms`` (suppressing pairs found at once, then one greedy pass) keeps exactly what the definition keeps:
    visit in descending score (ties: input order), keep a grasp unless an already kept one is closer than
    3 cm and 30 deg; with tied scores, rotations 30 deg apart and a threshold of 0."""
    rng = np.random.default_rng(5)
    n = 300
    axes = rng.normal(size=(n, 3))
    angles = rng.choice(np.deg2rad([0.0, 10.0, 30.0, 45.0]), n)
    R = np.stack([o3d.geometry.get_rotation_matrix_from_axis_angle(a / np.linalg.norm(a) * th)
                  for a, th in zip(axes, angles)])
    t = rng.choice([-0.02, 0.0, 0.02], (n, 3)) + rng.normal(0, 0.01, (n, 3))
    G = grasp_rows(np.round(rng.random(n), 1), 0.05, 0.02, R, t, 1)

    def greedy(G, dist_m, rot):
        kept = []
        for i in np.argsort(-G[:, 0], kind="stable"):
            if not any(np.linalg.norm(G[i, 13:16] - G[k, 13:16]) < dist_m
                       and rotation_angle(G[k, 4:13].reshape(3, 3), G[i, 4:13].reshape(3, 3)) < rot for k in kept):
                kept.append(i)
        return kept

    for dist_m, rot in ((0.03, np.deg2rad(30.0)), (0.05, np.deg2rad(50.0)), (0.0, np.deg2rad(30.0))):
        kept = nms(G, dist_m, rot).tolist()
        assert kept == greedy(G, dist_m, rot)
    assert 20 < len(nms(G)) < n


def test_cube_grasps_are_antipodal_collision_free_and_succeed(cube_grasps):
    P, gs = cube_grasps
    g = gs.grasps
    assert len(g) >= 5, gs.messages
    R = g[:, 4:13].reshape(-1, 3, 3)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-9)
    assert np.all(g[:, 1] <= 0.1) and np.all(np.isin(np.round(g[:, 3], 3), [0.01, 0.02, 0.03, 0.04]))
    assert np.all(g[:, 2] == 0.02) and np.all(g[:, 16] == 1) and np.all(np.diff(g[:, 0]) <= 0)
    # jaws close on the fingertip line t + depth x: inside the cube, across two opposite side faces
    centre = g[:, 13:16] + g[:, 3:4] * R[:, :, 0]
    assert np.all(np.abs(centre[:, :2]) < CUBE / 2 + 1e-3) and np.all((centre[:, 2] >= 0) & (centre[:, 2] < CUBE))
    # the closing axis leaves the face normal by at most the angle its own score admits (score <= 1 - tan(alpha)
    # / mu, mu = 0.5), plus 1 deg; the best grasps within 6 deg (diagonal pairs would be 45): the working cloud
    # is thinned on a 4 mm voxel (atan(4 mm / 4 cm) = 5.7 deg) and normals average over 1.5 cm, which bends
    # them near the 4 cm cube's edges, where the outlier removal also thins the corners
    off_face = np.degrees(np.arccos(np.clip(np.max(np.abs(R[:, :2, 1]), axis=1), -1, 1)))
    assert np.all(off_face <= np.degrees(np.arctan((1 - g[:, 0]) * 0.5)) + 1.0)
    assert np.all(off_face[g[:, 0] > 0.9] < 6.0) and np.count_nonzero(g[:, 0] > 0.9) >= 5
    np.testing.assert_allclose(g[:, 1], CUBE + 2 * 0.01, atol=0.003)
    n_col, n_in = check_against_points(g, P)
    assert np.all(n_col == 0) and np.all(n_in >= 10)
    corners_z = [np.min((box_corners(w, d) @ Rk.T + t)[:, 2]) for w, d, Rk, t in zip(g[:, 1], g[:, 3], R, g[:, 13:16])]
    assert min(corners_z) >= 0.003
    kept = nms(g)
    assert len(kept) == len(g)
    # scored on the exact mesh by GraspNet's procedure: every evaluated grasp is in force closure, those the
    # generator scores above 0.9 at mu 0.2 (the 11 deg ones next need 0.4: tan(11.3 deg) = 0.2 is the edge)
    r = SceneGraspEvaluator([cube_mesh()]).evaluate(g)
    best = r["grasps"][:, 0] > 0.9
    assert len(r["scores"]) == min(10, len(g)) and np.all(r["scores"] > 0) and np.all(r["scores"][best] == 0.2)
    assert np.count_nonzero(best) >= 5
    assert r["ap"] > 15   # 10 grasps of one object cap precision@k at 10 / k


def test_generation_is_deterministic(cube_grasps):
    P, gs = cube_grasps
    again = generate_grasps(P, np.ones(len(P), np.int64), support_plane=PLANE)
    np.testing.assert_array_equal(gs.grasps, again.grasps)


def test_table_plane_blocks_low_grasps():
    P = cube_points()
    free = generate_grasps(P, np.ones(len(P), np.int64)).grasps
    R = free[:, 4:13].reshape(-1, 3, 3)
    low = [np.min((box_corners(w, d) @ Rk.T + t)[:, 2]) < 0 for w, d, Rk, t in zip(free[:, 1], free[:, 3], R, free[:, 13:16])]
    assert any(low)          # without the table some grasps reach below z = 0 ...
    with_table = generate_grasps(P, np.ones(len(P), np.int64), support_plane=PLANE).grasps
    assert len(with_table) > 0


@pytest.mark.parametrize("P", [np.zeros((0, 3)), np.random.default_rng(0).uniform(size=(5, 3))])
def test_empty_or_sparse_cloud_gives_empty_group_and_message(P):
    gs = generate_grasps(P)
    assert gs.grasps.shape == (0, 17) and "no grasps" in gs.messages[0]


def test_object_without_antipodal_pair_is_reported():
    s = np.arange(0, 0.05, 0.002)
    a, b = [m.ravel() for m in np.meshgrid(s, s)]
    sheet = np.stack([a, b, np.full_like(a, 0.03)], 1)           # a single observed face: no opposite contact
    gs = generate_grasps(sheet, np.full(len(sheet), 3))
    assert gs.grasps.shape == (0, 17)
    assert any(m.startswith("object 3: no valid grasp") for m in gs.messages)


def test_object_ids_from_view_pixels():
    inst = [np.array([[0, 1], [2, 2]]), np.array([[5, 5], [5, 7]])]
    ids = cloud_object_ids(np.array([0, 0, 1, 1]), np.array([[1, 0], [0, 1], [0, 0], [1, 1]]), inst)
    assert ids.tolist() == [1, 2, 5, 7]
    assert cloud_object_ids(np.array([0]), np.array([[0, 0]]), [None]) is None


def test_support_plane_fit_and_orientation():
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-0.3, 0.3, (2000, 2)), rng.normal(0, 0.001, 2000)]
    plane = fit_support_plane(table, objects=cube_points())
    assert plane is not None and plane[2] > 0.999 and abs(plane[3]) < 0.002


def look_from(c):
    """T_world_cam of a camera at c looking at the cube."""
    return look_at(c, (0.0, 0.0, CUBE / 2))


CAMS = [look_from(np.array(c)) for c in ((0.3, 0.0, 0.1), (-0.3, 0.0, 0.1), (0.0, 0.3, 0.1), (0.0, -0.3, 0.1))]


def _write_folder(tmp_path, P):
    """A minimal output folder: fused.npz and depth/<view>.npz with instance ids (all 1), four cameras
    around the cube; each point belongs to the camera facing its face (the top to the first)."""
    n = len(P)
    h = CUBE / 2
    view = np.zeros(n, np.int64)
    view[P[:, 0] < -h + 1e-9] = 1
    view[P[:, 1] > h - 1e-9] = 2
    view[P[:, 1] < -h + 1e-9] = 3
    view[P[:, 0] > h - 1e-9] = 0
    view[P[:, 2] > CUBE - 1e-9] = 0
    names = ("0003", "0004", "0005", "0006")
    cloud = FusedCloud(P, np.full((n, 3), 128), np.full(n, 0.001), view, np.zeros((n, 2)), names)
    write_cloud_npz(tmp_path / "fused.npz", cloud)
    H, W = 4, 4
    for name, T in zip(names, CAMS):
        write_npz(tmp_path / "depth" / f"{name}.npz", depth=np.zeros((H, W), np.float32),
                  sigma=np.zeros((H, W), np.float32), valid=np.zeros((H, W), bool),
                  conf=np.ones((H, W), np.float32), K=np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]]),
                  T_world_cam=T, name=np.array(name), instance_ids=np.ones((H, W), np.int32))
    return cloud


def test_grasps_for_folder_and_graspnet_dump(tmp_path):
    _write_folder(tmp_path, cube_points())
    T = CAMS[0]
    gs, plane = grasps_for_folder(tmp_path)
    assert plane is None and len(gs.grasps) > 0
    assert any("no support plane" in m for m in gs.messages)
    info = write_grasps(tmp_path, gs, plane)
    assert json.loads((tmp_path / "grasps.json").read_text())["n_grasps"] == info["n_grasps"] == len(gs.grasps)
    np.testing.assert_array_equal(np.load(tmp_path / "grasps.npy"), gs.grasps)
    paths = write_graspnet_dump(tmp_path, tmp_path / "dump", 7)
    assert len(paths) == 4
    p = paths[0]
    assert p == tmp_path / "dump" / "scene_0007" / "realsense" / "0003.npy"
    cam = np.load(p)
    # back to the world: R_w = R_wc R_c, t_w = R_wc t_c + t_wc
    Rw = np.einsum("ij,njk->nik", T[:3, :3], cam[:, 4:13].reshape(-1, 3, 3))
    np.testing.assert_allclose(Rw.reshape(-1, 9), gs.grasps[:, 4:13], atol=1e-12)
    np.testing.assert_allclose(cam[:, 13:16] @ T[:3, :3].T + T[:3, 3], gs.grasps[:, 13:16], atol=1e-12)
    np.testing.assert_array_equal(cam[:, [0, 1, 2, 3, 16]], gs.grasps[:, [0, 1, 2, 3, 16]])


def test_cli_grasps_on_empty_cloud_writes_empty_group(tmp_path, capsys):
    from mg_factor.cli import main

    _write_folder(tmp_path, np.zeros((0, 3)))
    assert main(["grasps", str(tmp_path)]) == 0
    assert np.load(tmp_path / "grasps.npy").shape == (0, 17)
    assert "no grasps" in capsys.readouterr().err
    assert main(["grasps", str(tmp_path / "missing")]) == 2


def test_sigma_ranking_moves_uncertain_contacts_down():
    from mg_factor.grasping.selection import SigmaRankConfig, filter_by_sigma, rank_by_sigma
    from mg_factor.grasps import GraspFilterConfig, filter_grasps

    P = cube_points()
    g = generate_grasps(P, np.ones(len(P), np.int64), support_plane=PLANE).grasps
    R = g[:, 4:13].reshape(-1, 3, 3)
    along_y = np.abs(R[:, 1, 1]) > 0.9                      # closing on the y = +-2 cm faces
    assert along_y.any() and (~along_y).any()
    n = len(P)
    # Uniform sigma: n_eff = n_points / (1 + (sigma / 3 mm)^2), score' = score (1 - exp(-n_eff / 160)).
    n_pts = filter_grasps(g, FusedCloud(P, np.full((n, 3), 128), np.zeros(n), np.zeros(n), np.zeros((n, 2))),
                          GraspFilterConfig(min_points=1)).n_points
    assert n_pts.min() > 0
    support_only = SigmaRankConfig(contact_angle_mu=None)       # the contact-angle factor has its own test
    for s_m in (0.001, 0.006):
        cloud = FusedCloud(P, np.full((n, 3), 128), np.full(n, s_m), np.zeros(n), np.zeros((n, 2)), ("v0",))
        want = g[:, 0] * (1 - np.exp(-n_pts / (1 + (s_m / 0.003) ** 2) / 160))
        np.testing.assert_allclose(rank_by_sigma(g, cloud, support_only)[:, 0], np.sort(want)[::-1])
    # The y faces badly observed (10 mm): grasps closing on them lose support weight.
    yface = np.abs(P[:, 1]) > CUBE / 2 - 1e-9
    sigma = np.where(yface, 0.01, 0.001)
    cloud = FusedCloud(P, np.full((n, 3), 128), sigma, np.zeros(n), np.zeros((n, 2)), ("v0",))

    def count(mask):
        m = int(mask.sum())
        return filter_grasps(g, FusedCloud(P[mask], np.full((m, 3), 128), np.zeros(m), np.zeros(m),
                                           np.zeros((m, 2))), GraspFilterConfig(min_points=0)).n_points

    n_eff = count(~yface) / (1 + (1 / 3) ** 2) + count(yface) / (1 + (10 / 3) ** 2)

    def by_input(ranked):          # each output row's score, in the input's order (rows match on columns 1-16)
        j = [int(np.flatnonzero(np.all(np.isclose(ranked[:, 1:], row[1:]), axis=1))[0]) for row in g]
        return ranked[j, 0]

    ranked = rank_by_sigma(g, cloud, support_only)
    factor = by_input(ranked) / g[:, 0]
    np.testing.assert_allclose(factor, 1 - np.exp(-n_eff / 160))
    uniform = 1 - np.exp(-n_pts / (1 + (1 / 3) ** 2) / 160)      # every point at 1 mm
    assert np.all(factor[along_y] < uniform[along_y] - 0.05) and factor[along_y].mean() < factor[~along_y].mean()
    # The optional contact-sigma discount: 1 / (1 + (10 / 3)^2) more on the uncertain ones.
    both = by_input(rank_by_sigma(g, cloud, SigmaRankConfig(contact_angle_mu=None, contact_sigma_ref_m=0.003)))
    both = both / by_input(ranked)
    np.testing.assert_allclose(both[along_y], 1 / (1 + (10 / 3) ** 2))
    np.testing.assert_allclose(both[~along_y], 1 / (1 + (1 / 3) ** 2))
    # The filter's default contact bound (0.1 m) keeps them all; a 5 mm bound removes the y closings.
    assert len(filter_by_sigma(g, cloud)) == len(g)
    assert len(filter_by_sigma(g, cloud, GraspFilterConfig(max_contact_sigma_m=0.005))) == int((~along_y).sum())
    assert rank_by_sigma(np.zeros((0, 17)), cloud).shape == (0, 17)
    for bad in (SigmaRankConfig(sigma_ref_m=0), SigmaRankConfig(support_ref_points=float("nan")),
                SigmaRankConfig(contact_sigma_ref_m=-1.0), SigmaRankConfig(contact_angle_mu=0.0)):
        with pytest.raises(Exception, match="SigmaRankConfig"):
            rank_by_sigma(g, cloud, bad)



def test_ranking_measures_the_contact_angle_on_the_cloud():
    """Two grasps (approach x, closing y, centre at the origin, 6 cm wide): one closes on two planes normal to
    y, the other on a plane tilted by 20 degrees about z and a normal one. The patch angle is 0 and 20 degrees,
    and the ranking multiplies by 1 / (1 + (tan(beta) / 0.5)^2); a closing region with 5 points gets 0."""
    from mg_factor.grasping.gripper import grasp_rows
    from mg_factor.grasping.selection import SigmaRankConfig, rank_by_sigma
    from mg_factor.grasps import contact_patch_angles

    beta = np.deg2rad(20.0)
    s = np.linspace(-0.018, 0.018, 19)
    x, z = [m.ravel() for m in np.meshgrid(s, np.linspace(-0.008, 0.008, 9))]
    straight = np.concatenate([np.stack([x, np.full_like(x, -0.02), z], 1), np.stack([x, np.full_like(x, 0.02), z], 1)])
    tilted = np.concatenate([np.stack([x, -0.02 - np.tan(beta) * x, z], 1), np.stack([x, np.full_like(x, 0.02), z], 1)])
    shift = np.array([0.0, 0.0, 0.1])                                  # the second grasp 10 cm above the first
    P = np.concatenate([straight, tilted + shift])
    n = len(P)
    cloud = FusedCloud(P, np.full((n, 3), 128), np.full(n, 0.001), np.zeros(n), np.zeros((n, 2)), ("v0",))
    R = np.eye(3)
    g = np.stack([grasp_rows(0.9, 0.06, 0.02, R, -0.02 * R[:, 0], 1)[0],
                  grasp_rows(0.8, 0.06, 0.02, R, shift - 0.02 * R[:, 0], 1)[0]])
    np.testing.assert_allclose(contact_patch_angles(g, cloud), [0.0, beta], atol=1e-6)
    with_angle = rank_by_sigma(g, cloud)
    support = rank_by_sigma(g, cloud, SigmaRankConfig(contact_angle_mu=None))
    by_t = lambda r: r[np.argsort(r[:, 15])]                          # input order (the second is higher)
    np.testing.assert_allclose(by_t(with_angle)[:, 0] / by_t(support)[:, 0], [1.0, 1 / (1 + (np.tan(beta) / 0.5) ** 2)])
    sparse = FusedCloud(P[:5], np.full((5, 3), 128), np.full(5, 0.001), np.zeros(5), np.zeros((5, 2)), ("v0",))
    assert np.isnan(contact_patch_angles(g[:1], sparse)[0]) and rank_by_sigma(g[:1], sparse)[0, 0] == 0.0

def test_cli_grasps_rank_by_support_equals_the_library_ranking(tmp_path):
    """``mg-factor grasps --rank-by-support`` writes exactly ``rank_by_sigma`` of the plain grasps (scores
    multiplied by the support factor, re-sorted) and says so in grasps.json."""
    from mg_factor.cli import main
    from mg_factor.grasping.selection import rank_by_sigma

    cloud = _write_folder(tmp_path, cube_points())
    assert main(["grasps", str(tmp_path)]) == 0
    plain = np.load(tmp_path / "grasps.npy")
    assert main(["grasps", str(tmp_path), "--rank-by-support"]) == 0
    ranked = np.load(tmp_path / "grasps.npy")
    np.testing.assert_allclose(ranked, rank_by_sigma(plain, cloud))
    assert len(ranked) == len(plain) > 0 and np.all(np.diff(ranked[:, 0]) <= 0)
    assert np.all(ranked[:, 0] < plain[:, 0].max() + 1e-12)                   # the factor is below 1
    info = json.loads((tmp_path / "grasps.json").read_text())
    assert info["stats"]["ranking"] == "support" and "n_eff" in info["conventions"]


def _face_depth_map(x_face: float, hw=(120, 160), f=150.0, T=None):
    """A camera 0.3 m out on +x (by default level with the cube's centre) looking at the cube's +x face:
    analytic depth of the plane x = x_face inside the face (|y| < 2 cm, 0 < z < 4 cm), its K and T_world_cam."""
    H, W = hw
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    if T is None:
        T = look_at(np.array([0.3, 0.0, CUBE / 2]), np.array([0.0, 0.0, CUBE / 2]), np.array([0.0, 0.0, 1.0]))
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u, float)], -1) @ T[:3, :3].T
    z = (x_face - T[0, 3]) / ray[..., 0]                          # camera z-depth: rays have unit z in camera
    p = T[:3, 3] + z[..., None] * ray
    inside = (np.abs(p[..., 1]) < CUBE / 2) & (p[..., 2] > 0) & (p[..., 2] < CUBE)
    return np.where(inside, z, 0.0), inside.astype(np.int32), K, T


def test_dense_surface_supplies_the_face_the_fused_cloud_lacks():
    """A face one view alone sees has no correspondence, so the fused cloud lacks it and no grasp closes across
    it; the dense depth of that view brings it back (``mg_factor.grasping.scene.dense_surface``)."""
    from mg_factor.grasping.scene import dense_surface, with_dense_surface

    P = cube_points()
    P = P[P[:, 0] < CUBE / 2 - 1e-6]                              # the +x face is missing
    n = len(P)
    fused = FusedCloud(P, np.zeros((n, 3)), np.full(n, 0.001), np.zeros(n), np.zeros((n, 2)))
    depth, inst, K, T = _face_depth_map(CUBE / 2)
    sigma = np.where(inst > 0, 0.001, 0.0)
    conf = np.where(inst > 0, 5.0, 0.0)
    conf[:10] = 1.0                                               # low confidence: left out
    dense = dense_surface([depth], [K], [T], [inst], P, [sigma], [conf], 3.0, PLANE)
    m = (inst > 0) & (conf > 3.0)
    assert len(dense) == int(m.sum()) > 400
    np.testing.assert_allclose(dense.points[:, 0], CUBE / 2, atol=1e-9)    # unprojected onto the face
    assert np.all(dense.sigma == 0.001) and np.all(dense.view == 0)
    ids = np.ones(n, np.int64)

    def x_axis_grasps(cloud, obj):
        g = generate_grasps(cloud.points, obj, support_plane=PLANE).grasps
        R = g[:, 4:13].reshape(-1, 3, 3)
        return g[np.abs(R[:, 0, 1]) > np.cos(np.deg2rad(10))]       # closing along x

    assert len(x_axis_grasps(fused, ids)) == 0
    both = with_dense_surface(fused, dense)
    gx = x_axis_grasps(both, np.ones(len(both), np.int64))
    assert len(gx) >= 2
    r = SceneGraspEvaluator([cube_mesh()]).evaluate(gx)
    assert np.all(r["scores"] > 0)


def test_outlier_removal_lets_grasps_through_stray_points():
    """Stray points 5-15 mm off the cube's side faces (a heavy-tailed reconstruction's outliers) sit where the
    fingers go and veto the grasps; the statistical outlier removal drops them and the grasps return."""
    rng = np.random.default_rng(3)
    P = cube_points()
    side = P[(np.abs(P[:, 0]) > CUBE / 2 - 1e-6) | (np.abs(P[:, 1]) > CUBE / 2 - 1e-6)]
    pick = side[rng.choice(len(side), 40, replace=False)]
    out = np.where(np.abs(pick[:, :1]) > CUBE / 2 - 1e-6, np.sign(pick[:, :1]) * [[1, 0, 0]], np.sign(pick[:, 1:2]) * [[0, 1, 0]])
    stray = pick + out * rng.uniform(0.005, 0.015, (40, 1))
    Q = np.concatenate([P, stray])
    ids = np.ones(len(Q), np.int64)
    kept = generate_grasps(Q, ids, support_plane=PLANE)
    vetoed = generate_grasps(Q, ids, support_plane=PLANE, config=AntipodalConfig(outlier_neighbors=0))
    assert kept.stats["n_outliers"] >= 30
    assert len(kept.grasps) >= 2 * max(1, len(vetoed.grasps))
    r = SceneGraspEvaluator([cube_mesh()]).evaluate(kept.grasps)
    assert np.all(r["scores"] > 0)


def test_dense_surface_names_the_view_whose_maps_disagree():
    from mg_factor.grasping.scene import dense_surface

    depth, inst, K, T = _face_depth_map(CUBE / 2)
    with pytest.raises(InputError, match="view cam7: sigma map is \\(3, 3\\), depth is \\(120, 160\\)"):
        dense_surface([depth], [K], [T], [inst], cube_points(), [np.ones((3, 3))], None, 3.0, PLANE,
                      view_names=("cam7",))
    empty = dense_surface([depth], [K], [T], [inst], np.zeros((0, 3)))
    assert len(empty) == 0


def test_support_plane_from_noisy_table_that_objects_stand_on():
    """Stereo depth of a textureless table: 15 % of the points within 5 mm of the plane, the rest spread by
    several cm. The objects standing on it make it the support plane; the same plane 5 cm below them is not."""
    rng = np.random.default_rng(2)
    n = 4000
    z = np.where(rng.uniform(size=n) < 0.15, rng.normal(0, 0.001, n), rng.uniform(-0.06, 0.06, n))
    table = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), z]
    cube = cube_points()
    plane = fit_support_plane(table, objects=cube)
    assert plane is not None and plane[2] > 0.99 and abs(plane[3]) < 0.003
    assert fit_support_plane(table, objects=cube, min_share_standing=1.0) is None     # the 30 % test alone fails
    assert fit_support_plane(table, objects=cube + [0, 0, 0.05]) is None              # objects float above it


def test_grasps_for_folder_uses_the_dense_depth_by_default(tmp_path):
    """``mg-factor grasps``' path: the fused cloud lacks the +x face, view 0003's depth file has it (with
    sigma and C_hat). --surface dense (default) closes grasps across x, --surface fused cannot."""
    P = cube_points()
    _write_folder(tmp_path, P[P[:, 0] < CUBE / 2 - 1e-6])
    depth, inst, K, T = _face_depth_map(CUBE / 2, T=CAMS[0])
    write_npz(tmp_path / "depth" / "0003.npz", depth=depth.astype(np.float32),
              sigma=np.where(inst > 0, 0.001, 0.0).astype(np.float32), valid=inst > 0,
              conf=np.full(depth.shape, 5.0, np.float32), K=K, T_world_cam=T, name=np.array("0003"),
              instance_ids=inst)

    def n_x_axis(gs):
        R = gs.grasps[:, 4:13].reshape(-1, 3, 3)
        return int(np.count_nonzero(np.abs(R[:, 0, 1]) > np.cos(np.deg2rad(10))))

    dense, _ = grasps_for_folder(tmp_path)
    fused, _ = grasps_for_folder(tmp_path, surface="fused")
    assert dense.stats["surface"] == "dense" and fused.stats["surface"] == "fused"
    assert n_x_axis(fused) == 0 and n_x_axis(dense) >= 2
    assert dense.stats["n_points"] > fused.stats["n_points"] + 400
    with pytest.raises(InputError, match="unknown surface 'mesh'"):
        grasps_for_folder(tmp_path, surface="mesh")
    from mg_factor.cli import main

    assert main(["grasps", str(tmp_path), "--surface", "fused"]) == 0
    assert json.loads((tmp_path / "grasps.json").read_text())["stats"]["surface"] == "fused"


def _wall_view(depth_m=0.3, hw=(40, 60), f=50.0):
    """A camera at the origin looking along +z at a wall z = depth_m: (depth map, K, T_world_cam = I)."""
    K = np.array([[f, 0, hw[1] / 2], [0, f, hw[0] / 2], [0, 0, 1.0]])
    return np.full(hw, depth_m), K, np.eye(4)


def test_seen_through_counts_the_views_that_observe_free_space():
    from mg_factor.geometry import seen_through

    d, K, T = _wall_view()
    d[:, 40:] = 0.0                                                # no depth on the right: no evidence
    P = np.array([[0.0, 0.0, 0.25],                                # 5 cm in front of the wall: seen through
                  [0.0, 0.0, 0.303],                               # on the wall within 5 mm
                  [0.0, 0.0, 0.40],                                # behind the wall: occluded, not evidence
                  [1.0, 0.0, 0.25],                                # outside the image
                  [0.0, 0.0, -0.1],                                # behind the camera
                  [0.1, 0.0, 0.25]])                               # projects onto the pixels without depth
    assert 42 < (P[5, 0] / P[5, 2]) * 50 + 30 < 58
    np.testing.assert_array_equal(seen_through(P, [d], [K], [T]), [1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(seen_through(P, [d, d], [K, K], [T, T]), [2, 0, 0, 0, 0, 0])
    # a non-finite point is no evidence either (it projects nowhere), and the others keep their counts
    bad = np.array([[np.nan, 0.0, 0.25], [0.0, 0.0, np.inf], [np.inf, 0.0, 0.25]])
    np.testing.assert_array_equal(seen_through(np.concatenate([P, bad]), [d], [K], [T]), [1, 0, 0, 0, 0, 0, 0, 0, 0])
    # a silhouette: foreground at 0.2 m on columns < 30; a point on the foreground's edge, projecting onto
    # the first background column, is kept by the 3-pixel window's minimum and dropped without it
    s = np.where(np.arange(60)[None, :] < 30, 0.2, 0.3) * np.ones((40, 1))
    edge = np.array([[(30 - 30) / 50 * 0.2, 0.0, 0.2]])            # u = 30.0
    assert seen_through(edge, [s], [K], [T], window_px=3)[0] == 0
    assert seen_through(edge, [s], [K], [T], window_px=1)[0] == 1


def test_exact_depth_is_never_seen_through():
    """Every pixel of the exact depth maps of a synthetic scene, unprojected, is seen through by no view."""
    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    from mg_factor.geometry import seen_through
    from mg_factor.grasping.scene import background_points

    sc = make_tabletop_scene(3, SyntheticSceneConfig(n_views=4, width=128, height=72)).scene
    depths, Ks, Ts = [v.depth for v in sc.views], [v.K for v in sc.views], [v.T_world_cam for v in sc.views]
    P = background_points(depths, Ks, Ts, [np.ones(v.hw, bool) for v in sc.views], stride=1)
    assert len(P) > 4 * 128 * 72 * 0.9
    assert np.count_nonzero(seen_through(P, depths, Ks, Ts)) == 0
    # the same points moved 1 cm towards their own camera are seen through by other views
    assert np.count_nonzero(seen_through(P + [0, 0, 0.01], depths, Ks, Ts)) > 0.2 * len(P)


def test_phantom_sheet_above_the_cube_is_dropped_and_top_grasps_return():
    """A 9 x 9 cm double sheet of flying pixels 7-12 mm above the cube (dense, so the statistical outlier removal
    keeps it) blocks every grasp approaching from above. A camera above the cube sees the top face through it, so
    ``antipodal_surface`` drops the sheet, and the top grasps come back, all succeeding on the mesh."""
    from mg_factor.grasping.scene import antipodal_surface

    P = cube_points()
    s = np.arange(-0.045, 0.045 + 1e-9, 0.002)
    a, b = [m.ravel() for m in np.meshgrid(s, s)]
    sheet = np.concatenate([np.stack([a, b, np.full_like(a, CUBE + dz)], 1) for dz in (0.007, 0.012)])
    Q = np.concatenate([P, sheet])
    n = len(Q)
    cloud = FusedCloud(Q, np.zeros((n, 3)), np.full(n, 0.001), np.zeros(n), np.zeros((n, 2)))
    H, W, f = 120, 160, 150.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    T = look_at(np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    v, u = np.mgrid[0:H, 0:W]
    ray = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones((H, W))], -1) @ T[:3, :3].T
    z_top = (CUBE - 0.3) / ray[..., 2]
    on_top = np.all(np.abs(T[:3, 3][:2] + z_top[..., None] * ray[..., :2]) < CUBE / 2, axis=-1)
    depth = np.where(on_top, z_top, -0.3 / ray[..., 2])           # the top face, else the table z = 0
    surf, n_dropped = antipodal_surface(cloud, [depth], [K], [T], [None], PLANE, dense=False)
    assert n_dropped == len(sheet) and len(surf) == len(P)
    off, n_off = antipodal_surface(cloud, [depth], [K], [T], [None], PLANE, AntipodalConfig(free_space_tol_m=0),
                                   dense=False)
    assert n_off == 0 and len(off) == n

    def from_above(points):
        g = generate_grasps(points, np.ones(len(points), np.int64), support_plane=PLANE).grasps
        return g[g[:, 4:13].reshape(-1, 3, 3)[:, 2, 0] < -np.cos(np.deg2rad(30))]   # approach x points down

    assert len(from_above(off.points)) == 0
    top = from_above(surf.points)
    assert len(top) >= 2
    assert np.all(SceneGraspEvaluator([cube_mesh()]).evaluate(top)["scores"] > 0)


def test_compiled_box_counts_equal_the_gripper_boxes_in_numpy():
    """``collision.box_counts`` (the generator's compiled loop) counts, per grasp, approach and depth, the same
    finger + palm and closing-region points as ``gripper.region_masks`` on the gripper-frame points, with
    inactive approaches left at 0. Points within 1e-9 m of a face are left out here: the two compute the
    gripper coordinates in a different order, so there the last bit decides (faces: the next test)."""
    from mg_factor.grasping.antipodal import _cross
    from mg_factor.grasping.collision import box_counts
    from mg_factor.grasping.gripper import GripperGeometry

    geom = GripperGeometry()
    rng = np.random.default_rng(3)
    depths = np.asarray(geom.depths)
    n_p, n_k = 4, 6
    c = rng.normal(0, 0.02, (n_p, 3))
    y = rng.normal(size=(n_p, 3))
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    u = _cross(y, rng.normal(size=(n_p, 3)))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    th = 2 * np.pi * np.arange(n_k) / n_k
    X = np.cos(th)[None, :, None] * u[:, None] + np.sin(th)[None, :, None] * _cross(y, u)[:, None]
    Z = _cross(X, np.broadcast_to(y[:, None], X.shape))
    half_width = rng.uniform(0.01, 0.05, n_p)
    active = rng.random((n_p, n_k)) < 0.8
    pts = c[:, None] + rng.uniform(-0.09, 0.09, (n_p, 20000, 3))
    n_col, n_in = box_counts(pts.reshape(-1, 3), c, y, X, Z, active, half_width, geom.finger_width,
                             geom.depth_base, geom.height / 2, depths)
    n_checked = 0
    for p in range(n_p):
        for k in range(n_k):
            R = np.stack([X[p, k], y[p], Z[p, k]], axis=1)
            for n, d in enumerate(depths):
                if not active[p, k]:
                    assert n_col[p, k, n] == 0 and n_in[p, k, n] == 0
                    continue
                q = (pts.reshape(-1, 3) - (c[p] - d * R[:, 0])) @ R
                w2, fw, db = half_width[p], geom.finger_width, geom.depth_base
                faces = [(q[:, 0], [d, -db, -db - fw]), (np.abs(q[:, 1]), [w2, w2 + fw]),
                         (np.abs(q[:, 2]), [geom.height / 2])]
                near_face = np.zeros(len(q), bool)
                for coord, values in faces:
                    for f in values:
                        near_face |= np.abs(coord - f) < 1e-9
                left, right, palm, inner = region_masks(q, 2 * w2, d, geom)
                assert n_col[p, k, n] - np.count_nonzero(near_face) <= np.count_nonzero(left | right | palm)
                assert np.count_nonzero((left | right | palm) & ~near_face) <= n_col[p, k, n]
                if not near_face.any():
                    assert n_col[p, k, n] == np.count_nonzero(left | right | palm)
                    assert n_in[p, k, n] == np.count_nonzero(inner)
                    n_checked += 1
    assert n_checked >= 60 and n_col.sum() > 1000 and n_in.sum() > 1000


def test_compiled_box_counts_on_the_faces_follow_graspnet_inequalities():
    """On an axis-aligned gripper about the origin the coordinates are exact: a point on the fingertip plane, on
    the palm's front face or on a box's outer side or height face is in no box; one on the closing region's
    side face (|y| = w/2) is inside it (graspnetAPI: -w/2 <= y <= w/2), one just inside a finger collides."""
    from mg_factor.grasping.collision import box_counts
    from mg_factor.grasping.gripper import GripperGeometry

    geom = GripperGeometry()
    d, w2, fw, db, h2 = 0.02, 0.03, geom.finger_width, geom.depth_base, geom.height / 2
    lo = -(d + db)
    one = lambda *p: np.array([p], np.float64)
    args = (np.zeros((1, 3)), one(0, 1, 0), one(1, 0, 0)[None], one(0, 0, 1)[None], np.ones((1, 1), bool),
            np.array([w2]), fw, db, h2, np.array([d]))

    def counts(p):
        n_col, n_in = box_counts(np.asarray(p, np.float64).reshape(1, 3), *args)
        return int(n_col[0, 0, 0]), int(n_in[0, 0, 0])

    assert counts([-0.01, 0.0, 0.0]) == (0, 1)             # inside the closing region
    assert counts([-0.01, w2, 0.0]) == (0, 1)              # its side face belongs to it
    assert counts([-0.01, w2 + fw / 2, 0.0]) == (1, 0)     # inside a finger
    assert counts([lo - fw / 2, 0.0, 0.0]) == (1, 0)       # inside the palm
    for on_face in ([0.0, 0.0, 0.0], [0.0, w2 + fw / 2, 0.0], [lo, 0.0, 0.0], [lo, w2 + fw / 2, 0.0],
                    [-0.01, w2 + fw, 0.0], [-0.01, 0.0, h2], [lo - fw, 0.0, 0.0]):
        assert counts(on_face) == (0, 0), on_face


def test_voxel_representatives_keep_the_first_point_of_every_cell():
    from mg_factor.grasping.antipodal import voxel_representatives

    rng = np.random.default_rng(0)
    P = np.round(rng.uniform(-0.1, 0.1, (5000, 3)), 3)         # many points share cells and some coincide
    keep = voxel_representatives(P, 0.01)
    cells = np.floor((P - P.min(axis=0)) / 0.01).astype(np.int64)
    first = {}
    for i, c in enumerate(map(tuple, cells)):
        first.setdefault(c, i)
    assert keep.tolist() == sorted(first.values())
    # far outliers: keys too large for the (key, index) sort (100 km away), and a grid too large for
    # row-major keys (cell ranks instead, 1,000 km away); the rule holds on both paths
    for far in ([1e5, 1e5, 0.0], [1e6, 1e6, 1e6]):
        assert voxel_representatives(np.r_[P, [far]], 0.01).tolist() == sorted(first.values()) + [len(P)]


def test_column_bounds_and_in_box_equal_the_axis_reductions():
    from mg_factor.geometry import column_bounds, in_box

    rng = np.random.default_rng(1)
    P = np.round(rng.normal(size=(3000, 3)), 1)                 # ties with the box faces
    lo, hi = column_bounds(P)
    assert np.array_equal(lo, P.min(axis=0)) and np.array_equal(hi, P.max(axis=0))
    a, b = np.array([-0.5, -1.0, 0.0]), np.array([0.5, 1.0, 0.7])
    assert np.array_equal(in_box(P, a, b), np.all((P > a) & (P < b), axis=1))
    assert np.array_equal(in_box(P, a, b, closed=True), np.all((P >= a) & (P <= b), axis=1))
