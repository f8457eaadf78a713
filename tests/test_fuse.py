"""Fusion: V_i mask, unprojection, duplicate merging, radius filter, ground-truth cloud metrics.

Fixture: a box on a table ray-cast with Open3D from three views (exact depth, instance ids, exact
occlusion-aware correspondences), so every fused point has a known true surface.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from mg_factor.errors import DegenerateError, InputError
from mg_factor.evaluation.cloud_metrics import cloud_metrics, evaluate_fused, nn_distances
from mg_factor.fuse import (FuseConfig, FusedCloud, correspondence_masks, fuse, gt_cloud, merge_duplicates,
                            radius_filter, radius_outlier_mask, segmentation_masks, unproject_views, valid_masks)
from mg_factor.geometry import look_at
from mg_factor.types import (Correspondences, DepthMaps, Scene, View, backproject, invert_rigid, pixel_grid,
                             project, transform)

HW = (96, 128)
K = np.array([[110.0, 0, 63.5], [0, 110.0, 47.5], [0, 0, 1]])
BOX_CENTER = np.array([0.0, 0.0, 0.04])
BOX_SIZE = 0.08


def _meshes():
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.01).translate((-0.3, -0.3, -0.01))
    box = o3d.geometry.TriangleMesh.create_box(BOX_SIZE, BOX_SIZE, BOX_SIZE).translate(
        BOX_CENTER - BOX_SIZE / 2)
    return table, box


def _render(T_world_cam):
    table, box = _meshes()
    rc = o3d.t.geometry.RaycastingScene()
    ids = {rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m)): k for k, m in ((0, table), (1, box))}
    H, W = HW
    d_cam = backproject(pixel_grid(H, W), np.ones((H, W)), K)       # z = 1 rays: t_hit is the z-depth
    d_w = d_cam @ T_world_cam[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_world_cam[:3, 3], d_w.shape), d_w], -1).astype(np.float32)
    ans = rc.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    gid = ans["geometry_ids"].numpy()
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0).astype(np.float32)
    inst = np.zeros((H, W), np.int32)
    for g, k in ids.items():
        inst[hit & (gid == g)] = k
    return depth, inst


def box_scene(n_views=3) -> Scene:
    rng = np.random.default_rng(0)
    views = []
    for k in range(n_views):
        az = 0.3 + 1.2 * k / (n_views - 1)                  # an arc, as the paper's coverage-oriented views
        c = np.array([0.35 * np.cos(az), 0.35 * np.sin(az), 0.35])
        T = look_at(c, BOX_CENTER)
        depth, inst = _render(T)
        rgb = rng.integers(0, 255, (*HW, 3), dtype=np.uint8)
        views.append(View(f"v{k}", rgb, K, T, depth=depth, instance_ids=inst, depth_is_exact=True))
    return Scene("box", tuple(views), "fixture")


def exact_matches(scene: Scene, stride=1):
    """All-pairs correspondences from exact depth with an occlusion test (|z_proj - z_j| < 2 mm)."""
    return exact_matches_tol(scene, 0.002, stride)


@pytest.fixture(scope="module")
def scene():
    return box_scene()


@pytest.fixture(scope="module")
def matches(scene):
    return exact_matches(scene)


def exact_depth(scene, conf=5.0, sigma=None):
    conf_maps = tuple(np.full(HW, conf, np.float32) for _ in scene.views)
    return DepthMaps(tuple(v.depth for v in scene.views), conf_maps, sigma)


def on_box_surface(p, tol=1e-4):
    """Distance-free check that points lie on the closed box surface."""
    q = np.abs(p - BOX_CENTER)
    h = BOX_SIZE / 2
    inside = np.all(q <= h + tol, axis=1)
    on_face = np.any(np.abs(q - h) <= tol, axis=1)
    return inside & on_face


# --------------------------------------------------------------------------- masks
def test_valid_mask_combines_matches_confidence_and_segmentation(scene, matches):
    conf = [np.full(HW, 5.0, np.float32) for _ in scene.views]
    conf[0][:, :64] = 2.0                                    # left half of view 0 below tau_C = 3
    depth = DepthMaps(tuple(v.depth for v in scene.views), tuple(conf))
    V = valid_masks(scene, depth, matches, FuseConfig(match_dilate_px=0))
    M = correspondence_masks(matches, len(scene), HW)
    for k, v in enumerate(scene.views):
        expect = M[k] & (conf[k] > 3.0) & (v.instance_ids > 0) & (v.depth > 0)
        assert np.array_equal(V[k], expect)
    assert not V[0][:, :64].any() and V[0][:, 64:].any()
    # Some box pixels are unmatched (faces seen by one view only): M_i really restricts.
    assert (~M[0] & (scene.views[0].instance_ids > 0)).sum() > 0


def test_dilation_makes_strided_matches_cover_their_cells(scene, matches):
    dense = correspondence_masks(matches, len(scene), HW)
    strided = exact_matches(scene, stride=4)
    sparse = correspondence_masks(strided, len(scene), HW)
    covered = correspondence_masks(strided, len(scene), HW, dilate_px=2)
    for k in range(len(scene)):
        assert sparse[k].sum() < 0.6 * dense[k].sum()
        inter = (covered[k] & dense[k]).sum()
        assert inter > 0.95 * dense[k].sum() and covered[k].sum() < 1.15 * dense[k].sum()


def test_segmentation_modes(scene):
    objects = segmentation_masks(scene, FuseConfig(segmentation="objects"))
    auto = segmentation_masks(scene, FuseConfig())
    everything = segmentation_masks(scene, FuseConfig(segmentation="all"))
    for k, v in enumerate(scene.views):
        assert np.array_equal(objects[k], v.instance_ids > 0) and np.array_equal(auto[k], objects[k])
        assert everything[k].all()
    no_labels = Scene("nolabels", tuple(View(v.name, v.rgb, v.K, v.T_world_cam, v.depth) for v in scene.views))
    assert all(m.all() for m in segmentation_masks(no_labels, FuseConfig()))       # auto -> all
    with pytest.raises(InputError, match="instance_ids"):
        segmentation_masks(no_labels, FuseConfig(segmentation="objects"))
    with pytest.raises(InputError, match="mobile_sam|checkpoint"):
        segmentation_masks(scene, FuseConfig(segmentation="mobilesam"))


def test_user_mask_files(scene, matches, tmp_path):
    import cv2

    for k, v in enumerate(scene.views):
        m = np.zeros(HW, np.uint8)
        m[:, : HW[1] // 2] = 255
        if k == 0:
            np.save(tmp_path / f"{v.name}.npy", m > 0)
        else:
            cv2.imwrite(str(tmp_path / f"{v.name}.png"), m)
    cfg = FuseConfig(segmentation="masks", mask_dir=str(tmp_path), n_min=0)
    S = segmentation_masks(scene, cfg)
    assert all(s[:, :64].all() and not s[:, 64:].any() for s in S)
    cloud = fuse(scene, exact_depth(scene), matches, cfg)
    assert np.all(cloud.pixel[:, 0] < 64)
    (tmp_path / "v2.png").unlink()
    with pytest.raises(InputError, match="v2"):
        segmentation_masks(scene, cfg)


# --------------------------------------------------------------------------- fusion geometry
def test_fused_points_lie_on_the_true_surface(scene, matches):
    cloud = fuse(scene, exact_depth(scene), matches, FuseConfig())
    assert len(cloud) > 500
    # Objects-only segmentation: every point on the box, up to the voxel-averaging offset at edges.
    q = np.abs(cloud.points - BOX_CENTER)
    assert np.all(q <= BOX_SIZE / 2 + 1e-4)
    d_face = np.min(np.abs(q - BOX_SIZE / 2), axis=1)
    assert np.median(d_face) < 1e-5 and np.percentile(d_face, 99) < 1e-3
    # Each point's source view/pixel really observes it (re-unproject the representative pixel).
    v = scene.views[int(cloud.view[0])]
    u, r = cloud.pixel[0]
    p = transform(v.T_world_cam, backproject(np.array([u, r], float), np.float64(v.depth[r, u]), v.K))
    assert np.linalg.norm(p - cloud.points[0]) < 2 * FuseConfig().merge_voxel_m
    # Without merging, colour / view / pixel are exactly the source pixel's.
    raw = fuse(scene, exact_depth(scene), matches, FuseConfig(merge_voxel_m=0))
    rgb = np.stack([v.rgb for v in scene.views])
    assert np.array_equal(raw.colors, rgb[raw.view, raw.pixel[:, 1], raw.pixel[:, 0]])
    m = cloud_metrics(cloud, gt_cloud(scene))
    assert m["accuracy_mm"] < 0.3 and m["precision_5mm"] == 1.0 and m["fscore_5mm"] > 0.9


def test_merging_reduces_duplicates_and_keeps_geometry(scene, matches):
    depth = exact_depth(scene)
    V = valid_masks(scene, depth, matches, FuseConfig(segmentation="all"))
    raw = unproject_views(scene, depth, V)
    merged = merge_duplicates(raw, 0.01)
    assert len(merged) < 0.5 * len(raw)
    # No two merged points share a voxel, and every raw point is within a voxel diagonal of a merged one.
    assert nn_distances(raw.points, merged.points).max() < 0.01 * np.sqrt(3)
    key = np.floor((merged.points - raw.points.min(0)) / 0.01).astype(int)
    assert len(np.unique(key, axis=0)) == len(merged)


def test_merge_weights_and_sigma_combination():
    pts = np.array([[0.0001, 0.0001, 0.0001], [0.0009, 0.0001, 0.0001], [0.5, 0.5, 0.5]])
    cloud = FusedCloud(pts, np.array([[100, 0, 0], [200, 0, 0], [9, 9, 9]]), np.array([0.001, 0.002, 0.004]),
                       np.array([0, 1, 1]), np.array([[1, 2], [3, 4], [5, 6]]), ("a", "b"))
    bound = merge_duplicates(cloud, 0.001, "bound")
    iv = merge_duplicates(cloud, 0.001, "inverse_variance")
    assert len(bound) == 2
    # Inverse-variance weights 1/1 : 1/4 -> 0.8, 0.2.
    np.testing.assert_allclose(bound.points[0, 0], 0.8 * 0.0001 + 0.2 * 0.0009)
    np.testing.assert_allclose(bound.sigma[0], 0.8 * 0.001 + 0.2 * 0.002)
    np.testing.assert_allclose(iv.sigma[0], 1 / np.sqrt(1 / 0.001 ** 2 + 1 / 0.002 ** 2))
    assert bound.colors[0, 0] == 120 and bound.view[0] == 0 and tuple(bound.pixel[0]) == (1, 2)
    assert bound.sigma[1] == 0.004 and bound.view_names == ("a", "b")
    # An unknown sigma (0) in a voxel: uniform weights, merged sigma unknown.
    c2 = FusedCloud(pts[:2], np.zeros((2, 3)), np.array([0.001, 0.0]), np.zeros(2), np.zeros((2, 2)))
    m2 = merge_duplicates(c2, 0.001)
    np.testing.assert_allclose(m2.points[0, 0], 0.0005)
    assert m2.sigma[0] == 0.0


def test_radius_filter_matches_open3d():
    rng = np.random.default_rng(4)
    s = np.arange(0, 0.2, 0.002)
    a, b = np.meshgrid(s, s)
    plane = np.stack([a.ravel(), b.ravel(), 0.001 * rng.normal(size=a.size)], 1)
    pts = np.concatenate([plane, rng.uniform(-0.3, 0.5, (3000, 3)), plane[::50] + [0, 0, 0.2]])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    for r, n_min in ((0.03, 60), (0.01, 5), (0.05, 300)):
        _, idx = pcd.remove_radius_outlier(nb_points=n_min, radius=r)
        expect = np.zeros(len(pts), bool)
        expect[np.asarray(idx)] = True
        got = radius_outlier_mask(pts, r, n_min)
        assert 0 < expect.sum() < len(pts) and np.array_equal(got, expect)


def test_radius_filter_counts_other_points_like_the_paper():
    # A point with exactly n_min others within r stays; with n_min - 1 it goes.
    rng = np.random.default_rng(1)
    def ball(n, c):
        d = rng.normal(size=(n, 3))
        return c + 0.005 * d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([ball(11, np.zeros(3)), ball(10, np.array([1.0, 0, 0]))])
    n = len(pts)
    cloud = FusedCloud(pts, np.zeros((n, 3)), np.zeros(n), np.zeros(n), np.zeros((n, 2)))
    kept = radius_filter(cloud, radius_m=0.02, n_min=10)
    assert len(kept) == 11 and np.all(np.abs(kept.points[:, 0]) < 0.1)


def test_radius_filter_removes_flying_pixels(scene, matches):
    depth_maps = [v.depth.copy() for v in scene.views]
    M = correspondence_masks(matches, len(scene), HW)[0]
    rows, cols = np.nonzero((scene.views[0].instance_ids > 0) & M)
    sel = slice(0, len(rows), max(1, len(rows) // 20))    # ~20 scattered box pixels thrown 10-30 cm back
    depth_maps[0][rows[sel], cols[sel]] += np.linspace(0.1, 0.3, len(rows[sel])).astype(np.float32)
    depth = DepthMaps(tuple(depth_maps), tuple(np.full(HW, 5.0, np.float32) for _ in scene.views))
    unfiltered = fuse(scene, depth, matches, FuseConfig(n_min=0))
    filtered = fuse(scene, depth, matches, FuseConfig())
    far = lambda c: np.abs(c.points - BOX_CENTER).max(axis=1) > BOX_SIZE / 2 + 0.05
    assert far(unfiltered).sum() >= 15
    assert far(filtered).sum() == 0
    clean = fuse(scene, exact_depth(scene), matches, FuseConfig())
    # The box itself survives: at most the displaced pixels' own surface samples are missing.
    assert len(clean) - len(rows[sel]) <= len(filtered) <= len(clean)


def test_metrics_rank_a_biased_cloud_below_the_exact_one(scene, matches):
    exact = fuse(scene, exact_depth(scene), matches, FuseConfig())
    biased = DepthMaps(tuple(v.depth * np.float32(1.03) for v in scene.views),
                       tuple(np.full(HW, 5.0, np.float32) for _ in scene.views))
    worse = fuse(scene, biased, matches, FuseConfig())
    m_ok, m_bad = evaluate_fused(exact, scene), evaluate_fused(worse, scene)
    assert m_ok["chamfer_mm"] < 1.0 < m_bad["chamfer_mm"]
    assert m_ok["fscore_5mm"] > m_bad["fscore_5mm"] + 0.2
    # Completeness against the whole segmented surface: the exact cloud covers most of it.
    assert m_ok["completeness_5mm"] > 0.9


def test_cloud_metrics_known_offsets():
    g = np.random.default_rng(2).uniform(0, 0.1, (2000, 3))
    m = cloud_metrics(g + np.array([0.003, 0, 0]), g)
    assert m["precision_5mm"] == 1.0 and m["completeness_5mm"] == 1.0 and m["fscore_5mm"] == 1.0
    assert 0 < m["accuracy_mm"] <= 3.0 + 1e-9
    m = cloud_metrics(g + np.array([0.2, 0, 0]), g)
    assert m["fscore_5mm"] == 0.0 and m["chamfer_mm"] > 50
    empty = cloud_metrics(np.zeros((0, 3)), g)
    assert empty["n_points"] == 0 and empty["fscore_5mm"] == 0.0


def test_sigma_is_carried_through(scene, matches):
    sig = tuple(np.full(HW, 0.001 * (k + 1), np.float32) for k in range(len(scene)))
    cloud = fuse(scene, exact_depth(scene, sigma=sig), matches, FuseConfig(merge_voxel_m=0))
    np.testing.assert_allclose(cloud.sigma, 0.001 * (cloud.view + 1), rtol=1e-6)
    merged = fuse(scene, exact_depth(scene, sigma=sig), matches, FuseConfig())
    assert merged.sigma.min() >= 0.001 - 1e-9 and merged.sigma.max() <= 0.003 + 1e-9


# --------------------------------------------------------------------------- errors
def test_bad_inputs_are_reported(scene, matches):
    d = exact_depth(scene)
    with pytest.raises(InputError, match="depth maps for 3 views"):
        fuse(scene, DepthMaps(d.depth[:2], d.conf[:2]), matches)
    with pytest.raises(DegenerateError, match="tau_C"):
        fuse(scene, exact_depth(scene, conf=1.0), matches)
    with pytest.raises(InputError, match="segmentation"):
        fuse(scene, d, matches, FuseConfig(segmentation="sam2"))
    bad_sigma = tuple(np.full(HW, -1.0, np.float32) for _ in scene.views)
    with pytest.raises(InputError, match="sigma"):
        fuse(scene, exact_depth(scene, sigma=bad_sigma), matches)


# --------------------------------------------------------------------------- real capture
DATA = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "data" / "graspnet"


@pytest.mark.realdata
@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data/graspnet (GraspNet-1Billion sample) not present")
def test_graspnet_sensor_depth_fuses_onto_the_table_frame():
    """Fuse the 4 real GraspNet views' sensor depth: objects sit on the table plane z = 0 (exact there)."""
    from mg_factor.datasets.graspnet import load_graspnet_scene

    scene = load_graspnet_scene(DATA, camera="both")
    assert len(scene) == 4 and all(v.instance_ids is not None for v in scene.views)
    matches = exact_matches_tol(scene, tol=0.01)
    depth = DepthMaps(tuple(v.depth for v in scene.views), tuple(np.full(scene.hw, 5.0, np.float32) for _ in scene.views))
    objects = fuse(scene, depth, matches)                                 # default: objects (label > 0)
    table = fuse(scene, depth, matches, seg=[v.instance_ids == 0 for v in scene.views])
    assert len(objects) > 5000 and len(table) > 5000
    z_obj, z_tab = objects.points[:, 2], table.points[:, 2]
    on_table = np.abs(table.points[:, :2]).max(axis=1) < 0.25
    assert abs(np.median(z_tab[on_table])) < 0.005                       # sensor noise is a few mm
    assert np.percentile(z_obj, 1) > -0.01 and np.median(z_obj) > 0.01   # objects stand on the table


