"""Synthetic tabletop scenes: exact depth, consistent poses, intrinsics, determinism."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene, rescale_intrinsics
from mg_factor.errors import InputError
from mg_factor.types import backproject, depth_to_world, pixel_grid, project, sample_bilinear, transform

SMALL = SyntheticSceneConfig(n_views=3, width=160, height=90)


@pytest.fixture(scope="module")
def syn():
    return make_tabletop_scene(3, SMALL)


def test_default_intrinsics_are_graspnet_realsense_over_2p5():
    K = SyntheticSceneConfig().K
    assert np.allclose(K, [[927.16973877 / 2.5, 0, (651.31506348 + 0.5) / 2.5 - 0.5],
                           [0, 927.36688232 / 2.5, (349.62133789 + 0.5) / 2.5 - 0.5], [0, 0, 1]])
    assert abs(K[0, 2] - 260.226) < 1e-3 and abs(K[1, 2] - 139.549) < 1e-3


def test_rescaled_intrinsics_keep_the_pixel_centre_convention():
    """A 3D point lands at continuous coordinate (u + 0.5) * s - 0.5 after resizing by s."""
    K = np.array([[927.2, 0, 651.3], [0, 927.4, 349.6], [0, 0, 1]])
    K2 = rescale_intrinsics(K, (1280, 720), (512, 288))
    p = np.array([[0.05, -0.03, 0.6], [-0.2, 0.1, 0.9]])
    uv, _ = project(p, K)
    uv2, _ = project(p, K2)
    assert np.allclose(uv2, (uv + 0.5) / 2.5 - 0.5, atol=1e-9)
    # the image corners' continuous extent maps onto the new image's extent
    assert np.allclose(rescale_intrinsics(K2, (512, 288), (1280, 720)), K)


def test_table_depth_is_analytic_without_objects():
    """No objects: every ray hitting the table top's interior has depth -z_c / d_z exactly."""
    cfg = replace(SMALL, n_objects_range=(0, 0))
    s = make_tabletop_scene(1, cfg).scene
    tx, ty = cfg.table_size_m
    n_checked = 0
    for v in s.views:
        H, W = v.hw
        d_world = backproject(pixel_grid(H, W), np.ones((H, W)), v.K) @ v.T_world_cam[:3, :3].T
        c = v.center_world
        t = -c[2] / d_world[..., 2]  # ray parameter of z = 0, = z-depth since rays have z_cam = 1
        hit = c + t[..., None] * d_world
        on_top = (t > 0) & (np.abs(hit[..., 0]) < tx / 2 - 0.01) & (np.abs(hit[..., 1]) < ty / 2 - 0.01)
        assert on_top.mean() > 0.5
        rel = np.abs(v.depth[on_top] - t[on_top]) / t[on_top]
        assert rel.max() < 2e-5
        assert np.all(v.instance_ids[on_top] == 0)
        n_checked += int(on_top.sum())
    assert n_checked > 10000


def test_depth_back_projects_onto_the_mesh(syn):
    """Every pixel's back-projected point lies on the scene surface (independent Open3D distance query)."""
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(syn.mesh))
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(syn.background_mesh))
    for v in syn.scene.views:
        p = depth_to_world(v.depth, v.K, v.T_world_cam).reshape(-1, 3)
        dist = rc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        assert np.quantile(dist, 0.999) < 1e-4 * 3  # float32 ray casting at up to ~3 m
        obj = v.instance_ids.reshape(-1) > 0
        assert obj.sum() > 100 and np.max(dist[obj]) < 1e-4


def test_instance_ids_label_the_right_object(syn):
    """Pixels of instance k back-project onto object k's own mesh."""
    v = syn.scene.views[0]
    p = depth_to_world(v.depth, v.K, v.T_world_cam)
    seen = 0
    for k, m in zip(syn.object_ids, syn.object_meshes):
        sel = v.instance_ids == k
        if sel.sum() < 20:
            continue
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        dist = rc.compute_distance(o3d.core.Tensor(p[sel].astype(np.float32))).numpy()
        assert np.max(dist) < 1e-4
        seen += 1
    assert seen >= 2


