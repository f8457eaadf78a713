"""The fusion's optional free-space test (``FuseConfig.free_space_tol_m``) on synthetic scenes.

    python bench/measure_free_space.py --out DIR [--seeds 0 1 2] [--families smooth pixel_noise ...]
                                       [--tol-mm 5]

Per family and seed, one demo run (5 views) with the test off; its refined (AB) and unrefined (A) depth
are then fused again with the test on, from the same masks, so the two clouds of each cell differ in the
test alone. Every cloud is scored against the exact ground truth: Chamfer, F-score @ 5 mm, completeness
@ 5 mm, the median true error of the points along their rays, 2-sigma coverage and Spearman(sigma, error)
(AB only). Writes DIR/free_space.json (per scene, after each one) and DIR/free_space.md (means per family).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from measure_grasps import demo_config  # noqa: E402

from mg_factor.demo import run_demo  # noqa: E402
from mg_factor.frontends.simulator import FAMILIES  # noqa: E402
from mg_factor.evaluation.cloud_metrics import evaluate_fused, point_errors_along_ray, sigma_calibration  # noqa: E402
from mg_factor.fuse import fuse  # noqa: E402
from mg_factor.io.atomic import atomic_write, write_json  # noqa: E402

def _metrics(cloud, scene, with_sigma: bool) -> dict:
    m = evaluate_fused(cloud, scene)
    e = point_errors_along_ray(cloud, scene)
    out = {k: float(m[k]) for k in ("chamfer_mm", "fscore_5mm", "completeness_5mm", "precision_5mm")}
    out |= {"n_points": len(cloud), "median_point_error_mm": float(np.nanmedian(e) * 1000)}
    if with_sigma:
        cal = sigma_calibration(cloud, scene) or {}
        out |= {"coverage_2sigma": cal.get("coverage_2sigma"), "spearman": cal.get("spearman")}
    return out


def scene_row(family: str, seed: int, tol_m: float) -> dict:
    cfg = demo_config(family, seed, 5)
    r = run_demo(cfg)
    fcfg = replace(cfg.pipeline.fuse, free_space_tol_m=tol_m)
    row = {"family": family, "seed": seed}
    cells = (("AB", r.scene_refined, r.depth_refined, r.cloud), ("A", r.scene, r.depth_scaled, r.cloud_unrefined))
    for cell, scene_in, depth, cloud_off in cells:
        cloud_on = fuse(scene_in, depth, r.matches, fcfg, r.segmentation)
        row[cell] = {"off": _metrics(cloud_off, r.scene, cell == "AB"), "on": _metrics(cloud_on, r.scene, cell == "AB")}
    return row


def table(rows: list) -> str:
    def mean(rs, cell, state, key):
        v = [x[cell][state][key] for x in rs if x[cell][state].get(key) is not None]
        return float(np.mean(v)) if v else float("nan")

    lines = ["| family | Chamfer mm off -> on | F-score @ 5 mm | completeness @ 5 mm | median point error mm | "
             "points dropped | 2-sigma coverage | Spearman | A: Chamfer, F-score on |", "|---" * 9 + "|"]
    fams = list(dict.fromkeys(x["family"] for x in rows))
    for f in fams + ["mean"]:
        rs = [x for x in rows if f == "mean" or x["family"] == f]
        drop = np.mean([1 - x["AB"]["on"]["n_points"] / x["AB"]["off"]["n_points"] for x in rs])
        cells = [f"{mean(rs, 'AB', 'off', k):{fmt}} -> {mean(rs, 'AB', 'on', k):{fmt}}" for k, fmt in
                 (("chamfer_mm", ".2f"), ("fscore_5mm", ".3f"), ("completeness_5mm", ".3f"),
                  ("median_point_error_mm", ".2f"))]
        cells.append(f"{100 * drop:.1f} %")
        cells += [f"{mean(rs, 'AB', 'off', k):{fmt}} -> {mean(rs, 'AB', 'on', k):{fmt}}" for k, fmt in
                  (("coverage_2sigma", ".3f"), ("spearman", ".2f"))]
        cells.append(f"{mean(rs, 'A', 'on', 'chamfer_mm'):.2f}, {mean(rs, 'A', 'on', 'fscore_5mm'):.3f}")
        lines.append(f"| {f} ({len(rs)}) | " + " | ".join(cells) + " |")
    better = sum(x["AB"]["on"]["chamfer_mm"] < x["AB"]["off"]["chamfer_mm"] for x in rows)
    f_ok = sum(x["AB"]["on"]["fscore_5mm"] >= x["AB"]["off"]["fscore_5mm"] for x in rows)
    lines.append(f"\nChamfer lower with the test on {better} of {len(rows)} scenes; F-score not lower on {f_ok}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--families", nargs="+", default=list(FAMILIES))
    ap.add_argument("--tol-mm", type=float, default=5.0)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for fam in a.families:
        for seed in a.seeds:
            t0 = time.perf_counter()
            rows.append(scene_row(fam, seed, a.tol_mm / 1000.0))
            ab = rows[-1]["AB"]
            print(f"{fam} seed {seed}: Chamfer {ab['off']['chamfer_mm']:.2f} -> {ab['on']['chamfer_mm']:.2f} mm, "
                  f"F {ab['off']['fscore_5mm']:.3f} -> {ab['on']['fscore_5mm']:.3f}  ({time.perf_counter() - t0:.0f}s)",
                  flush=True)
            write_json(out / "free_space.json", {"tol_mm": a.tol_mm, "scenes": rows})
    md = table(rows)
    with atomic_write(out / "free_space.md", "w") as f:
        f.write(md)
    print(md)
    return {"scenes": rows}


if __name__ == "__main__":
    main()
