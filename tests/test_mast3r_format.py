"""MASt3R prediction file format (writer / validating loader), resolution mapping and live inference
with a stand-in model that follows MASt3R's call interface."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from mg_factor.errors import InputError
from mg_factor.frontends import mast3r as m3
from mg_factor.frontends.mast3r import (PredictionSet, ResizeSpec, load_predictions, resize_image, resize_spec,
                                        run_mast3r, write_pair_predictions, write_predictions)
from mg_factor.progress import Progress
from mg_factor.types import PairPrediction, Scene, View, project

REALSENSE_K = np.array([[927.17, 0, 651.32], [0, 927.37, 349.62], [0, 0, 1.0]])


# --------------------------------------------------------------------------- fixtures
def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _random_set(n_views=3, hw=(16, 24), orig_hw=(40, 60), seed=0) -> PredictionSet:
    rng = np.random.default_rng(seed)
    spec = ResizeSpec(orig_hw, hw, (orig_hw[1] / hw[1], orig_hw[0] / hw[0]), (0.0, 0.0))
    K = np.array([[50.0, 0, (orig_hw[1] - 1) / 2 + 1.3], [0, 51.0, (orig_hw[0] - 1) / 2 - 0.7], [0, 0, 1]])
    K_orig = np.stack([K] * n_views)
    preds = []
    for i, j in m3.all_ordered_pairs(n_views):
        X = rng.normal(size=hw + (3,)) * 0.1 + [0, 0, 1.0]
        preds.append(PairPrediction(
            i, j, X, X + 0.01, 1 + rng.random(hw), 1 + rng.random(hw), 5 * rng.random(hw), 5 * rng.random(hw),
            _unit(rng.normal(size=hw + (24,))), _unit(rng.normal(size=hw + (24,)))))
    return PredictionSet(tuple(preds), spec, K_orig, np.stack([spec.K_to_work(k) for k in K_orig]),
                         tuple(f"v{k}" for k in range(n_views)))


def _rewrite(src: Path, dst: Path, **changes) -> Path:
    """Copy an .npz with keys replaced (value None deletes the key)."""
    z = dict(np.load(src))
    for k, v in changes.items():
        if v is None:
            z.pop(k)
        else:
            z[k] = v
    np.savez(dst, **z)
    return dst


@pytest.fixture()
def written(tmp_path):
    pset = _random_set()
    path = write_predictions(tmp_path / "scene.npz", pset)
    return pset, path


# --------------------------------------------------------------------------- resolution mapping
def test_resize_spec_realsense_to_512x288():
    spec = resize_spec((720, 1280))
    assert spec.work_hw == (288, 512) and spec.scale_xy == (2.5, 2.5) and spec.crop_xy == (0.0, 0.0)
    Kw = spec.K_to_work(REALSENSE_K)
    assert Kw[0, 2] == pytest.approx((651.32 + 0.5) / 2.5 - 0.5)
    assert Kw[1, 1] == pytest.approx(927.37 / 2.5)


@pytest.mark.parametrize("orig_hw", [(720, 1280), (480, 640), (700, 1000), (1000, 700)])
def test_K_mapping_matches_projection_and_uv_mapping(orig_hw):
    spec = resize_spec(orig_hw)
    assert spec.work_hw[0] % 16 == 0 and spec.work_hw[1] % 16 == 0 and max(spec.work_hw) <= 512
    H, W = orig_hw
    K = np.array([[0.8 * W, 0, W / 2 - 3.0], [0, 0.8 * W, H / 2 + 2.0], [0, 0, 1]])
    pts = np.random.default_rng(1).normal(size=(50, 3)) * 0.2 + [0, 0, 1.0]
    uv_o, _ = project(pts, K)
    uv_w, _ = project(pts, spec.K_to_work(K))
    np.testing.assert_allclose(spec.uv_to_work(uv_o), uv_w, atol=1e-9)
    np.testing.assert_allclose(spec.uv_to_orig(uv_w), uv_o, atol=1e-9)


@pytest.mark.parametrize("orig_hw", [(720, 1280), (700, 1000)])
def test_resize_image_follows_the_pixel_mapping(orig_hw):
    # A linear ramp img(u, v) = (u, v) resized must read, at working pixel (u', v'), its original position.
    H, W = orig_hw
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    ramp = np.stack([u, v, u + v], axis=-1)
    spec = resize_spec(orig_hw)
    out = resize_image(ramp, spec)
    assert out.shape[:2] == spec.work_hw
    Hw, Ww = spec.work_hw
    vw, uw = np.mgrid[2:Hw - 2, 2:Ww - 2]
    want = spec.uv_to_orig(np.stack([uw, vw], -1).astype(np.float64))
    # Area averaging of a piecewise-constant image wobbles by <= 0.05 px around the exact centre; no bias.
    err = out[2:Hw - 2, 2:Ww - 2, :2] - want
    assert np.abs(err).max() < 0.06 and abs(err.mean()) < 0.005


# --------------------------------------------------------------------------- round trips
def test_scene_file_round_trip(written):
    pset, path = written
    back = load_predictions(path)
    assert back.pairs == pset.pairs and back.view_names == pset.view_names and back.spec == pset.spec
    np.testing.assert_array_equal(back.K_orig, pset.K_orig)
    np.testing.assert_array_equal(back.K_work, pset.K_work)
    for a, b in zip(pset.predictions, back.predictions):
        for key in ("X_ii", "X_ij", "C_ii", "C_ij", "Q_ii", "Q_ij"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        for key in ("D_ii", "D_ij"):  # stored as float16 by default
            np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=1e-3)


def test_float32_descriptors_round_trip_exactly(tmp_path):
    pset = _random_set(n_views=2)
    back = load_predictions(write_predictions(tmp_path / "s.npz", pset, descriptor_dtype="float32", compress=True))
    np.testing.assert_array_equal(back.predictions[1].D_ij, pset.predictions[1].D_ij)


def test_per_pair_folder_round_trip(tmp_path):
    pset = _random_set()
    files = write_pair_predictions(tmp_path / "pairs", pset)
    assert len(files) == 6 and files[0].name == "pair_000_001.npz"
    back = load_predictions(tmp_path / "pairs")
    assert sorted(back.pairs) == sorted(pset.pairs)
    one = load_predictions(files[3])
    assert one.pairs == [pset.pairs[3]]
    np.testing.assert_array_equal(one.predictions[0].X_ij, pset.predictions[3].X_ij)


def test_scene_check_passes_for_matching_scene(written):
    pset, path = written
    H, W = pset.spec.orig_hw
    views = [View(n, np.zeros((H, W, 3), np.uint8), pset.K_orig[k], np.eye(4)) for k, n in enumerate(pset.view_names)]
    assert len(load_predictions(path, Scene("s", tuple(views)))) == 6
    bad = [View(n, np.zeros((H + 2, W, 3), np.uint8), pset.K_orig[k], np.eye(4)) for k, n in enumerate(pset.view_names)]
    with pytest.raises(InputError, match=r"scene\.npz: key 'orig_hw' is \(40, 60\) \(working \(16, 24\)\) but "
                                         r"the scene's images are \(42, 60\)"):
        load_predictions(path, Scene("s", tuple(bad)))
    # A scene already at the working resolution is checked against K_work.
    work = [View(n, np.zeros((16, 24, 3), np.uint8), pset.K_work[k], np.eye(4)) for k, n in enumerate(pset.view_names)]
    assert len(load_predictions(path, Scene("s", tuple(work)))) == 6
    wrongK = [View(n, np.zeros((16, 24, 3), np.uint8), pset.K_work[k] * [[1.1], [1], [1]], np.eye(4))
              for k, n in enumerate(pset.view_names)]
    with pytest.raises(InputError, match=r"key 'K_work\[0\]' .* does not match view 'v0' K"):
        load_predictions(path, Scene("s", tuple(wrongK)))


def test_writer_is_atomic(tmp_path, monkeypatch):
    pset = _random_set(n_views=2)
    target = tmp_path / "s.npz"
    write_predictions(target, pset)
    before = target.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(RuntimeError):
        write_predictions(target, _random_set(n_views=2, seed=5))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.npz"]


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("change, message", [
    (dict(C_ij=None), r"missing key\(s\) \['C_ij'\]"),
    (dict(X_ij=np.zeros((6, 16, 23, 3), np.float32)), r"key 'X_ij' has shape \(6, 16, 23, 3\), expected 6x16x24x3"),
    (dict(work_hw=np.array([18, 24], np.int32)), r"key 'work_hw' \(18, 24\) with crop_xy .* does not fit"),
    (dict(format_version=np.array(7)), r"key 'format_version' is 7"),
    (dict(format=np.array("something/else")), r"key 'format' is 'something/else'"),
    (dict(pairs=np.array([[0, 1]] * 5 + [[0, 3]], np.int32)), r"key 'pairs' has view indices outside \[0, 2\]"),
    (dict(C_ii=-np.ones((6, 16, 24), np.float32)), r"key 'C_ii' has 2304 negative confidences"),
    (dict(K_orig=np.stack([np.array([[50.0, 0, 10], [0, 51, 10], [0, 0, 1]])] * 3)),
     r"key 'K_work\[0\]' \(view 'v0'\) = .* does not match K_orig mapped"),
    (dict(scale_xy=np.array([5.0, 5.0])), r"key 'work_hw' \(16, 24\) with crop_xy .* does not fit the original"),
])
def test_malformed_files_name_file_and_key(written, tmp_path, change, message):
    _, path = written
    bad = _rewrite(path, tmp_path / "bad.npz", **change)
    with pytest.raises(InputError, match=r"bad\.npz: " + message):
        load_predictions(bad)


def test_nan_and_unnormalised_descriptors_rejected(written, tmp_path):
    _, path = written
    z = dict(np.load(path))
    X = z["X_ij"].copy()
    X[2, 3, 4, 1] = np.nan
    with pytest.raises(InputError, match=r"bad\.npz: key 'X_ij' contains 1 non-finite values"):
        load_predictions(_rewrite(path, tmp_path / "bad.npz", X_ij=X))
    D = z["D_ii"].astype(np.float32).copy()
    D[1, 0, 0] *= 1.5
    with pytest.raises(InputError, match=r"key 'D_ii' is not L2-normalised: 1 descriptors"):
        load_predictions(_rewrite(path, tmp_path / "bad2.npz", D_ii=D))
    X = z["X_ii"].copy()
    X[0, 0, 0, 2] = -1.0
    with pytest.raises(InputError, match=r"key 'X_ii' has 1 points with z <= 0"):
        load_predictions(_rewrite(path, tmp_path / "bad3.npz", X_ii=X))


def test_K_for_another_resolution_rejected(tmp_path):
    # Intrinsics of a 1280x720 camera stored for 640x480 images: consistent mapping, wrong resolution.
    pset = _random_set()
    K_hd = np.stack([REALSENSE_K] * 3)
    spec = pset.spec
    bad = PredictionSet(pset.predictions, spec, K_hd, np.stack([spec.K_to_work(k) for k in K_hd]), pset.view_names)
    path = write_predictions(tmp_path / "hd.npz", bad)
    with pytest.raises(InputError, match=r"hd\.npz: key 'K_orig\[0\]' \(view 'v0'\) has principal point "
                                         r"\(651\.3, 349\.6\) far from the centre of the 60x40 image"):
        load_predictions(path)


def test_unreadable_and_missing_files(tmp_path):
    with pytest.raises(InputError, match=r"nope\.npz: prediction file not found"):
        load_predictions(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(InputError, match=r"junk\.npz' is a text file, not a \.npz archive"):
        load_predictions(tmp_path / "junk.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no .npz"):
        load_predictions(tmp_path / "empty")


def test_writer_rejects_predictions_without_descriptors(tmp_path):
    pset = _random_set(n_views=2)
    p = pset.predictions[0]
    nodesc = PairPrediction(p.i, p.j, p.X_ii, p.X_ij, p.C_ii, p.C_ij, p.Q_ii, p.Q_ij)
    bad = PredictionSet((nodesc,), pset.spec, pset.K_orig, pset.K_work, pset.view_names)
    with pytest.raises(InputError, match="has no descriptors"):
        write_predictions(tmp_path / "x.npz", bad)


# --------------------------------------------------------------------------- live inference (stand-in model)
class StandInMASt3R:
    """Follows ``AsymmetricMASt3R``'s interface: ``pred1, pred2 = model(view1, view2)`` on dust3r batches.

    Its outputs are functions of the input pixels, so the test can check which image went where:
    pts3d = (r, g, 1 + b) of the normalised image, confidences = 1 + 2 * (img + 1), descriptors = a unit
    vector built from the pixel colour.
    """

    def __init__(self):
        import torch
        self.torch = torch
        self.calls = []

    def _head(self, view, key):
        t = self.torch
        img = view["img"]  # B x 3 x H x W in [-1, 1]
        x = img.permute(0, 2, 3, 1)
        pts = t.stack([x[..., 0], x[..., 1], 1.0 + 0.5 * (x[..., 2] + 1)], dim=-1)
        desc = t.nn.functional.normalize(t.cat([x, t.ones_like(x[..., :1]).expand(*x.shape[:3], 21)], -1), dim=-1)
        return {key: pts, "conf": 1 + (x[..., 0] + 1), "desc": desc, "desc_conf": 2 * (x[..., 1] + 1)}

    def __call__(self, view1, view2):
        self.calls.append((tuple(view1["img"].shape), list(view1["idx"]), list(view2["idx"]),
                           view1["true_shape"].tolist()))
        return self._head(view1, "pts3d"), self._head(view2, "pts3d_in_other_view")


def _image_scene(n=3, hw=(72, 128)):
    rng = np.random.default_rng(3)
    H, W = hw
    K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]])
    views = [View(f"{k:04d}", rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8), K, np.eye(4)) for k in range(n)]
    return Scene("imgs", tuple(views))


def test_run_mast3r_batches_resizes_and_writes(tmp_path):
    scene = _image_scene()
    model = StandInMASt3R()
    log = io.StringIO()
    out = tmp_path / "pred.npz"
    config = m3.MASt3RConfig(long_edge_px=64, descriptor_dtype="float32")
    pset = run_mast3r(scene, pairs=None, batch_size=4, progress=Progress(stream=log), model=model,
                      out_path=out, config=config)
    # 6 ordered pairs in batches of 4 + 2 at 64x36 -> crop to 64x32.
    assert [c[0] for c in model.calls] == [(4, 3, 32, 64), (2, 3, 32, 64)]
    assert model.calls[0][1:3] == ([0, 0, 1, 1], [1, 2, 0, 2]) and model.calls[0][3] == [[32, 64]] * 4
    assert pset.pairs == m3.all_ordered_pairs(3) and pset.spec.work_hw == (32, 64)
    assert "MASt3R batches" in log.getvalue()
    # Pair (i, j): X_ii from image i, X_ij from image j, through the same resize as resize_image.
    spec = pset.spec
    for p in pset.predictions:
        for key, k in (("X_ii", p.i), ("X_ij", p.j)):
            x = resize_image(scene.views[k].rgb, spec).astype(np.float32) / 127.5 - 1
            np.testing.assert_allclose(getattr(p, key)[..., 0], x[..., 0], atol=1e-6)
        np.testing.assert_allclose(p.Q_ij, 2 * (resize_image(scene.views[p.j].rgb, spec)[..., 1] / 127.5), atol=1e-5)
    back = load_predictions(out, scene)
    assert back.pairs == pset.pairs
    np.testing.assert_array_equal(back.predictions[4].D_ij, pset.predictions[4].D_ij)
    np.testing.assert_allclose(back.K_work[0], spec.K_to_work(scene.views[0].K))


def test_run_mast3r_subset_of_pairs_and_bad_pairs():
    scene = _image_scene()
    model = StandInMASt3R()
    pset = run_mast3r(scene, pairs=[(2, 0), (0, 2)], batch_size=1, model=model,
                      config=m3.MASt3RConfig(long_edge_px=32))
    assert pset.pairs == [(2, 0), (0, 2)] and len(model.calls) == 2
    with pytest.raises(InputError, match=r"pair \(1, 1\) is not an ordered pair"):
        run_mast3r(scene, pairs=[(1, 1)], model=model)
    with pytest.raises(InputError, match="batch_size must be >= 1"):
        run_mast3r(scene, batch_size=0, model=model)


def test_model_output_without_descriptor_head_is_reported():
    scene = _image_scene(n=2)

    class DUSt3ROnly(StandInMASt3R):
        def __call__(self, v1, v2):
            p1, p2 = super().__call__(v1, v2)
            p1.pop("desc")
            return p1, p2
    with pytest.raises(InputError, match=r"lacks key 'desc'.*pts3d\+desc24"):
        run_mast3r(scene, model=DUSt3ROnly(), config=m3.MASt3RConfig(long_edge_px=32))


def test_missing_mast3r_gives_install_instructions(monkeypatch):
    import builtins
    real_import = builtins.__import__

    def no_mast3r(name, *a, **k):
        if name.startswith("mast3r"):
            raise ImportError("No module named 'mast3r'")
        return real_import(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_mast3r)
    with pytest.raises(m3.MASt3RUnavailableError, match=r"cannot import mast3r.*git clone --recursive "
                                                        r"https://github.com/naver/mast3r.*--checkpoint"):
        run_mast3r(_image_scene(n=2), checkpoint="ckpt/MASt3R.pth")
    with pytest.raises(InputError, match="no MASt3R checkpoint given"):
        run_mast3r(_image_scene(n=2))


# --------------------------------------------------------------------------- CLI
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box not present")
def test_cli_mast3r_infer_with_stand_in(tmp_path, monkeypatch, capsys):
    from mg_factor import cli
    model = StandInMASt3R()
    monkeypatch.setattr(m3, "load_mast3r_model", lambda checkpoint, device: model)
    out = tmp_path / "pred.npz"
    rc = cli.main(["mast3r-infer", str(DATA / "tabletop_box"), "--checkpoint", "ckpt.pth", "--out", str(out),
                   "--view-ids", "15,45,113", "--device", "cpu", "--long-edge", "128", "--batch-size", "5", "--quiet"])
    assert rc == 0 and len(model.calls) == 2
    pset = load_predictions(out)
    assert pset.spec.orig_hw == (480, 640) and pset.spec.work_hw == (96, 128) and len(pset) == 6
    assert pset.view_names == ("000015", "000045", "000113")
    assert '"pairs": 6' in capsys.readouterr().out


def test_cli_mast3r_infer_without_mast3r_fails_cleanly(tmp_path, capsys):
    pytest.importorskip("cv2")
    try:
        import mast3r  # noqa: F401
        pytest.skip("mast3r is installed here")
    except ImportError:
        pass
    from mg_factor import cli
    scene_dir = DATA / "tabletop_box"
    if not scene_dir.is_dir():
        pytest.skip("../shared/data/tabletop_box not present")
    rc = cli.main(["mast3r-infer", str(scene_dir), "--checkpoint", "ckpt.pth", "--out", str(tmp_path / "p.npz"),
                   "--view-ids", "15,45", "--device", "cpu", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot import mast3r" in err and "git clone --recursive" in err
    assert not (tmp_path / "p.npz").exists()
