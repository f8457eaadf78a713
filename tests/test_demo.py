"""End-to-end demo on a small synthetic scene: report contents measured against ground truth."""
import json

import numpy as np
import pytest

from mg_factor.cli import main
from mg_factor.demo import DemoConfig, run_demo


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--views", "3", "--seed", "1", "--quiet", "--plots"]) == 0
    return out


def test_demo_report_has_scale_and_metrics(report_dir):
    rep = json.loads((report_dir / "report.json").read_text())
    assert len(rep["scale"]["per_view"]) == 3
    # Scale recovery grounds every view in metres to well under 1 %.
    assert max(rep["scale"]["per_view_rel_error"]) < 0.01
    assert len(rep["scale"]["baseline_rel_error"]) == 3
    m = rep["metrics"]["scaled"]
    assert set(m) >= {"consistency_mm", "matched", "fused", "fused_propagated", "gt_covered"}
    assert set(m["matched"]) >= {"abs_rel", "median_abs_mm", "acc_1cm", "n_pixels"}
    assert m["matched"]["n_pixels"] > 1000 and m["matched"]["median_abs_mm"] < 10 and m["matched"]["acc_1cm"] > 0.8
    assert rep["timings_s"]["scale_recovery"] > 0
    assert (report_dir / "depth_errors.png").stat().st_size > 1000
    assert not list(report_dir.rglob(".*"))  # atomic writes leave no hidden temporaries


def test_scaled_depth_really_is_metric():
    res = run_demo(DemoConfig(seed=2, n_views=3))
    for k, v in enumerate(res.scene.views):
        ok = (v.depth > 0) & res.matched_masks[k]
        ratio = np.median(res.depth_scaled.depth[k][ok] / v.depth[ok])
        assert abs(ratio - 1) < 0.01


def test_cli_bad_input_is_one_line(capsys):
    assert main(["demo", "--out", "never_written", "--views", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_failed_write_keeps_the_previous_complete_result(tmp_path, monkeypatch):
    from mg_factor import demo as demo_mod
    from mg_factor.io import outputs

    res = run_demo(DemoConfig(seed=0, n_views=2))
    demo_mod.write_demo_outputs(res, tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    report = (tmp_path / "report.json").read_text()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(outputs, "write_depth_maps", boom)
    with pytest.raises(OSError):
        demo_mod.write_demo_outputs(res, tmp_path)
    # The run was staged: the folder still holds the earlier run, whole, and its report still vouches for it.
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "report.json").read_text() == report
    assert not [p for p in tmp_path.parent.iterdir() if p.name.startswith(f".{tmp_path.name}.")]
