"""COLMAP interop: pixel conventions, model and dense-array round trips, COLMAP's own stereo_fusion on our depth."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pycolmap
import pytest
from scipy.spatial import cKDTree

from mg_factor.errors import InputError
from mg_factor.io import colmap as cio
from mg_factor.geometry import look_at, pixel_rays
from mg_factor.types import Scene, View, depth_to_world, pixel_grid, project, transform


# --------------------------------------------------------------------------- fixture: textured box on a plane
def _value_noise(p: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth hash noise in [0, 1] of 3D points (texture glued to the surface, identical in every view)."""
    g = p / cell
    i0 = np.floor(g).astype(np.int64)
    f = g - i0
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for corner in np.ndindex(2, 2, 2):
        c = i0 + np.array(corner)
        h = ((c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791) ^ (seed * 2654435761)) & 0xFFFFFFFF
        h = (h * 0x5BD1E995) & 0xFFFFFFFF
        h ^= h >> 13
        w = np.prod([f[:, a] if corner[a] else 1 - f[:, a] for a in range(3)], axis=0)
        out += w * ((h & 0xFFFF) / 65535.0)
    return out


def box_mesh() -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(0.10, 0.08, 0.06).translate((-0.05, -0.04, 0.0))
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.001).translate((-0.3, -0.3, -0.001))
    return box + table


def render_box_scene(n_views: int = 3, H: int = 120, W: int = 160, f: float = 150.0, seed: int = 0,
                     arc: float = 0.7) -> Scene:
    """A textured 10x8x6 cm box on a table seen from ``n_views`` cameras 0.5 m away (exact depth)."""
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box_mesh()))
    K = np.array([[f, 0, (W - 1) / 2 + 0.3], [0, f, (H - 1) / 2 - 0.2], [0, 0, 1.0]])
    rays_cam = pixel_rays(pixel_grid(H, W), K).reshape(-1, 3)
    views = []
    for k in range(n_views):
        az = arc * k / max(n_views - 1, 1)
        c = np.array([0.35 * np.cos(az), 0.35 * np.sin(az), 0.35])
        T = look_at(c, np.array([0.0, 0.0, 0.02]))
        d = rays_cam @ T[:3, :3].T          # z = 1 in the camera frame: t_hit is the z-depth
        rays = np.concatenate([np.broadcast_to(c, d.shape), d], 1).astype(np.float32)
        t = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        ok = np.isfinite(t)
        p = c + d * np.where(ok, t, 0.0)[:, None]
        tex = (0.5 * _value_noise(p, 0.008, seed) + 0.3 * _value_noise(p, 0.02, seed + 1)
               + 0.2 * _value_noise(p, 0.05, seed + 2))
        rgb = np.stack([tex, 0.8 * tex + 0.1, 1 - 0.7 * tex], -1)
        rgb = (np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)
        depth = np.where(ok, t, 0.0).reshape(H, W).astype(np.float32)
        inst = ((p[:, 2] > 1e-4) & ok).reshape(H, W).astype(np.int32)  # 1 = box, 0 = table
        views.append(View(f"{k:04d}", rgb, K, T, depth=depth, instance_ids=inst, depth_is_exact=True))
    return Scene("box", tuple(views), "test fixture")


def mesh_distance(points: np.ndarray) -> np.ndarray:
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box_mesh()))
    return rs.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


@pytest.fixture(scope="module")
def scene():
    return render_box_scene()


# --------------------------------------------------------------------------- cameras and models
def test_sfm_export_projects_like_colmap_with_half_pixel_shift(scene):
    rec = cio.scene_to_reconstruction(scene, cio.SFM)
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.05, -0.04, 0], [0.05, 0.04, 0.06], (20, 3))
    for k, v in enumerate(scene.views):
        im = rec.image(k + 1)
        assert im.has_pose and rec.camera(k + 1).model.name == "PINHOLE"
        ours, _ = project(transform(v.T_cam_world, X), v.K)
        theirs = np.array([np.asarray(im.project_point(x)).ravel() for x in X])
        np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-9)  # COLMAP: top-left pixel centre at (0.5, 0.5)
        np.testing.assert_allclose(cio.T_world_cam_from_image(im), v.T_world_cam, atol=1e-12)


