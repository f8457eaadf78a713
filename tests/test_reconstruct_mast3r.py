"""`mg-factor reconstruct --frontend mast3r`: a prediction file for a capture folder, end to end.

The capture is a synthetic scene written in the RGB-D sequence layout (so the loader, the file format, the
dense matcher and the pipeline all run as for a user's own MASt3R outputs), with exact depth as reference.
"""
import json

import cv2
import numpy as np
import pytest

from mg_factor.cli import main
from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.frontends.mast3r import PredictionSet, resize_spec, write_predictions
from mg_factor.frontends.simulator import all_ordered_pairs, simulate_predictions
from mg_factor.types import Scene


def write_rgbd_sequence(scene: Scene, folder):
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / "intrinsics.K.txt", scene.views[0].K)
    for k, v in enumerate(scene.views):
        stem = folder / f"frame-{k:06d}"
        cv2.imwrite(f"{stem}.color.png", v.rgb[..., ::-1])
        cv2.imwrite(f"{stem}.depth.png", np.round(v.depth * 1000).astype(np.uint16))
        np.savetxt(f"{stem}.pose.txt", v.T_world_cam)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("mast3r_capture")
    syn = make_tabletop_scene(4, SyntheticSceneConfig(n_views=3))
    write_rgbd_sequence(syn.scene, root / "seq")
    # View names as the loader will name them, and K as read back (float text round trip).
    from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence
    loaded = load_rgbd_sequence(root / "seq")
    preds = simulate_predictions(syn.scene, all_ordered_pairs(3), seed=4)
    spec = resize_spec(loaded.hw)
    K = np.stack([v.K for v in loaded.views])
    pset = PredictionSet(tuple(preds), spec, K, np.stack([spec.K_to_work(k) for k in K]),
                         tuple(v.name for v in loaded.views), source="simulator")
    write_predictions(root / "preds.npz", pset)
    return root


def test_reconstruct_from_prediction_file(capture, tmp_path):
    out = tmp_path / "out"
    rc = main(["reconstruct", str(capture / "seq"), "--format", "rgbd-sequence", "--frontend", "mast3r",
               "--predictions", str(capture / "preds.npz"), "--out", str(out), "--quiet"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["frontend"]["frontend"] == "mast3r" and rep["frontend"]["n_pairs"] == 6
    m = rep["metrics"]
    # Scale recovery makes the simulated (roughly metric, 15 % spread) predictions metric, and refinement
    # makes the views consistent, measured against the exact depth stored in the sequence (1 mm quantised).
    assert m["scaled"]["matched"]["median_abs_mm"] < 6
    assert m["refined"]["consistency_mm"] < m["scaled"]["consistency_mm"] / 2
    assert m["refined"]["matched"]["median_abs_mm"] < m["scaled"]["matched"]["median_abs_mm"]
    assert (out / "fused.ply").exists()


def test_prediction_file_for_other_views_is_one_line_error(capture, tmp_path, capsys):
    rc = main(["reconstruct", str(capture / "seq"), "--format", "rgbd-sequence", "--frontend", "mast3r",
               "--predictions", str(capture / "preds.npz"), "--view-ids", "0,1", "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "view_names" in err[0]


def test_mast3r_frontend_needs_a_file(capture, tmp_path, capsys):
    rc = main(["reconstruct", str(capture / "seq"), "--frontend", "mast3r", "--out", str(tmp_path), "--quiet"])
    assert rc == 2 and "--predictions" in capsys.readouterr().err
