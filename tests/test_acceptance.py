"""Acceptance: every row of the README "Measured" table, asserted at its stated level, per preset and family.

One test per README row, named after it (``test_<key>``, the key printed beside the row), parametrised by
the table's columns. The demo runs once per (family, seed) and module; the quantities come from
``bench/measure_families.py`` (``run_one`` / ``summarize``), the script that prints the README table, so
the test and the table measure the same thing.

* ``-m slow``: seeds 0-4, 5 views, 512x288, every column (``BOUNDS``; about 40 demo runs).
* default suite: the fast subset, seed 0, 3 views, 256x144, the smooth preset and the mixed family
  (``FAST_BOUNDS``).

The bounds are measured values plus a margin in the direction the claim allows (worse by the margin; seed
counts exact), written by ``measure_families.py`` into DIR/bounds.json: after an estimator change, rerun
it, paste bounds.json here and the table into the README. Where the estimator loses today (refinement
worse than unrefined on some seeds), the bound says so: the claim is the measured one, not the hoped one.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "measure_families", Path(__file__).resolve().parents[1] / "bench" / "measure_families.py")
mf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mf)

# ---------------------------------------------------------------------------------------------- bounds
# README "Measured" (seeds 0-4, 5 views, 512x288, dense matcher), measured with the coupled MAP graph
# (factors/coupling.py, Stage II off). field_max: value <= bound; field_min: >=.
BOUNDS = {
    "smooth": {
        "scale_error_median_max": 0.00144, "scale_error_worst_max": 0.00553,
        "scale_over_baseline_median_max": 0.522, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.234, "abs_rel_ratio_worst_max": 0.209,
        "median_abs_mm_refined_max": 0.396, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 0.767, "gt_covered_share_min": 0.083,
        "chamfer_mm_refined_max": 1.76, "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.957,
        "coverage_min_min": 0.918, "coverage_max_max": 0.979, "spearman_min_min": 0.4,
        "variance_factor_min_min": 0.173, "variance_factor_max_max": 0.604, "within_2px_worst_min": 0.963,
    },
    "pixel_noise": {
        "scale_error_median_max": 0.000991, "scale_error_worst_max": 0.00281,
        "scale_over_baseline_median_max": 0.317, "scale_beats_baseline_seeds_min": 5,
        "consistency_ratio_worst_max": 0.176, "abs_rel_ratio_worst_max": 0.203,
        "median_abs_mm_refined_max": 0.459, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 1.94, "gt_covered_share_min": 0.083, "chamfer_mm_refined_max": 2.49,
        "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.926, "coverage_min_min": 0.903,
        "coverage_max_max": 0.975, "spearman_min_min": 0.46, "variance_factor_min_min": 0.176,
        "variance_factor_max_max": 0.609, "within_2px_worst_min": 0.964,
    },
    "flat_descriptors": {
        "scale_error_median_max": 0.00197, "scale_error_worst_max": 0.00548,
        "scale_over_baseline_median_max": 0.804, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.916, "abs_rel_ratio_worst_max": 0.677,
        "median_abs_mm_refined_max": 1.42, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 1.47, "gt_covered_share_min": 0.083, "chamfer_mm_refined_max": 1.77,
        "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.961, "coverage_min_min": 0.964,
        "coverage_max_max": 1.0, "spearman_min_min": 0.14, "variance_factor_min_min": 4.16,
        "variance_factor_max_max": 11.2, "within_2px_worst_min": 0.218,
    },
    "heavy_tail": {
        "scale_error_median_max": 0.00121, "scale_error_worst_max": 0.00658,
        "scale_over_baseline_median_max": 0.342, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.183, "abs_rel_ratio_worst_max": 0.193,
        "median_abs_mm_refined_max": 0.46, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 1.5, "gt_covered_share_min": 0.083, "chamfer_mm_refined_max": 2.43,
        "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.928, "coverage_min_min": 0.897,
        "coverage_max_max": 0.972, "spearman_min_min": 0.44, "variance_factor_min_min": 0.178,
        "variance_factor_max_max": 0.629, "within_2px_worst_min": 0.96,
    },
    "warp_bias": {
        "scale_error_median_max": 0.0015, "scale_error_worst_max": 0.00541,
        "scale_over_baseline_median_max": 0.404, "scale_beats_baseline_seeds_min": 5,
        "consistency_ratio_worst_max": 0.211, "abs_rel_ratio_worst_max": 0.209,
        "median_abs_mm_refined_max": 0.412, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 0.824, "gt_covered_share_min": 0.083,
        "chamfer_mm_refined_max": 1.73, "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.956,
        "coverage_min_min": 0.91, "coverage_max_max": 0.981, "spearman_min_min": 0.34,
        "variance_factor_min_min": 0.177, "variance_factor_max_max": 0.647, "within_2px_worst_min": 0.961,
    },
    "edge_bleed": {
        "scale_error_median_max": 0.00119, "scale_error_worst_max": 0.00574,
        "scale_over_baseline_median_max": 0.391, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.234, "abs_rel_ratio_worst_max": 0.225,
        "median_abs_mm_refined_max": 0.4, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 0.798, "gt_covered_share_min": 0.085,
        "chamfer_mm_refined_max": 1.77, "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.951,
        "coverage_min_min": 0.894, "coverage_max_max": 0.956, "spearman_min_min": 0.42,
        "variance_factor_min_min": 0.175, "variance_factor_max_max": 0.629, "within_2px_worst_min": 0.958,
    },
    "weak_conf": {
        "scale_error_median_max": 0.00122, "scale_error_worst_max": 0.00544,
        "scale_over_baseline_median_max": 0.396, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.198, "abs_rel_ratio_worst_max": 0.226,
        "median_abs_mm_refined_max": 0.469, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 1.36, "gt_covered_share_min": 0.096, "chamfer_mm_refined_max": 2.17,
        "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.944, "coverage_min_min": 0.872,
        "coverage_max_max": 0.964, "spearman_min_min": 0.41, "variance_factor_min_min": 0.259,
        "variance_factor_max_max": 0.923, "within_2px_worst_min": 0.957,
    },
    "mixed": {
        "scale_error_median_max": 0.00165, "scale_error_worst_max": 0.00717,
        "scale_over_baseline_median_max": 0.531, "scale_beats_baseline_seeds_min": 4,
        "consistency_ratio_worst_max": 0.641, "abs_rel_ratio_worst_max": 0.785,
        "median_abs_mm_refined_max": 1.86, "refined_depth_better_seeds_min": 5,
        "fused_median_abs_mm_refined_max": 3.48, "gt_covered_share_min": 0.096, "chamfer_mm_refined_max": 3.28,
        "chamfer_better_seeds_min": 5, "fscore_refined_min": 0.874, "coverage_min_min": 0.909,
        "coverage_max_max": 0.969, "spearman_min_min": 0.39, "variance_factor_min_min": 3.4,
        "variance_factor_max_max": 16.9, "within_2px_worst_min": 0.328,
    },
}
SEEDS, N_VIEWS, HW = (0, 1, 2, 3, 4), 5, (288, 512)

# The fast subset in the default suite (seed 0, 3 views, 256x144), measured on the same change set as BOUNDS
# (python bench/measure_families.py --out DIR --seeds 0 --views 3 --width 256 --height 144 --families smooth mixed).
FAST_BOUNDS = {
    "smooth": {
        "scale_error_median_max": 0.00299, "scale_error_worst_max": 0.00401,
        "scale_over_baseline_median_max": 1.35, "scale_beats_baseline_seeds_min": 0,
        "consistency_ratio_worst_max": 0.23, "abs_rel_ratio_worst_max": 0.226,
        "median_abs_mm_refined_max": 0.602, "refined_depth_better_seeds_min": 1,
        "fused_median_abs_mm_refined_max": 0.982, "gt_covered_share_min": 0.207, "chamfer_mm_refined_max": 4.3,
        "chamfer_better_seeds_min": 1, "fscore_refined_min": 0.852, "coverage_min_min": 0.935,
        "coverage_max_max": 0.985, "spearman_min_min": 0.32, "variance_factor_min_min": 0.179,
        "variance_factor_max_max": 0.402, "within_2px_worst_min": 0.967,
    },
    "mixed": {
        "scale_error_median_max": 0.00233, "scale_error_worst_max": 0.0032,
        "scale_over_baseline_median_max": 1.03, "scale_beats_baseline_seeds_min": 1,
        "consistency_ratio_worst_max": 0.349, "abs_rel_ratio_worst_max": 0.389,
        "median_abs_mm_refined_max": 1.87, "refined_depth_better_seeds_min": 1,
        "fused_median_abs_mm_refined_max": 3.33, "gt_covered_share_min": 0.266, "chamfer_mm_refined_max": 5.0,
        "chamfer_better_seeds_min": 1, "fscore_refined_min": 0.812, "coverage_min_min": 0.891,
        "coverage_max_max": 0.941, "spearman_min_min": 0.38, "variance_factor_min_min": 1.98,
        "variance_factor_max_max": 4.45, "within_2px_worst_min": 0.856,
    },
}
FAST_SEEDS, FAST_VIEWS, FAST_HW = (0,), 3, (144, 256)

ROWS = {key: checks for _, key, _, checks in mf.ROWS}


# ---------------------------------------------------------------------------------------------- runs
_runs: dict = {}


def _summary(family: str, seeds, n_views: int, hw) -> dict:
    """summarize() over the runs of one column (each demo run once per module)."""
    for seed in seeds:
        k = (family, seed, n_views, hw)
        if k not in _runs:
            _runs[k] = mf.run_one(family, seed, n_views, width=hw[1], height=hw[0])
    return mf.summarize([_runs[(family, s, n_views, hw)] for s in seeds])[family]


def _check(row: str, summary: dict, bounds: dict) -> None:
    failed = []
    for field, direction in ROWS[row]:
        bound, value = bounds[f"{field}_{direction}"], summary[field]
        if bound is None:
            continue  # not reported by this build (e.g. pixel sets before they existed)
        ok = value <= bound if direction == "max" else value >= bound
        if not ok:
            failed.append(f"{field} = {value:.4g}, README claims {'<=' if direction == 'max' else '>='} {bound:.4g}")
    assert not failed, "; ".join(failed)


def _assert_row(row: str, family: str, fast: bool) -> None:
    if fast:
        _check(row, _summary(family, FAST_SEEDS, FAST_VIEWS, FAST_HW), FAST_BOUNDS[family])
    else:
        _check(row, _summary(family, SEEDS, N_VIEWS, HW), BOUNDS[family])


# every column at seeds 0-4 (slow), and the fast subset (default suite)
ALL = ([pytest.param(f, False, marks=pytest.mark.slow, id=f) for f in BOUNDS]
       + [pytest.param(f, True, id=f"fast-{f}") for f in FAST_BOUNDS])


# ---------------------------------------------------------------------------------------------- one test per row
@pytest.mark.parametrize("family, fast", ALL)
def test_scale_error(family, fast):
    """per-view scale error, median / worst"""
    _assert_row("scale_error", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_baseline(family, fast):
    """pose-alignment baseline, median / worst; seeds where scale recovery beats it"""
    _assert_row("baseline", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_consistency_ratio(family, fast):
    """consistency after / before refinement, worst seed"""
    _assert_row("consistency_ratio", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_abs_rel_ratio(family, fast):
    """abs_rel after / before refinement, worst seed"""
    _assert_row("abs_rel_ratio", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_median_depth_error(family, fast):
    """median depth error on the matched pixels, scaled -> refined; seeds refined better"""
    _assert_row("median_depth_error", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_fused_pixels(family, fast):
    """median depth error on the fused pixels, scaled -> refined; share propagated"""
    _assert_row("fused_pixels", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_gt_covered(family, fast):
    """ground-truth pixels covered by the cloud"""
    _assert_row("gt_covered", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_chamfer(family, fast):
    """fused Chamfer, unrefined -> refined; seeds refined better"""
    _assert_row("chamfer", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_fscore(family, fast):
    """F-score @ 5 mm, unrefined -> refined"""
    _assert_row("fscore", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_coverage_spearman(family, fast):
    """2-sigma coverage of fused points (range) / Spearman(sigma, error) min"""
    _assert_row("coverage_spearman", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_variance_factor(family, fast):
    """variance factor (range)"""
    _assert_row("variance_factor", family, fast)


@pytest.mark.parametrize("family, fast", ALL)
def test_within_2px(family, fast):
    """retained matches within 2 px, worst seed"""
    _assert_row("within_2px", family, fast)


def test_every_readme_row_has_a_test_and_every_column_its_bounds():
    names = {n for n in globals() if n.startswith("test_")}
    assert {f"test_{key}" for key in ROWS} <= names
    for table in (BOUNDS, FAST_BOUNDS):
        for family, b in table.items():
            want = {f"{field}_{d}" for checks in ROWS.values() for field, d in checks}
            assert set(b) == want, (family, sorted(want ^ set(b)))
    assert set(BOUNDS) == set(mf.FAMILY_COLUMNS), "every preset and family has a README column and bounds"


# Issue 11's coverage must-hold, which the README says seven families meet: 2-sigma coverage of the fused points in
# [0.90, 0.98] and Spearman(sigma, error) >= 0.4 on every seed. The row bounds above carry a noise margin, so they
# cannot tell whether the must-hold is met; this asserts it as stated. flat_descriptors misses it (0.99-1.00 /
# 0.24; README).
COVERAGE_MUST_HOLD = [f for f in mf.FAMILY_COLUMNS if f != "flat_descriptors"]


@pytest.mark.slow
@pytest.mark.parametrize("family", COVERAGE_MUST_HOLD)
def test_coverage_must_hold(family):
    s = _summary(family, SEEDS, N_VIEWS, HW)
    assert 0.90 <= s["coverage_min"] and s["coverage_max"] <= 0.98, (s["coverage_min"], s["coverage_max"])
    assert s["spearman_min"] >= 0.4, s["spearman_min"]