def exact_matches_tol(scene: Scene, tol: float, stride: int = 4):
    """Correspondences by reprojecting reference depth, kept where the other view's depth agrees within tol."""
    H, W = scene.hw
    out = []
    for i, vi in enumerate(scene.views):
        for j, vj in enumerate(scene.views):
            if i == j:
                continue
            uv = pixel_grid(H, W)[::stride, ::stride].reshape(-1, 2)
            z = vi.depth[::stride, ::stride].reshape(-1).astype(np.float64)
            ok = z > 0
            pw = transform(vi.T_world_cam, backproject(uv[ok], z[ok], vi.K))
            uvj, zj = project(transform(invert_rigid(vj.T_world_cam), pw), vj.K)
            r = np.rint(uvj).astype(int)
            inb = (r[:, 0] >= 0) & (r[:, 0] < W) & (r[:, 1] >= 0) & (r[:, 1] < H) & (zj > 0)
            vis = np.zeros(len(zj), bool)
            vis[inb] = np.abs(vj.depth[r[inb, 1], r[inb, 0]] - zj[inb]) < tol
            out.append(Correspondences(i, j, uv[ok][vis], uvj[vis], np.full(vis.sum(), 10.0)))
    return out


def test_sigma_calibration_of_fused_points(scene, matches):
    """Depth errors drawn from N(0, sigma^2) per pixel: 2-sigma coverage ~95 % unmerged, more when merged."""
    from mg_factor.evaluation.cloud_metrics import point_errors_along_ray, sigma_calibration

    rng = np.random.default_rng(7)
    sig = [np.where(np.arange(HW[1])[None, :] < 64, 0.001, 0.004) * np.ones(HW) for _ in scene.views]
    noisy = tuple((v.depth + rng.normal(size=HW) * s * (v.depth > 0)).astype(np.float32)
                  for v, s in zip(scene.views, sig))
    depth = DepthMaps(noisy, tuple(np.full(HW, 5.0, np.float32) for _ in scene.views),
                      tuple(s.astype(np.float32) for s in sig))
    raw = fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0, n_min=0))
    e = point_errors_along_ray(raw, scene)
    # Error along the ray of an unmerged point is exactly |dz| * |ray| / z.
    ray = np.linalg.norm(backproject(raw.pixel.astype(float), np.ones(len(raw)), K), axis=1)
    dz = np.array([noisy[k][r, u] - scene.views[k].depth[r, u] for k, (u, r) in zip(raw.view, raw.pixel)])
    np.testing.assert_allclose(e, np.abs(dz) * ray, rtol=1e-4, atol=1e-7)
    cal = sigma_calibration(raw, scene)
    assert 0.93 < cal["coverage_2sigma"] < 0.98 and cal["spearman"] > 0.3
    # Merging on a 5 mm grid (~4 points per voxel here): the 'bound' sigma stays calibrated; the
    # inverse-variance one shrinks below the error that voxel averaging itself adds.
    bound = sigma_calibration(fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0.005, n_min=0)), scene)
    iv = sigma_calibration(fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0.005, n_min=0,
                                                                  sigma_merge="inverse_variance")), scene)
    assert bound["coverage_2sigma"] > 0.93 and iv["coverage_2sigma"] < bound["coverage_2sigma"] - 0.03