def test_depth_reprojects_consistently_between_views(syn):
    """Back-project view a, project into view b: where visible, the depths agree (poses consistent)."""
    views = syn.scene.views
    for a, b in [(0, 1), (1, 2), (2, 0)]:
        va, vb = views[a], views[b]
        H, W = va.hw
        uv = pixel_grid(H, W).reshape(-1, 2)
        pw = transform(va.T_world_cam, backproject(uv, va.depth.reshape(-1).astype(np.float64), va.K))
        uvb, zb = project(transform(vb.T_cam_world, pw), vb.K)
        inside = (zb > 0) & (uvb[:, 0] >= 0) & (uvb[:, 0] <= W - 1) & (uvb[:, 1] >= 0) & (uvb[:, 1] <= H - 1)
        rel = np.abs(sample_bilinear(vb.depth.astype(np.float64), uvb[inside]) - zb[inside]) / zb[inside]
        assert inside.mean() > 0.3
        # visible, smooth pixels agree to bilinear-interpolation accuracy; the rest are occlusions / edges
        assert np.median(rel) < 2e-3
        assert np.mean(rel < 0.01) > 0.7


def test_cameras_follow_the_config(syn):
    cfg = syn.config
    for v in syn.scene.views:
        c = v.center_world
        dist = np.linalg.norm(c)
        assert cfg.distance_range_m[0] - 0.05 < dist < cfg.distance_range_m[1] + 0.05
        el = np.degrees(np.arcsin(c[2] / dist))
        assert cfg.elevation_range_deg[0] - 5 < el < cfg.elevation_range_deg[1] + 5
        R = v.T_world_cam[:3, :3]
        assert R[2, 1] < -0.9 * np.cos(np.radians(el))  # image 'down' (y_cam) points down in the world
        # the optical axis passes within the look-at jitter of the table centre
        t = -c @ R[:, 2]
        assert np.linalg.norm(c + t * R[:, 2]) < 0.05
        assert np.all(v.depth > 0) and v.depth_is_exact


def test_objects_rest_on_the_table_without_overlapping(syn):
    assert 5 <= len(syn.object_ids) <= 10 and syn.object_ids == tuple(range(1, len(syn.object_ids) + 1))
    boxes = []
    for m in syn.object_meshes:
        p = np.asarray(m.vertices)
        assert abs(p[:, 2].min()) < 1e-6  # touches z = 0
        ext = p.max(0) - p.min(0)
        assert 0.029 < ext.max() < 0.121 + 1e-6
        boxes.append(p)
    # footprint circles (centre = vertex centroid, radius = farthest vertex) are separated
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            ca, cb = boxes[a][:, :2].mean(0), boxes[b][:, :2].mean(0)
            ra = np.linalg.norm(boxes[a][:, :2] - ca, axis=1).max()
            rb = np.linalg.norm(boxes[b][:, :2] - cb, axis=1).max()
            assert np.linalg.norm(ca - cb) > ra + rb


def test_images_are_textured_everywhere(syn):
    g = syn.scene.views[0].rgb.astype(np.float64).mean(-1)
    H, W = g.shape
    patches = g[: H // 8 * 8, : W // 8 * 8].reshape(H // 8, 8, W // 8, 8).std(axis=(1, 3))
    assert np.mean(patches > 3.0) > 0.9


def test_deterministic_under_seed():
    a = make_tabletop_scene(7, SMALL)
    b = make_tabletop_scene(7, SMALL)
    c = make_tabletop_scene(8, SMALL)
    for va, vb in zip(a.scene.views, b.scene.views):
        assert np.array_equal(va.rgb, vb.rgb) and np.array_equal(va.depth, vb.depth)
        assert np.array_equal(va.instance_ids, vb.instance_ids) and np.array_equal(va.T_world_cam, vb.T_world_cam)
    assert not np.array_equal(a.scene.views[0].depth, c.scene.views[0].depth)


def test_bad_config_names_the_field():
    with pytest.raises(InputError, match="object_kinds"):
        make_tabletop_scene(0, replace(SMALL, object_kinds=("teapot",)))
    with pytest.raises(InputError, match="elevation_range_deg"):
        make_tabletop_scene(0, replace(SMALL, elevation_range_deg=(30, 95)))


def test_default_scene_size():
    # its render time is a speed goal in bench/bench_walltime.py, not a unit test
    s = make_tabletop_scene(0)
    assert s.scene.hw == (288, 512) and len(s.scene) == 5
