"""Result files: fused.ply (custom properties, read by Open3D and by our reader), fused.npz, depth/<view>.npz."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from mg_factor.errors import InputError
from mg_factor.fuse import FusedCloud
from mg_factor.io.outputs import read_cloud_npz, read_depth_npz, safe_name, write_depth_maps, write_fused
from mg_factor.io.ply import read_cloud_ply, read_ply, write_ply
from mg_factor.types import DepthMaps, Scene, View


def random_cloud(n=500, seed=0) -> FusedCloud:
    rng = np.random.default_rng(seed)
    return FusedCloud(rng.normal(size=(n, 3)) * 0.3 + [10.0, -2.0, 0.5], rng.integers(0, 256, (n, 3)),
                      rng.uniform(0, 0.01, n), rng.integers(0, 4, n), rng.integers(0, 500, (n, 2)),
                      ("a", "b", "c", "d"))


def test_ply_round_trip_own_reader_and_open3d(tmp_path):
    cloud = random_cloud()
    paths = write_fused(tmp_path, cloud)
    raw = read_ply(paths["ply"])
    assert set(raw) == {"x", "y", "z", "red", "green", "blue", "sigma", "view"}
    back = read_cloud_ply(paths["ply"])
    np.testing.assert_array_equal(back.points, cloud.points)                 # double: exact
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_allclose(back.sigma, cloud.sigma, rtol=1e-6)            # float32
    np.testing.assert_array_equal(back.view, cloud.view)
    pcd = o3d.io.read_point_cloud(str(paths["ply"]))
    np.testing.assert_allclose(np.asarray(pcd.points), cloud.points, atol=1e-12)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255, cloud.colors, atol=1e-6)
    # Header is standard binary little-endian with the extra properties declared.
    head = paths["ply"].read_bytes()[:600].split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in head and "property float sigma" in head
    assert "property int view" in head and "element vertex 500" in head


def test_ply_reader_handles_ascii_and_big_endian(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                 "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n"
                 "property list uchar int vertex_indices\nend_header\n1 2 3 10 20 30\n4 5 6 40 50 60\n")
    v = read_ply(p)
    np.testing.assert_array_equal(v["x"], [1, 4])
    np.testing.assert_array_equal(v["blue"], [30, 60])
    rec = np.zeros(3, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("s", ">f8")])
    rec["x"], rec["s"] = [1, 2, 3], [0.5, 0.25, 0.125]
    q = tmp_path / "b.ply"
    q.write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nproperty double s\nend_header\n" + rec.tobytes())
    v = read_ply(q)
    np.testing.assert_array_equal(v["x"], [1, 2, 3])
    np.testing.assert_array_equal(v["s"], [0.5, 0.25, 0.125])


def test_ply_errors(tmp_path):
    with pytest.raises(InputError, match="not a PLY"):
        (tmp_path / "x.ply").write_text("hello\n")
        read_ply(tmp_path / "x.ply")
    cloud = random_cloud(10)
    write_ply(tmp_path / "t.ply", cloud.points, cloud.colors, {"sigma": cloud.sigma})
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-7])
    with pytest.raises(InputError, match="truncated"):
        read_ply(tmp_path / "t.ply")
    with pytest.raises(InputError, match="extra property"):
        write_ply(tmp_path / "u.ply", cloud.points, None, {"sigma": cloud.sigma[:5]})


def test_npz_round_trip_and_errors(tmp_path):
    cloud = random_cloud()
    paths = write_fused(tmp_path, cloud)
    back = read_cloud_npz(paths["npz"])
    for k in ("points", "colors", "sigma", "view", "pixel"):
        np.testing.assert_array_equal(getattr(back, k), getattr(cloud, k))
    assert back.view_names == cloud.view_names
    np.savez(tmp_path / "bad.npz", points=cloud.points)
    with pytest.raises(InputError, match="lacks arrays"):
        read_cloud_npz(tmp_path / "bad.npz")
    with pytest.raises(InputError, match="does not exist"):
        read_cloud_npz(tmp_path / "missing.npz")
    # Atomic writes leave no temporary files behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz", "fused.npz", "fused.ply"]


def test_depth_maps(tmp_path):
    rng = np.random.default_rng(3)
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    views = tuple(View(n, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), K, np.eye(4)) for n in ("0016", "cam/1"))
    scene = Scene("s", views)
    d = tuple(rng.uniform(0.3, 1.0, (24, 32)).astype(np.float32) for _ in views)
    d[0][0, 0] = 0
    depth = DepthMaps(d, tuple(np.full((24, 32), 4.0, np.float32) for _ in views),
                      tuple(np.full((24, 32), 0.002, np.float32) for _ in views))
    valid = [np.zeros((24, 32), bool), np.ones((24, 32), bool)]
    paths = write_depth_maps(tmp_path, scene, depth, valid)
    assert [p.name for p in paths] == ["0016.npz", "cam_1.npz"] and safe_name("../x") == ".._x"
    z = read_depth_npz(paths[1])
    np.testing.assert_array_equal(z["depth"], d[1])
    np.testing.assert_array_equal(z["valid"], valid[1])
    np.testing.assert_array_equal(z["K"], K)
    np.testing.assert_array_equal(z["T_world_cam"], np.eye(4))
    assert z["name"] == "cam/1" and np.all(z["sigma"] == np.float32(0.002))
    write_depth_maps(tmp_path / "b", scene, DepthMaps(d, depth.conf))             # defaults: valid = depth > 0
    z = read_depth_npz(tmp_path / "b" / "depth" / "0016.npz")
    assert not z["valid"][0, 0] and z["valid"].sum() == 24 * 32 - 1 and np.all(z["sigma"] == 0)