def test_sparse_workspace_round_trip(scene, tmp_path):
    cio.write_sparse_workspace(scene, tmp_path)
    back = cio.reconstruction_to_scene(cio.read_colmap_model(tmp_path / "sparse"), tmp_path / "images")
    assert [v.name for v in back.views] == [v.name for v in scene.views]
    for a, b in zip(scene.views, back.views):
        np.testing.assert_allclose(b.K, a.K, atol=1e-12)
        np.testing.assert_allclose(b.T_world_cam, a.T_world_cam, atol=1e-12)
        np.testing.assert_array_equal(b.rgb, a.rgb)  # PNG is lossless


def test_distorted_camera_and_bad_folder_are_input_errors(tmp_path):
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=10, height=10, params=[10, 5, 5, 0.1], camera_id=3)
    with pytest.raises(InputError, match="undistort"):
        cio.K_from_camera(cam)
    with pytest.raises(InputError, match="not a COLMAP sparse model"):
        cio.read_colmap_model(tmp_path)


# --------------------------------------------------------------------------- dense arrays
def test_dense_array_round_trip_and_pycolmap_reads_our_depth(tmp_path):
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.2, 1.5, (9, 13)).astype(np.float32)
    normals = rng.normal(size=(9, 13, 3)).astype(np.float32)
    cio.write_colmap_array(tmp_path / "d.bin", depth)
    cio.write_colmap_array(tmp_path / "n.bin", normals)
    assert (tmp_path / "d.bin").read_bytes().startswith(b"13&9&1&")
    np.testing.assert_array_equal(cio.read_colmap_array(tmp_path / "d.bin"), depth)
    np.testing.assert_array_equal(cio.read_colmap_array(tmp_path / "n.bin"), normals)
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "d.bin"))
    np.testing.assert_array_equal(dm.to_array(), depth)  # COLMAP's own reader agrees
    pycolmap.DepthMap.from_array(depth, 0.0, 2.0).write(str(tmp_path / "d2.bin"))
    np.testing.assert_array_equal(cio.read_colmap_array(tmp_path / "d2.bin"), depth)  # and its writer


def test_truncated_dense_array_is_input_error(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"4&4&1&" + b"\0" * 12)
    with pytest.raises(InputError, match="body has 12 bytes"):
        cio.read_colmap_array(tmp_path / "bad.bin")
    (tmp_path / "junk.bin").write_bytes(b"hello")
    with pytest.raises(InputError, match="header"):
        cio.read_colmap_array(tmp_path / "junk.bin")


def test_normals_from_depth_of_a_plane():
    H, W = 40, 50
    K = np.array([[60.0, 0, 24.5], [0, 60.0, 19.5], [0, 0, 1]])
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    d0 = 0.6  # plane n . p = -d0 (in front of the camera)
    ray = pixel_rays(pixel_grid(H, W), K)
    depth = (-d0 / (ray @ n_true)).astype(np.float32)
    depth[10:14, 20:30] = 0  # a hole: one-sided differences around it
    n = cio.normals_from_depth(depth, K)
    ok = depth > 0
    ang = np.degrees(np.arccos(np.clip(n[ok] @ n_true, -1, 1)))
    assert np.max(ang) < 0.05  # float32 depth rounding
    assert np.all(np.sum(n * ray, -1) < 0)  # facing the camera


