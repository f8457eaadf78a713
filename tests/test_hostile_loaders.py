"""Property-based hostile-input tests: every loader and file format, fed corrupt, truncated, wrong-typed, NaN and
extreme inputs, lets only the project's error types escape, each a one-line message naming the file.

Formats: GraspGroup array (.npy), prediction file (.npz), RGB-D sequence folder, GraspNet scene, COLMAP model
(binary), fused.npz. Examples are derandomised (the same inputs every run) and capped so the whole module runs
in well under a minute.
"""
from __future__ import annotations

import io
import pickle
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mg_factor.errors import MGFactorError

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

EXTREMES = [np.nan, np.inf, -np.inf, 0.0, -1.0, 1e30, -1e30, 1e-30, 0.5, 2.0 ** 31]


def assert_clean(exc: BaseException, *names: str) -> None:
    """A project error whose message is one line and names one of ``names`` (file or folder names)."""
    assert isinstance(exc, MGFactorError), f"{type(exc).__name__} escaped: {exc}"
    msg = str(exc)
    assert "\n" not in msg, msg
    assert any(n in msg for n in names), f"message names none of {names}: {msg}"


def run_clean(fn, *names):
    """Call ``fn``; it may succeed, or raise a clean project error."""
    try:
        return fn()
    except Exception as e:  # noqa: BLE001 -- the property under test
        assert_clean(e, *names)
        return None


# --------------------------------------------------------------------------- byte-level mutations
@st.composite
def mutations(draw, n_bytes: int):
    """(kind, position, payload) applied by ``mutate``."""
    kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "garbage", "empty", "pickle", "text"]))
    pos = draw(st.integers(0, max(n_bytes - 1, 0)))
    payload = draw(st.binary(min_size=1, max_size=16))
    return kind, pos, payload


def mutate(data: bytes, m) -> bytes:
    kind, pos, payload = m
    pos = pos % max(len(data), 1)
    if kind == "truncate":
        return data[:pos]
    if kind == "flip":
        b = bytearray(data)
        b[pos] ^= 0xFF
        return bytes(b)
    if kind == "overwrite":
        return data[:pos] + payload + data[pos + len(payload):]
    if kind == "garbage":
        return payload * 8
    if kind == "empty":
        return b""
    if kind == "pickle":
        return pickle.dumps({"x": np.zeros(3)})
    return b"this is a text file\n1 2 3\n"


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


# --------------------------------------------------------------------------- GraspGroup arrays
def _grasp_rows(n=3) -> np.ndarray:
    g = np.zeros((n, 17))
    g[:, 0], g[:, 1], g[:, 2], g[:, 3] = 0.5, 0.05, 0.02, 0.02
    g[:, 4:13] = np.eye(3).reshape(-1)
    g[:, 13:16] = [0.0, 0.0, 0.3]
    g[:, 16] = 1
    return g


@SETTINGS
@given(m=mutations(400))
def test_grasp_file_bytes(tmp_path_factory, m):
    from mg_factor.grasps import load_grasps

    path = tmp_path_factory.mktemp("g") / "grasps.npy"
    path.write_bytes(mutate(npy_bytes(_grasp_rows()), m))
    run_clean(lambda: load_grasps(path), "grasps.npy")


@SETTINGS
@given(row=st.integers(0, 2), col=st.integers(0, 16), value=st.sampled_from(EXTREMES + [0.11, 0.3, -0.02, 1.5]))
def test_grasp_columns(row, col, value):
    from mg_factor.grasps import check_grasp_array

    g = _grasp_rows()
    g[row, col] = value
    out = run_clean(lambda: check_grasp_array(g, "grasps.npy"), "grasps.npy")
    if out is not None:  # accepted: every column is in its documented range
        assert np.all(np.isfinite(out)) and np.all(out[:, 1] <= 0.1) and np.all(out[:, 3] > 0)
        assert np.all(out[:, 16] == np.round(out[:, 16]))


