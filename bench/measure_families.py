"""The README "Measured" table: every simulator preset and error family through ``mg-factor demo``.

    python bench/measure_families.py --out DIR [--seeds 0 1 2 3 4] [--views 5] [--families smooth ...]

Runs the demo (default dense matcher, this repository's defaults) once per (family, seed), keeps the
figures the README quotes from each report.json in DIR/runs.json (written after every run, so an
interrupted sweep keeps what it measured; ``--resume`` skips runs already there), then writes
DIR/summary.json and DIR/measured.md and prints the markdown table, one column per family.
``tests/test_acceptance.py`` imports ``run_one`` / ``summarize`` from here and asserts the same rows.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

FAMILY_COLUMNS = ("smooth", "pixel_noise", "flat_descriptors", "heavy_tail", "warp_bias", "edge_bleed", "weak_conf",
                  "mixed")


STAGES = ("scaled", "stage1", "refined")


def _depth(metrics: dict, stage: str, pixels: str, key: str):
    """A depth metric of one stage on one pixel set (``matched``, ``fused``), None when not reported.

    Reports with a flat ``metrics[stage]`` (before the pixel sets were split) count as ``matched``.
    """
    m = metrics.get(stage) or {}
    if pixels in m and isinstance(m[pixels], dict):
        return m[pixels].get(key)
    return m.get(key) if pixels == "matched" else None


def run_one(family: str, seed: int, n_views: int = 5, width: int = 512, height: int = 288) -> dict:
    """One demo run reduced to the figures the README table quotes (all against the exact ground truth)."""
    from dataclasses import replace

    from mg_factor.demo import DemoConfig, run_demo

    cfg = DemoConfig(seed=seed, n_views=n_views, family=family)
    cfg = replace(cfg, scene=replace(cfg.scene, width=width, height=height))
    t0 = time.perf_counter()
    r = run_demo(cfg).report
    m, unc = r["metrics"], r.get("uncertainty", {})
    return {
        "family": family, "drawn_family": r["demo"]["family"], "seed": seed, "n_views": n_views, "hw": [height, width],
        "simulator": r["demo"]["simulator"],
        "scale_rel_error": r["scale"]["per_view_rel_error"],
        "baseline_rel_error": r["scale"]["baseline_rel_error"],
        "consistency_mm": {k: m[k]["consistency_mm"] for k in ("scaled", "refined")},
        "abs_rel": {k: _depth(m, k, "matched", "abs_rel") for k in STAGES},
        "median_abs_mm": {k: _depth(m, k, "matched", "median_abs_mm") for k in STAGES},
        "fused_pixels": {"median_abs_mm": {k: _depth(m, k, "fused", "median_abs_mm") for k in STAGES},
                         "share_propagated": _depth(m, "refined", "fused", "share_propagated"),
                         "gt_covered": _depth(m, "refined", "gt_covered", "share")},
        "chamfer_mm": {"unrefined": m["fused_unrefined"]["chamfer_mm"], "refined": m["fused"]["chamfer_mm"]},
        "fscore_5mm": {"unrefined": m["fused_unrefined"]["fscore_5mm"], "refined": m["fused"]["fscore_5mm"]},
        "coverage_2sigma": unc.get("coverage_2sigma"), "spearman": unc.get("spearman"),
        "variance_factor": unc.get("variance_factor"),
        "within_2px": r["matching"]["within_2px"],
        "wall_s": time.perf_counter() - t0,
    }


def summarize(runs: list[dict]) -> dict:
    """Per family: the quantity of every README row (medians / worst cases over seeds and views)."""
    out = {}
    for fam in dict.fromkeys(x["family"] for x in runs):
        rs = [x for x in runs if x["family"] == fam]
        se = np.concatenate([x["scale_rel_error"] for x in rs])
        be = np.concatenate([x["baseline_rel_error"] for x in rs])

        def ratio(key, a="refined", b="scaled"):
            return [x[key][a] / x[key][b] for x in rs]

        out[fam] = {
            "seeds": [x["seed"] for x in rs],
            "scale_error_median": float(np.median(se)), "scale_error_worst": float(se.max()),
            "baseline_error_median": float(np.median(be)), "baseline_error_worst": float(be.max()),
            # per seed: median per-view error of scale recovery below the pose-alignment baseline's
            "scale_over_baseline_median": float(np.median(se) / max(np.median(be), 1e-12)),
            "scale_beats_baseline_seeds": int(sum(np.median(x["scale_rel_error"]) < np.median(x["baseline_rel_error"])
                                                  for x in rs)),
            "consistency_ratio_worst": float(max(ratio("consistency_mm"))),
            "abs_rel_ratio_worst": float(max(ratio("abs_rel"))),
            "median_abs_mm_scaled": float(np.median([x["median_abs_mm"]["scaled"] for x in rs])),
            "median_abs_mm_refined": float(np.median([x["median_abs_mm"]["refined"] for x in rs])),
            "refined_depth_better_seeds": int(sum(x["median_abs_mm"]["refined"] < x["median_abs_mm"]["scaled"]
                                                  for x in rs)),
            "chamfer_mm_unrefined": float(np.median([x["chamfer_mm"]["unrefined"] for x in rs])),
            "chamfer_mm_refined": float(np.median([x["chamfer_mm"]["refined"] for x in rs])),
            "chamfer_better_seeds": int(sum(x["chamfer_mm"]["refined"] < x["chamfer_mm"]["unrefined"] for x in rs)),
            "fscore_unrefined": float(np.median([x["fscore_5mm"]["unrefined"] for x in rs])),
            "fscore_refined": float(np.median([x["fscore_5mm"]["refined"] for x in rs])),
            "coverage_min": float(min(x["coverage_2sigma"] for x in rs)),
            "coverage_max": float(max(x["coverage_2sigma"] for x in rs)),
            "spearman_min": float(min(x["spearman"] for x in rs)),
            "variance_factor_min": float(min(x["variance_factor"] for x in rs)),
            "variance_factor_max": float(max(x["variance_factor"] for x in rs)),
            "fused_median_abs_mm_scaled": _median([x["fused_pixels"]["median_abs_mm"]["scaled"] for x in rs]),
            "fused_median_abs_mm_refined": _median([x["fused_pixels"]["median_abs_mm"]["refined"] for x in rs]),
            "fused_share_propagated": _median([x["fused_pixels"]["share_propagated"] for x in rs]),
            "gt_covered_share": _median([x["fused_pixels"]["gt_covered"] for x in rs]),
            "within_2px_worst": float(min(x["within_2px"] for x in rs)),
            "within_2px_median": float(np.median([x["within_2px"] for x in rs])),
        }
    return out


def _median(xs):
    """Median, or None when a report did not carry the figure."""
    return None if any(x is None for x in xs) else float(np.median(xs))


def _mm(x):
    return "n/a" if x is None else f"{x:.2f}"


# README row label -> formatter of one family's summary. The labels are the README's, and each names the
# acceptance test that guards it (tests/test_acceptance.py, test_<name>).
def _pct(x):
    return f"{100 * x:.2f} %"


# One README row each: (label, key, formatter, checks). tests/test_acceptance.py has one test per row,
# test_<key>, asserting every (summary field, direction) of ``checks`` against its table of bounds:
# "max" = the field stays at or below the bound, "min" = at or above it.
ROWS = (
    ("per-view scale error, median / worst", "scale_error",
     lambda s: f"{_pct(s['scale_error_median'])} / {_pct(s['scale_error_worst'])}",
     (("scale_error_median", "max"), ("scale_error_worst", "max"))),
    ("pose-alignment baseline, median / worst; seeds where scale recovery beats it", "baseline",
     lambda s: f"{_pct(s['baseline_error_median'])} / {_pct(s['baseline_error_worst'])}; "
               f"{s['scale_beats_baseline_seeds']}/{len(s['seeds'])}",
     (("scale_over_baseline_median", "max"), ("scale_beats_baseline_seeds", "min"))),
    ("consistency after / before refinement, worst seed", "consistency_ratio",
     lambda s: f"{s['consistency_ratio_worst']:.2f}", (("consistency_ratio_worst", "max"),)),
    ("abs_rel after / before refinement, worst seed", "abs_rel_ratio", lambda s: f"{s['abs_rel_ratio_worst']:.2f}",
     (("abs_rel_ratio_worst", "max"),)),
    ("median depth error on the matched pixels, scaled -> refined (median); seeds refined better",
     "median_depth_error",
     lambda s: f"{s['median_abs_mm_scaled']:.2f} -> {s['median_abs_mm_refined']:.2f} mm; "
               f"{s['refined_depth_better_seeds']}/{len(s['seeds'])}",
     (("median_abs_mm_refined", "max"), ("refined_depth_better_seeds", "min"))),
    ("median depth error on the fused pixels, scaled -> refined (median); share propagated", "fused_pixels",
     lambda s: f"{_mm(s['fused_median_abs_mm_scaled'])} -> {_mm(s['fused_median_abs_mm_refined'])} mm; "
               + ("n/a" if s["fused_share_propagated"] is None else f"{100 * s['fused_share_propagated']:.0f} %"),
     (("fused_median_abs_mm_refined", "max"),)),
    ("ground-truth pixels covered by the cloud (median)", "gt_covered",
     lambda s: "n/a" if s["gt_covered_share"] is None else f"{100 * s['gt_covered_share']:.0f} %",
     (("gt_covered_share", "min"),)),
    ("fused Chamfer, unrefined -> refined (median); seeds refined better", "chamfer",
     lambda s: f"{s['chamfer_mm_unrefined']:.2f} -> {s['chamfer_mm_refined']:.2f} mm; "
               f"{s['chamfer_better_seeds']}/{len(s['seeds'])}",
     (("chamfer_mm_refined", "max"), ("chamfer_better_seeds", "min"))),
    ("F-score @ 5 mm, unrefined -> refined (median)", "fscore",
     lambda s: f"{s['fscore_unrefined']:.3f} -> {s['fscore_refined']:.3f}", (("fscore_refined", "min"),)),
    ("2-sigma coverage of fused points (range) / Spearman(sigma, error) min", "coverage_spearman",
     lambda s: f"{s['coverage_min']:.2f}-{s['coverage_max']:.2f} / {s['spearman_min']:.2f}",
     (("coverage_min", "min"), ("coverage_max", "max"), ("spearman_min", "min"))),
    ("variance factor (range)", "variance_factor",
     lambda s: f"{s['variance_factor_min']:.2f}-{s['variance_factor_max']:.2f}",
     (("variance_factor_min", "min"), ("variance_factor_max", "max"))),
    ("retained matches within 2 px, worst seed", "within_2px", lambda s: f"{_pct(s['within_2px_worst'])}",
     (("within_2px_worst", "min"),)),
)


def _bound(field: str, direction: str, value):
    """Measured value plus margin, in the direction the claim allows (worse than measured by the margin)."""
    if value is None:
        return None
    if field.endswith("_seeds"):
        return int(value)  # seed counts: exactly as measured (at least)
    if direction == "max":
        if field.startswith("coverage"):
            return round(min(1.0, value + 0.02), 3)
        if field.startswith("variance_factor"):
            return float(f"{value * 1.5:.3g}")
        return float(f"{value * 1.25 + (0.05 if 'mm' in field else 0.0005 if 'error' in field else 0.02):.3g}")
    if field.startswith("variance_factor"):
        return float(f"{value / 1.5:.3g}")
    if field.startswith("spearman"):
        return round(value - 0.1, 2)
    return round(value - (0.03 if field.startswith("coverage") or field.startswith("gt_") else 0.02), 3)


def suggest_bounds(summary: dict) -> dict:
    """{family: {field_direction: bound}} from a measurement: what tests/test_acceptance.py's table holds."""
    return {fam: {f"{field}_{d}": _bound(field, d, s[field]) for _, _, _, checks in ROWS for field, d in checks}
            for fam, s in summary.items()}