# --------------------------------------------------------------------------- COLMAP fusion on our depth maps
def test_colmap_fusion_of_our_depth_matches_direct_unprojection(scene, tmp_path):
    depths = [v.depth for v in scene.views]
    ws = cio.write_dense_workspace(scene, depths, tmp_path / "ws")
    for name in ("images/0000.png", "sparse/cameras.bin", "stereo/fusion.cfg", "stereo/patch-match.cfg",
                 "stereo/depth_maps/0001.png.geometric.bin", "stereo/normal_maps/0002.png.geometric.bin"):
        assert (ws / name).exists(), name
    back = cio.read_dense_depth_maps(ws)
    for v in scene.views:
        np.testing.assert_array_equal(back[f"{v.name}.png"], v.depth)
    fused = cio.run_stereo_fusion(ws, scene=scene, output_ply=tmp_path / "fused.ply")
    assert (tmp_path / "fused.ply").exists()
    n_pix = sum(int((d > 0).sum()) for d in depths)
    assert len(fused) > 0.25 * n_pix / len(scene)
    assert max(len(x) for x in fused.visibility) == len(scene)  # points fused across all views
    ours = np.concatenate([depth_to_world(v.depth, v.K, v.T_world_cam)[v.depth > 0] for v in scene.views])
    d_ours = cKDTree(ours).query(fused.points)[0]
    d_mesh = mesh_distance(fused.points)
    # Exact depth: COLMAP's fused points lie on the surface (float32 arithmetic) and within half a pixel
    # footprint (~1.2 mm here) of our own unprojection.
    assert np.median(d_mesh) < 2e-5 and np.percentile(d_mesh, 99) < 5e-4
    assert np.median(d_ours) < 1e-3
    # Normals from depth, rotated to the world by COLMAP: table points point up.
    up = np.abs(fused.points[:, 2]) < 1e-4  # table top z = 0
    assert np.median(fused.normals[up] @ np.array([0, 0, 1.0])) > 0.999


def test_sfm_principal_point_in_mvs_workspace_shifts_fusion(scene, tmp_path):
    """Why the dense workspace uses cx_colmap = cx: COLMAP's MVS reads pixel indices as coordinates."""
    depths = [v.depth for v in scene.views]
    errs = {}
    for conv in (cio.MVS, cio.SFM):
        ws = cio.write_dense_workspace(scene, depths, tmp_path / conv, config=cio.DenseWorkspaceConfig(pixel_convention=conv))
        fused = cio.run_stereo_fusion(ws, cio.FusionConfig(min_num_pixels=1))
        errs[conv] = float(np.mean(mesh_distance(fused.points)))
    assert errs[cio.SFM] > 10 * errs[cio.MVS], errs


def test_fusion_reads_planar_normal_maps(scene, tmp_path):
    """Per-pixel normals written by write_colmap_array come back from COLMAP's fusion unscrambled."""
    H, W = scene.hw
    v, u = np.mgrid[0:H, 0:W]
    n = np.stack([u / W - 0.5, v / H - 0.5, -np.ones((H, W))], -1)
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    ws = cio.write_dense_workspace(scene, [x.depth for x in scene.views], tmp_path / "ws", normals=[n] * len(scene))
    fused = cio.run_stereo_fusion(ws, cio.FusionConfig(min_num_pixels=1, max_normal_error_deg=180), scene=scene)
    view0 = scene.views[0]
    uv, _ = project(transform(view0.T_cam_world, fused.points), view0.K)
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    only0 = np.array([list(x) == [0] for x in fused.visibility])
    ok = only0 & (ui >= 0) & (vi >= 0) & (ui < W) & (vi < H)
    assert ok.sum() > 100
    expect = n[vi[ok], ui[ok]] @ view0.T_world_cam[:3, :3].T
    assert np.median(np.sum(expect * fused.normals[ok], 1)) > 0.9999


def test_dense_workspace_rejects_wrong_depth_shapes(scene, tmp_path):
    with pytest.raises(InputError, match="view '0001'"):
        cio.write_dense_workspace(scene, [scene.views[0].depth, np.zeros((3, 3)), scene.views[2].depth], tmp_path)
    with pytest.raises(InputError, match="2 depth maps for 3 views"):
        cio.write_dense_workspace(scene, [v.depth for v in scene.views[:2]], tmp_path)