@SETTINGS
@given(dtype=st.sampled_from(["U5", "complex128", "bool", "int8", "float16", "V8"]),
       shape=st.sampled_from([(3, 17), (17,), (0, 17), (2, 16), (1, 1, 17), ()]))
def test_grasp_wrong_types(tmp_path_factory, dtype, shape):
    from mg_factor.grasps import load_grasps

    path = tmp_path_factory.mktemp("g") / "grasps.npy"
    np.save(path, np.zeros(shape, dtype=dtype), allow_pickle=False)
    run_clean(lambda: load_grasps(path), "grasps.npy")


# --------------------------------------------------------------------------- prediction files
@pytest.fixture(scope="module")
def prediction_file(tmp_path_factory):
    from mg_factor.frontends.mast3r import PredictionSet, ResizeSpec, all_ordered_pairs, write_predictions
    from mg_factor.types import PairPrediction

    rng = np.random.default_rng(0)
    hw, orig = (8, 12), (16, 24)
    spec = ResizeSpec(orig, hw, (2.0, 2.0), (0.0, 0.0))
    K = np.stack([np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])] * 2)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    preds = tuple(PairPrediction(i, j, rng.normal(size=hw + (3,)) * 0.1 + [0, 0, 1], rng.normal(size=hw + (3,)) * 0.1
                                 + [0, 0, 1], 1 + rng.random(hw), 1 + rng.random(hw), 5 * rng.random(hw),
                                 5 * rng.random(hw), unit(rng.normal(size=hw + (4,))), unit(rng.normal(size=hw + (4,))))
                  for i, j in all_ordered_pairs(2))
    pset = PredictionSet(preds, spec, K, np.stack([spec.K_to_work(k) for k in K]), ("a", "b"))
    return write_predictions(tmp_path_factory.mktemp("pred") / "pred.npz", pset)


@SETTINGS
@given(m=mutations(4000))
def test_prediction_file_bytes(tmp_path_factory, prediction_file, m):
    from mg_factor.frontends.mast3r import load_predictions

    path = tmp_path_factory.mktemp("p") / "pred.npz"
    path.write_bytes(mutate(prediction_file.read_bytes(), m))
    run_clean(lambda: load_predictions(path), "pred.npz")


@SETTINGS
@given(key=st.sampled_from(["X_ii", "X_ij", "C_ii", "Q_ij", "D_ii", "pairs", "orig_hw", "work_hw", "K_orig",
                            "scale_xy", "view_names", "format_version"]),
       kind=st.sampled_from(["nan", "extreme", "scaled", "wrong_dtype", "wrong_shape", "huge_header", "missing"]))
def test_prediction_file_arrays(tmp_path_factory, prediction_file, key, kind):
    from mg_factor.frontends.mast3r import load_predictions

    z = dict(np.load(prediction_file))
    a = z[key]
    path = tmp_path_factory.mktemp("p") / "pred.npz"
    if kind == "nan" and a.dtype.kind == "f":
        z[key] = np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a)
    elif kind == "extreme" and a.dtype.kind in "fi":
        z[key] = np.full_like(a, np.iinfo(np.int32).max if a.dtype.kind == "i" else 3e38)
    elif kind == "scaled" and a.dtype.kind == "f":
        z[key] = a * 1e30
    elif kind == "wrong_dtype":
        z[key] = np.full(a.shape, "x", dtype="U1")
    elif kind == "wrong_shape":
        z[key] = np.zeros((3,) + a.shape[1:], a.dtype) if a.ndim else np.zeros((2, 2))
    elif kind == "missing":
        z.pop(key)
    np.savez(path, **z)
    if kind == "huge_header":  # the member's .npy header claims a shape of 9.7 TiB
        data = path.read_bytes()
        with zipfile.ZipFile(path, "w") as zf:
            for name, arr in z.items():
                b = npy_bytes(arr)
                if name == key:
                    b = b.replace(repr(arr.shape).encode(), b"(1000000, 1000000, 1327)", 1) if arr.ndim else b
                zf.writestr(name + ".npy", b)
        del data
    run_clean(lambda: load_predictions(path), "pred.npz")