def test_radius_filter_counts_observations_before_merging(scene, matches):
    """n_min counts unprojected observations (paper), so merging duplicates cannot erode a surface."""
    depth = exact_depth(scene)
    raw_first = fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0.01, n_min=40))
    merged_first = fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0.01, n_min=40, filter_before_merge=False))
    unfiltered = fuse(scene, depth, matches, FuseConfig(merge_voxel_m=0.01, n_min=0))
    # ~4 observations per 1 cm voxel here: merged-first leaves ~1/4 of the support and wipes the box out.
    assert len(raw_first) > 0.9 * len(unfiltered) and len(merged_first) < 0.2 * len(unfiltered)


def test_dilated_pixels_need_an_estimate_when_sigma_is_given(scene):
    """With sigma maps, pixels added by dilating a strided M_i are fused only where the depth has an estimate
    (sigma > 0); without sigma maps (unrefined depth) all of them are."""
    strided = exact_matches(scene, stride=4)
    cfg = FuseConfig(match_dilate_px=2)
    assert cfg.match_dilate_px <= FuseConfig().match_dilate_px
    M0 = correspondence_masks(strided, len(scene), HW)
    M2 = correspondence_masks(strided, len(scene), HW, dilate_px=2)
    plain = exact_depth(scene)
    sig = tuple(np.where(M0[k] | (np.arange(HW[1])[None, :] < 64), 0.001, 0.0).astype(np.float32)
                for k in range(len(scene)))
    with_sigma = DepthMaps(plain.depth, plain.conf, sig)
    V_plain = valid_masks(scene, plain, strided, cfg)
    V_sig = valid_masks(scene, with_sigma, strided, cfg)
    for k in range(len(scene)):
        assert np.array_equal(V_sig[k], V_plain[k] & (M0[k] | (sig[k] > 0)))
        added = V_plain[k] & ~M0[k]
        assert added.any() and (added & (sig[k] == 0)).any()
        assert not (V_sig[k] & ~M0[k] & (sig[k] == 0)).any()
        assert np.array_equal(V_plain[k], M2[k] & V_plain[k])


