"""The estimator (issue 11) judged per simulator family / preset and seed, and on the real captures.

    python bench/measure_estimator.py [--families smooth pixel_noise ...] [--seeds 0 1] [--views 5]
        [--matcher dense|ground_truth] [--set refine.log_depth_prior=False ...] [--real] [--out FILE.json]

One ``mg-factor demo`` pipeline per (family, seed); prints one row per run with the figures the issue's
must-holds are stated in, all against exact ground truth:
* median |depth error| (mm) of scaled / Stage I / refined on the ``matched`` set and scaled / refined on
  the ``fused`` set, and the refined/scaled ratio on the matched set (must be <= 0.8);
* fused Chamfer (mm) and F-score @ 5 mm, unrefined -> refined;
* 2-sigma coverage and Spearman(sigma, error) on the fused points; match accuracy (within 2 px);
* the share of matches the 3D kernel classifies as outliers (3D distance beyond ``delta_3d_m`` at the
  estimate), the fitted prior sigma model (sigma at the median confidence) and the backend wall time
  (scale recovery + refinement + uncertainty + fusion).

``--set section.field=value`` overrides a field of the pipeline config (``refine``, ``uncertainty``,
``fuse``, ``scale``; value parsed as a Python literal), so alternatives run beside the default.
``--real`` also runs ``mg-factor reconstruct`` on ../shared/data/tabletop_box (5 and 8 views) and the
GraspNet sample (both cameras) and prints the same depth rows against sensor depth.
"""
from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mg_factor.apps.batch import _get  # nested report lookup, None where a key is missing

FAMILIES = ("smooth", "pixel_noise", "flat_descriptors", "heavy_tail", "warp_bias", "edge_bleed", "weak_conf",
            "mixed")
BACKEND_STAGES = ("scale_recovery", "refinement", "uncertainty", "fusion")



def _override(pipeline, sets):
    for s in sets:
        key, val = s.split("=", 1)
        section, name = key.split(".", 1)
        sub = getattr(pipeline, section)
        try:
            v = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            v = val
        pipeline = replace(pipeline, **{section: replace(sub, **{name: v})})
    return pipeline


def row_from_report(r: dict) -> dict:
    """The must-hold figures of one report.json (demo or reconstruct)."""
    m = r.get("metrics", {})
    med = lambda st, ps: _get(m, st, ps, "median_abs_mm")
    out = {
        "matched": {st: med(st, "matched") for st in ("scaled", "stage1", "refined")},
        "fused": {st: med(st, "fused") for st in ("scaled", "stage1", "refined")},
        "chamfer_mm": [_get(m, "fused_unrefined", "chamfer_mm"), _get(m, "fused", "chamfer_mm")],
        "fscore_5mm": [_get(m, "fused_unrefined", "fscore_5mm"), _get(m, "fused", "fscore_5mm")],
        "coverage_2sigma": _get(r, "uncertainty", "coverage_2sigma"),
        "spearman": _get(r, "uncertainty", "spearman"),
        "within_2px": _get(r, "matching", "within_2px"),
        "prior": _get(r, "refinement", "prior_model"),
        "outlier_share_3d": _get(r, "refinement", "outlier_share_3d"),
        "backend_s": float(sum(r.get("timings_s", {}).get(k, 0.0) for k in BACKEND_STAGES)),
        "calibration_sensor": _get(r, "uncertainty", "sensor_calibration"),
    }
    a, b = out["matched"]["refined"], out["matched"]["scaled"]
    out["matched_ratio"] = a / b if a is not None and b else None
    return out


def run_synthetic(family: str, seed: int, n_views: int, matcher: str, sets) -> dict:
    from mg_factor.demo import DemoConfig, run_demo
    preset = family if family in ("smooth", "pixel_noise") else "smooth"
    fam = None if family in ("smooth", "pixel_noise") else family
    cfg = DemoConfig(seed=seed, n_views=n_views, preset=preset, matcher=matcher, family=fam)
    cfg = replace(cfg, pipeline=_override(cfg.pipeline, sets))
    t0 = time.perf_counter()
    res = run_demo(cfg)
    row = row_from_report(res.report)
    row.update(family=family, seed=seed, wall_s=time.perf_counter() - t0)
    return row


REAL = (("tabletop_box_5", ["tabletop_box", "--views", "5"]),
        ("tabletop_box_8", ["tabletop_box", "--views", "8"]),
        ("graspnet_both", ["graspnet", "--camera", "both", "--view-ids", "16,135"]))


def run_real(data: Path, sets) -> list[dict]:
    rows = []
    exe = Path(sys.executable).with_name("mg-factor")
    for name, args in REAL:
        if not (data / args[0]).exists():
            continue
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [str(exe), "reconstruct", str(data / args[0]), *args[1:], "--out", tmp, "--quiet"]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                print(f"{name}: failed: {p.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                continue
            r = json.loads((Path(tmp) / "report.json").read_text())
        row = row_from_report(r)
        row.update(family=name, seed=0, wall_s=time.perf_counter() - t0)
        rows.append(row)
    return rows


def _f(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def print_rows(rows):
    print("| run | seed | matched scaled/I/II mm | II/scaled | fused scaled/II mm | chamfer unref->ref | "
          "F@5 unref->ref | cov2s | spearman | within2px | 3D outliers | prior sigma@medC | backend s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for x in rows:
        mt, fu = x["matched"], x["fused"]
        pr = x.get("prior") or {}
        bins = pr.get("bins") or []
        sig = np.exp(pr["a"] + pr["b"] * np.log(np.median([b[0] for b in bins]))) if bins else None
        print(f"| {x['family']} | {x['seed']} | {_f(mt['scaled'])}/{_f(mt['stage1'])}/{_f(mt['refined'])} | "
              f"{_f(x['matched_ratio'])} | {_f(fu['scaled'])}/{_f(fu['refined'])} | "
              f"{_f(x['chamfer_mm'][0])}->{_f(x['chamfer_mm'][1])} | {_f(x['fscore_5mm'][0], '{:.3f}')}->"
              f"{_f(x['fscore_5mm'][1], '{:.3f}')} | {_f(x['coverage_2sigma'])} | {_f(x['spearman'])} | "
              f"{_f(x['within_2px'])} | {_f(x.get('outlier_share_3d'), '{:.3f}')} | {_f(sig, '{:.4f}')} | "
              f"{_f(x['backend_s'])} |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="*", default=list(FAMILIES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--matcher", default="dense", choices=("dense", "ground_truth"))
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rows = []
    for fam in a.families:
        for s in a.seeds:
            rows.append(run_synthetic(fam, s, a.views, a.matcher, a.sets))
            print_rows(rows[-1:])
    if a.real:
        real = run_real(Path(a.data), a.sets)
        print_rows(real)
        rows += real
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1, default=float))
    print_rows(rows)
    return rows


if __name__ == "__main__":
    main()