# --------------------------------------------------------------------------- RGB-D sequence folders
def _png(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def rgbd_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq") / "seq"
    root.mkdir()
    (root / "intrinsics.K.txt").write_text("20 0 15.5\n0 20 11.5\n0 0 1\n")
    rng = np.random.default_rng(1)
    for k in range(2):
        stem = f"frame-{k:06d}"
        (root / f"{stem}.color.png").write_bytes(_png(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)))
        (root / f"{stem}.depth.png").write_bytes(_png(np.full((24, 32), 800, np.uint16)))
        T = np.eye(4)
        T[0, 3] = 0.05 * k
        (root / f"{stem}.pose.txt").write_text("\n".join(" ".join(f"{x:.9f}" for x in r) for r in T) + "\n")
    return root


RGBD_FILES = ["intrinsics.K.txt", "frame-000000.color.png", "frame-000001.depth.png", "frame-000000.pose.txt"]


@SETTINGS
@given(name=st.sampled_from(RGBD_FILES), m=mutations(300))
def test_rgbd_sequence_bytes(tmp_path_factory, rgbd_folder, name, m):
    from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence

    root = tmp_path_factory.mktemp("s") / "seq"
    shutil.copytree(rgbd_folder, root)
    (root / name).write_bytes(mutate((root / name).read_bytes(), m))
    run_clean(lambda: load_rgbd_sequence(root), "seq", name)