def test_free_space_test_drops_a_dense_phantom_that_the_radius_filter_keeps(scene, matches):
    """A 12 x 12 pixel block of view 0's box pixels pulled 2 cm towards its camera: dense enough for the radius
    filter, but the other views see the box behind it, so ``FuseConfig.free_space_tol_m`` drops it. On the
    exact depth the test drops nothing."""
    depth_maps = [v.depth.copy() for v in scene.views]
    M = correspondence_masks(matches, len(scene), HW)[0]
    rows, cols = np.nonzero((scene.views[0].instance_ids > 0) & M)
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    block = (slice(r0 - 6, r0 + 6), slice(c0 - 6, c0 + 6))
    assert np.all(scene.views[0].instance_ids[block] > 0)
    depth_maps[0][block] -= 0.02
    conf = tuple(np.full(HW, 5.0, np.float32) for _ in scene.views)
    depth = DepthMaps(tuple(depth_maps), conf)
    ref = gt_cloud(scene, FuseConfig())
    off_surface = lambda c: int(np.count_nonzero(nn_distances(c.points, ref) > 0.01))
    kept = fuse(scene, depth, matches, FuseConfig())
    cleaned = fuse(scene, depth, matches, FuseConfig(free_space_tol_m=0.005))
    assert off_surface(kept) >= 60
    assert off_surface(cleaned) == 0
    assert len(kept) - len(cleaned) <= 2 * 144                       # the block (and its merged duplicates) only
    exact = exact_depth(scene)
    assert len(fuse(scene, exact, matches, FuseConfig(free_space_tol_m=0.005))) == len(fuse(scene, exact, matches))
    with pytest.raises(InputError, match="free_space_tol_m"):
        fuse(scene, exact, matches, FuseConfig(free_space_tol_m=-1.0))


