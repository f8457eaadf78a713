"""The exact-ground-truth route through files: a demo scene written as an RGB-D sequence (float depth in
metres, declared exact) plus its simulated MASt3R prediction file gives, through ``reconstruct --frontend
mast3r``, the same report numbers as ``demo`` on the same scene."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from mg_factor.cli import main
from mg_factor.datasets.base import LoaderConfig
from mg_factor.datasets.rgbd_sequence import RGBDSequenceConfig, load_rgbd_sequence, write_rgbd_sequence
from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.demo import DemoConfig, export_capture, run_demo, write_demo_outputs
from mg_factor.errors import InputError

SMALL = SyntheticSceneConfig(width=256, height=144)


def test_float_depth_sequence_round_trips_bit_for_bit(tmp_path):
    scene = make_tabletop_scene(1, replace(SMALL, n_views=2)).scene
    write_rgbd_sequence(scene, tmp_path / "seq")
    back = load_rgbd_sequence(tmp_path / "seq", config=RGBDSequenceConfig(loader=LoaderConfig(long_side_px=None)))
    for a, b in zip(scene.views, back.views):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.K, b.K)
        # the loader re-orthonormalises every pose (check_rigid): equal to rounding
        assert np.abs(a.T_world_cam - b.T_world_cam).max() < 1e-14
        assert b.depth.dtype == np.float32 and np.array_equal(a.depth, b.depth)  # no 1 mm quantisation
        assert np.array_equal(a.instance_ids, b.instance_ids) and b.depth_is_exact
    # without the exactness declaration the same depth is a (sensor) reference only
    (tmp_path / "seq" / "sequence.json").write_text('{"depth_is_exact": false}')
    assert not any(v.depth_is_exact for v in load_rgbd_sequence(tmp_path / "seq").views)


def test_bad_float_depth_is_one_line_error(tmp_path):
    scene = make_tabletop_scene(1, replace(SMALL, n_views=2)).scene
    write_rgbd_sequence(scene, tmp_path / "seq")
    np.save(tmp_path / "seq" / "frame-000001.depth.npy", np.full((4, 4, 2), 1.0))
    with pytest.raises(InputError, match=r"frame-000001\.depth\.npy .*expected H x W float metres"):
        load_rgbd_sequence(tmp_path / "seq")
    np.save(tmp_path / "seq" / "frame-000001.depth.npy", -np.ones(scene.hw, np.float32))
    with pytest.raises(InputError, match="negative"):
        load_rgbd_sequence(tmp_path / "seq")


def _flat(x, prefix=""):
    """Nested report dicts -> {dotted key: number} (pytest.approx compares flat mappings only)."""
    if isinstance(x, dict):
        return {k2: v2 for k, v in x.items() for k2, v2 in _flat(v, f"{prefix}{k}.").items()}
    if isinstance(x, list):
        return {k2: v2 for i, v in enumerate(x) for k2, v2 in _flat(v, f"{prefix}{i}.").items()}
    return {prefix.rstrip("."): x}


@pytest.mark.parametrize("family", ["mixed", pytest.param("smooth", marks=pytest.mark.slow)])
def test_demo_and_reconstruct_from_files_report_the_same_numbers(tmp_path, family):
    cfg = DemoConfig(seed=3, n_views=3, family=family, scene=SMALL)
    files = export_capture(cfg, tmp_path / "capture")
    demo_out, rec_out = tmp_path / "demo", tmp_path / "rec"
    write_demo_outputs(run_demo(cfg), demo_out)  # what `mg-factor demo` runs (at 256x144: the CLI has no size)
    assert main(["reconstruct", files["sequence"], "--frontend", "mast3r", "--predictions", files["predictions"],
                 "--long-side", str(files["long_side"]), "--out", str(rec_out), "--quiet"]) == 0
    d = json.loads((demo_out / "report.json").read_text())
    r = json.loads((rec_out / "report.json").read_text())
    assert r["capture"]["depth_reference"] == "exact"
    # The scale truth and the matching accuracy are reported from files too, and every number agrees; only
    # the poses differ, by re-orthonormalisation rounding (1e-16), hence a 1e-6 relative tolerance.
    def same(a, b):
        return _flat(a) == pytest.approx(_flat(b), rel=1e-6, abs=1e-9)
    assert same(r["scale"]["per_view_rel_error"], d["scale"]["per_view_rel_error"])
    assert same(r["scale"]["baseline_rel_error"], d["scale"]["baseline_rel_error"])
    assert same(r["matching"]["within_2px"], d["matching"]["within_2px"]) and d["matching"]["within_2px"] > 0.3
    assert r["matching"]["n_matches"] == d["matching"]["n_matches"]
    for key in ("scaled", "stage1", "refined", "fused", "fused_unrefined"):
        assert same(r["metrics"][key], d["metrics"][key]), key
    for key in ("coverage_2sigma", "spearman", "variance_factor"):
        assert same(r["uncertainty"][key], d["uncertainty"][key]), key