@SETTINGS
@given(r=st.integers(0, 3), c=st.integers(0, 3), value=st.sampled_from(EXTREMES + [1.002, 1.0005]))
def test_rgbd_pose_values(tmp_path_factory, rgbd_folder, r, c, value):
    from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence

    root = tmp_path_factory.mktemp("s") / "seq"
    shutil.copytree(rgbd_folder, root)
    T = np.eye(4)
    T[r, c] = value if (r, c) != (3, 3) or value != 0.0 else 2.0
    (root / "frame-000001.pose.txt").write_text("\n".join(" ".join(repr(float(x)) for x in row) for row in T))
    scene = run_clean(lambda: load_rgbd_sequence(root), "frame-000001.pose.txt", "000001")
    if scene is not None:  # accepted poses are exact rotations
        R = scene.views[1].T_world_cam[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9


# --------------------------------------------------------------------------- GraspNet scenes
@pytest.fixture(scope="module")
def graspnet_scene(tmp_path_factory):
    from scipy.io import savemat

    scene = tmp_path_factory.mktemp("gn") / "scene_0000"
    cam = scene / "realsense"
    for sub in ("rgb", "depth", "label", "meta"):
        (cam / sub).mkdir(parents=True)
    np.save(cam / "camK.npy", np.array([[20.0, 0, 15.5], [0, 20.0, 8.5], [0, 0, 1]]))
    poses = np.stack([np.eye(4)] * 2)
    poses[1, 0, 3] = 0.05
    np.save(cam / "camera_poses.npy", poses)
    np.save(cam / "cam0_wrt_table.npy", np.eye(4))
    rng = np.random.default_rng(2)
    for i in range(2):
        (cam / "rgb" / f"{i:04d}.png").write_bytes(_png(rng.integers(0, 255, (18, 32, 3), dtype=np.uint8)))
        (cam / "depth" / f"{i:04d}.png").write_bytes(_png(np.full((18, 32), 700, np.uint16)))
        (cam / "label" / f"{i:04d}.png").write_bytes(_png(np.zeros((18, 32), np.uint8)))
        savemat(str(cam / "meta" / f"{i:04d}.mat"), {"factor_depth": np.array([[1000.0]])})
    (scene / "object_id_list.txt").write_text("0\n5\n")
    return scene


GRASPNET_FILES = ["realsense/camK.npy", "realsense/camera_poses.npy", "realsense/cam0_wrt_table.npy",
                  "realsense/meta/0001.mat", "realsense/rgb/0000.png", "realsense/depth/0001.png",
                  "realsense/label/0000.png"]


@SETTINGS
@given(name=st.sampled_from(GRASPNET_FILES), m=mutations(300))
def test_graspnet_scene_bytes(tmp_path_factory, graspnet_scene, name, m):
    from mg_factor.datasets.graspnet import load_graspnet_scene

    scene = tmp_path_factory.mktemp("g") / "scene_0000"
    shutil.copytree(graspnet_scene, scene)
    (scene / name).write_bytes(mutate((scene / name).read_bytes(), m))
    run_clean(lambda: load_graspnet_scene(scene), Path(name).name, "scene_0000")


@SETTINGS
@given(kind=st.sampled_from(["no_factor_depth", "factor_nan", "factor_zero", "factor_text", "poses_nan",
                             "poses_shape", "poses_object", "poses_huge", "few_poses"]))
def test_graspnet_scene_values(tmp_path_factory, graspnet_scene, kind):
    from scipy.io import savemat

    from mg_factor.datasets.graspnet import load_graspnet_scene

    scene = tmp_path_factory.mktemp("g") / "scene_0000"
    shutil.copytree(graspnet_scene, scene)
    cam = scene / "realsense"
    meta, poses = cam / "meta" / "0001.mat", cam / "camera_poses.npy"
    if kind == "no_factor_depth":
        savemat(str(meta), {"intrinsic_matrix": np.eye(3)})
    elif kind.startswith("factor_"):
        v = {"factor_nan": np.nan, "factor_zero": 0.0, "factor_text": "mm"}[kind]
        savemat(str(meta), {"factor_depth": v})
    elif kind == "poses_nan":
        p = np.load(poses)
        p[1, 0, 0] = np.nan
        np.save(poses, p)
    elif kind == "poses_shape":
        np.save(poses, np.zeros((2, 3, 4)))
    elif kind == "poses_object":
        np.save(poses, np.array([None, None], dtype=object), allow_pickle=True)
    elif kind == "poses_huge":
        b = npy_bytes(np.load(poses)).replace(b"(2, 4, 4)", b"(99999999999, 4, 4)")
        poses.write_bytes(b)
    elif kind == "few_poses":
        np.save(poses, np.load(poses)[:1])
    names = ("0001.mat", "camera_poses.npy", "scene_0000", "0001")
    with pytest.raises(MGFactorError) as e:
        load_graspnet_scene(scene, view_ids=[0, 1])
    assert_clean(e.value, *names)


# --------------------------------------------------------------------------- COLMAP models
@pytest.fixture(scope="module")
def colmap_model(tmp_path_factory):
    import pycolmap

    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    from mg_factor.io.colmap import scene_to_reconstruction, write_reconstruction

    syn = make_tabletop_scene(0, SyntheticSceneConfig(n_views=3, width=32, height=24))
    rec = scene_to_reconstruction(syn.scene)
    ids = sorted(rec.reg_image_ids())
    for iid in ids:
        rec.image(iid).points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([5.0 + k, 6.0])) for k in range(3)])
    for k in range(3):
        track = pycolmap.Track()
        for iid in ids[:2]:
            track.add_element(iid, k)
        rec.add_point3D(np.array([0.01 * k, 0.0, 0.5]), track, np.array([1, 2, 3], np.uint8))
    return write_reconstruction(rec, tmp_path_factory.mktemp("colmap") / "sparse")


@SETTINGS
@given(name=st.sampled_from(["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"]),
       m=mutations(500))