def bounds_literal(bounds: dict, name: str = "BOUNDS") -> str:
    """``bounds`` as the Python dict literal tests/test_acceptance.py holds (paste over its table)."""
    out = [f"{name} = {{"]
    for fam, b in bounds.items():
        out.append(f'    "{fam}": {{')
        line = " " * 8
        for k, v in b.items():
            item = f'"{k}": {v!r}, '
            if len(line) + len(item) > 112:
                out.append(line.rstrip())
                line = " " * 8
            line += item
        out.append(line.rstrip())
        out.append("    },")
    out.append("}")
    return "\n".join(out)


def markdown_table(summary: dict) -> str:
    fams = list(summary)
    seeds = sorted({s for f in fams for s in summary[f]["seeds"]})
    head = f"| quantity (seeds {seeds[0]}-{seeds[-1]}, dense matcher) | " + " | ".join(fams) + " |"
    lines = [head, "|---|" + "---|" * len(fams)]
    for label, key, fmt, _ in ROWS:
        lines.append(f"| {label} (`test_{key}`) | " + " | ".join(fmt(summary[f]) for f in fams) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (runs.json, summary.json, measured.md)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--width", type=int, default=512, help="image width px (default: %(default)s)")
    ap.add_argument("--height", type=int, default=288, help="image height px (default: %(default)s)")
    ap.add_argument("--families", nargs="+", default=list(FAMILY_COLUMNS), choices=FAMILY_COLUMNS + ("random",))
    ap.add_argument("--resume", action="store_true", help="keep the runs already in DIR/runs.json")
    a = ap.parse_args(argv)
    from mg_factor.io.atomic import atomic_write, write_json

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = json.loads((out / "runs.json").read_text()) if a.resume and (out / "runs.json").is_file() else []
    key = lambda x: (x["family"], x["seed"], x["n_views"], tuple(x.get("hw", (288, 512))))  # noqa: E731
    done = {key(x) for x in runs}
    for fam in a.families:
        for seed in a.seeds:
            if (fam, seed, a.views, (a.height, a.width)) in done:
                continue
            x = run_one(fam, seed, a.views, a.width, a.height)
            runs.append(x)
            write_json(out / "runs.json", runs)
            print(f"{fam:16s} seed {seed}: scale err max {_pct(max(x['scale_rel_error']))} | depth "
                  f"{x['median_abs_mm']['scaled']:.2f}->{x['median_abs_mm']['refined']:.2f} mm | chamfer "
                  f"{x['chamfer_mm']['unrefined']:.2f}->{x['chamfer_mm']['refined']:.2f} | within 2 px "
                  f"{x['within_2px']:.3f} | {x['wall_s']:.0f} s", file=sys.stderr, flush=True)
    runs = [x for x in runs if key(x)[1:] in {(s, a.views, (a.height, a.width)) for s in a.seeds}
            and x["family"] in a.families]
    summary = summarize(runs)
    write_json(out / "summary.json", summary)
    bounds = suggest_bounds(summary)
    write_json(out / "bounds.json", bounds)
    with atomic_write(out / "bounds.py", "w") as f:
        f.write(bounds_literal(bounds) + "\n")
    table = markdown_table(summary)
    with atomic_write(out / "measured.md", "w") as f:
        f.write(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
