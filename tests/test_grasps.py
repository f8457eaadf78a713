"""Grasp filtering with known geometry: a 4 cm cube sampled on its surface at 2 mm, grasps from above."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from mg_factor.errors import InputError
from mg_factor.fuse import FusedCloud
from mg_factor.grasps import (GraspFilterConfig, check_grasp_array, filter_grasps, load_grasps, reasons_path,
                              write_filter_outputs)
from mg_factor.io.outputs import write_fused

CUBE = 0.04
CENTER = np.array([0.0, 0.0, CUBE / 2])


def cube_cloud(sigma_fn=lambda p: np.full(len(p), 0.001)) -> FusedCloud:
    """Surface samples of the cube [-2, 2] x [-2, 2] x [0, 4] cm (top and four sides; bottom on the table)."""
    s = np.arange(-CUBE / 2, CUBE / 2 + 1e-9, 0.002)
    a, b = np.meshgrid(s, s, indexing="ij")
    a, b = a.ravel(), b.ravel()
    h = CUBE / 2
    faces = [np.stack([a, b, np.full_like(a, h)], 1)]                       # top (relative to the centre)
    for axis in (0, 1):
        for sign in (-1, 1):
            f = np.stack([a, b, a * 0], 1)
            f[:, axis], f[:, 1 - axis], f[:, 2] = sign * h, a, b
            faces.append(f)
    p = np.unique(np.round(np.concatenate(faces), 9), axis=0) + CENTER
    n = len(p)
    return FusedCloud(p, np.full((n, 3), 128), sigma_fn(p), np.zeros(n), np.zeros((n, 2)), ("v0",))


def top_grasp(x=0.0, y=0.0, z=CUBE, width=0.06, depth=0.02, height=0.02, score=0.9, R=None) -> np.ndarray:
    """Approach straight down (gripper x = -world z), close along world y, grasp point at the top face."""
    if R is None:
        R = np.stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]], axis=1).astype(float)   # columns: x, y, z axes
    t = np.array([x, y, z])
    return np.concatenate([[score, width, height, depth], R.reshape(-1), t, [1]])


def test_closing_region_follows_graspnetapi_geometry():
    cloud = cube_cloud()
    R = np.stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]], axis=1).astype(float)
    assert np.isclose(np.linalg.det(R), 1)
    res = filter_grasps(top_grasp()[None], cloud)
    # Region: x in (-0.02, 0.02) along -z from z = 4 cm -> world z in (2, 6) cm; |y| <= 3 cm; |world x| < 1 cm.
    p = cloud.points
    expect = ((p[:, 2] > 0.02) & (p[:, 2] < 0.06) & (np.abs(p[:, 1]) <= 0.03) & (np.abs(p[:, 0]) < 0.01)).sum()
    assert res.n_points[0] == expect > 100
    assert res.reasons == ("kept",)
    np.testing.assert_allclose(res.contact_sigma_m[0], [0.001, 0.001])


def test_low_sigma_kept_empty_and_uncertain_removed(tmp_path):
    # Right side face (y = +2 cm) badly observed (sigma 2 cm); top face also uncertain (not a contact).
    def sigma(p):
        s = np.full(len(p), 0.001)
        s[p[:, 1] > CUBE / 2 - 1e-9] = 0.02
        s[(p[:, 2] > CUBE - 1e-9) & (np.abs(p[:, 1]) < CUBE / 2 - 0.006)] = 0.03
        return s
    cloud = cube_cloud(sigma)
    Rz90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    R_top = np.stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]], axis=1).astype(float)
    grasps = np.stack([
        top_grasp(),                              # closes on y = -+2 cm: right face uncertain -> removed
        top_grasp(R=Rz90 @ R_top),                # closes along world x: both x faces sigma 1 mm -> kept
        top_grasp(x=0.3),                         # empty space -> removed
        top_grasp(x=0.3, width=0.2, depth=0.04),  # wide, deep, still empty
    ])
    strict = GraspFilterConfig(max_contact_sigma_m=0.005)
    res = filter_grasps(grasps, cloud, strict)
    assert res.reasons == ("uncertain_contacts", "kept", "too_few_points", "too_few_points")
    assert res.keep.tolist() == [False, True, False, False]
    np.testing.assert_allclose(res.contact_sigma_m[0], [0.001, 0.02])
    np.testing.assert_allclose(res.contact_sigma_m[1], [0.001, 0.001])     # the uncertain top is not a contact
    assert res.n_points[2] == 0
    # Looser thresholds keep the first (the default 0.1 m is a sanity bound); stricter min_points removes the
    # second.
    assert filter_grasps(grasps, cloud, GraspFilterConfig(max_contact_sigma_m=0.03)).keep[0]
    assert filter_grasps(grasps, cloud).keep.tolist() == [True, True, False, False]
    assert not filter_grasps(grasps, cloud, GraspFilterConfig(min_points=10 ** 6)).keep[1]
    # Files: kept rows (.npy, dtype preserved) and the reason table.
    out = tmp_path / "kept.npy"
    write_filter_outputs(out, filter_grasps(grasps.astype(np.float32), cloud, strict))
    kept = np.load(out)
    assert kept.dtype == np.float32 and kept.shape == (1, 17) and np.allclose(kept[0], grasps[1])
    rows = list(csv.DictReader(open(reasons_path(out))))
    assert [r["reason"] for r in rows] == list(res.reasons) and rows[0]["contact_sigma_right_mm"] == "20.0"


def test_grasps_in_a_camera_frame():
    cloud = cube_cloud()
    rng = np.random.default_rng(0)
    A = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    A *= np.sign(np.linalg.det(A))
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = A, [0.1, -0.2, 0.5]
    # Off the 2 mm sample grid, so no point sits on a region boundary where rounding could flip it.
    g_world = np.stack([top_grasp(x=0.0011, y=0.0007, z=CUBE + 0.0013), top_grasp(x=0.3)])
    g_cam = g_world.copy()
    Rc = np.einsum("ij,njk->nik", A.T, g_world[:, 4:13].reshape(-1, 3, 3))
    g_cam[:, 4:13] = Rc.reshape(-1, 9)
    g_cam[:, 13:16] = (g_world[:, 13:16] - T_world_cam[:3, 3]) @ A
    a = filter_grasps(g_world, cloud)
    b = filter_grasps(g_cam, cloud, T_cloud_grasps=T_world_cam)
    assert a.reasons == b.reasons == ("kept", "too_few_points")
    np.testing.assert_array_equal(a.n_points, b.n_points)
    assert np.array_equal(b.kept, g_cam[:1])                           # rows are returned in their own frame


def test_unknown_sigma_policy():
    cloud = cube_cloud(lambda p: np.zeros(len(p)))
    g = top_grasp()[None]
    assert filter_grasps(g, cloud).reasons == ("sigma_unknown",) and filter_grasps(g, cloud).keep[0]
    assert not filter_grasps(g, cloud, GraspFilterConfig(reject_unknown_sigma=True)).keep[0]


def test_malformed_grasp_arrays_are_rejected(tmp_path):
    g = top_grasp()
    with pytest.raises(InputError, match="expected N x 17"):
        check_grasp_array(np.zeros((3, 16)))
    bad = np.stack([g, g])
    bad[1, 5] = np.nan
    with pytest.raises(InputError, match=r"rows \[1\].*NaN"):
        check_grasp_array(bad)
    scaled = g.copy()
    scaled[4:13] *= 1.5
    with pytest.raises(InputError, match="rotation"):
        check_grasp_array(scaled[None])
    mirror = g.copy()
    mirror[4:13] = np.diag([1.0, 1.0, -1.0]).reshape(-1)
    with pytest.raises(InputError, match="det = -1"):
        check_grasp_array(mirror[None])
    neg = g.copy()
    neg[1] = -0.01
    with pytest.raises(InputError, match="width <= 0"):
        check_grasp_array(neg[None])
    with pytest.raises(InputError, match="numeric"):
        check_grasp_array(np.array([["a"] * 17]))
    np.save(tmp_path / "g.npy", np.zeros((2, 18)))
    with pytest.raises(InputError, match="g.npy"):
        load_grasps(tmp_path / "g.npy")
    assert check_grasp_array(g).shape == (1, 17)                      # a single row is accepted
    assert filter_grasps(np.zeros((0, 17)), cube_cloud()).keep.shape == (0,)


def test_cli_filter_grasps(tmp_path):
    from mg_factor.cli import main

    cloud = cube_cloud()
    write_fused(tmp_path, cloud)
    np.save(tmp_path / "in.npy", np.stack([top_grasp(), top_grasp(x=0.3)]).astype(np.float32))
    rc = main(["filter-grasps", "--cloud", str(tmp_path / "fused.npz"), "--grasps", str(tmp_path / "in.npy"),
               "--out", str(tmp_path / "out.npy")])
    assert rc == 0 and np.load(tmp_path / "out.npy").shape == (1, 17)
    assert (tmp_path / "out.reasons.csv").exists()
    np.save(tmp_path / "bad.npy", np.zeros((2, 16)))
    rc = main(["filter-grasps", "--cloud", str(tmp_path / "fused.npz"), "--grasps", str(tmp_path / "bad.npy"),
               "--out", str(tmp_path / "out2.npy")])
    assert rc == 2 and not (tmp_path / "out2.npy").exists()


def test_cli_grasps_in_a_view_frame(tmp_path):
    """--grasp-frame VIEW reads T_world_cam from DIR/depth/VIEW.npz next to the cloud."""
    from mg_factor.cli import main
    from mg_factor.io.outputs import write_depth_maps
    from mg_factor.types import DepthMaps, Scene, View

    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]              # looking down from 0.5 m
    T_world_cam[:3, 3] = [0.0, 0.0, 0.5]
    views = tuple(View(n, np.zeros((4, 6, 3), np.uint8), np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]),
                       T_world_cam) for n in ("top", "other"))
    write_depth_maps(tmp_path, Scene("s", views), DepthMaps((np.ones((4, 6)),) * 2, (np.ones((4, 6)),) * 2))
    write_fused(tmp_path, cube_cloud())
    g_world = np.stack([top_grasp(x=0.0011, y=0.0007, z=CUBE + 0.0013), top_grasp(x=0.3)])
    g_cam = g_world.copy()
    R = T_world_cam[:3, :3]
    g_cam[:, 4:13] = np.einsum("ij,njk->nik", R.T, g_world[:, 4:13].reshape(-1, 3, 3)).reshape(-1, 9)
    g_cam[:, 13:16] = (g_world[:, 13:16] - T_world_cam[:3, 3]) @ R
    np.save(tmp_path / "cam.npy", g_cam)
    args = ["filter-grasps", "--cloud", str(tmp_path / "fused.npz"), "--grasps", str(tmp_path / "cam.npy")]
    assert main(args + ["--out", str(tmp_path / "a.npy"), "--grasp-frame", "top"]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), g_cam[:1])
    assert main(args + ["--out", str(tmp_path / "b.npy")]) == 0                # wrongly read as world: nothing kept
    assert np.load(tmp_path / "b.npy").shape == (0, 17)
    assert main(args + ["--out", str(tmp_path / "c.npy"), "--grasp-frame", "nope"]) == 2