def test_colmap_model_bytes(tmp_path_factory, colmap_model, name, m):
    from mg_factor.io.colmap import read_colmap_model

    d = tmp_path_factory.mktemp("m") / "sparse"
    shutil.copytree(colmap_model, d)
    (d / name).write_bytes(mutate((d / name).read_bytes(), m))
    run_clean(lambda: read_colmap_model(d), name, "sparse")


# --------------------------------------------------------------------------- fused.npz
@pytest.fixture(scope="module")
def fused_file(tmp_path_factory):
    from mg_factor.fuse import FusedCloud
    from mg_factor.io.outputs import write_cloud_npz

    n = 20
    rng = np.random.default_rng(3)
    cloud = FusedCloud(rng.normal(size=(n, 3)), rng.integers(0, 255, (n, 3), dtype=np.uint8), np.full(n, 0.001),
                       np.zeros(n, np.int32), np.zeros((n, 2), np.int32), view_names=("a",))
    path = tmp_path_factory.mktemp("f") / "fused.npz"
    write_cloud_npz(path, cloud)
    return path


def _read_fused(path):
    from mg_factor.io.outputs import read_cloud_npz
    from mg_factor.io.safe_load import check_npz_headers

    check_npz_headers(path, "cloud file", ("points", "colors", "sigma", "view", "pixel"))  # as filter-grasps
    return read_cloud_npz(path)


@SETTINGS
@given(m=mutations(3000))
def test_fused_npz_bytes(tmp_path_factory, fused_file, m):
    path = tmp_path_factory.mktemp("f") / "fused.npz"
    path.write_bytes(mutate(fused_file.read_bytes(), m))
    run_clean(lambda: _read_fused(path), "fused.npz")


@SETTINGS
@given(key=st.sampled_from(["points", "colors", "sigma", "view", "pixel", "view_names"]),
       kind=st.sampled_from(["object", "nan", "negative", "wrong_shape", "text", "missing"]))
def test_fused_npz_arrays(tmp_path_factory, fused_file, key, kind):
    z = dict(np.load(fused_file))
    a = z[key]
    if kind == "object":
        z[key] = np.array([object()] * len(a), dtype=object)
    elif kind == "nan" and a.dtype.kind == "f":
        z[key] = np.full_like(a, np.nan)
    elif kind == "negative" and a.dtype.kind in "fi":
        z[key] = -np.ones_like(a)
    elif kind == "wrong_shape":
        z[key] = np.zeros((len(a) + 1, 7))
    elif kind == "text":
        z[key] = np.full(a.shape, "x")
    elif kind == "missing":
        z.pop(key)
    path = tmp_path_factory.mktemp("f") / "fused.npz"
    np.savez(path, **z)  # object arrays are pickled by savez: the reader must refuse them
    run_clean(lambda: _read_fused(path), "fused.npz")


def test_blank_sensor_depth_is_dropped_not_fatal(tmp_path, rgbd_folder, caplog):
    """Sensor depth is an evaluation reference only: an all-zero depth image must not stop the job."""
    from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence

    root = tmp_path / "seq"
    shutil.copytree(rgbd_folder, root)
    (root / "frame-000001.depth.png").write_bytes(_png(np.zeros((24, 32), np.uint16)))
    with caplog.at_level("WARNING"):
        scene = load_rgbd_sequence(root)
    assert scene.views[0].depth is not None and scene.views[1].depth is None
    assert "000001" in caplog.text and "no valid pixel" in caplog.text


def test_image_not_matching_k_blames_the_image(tmp_path, rgbd_folder):
    from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence

    root = tmp_path / "seq"
    shutil.copytree(rgbd_folder, root)
    (root / "intrinsics.K.txt").write_text("40 0 31.5\n0 40 23.5\n0 0 1\n")  # K of a 64x48 image
    with pytest.raises(MGFactorError, match=r"colour image is 32x24 .*principal point.*about 64x48"):
        load_rgbd_sequence(root)