def test_compiled_neighbour_scan_equals_the_kd_tree():
    from scipy.spatial import cKDTree

    from mg_factor.fuse import _has_neighbours
    rng = np.random.default_rng(7)
    # clusters of very different density, a sparse background and exact duplicates
    pts = np.concatenate([rng.normal(c, sd, (n, 3)) for c, sd, n in
                          (((0, 0, 0), 0.004, 3000), ((0.05, 0.02, 0), 0.02, 2000), ((0.3, 0.3, 0.3), 0.001, 40))]
                         + [rng.uniform(-0.2, 0.5, (500, 3))])
    pts = np.concatenate([pts, pts[:30]])
    idx = np.arange(len(pts))
    for r, need in ((0.01, 5), (0.03, 61), (0.002, 2)):
        d, _ = cKDTree(pts).query(pts, k=[need], distance_upper_bound=r)
        expect = np.isfinite(d[:, 0])
        assert 0 < expect.sum() < len(pts)
        assert np.array_equal(_has_neighbours(pts, idx, r, need), expect)
    # an absurd extent (cell keys would overflow) falls back to the tree
    far = np.concatenate([pts, [[1e15, -1e15, 1e15]]])
    d, _ = cKDTree(far).query(far, k=[5], distance_upper_bound=0.01)
    assert np.array_equal(_has_neighbours(far, np.arange(len(far)), 0.01, 5), np.isfinite(d[:, 0]))


def test_merge_picks_the_first_of_equal_weights_as_representative():
    pts = np.array([[0.5, 0.5, 0.5], [0.0002, 0.0001, 0.0001], [0.0003, 0.0002, 0.0001], [0.0001, 0.0003, 0.0002]])
    cloud = FusedCloud(pts, np.zeros((4, 3)), np.array([0.004, 0.002, 0.001, 0.001]), np.array([0, 1, 2, 3]),
                       np.arange(8).reshape(4, 2))
    m = merge_duplicates(cloud, 0.001)
    # voxel of points 1-3: the two largest weights (sigma 0.001) tie, the lower index (2) represents it
    assert len(m) == 2 and sorted(m.view.tolist()) == [0, 2]
