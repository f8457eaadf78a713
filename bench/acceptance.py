"""Acceptance sweep: the issues' "must hold" quantities over seeds and simulator presets.

    python bench/acceptance.py --out DIR [--seeds 0 1 2 3 4] [--presets smooth pixel_noise]
                               [--matchers dense ground_truth]

Runs ``mg-factor demo`` defaults per (preset, matcher, seed) and writes DIR/acceptance.json plus a printed
table: per-view scale error vs the pose-alignment baseline, refinement ratios (consistency, abs_rel),
Stage I -> II reprojection error, refinement / scale-recovery / variance wall times, fused vs unrefined
Chamfer and F-score, 2-sigma coverage and Spearman, matching accuracy. Medians over seeds are in ``summary``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def one_run(seed: int, preset: str, matcher: str) -> dict:
    from mg_factor.demo import DemoConfig, run_demo

    r = run_demo(DemoConfig(seed=seed, preset=preset, matcher=matcher)).report
    m, t, ref = r["metrics"], r["timings_s"], r.get("refinement", {})
    return {
        "seed": seed, "preset": preset, "matcher": matcher,
        "scale_rel_error": r["scale"]["per_view_rel_error"],
        "baseline_rel_error": r["scale"]["baseline_rel_error"],
        "consistency_ratio": m["refined"]["consistency_mm"] / m["scaled"]["consistency_mm"],
        "abs_rel_ratio": m["refined"]["abs_rel"] / m["scaled"]["abs_rel"],
        "scaled": m["scaled"], "stage1": m["stage1"], "refined": m["refined"],
        "reproj_px": {k: ref.get(k, {}).get("reproj_median_px") for k in ("before", "after_stage1", "after_stage2")},
        "stage2_improves_reprojection": ref["after_stage2"]["reproj_median_px"] < ref["after_stage1"]["reproj_median_px"],
        "refine_s": t["stage1"] + t["stage2"], "refinement_total_s": t["refinement"],
        "scale_recovery_s": t["scale_recovery"], "variances_s": r["uncertainty"]["variances_s"],
        "fused": m["fused"], "fused_unrefined": m["fused_unrefined"],
        "fused_beats_unrefined": (m["fused"]["chamfer_mm"] < m["fused_unrefined"]["chamfer_mm"]
                                  and m["fused"]["fscore_5mm"] > m["fused_unrefined"]["fscore_5mm"]),
        "coverage_2sigma": r["uncertainty"].get("coverage_2sigma"), "spearman": r["uncertainty"].get("spearman"),
        "matching": r.get("matching"), "total_s": t["total"],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--presets", nargs="+", default=["smooth", "pixel_noise"])
    ap.add_argument("--matchers", nargs="+", default=["dense"])
    a = ap.parse_args(argv)
    runs = []
    for matcher in a.matchers:
        for preset in a.presets:
            for s in a.seeds:
                x = one_run(s, preset, matcher)
                runs.append(x)
                print(f"{matcher:12s} {preset:11s} seed {s}: scale err max {100 * max(x['scale_rel_error']):.3f}% | "
                      f"consistency x{x['consistency_ratio']:.2f} abs_rel x{x['abs_rel_ratio']:.2f} | reproj "
                      f"{x['reproj_px']['after_stage1']:.3f}->{x['reproj_px']['after_stage2']:.3f} px | refine "
                      f"{x['refine_s']:.2f}s | chamfer {x['fused']['chamfer_mm']:.2f}/{x['fused_unrefined']['chamfer_mm']:.2f}"
                      f" F {x['fused']['fscore_5mm']:.3f}/{x['fused_unrefined']['fscore_5mm']:.3f} | cov "
                      f"{x['coverage_2sigma']:.3f} rho {x['spearman']:.2f}", flush=True)
    summary = {}
    for matcher in a.matchers:
        for preset in a.presets:
            rs = [x for x in runs if x["preset"] == preset and x["matcher"] == matcher]
            se = np.concatenate([x["scale_rel_error"] for x in rs])
            be = np.concatenate([x["baseline_rel_error"] for x in rs])
            med = lambda k: float(np.median([x[k] for x in rs]))  # noqa: E731
            summary[f"{matcher}/{preset}"] = {
                "scale_rel_error_median": float(np.median(se)), "scale_rel_error_max": float(se.max()),
                "baseline_rel_error_median": float(np.median(be)), "baseline_rel_error_max": float(be.max()),
                "consistency_ratio_max": max(x["consistency_ratio"] for x in rs),
                "abs_rel_ratio_max": max(x["abs_rel_ratio"] for x in rs),
                "stage2_improves_all": all(x["stage2_improves_reprojection"] for x in rs),
                "refine_s_median": med("refine_s"), "scale_recovery_s_max": max(x["scale_recovery_s"] for x in rs),
                "variances_s_median": med("variances_s"), "variances_s_max": max(x["variances_s"] for x in rs),
                "fused_beats_unrefined_all": all(x["fused_beats_unrefined"] for x in rs),
                "coverage_2sigma_range": [min(x["coverage_2sigma"] for x in rs), max(x["coverage_2sigma"] for x in rs)],
                "spearman_min": min(x["spearman"] for x in rs),
                "within_2px_min": min(x["matching"]["within_2px"] for x in rs),
                "refined_median_abs_mm_median": float(np.median([x["refined"]["median_abs_mm"] for x in rs])),
                "refined_abs_rel_median": float(np.median([x["refined"]["abs_rel"] for x in rs])),
                "refined_consistency_mm_median": float(np.median([x["refined"]["consistency_mm"] for x in rs])),
                "fused_chamfer_mm_median": float(np.median([x["fused"]["chamfer_mm"] for x in rs])),
                "demo_total_s_max": max(x["total_s"] for x in rs),
            }
    from mg_factor.io.atomic import write_json

    write_json(Path(a.out) / "acceptance.json", {"runs": runs, "summary": summary})
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
