"""bench/paired.py: the paired timing refuses a checkout that would import this one's packages, and a checkout
paired with itself gives one ratio per pair, near 1."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _paired():
    spec = importlib.util.spec_from_file_location("paired", ROOT / "bench" / "paired.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_refuses_a_folder_without_mg_factor(tmp_path):
    with pytest.raises(SystemExit, match="holds no mg_factor"):
        _paired().main(["--other", str(tmp_path), "--views", "2", "--pairs", "1"])


def test_refuses_a_checkout_that_imports_this_ones_packages(tmp_path):
    # an mg_factor without factors/ and datasets/ (and anything else): the editable install fills them in from
    # this checkout, which the worker's report of its package roots exposes
    (tmp_path / "mg_factor").mkdir()
    (tmp_path / "mg_factor" / "__init__.py").write_text("")
    with pytest.raises(SystemExit, match="not from"):
        _paired().main(["--other", str(tmp_path), "--views", "2", "--pairs", "1"])


def test_this_checkout_paired_with_itself():
    out = _paired().main(["--other", str(ROOT), "--views", "2", "--pairs", "2"])
    assert out["pairs"] == 2 and out["this_s_median"] > 0 and out["other_s_median"] > 0
    assert 0.3 < out["ratio_other_over_this_median"] < 3.0
