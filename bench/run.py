"""All benchmarks in one run: ``python bench/run.py --out DIR`` (also ``mg-factor bench --out DIR``).

1. ``bench_refine``: the whole backend per view count against issue 11's goals, refinement vs naive GTSAM
   CustomFactors / SciPy, correspondence scaling, marginal variances vs per-key ``gtsam.Marginals``
   -> DIR/bench.json + plots;
2. ``bench_matching``: torch dense matcher vs a float64 NumPy version of the same algorithm;
   ``bench_grasps``: antipodal grasp generation and GraspNet-style evaluation of 50 grasps (issue 12 goals);
3. the whole demo pipeline, median per-stage wall time over ``--reps`` runs (the paper's runtime table);
4. ``bench_batch``: output writing, batch vs loop-of-commands throughput, per-worker memory (issue 13 goals).
Everything lands in DIR/bench.json (written atomically); ratios are against baselines timed in this run.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_grasps  # noqa: E402
import bench_batch  # noqa: E402
import bench_frontend  # noqa: E402
import bench_matching  # noqa: E402
import bench_refine  # noqa: E402


def pipeline_stage_medians(reps: int, seed: int = 0) -> dict:
    from mg_factor.demo import DemoConfig, run_demo

    runs = [run_demo(DemoConfig(seed=seed)).report["timings_s"] for _ in range(reps)]
    keys = sorted(set().union(*runs))
    return {k: float(np.median([r[k] for r in runs if k in r])) for k in keys}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--reps", type=int, default=5, help="repetitions per timing (medians reported)")
    ap.add_argument("--quick", action="store_true", help="smoke run: fewer repetitions and view counts")
    a = ap.parse_args(argv)
    out = Path(a.out)
    reps = 2 if a.quick else a.reps
    bench_refine.main(["--out", str(out), "--reps", str(reps)] + (["--quick"] if a.quick else []))
    report = json.loads((out / "bench.json").read_text())
    report["matching"] = bench_matching.main(["--runs", str(max(3, reps))])
    report["grasps"] = bench_grasps.main(["--reps", str(reps)])
    report["pipeline_stage_medians_s"] = pipeline_stage_medians(max(1, reps // 2 if a.quick else reps))
    report["batch"] = bench_batch.main(["--reps", str(reps)] + (["--quick"] if a.quick else []))
    report["frontend"] = bench_frontend.main(["--views", "5"] if a.quick else [])  # mvs beside SGBM, 640x480
    from mg_factor.io.atomic import write_json

    write_json(out / "bench.json", report)
    headline = {k: report[k] for k in ("refine_s_median", "ratio_vs_naive_gtsam", "ratio_vs_scipy",
                                       "ratio_vs_no_chord_steps", "variances_s",
                                       "ratio_vs_perkey_marginals")}
    headline["backend_s_median"] = {k: v["backend_s_median"] for k, v in report["backend"].items()}
    headline["correspondence_growth_exponent"] = report["correspondence_growth_exponent"]
    headline["matching_s_median"] = report["matching"]["torch_median_s"]
    headline["matching_speedup_vs_numpy"] = report["matching"]["speedup_vs_numpy"]
    headline["scale_recovery_s_median"] = report["pipeline_stage_medians_s"].get("scale_recovery")
    headline["write_outputs_s_median"] = report["batch"]["write"]["default"]["median_s"]
    headline["batch_vs_loop_ratio"] = {k: v.get("ratio") for k, v in report["batch"]["throughput"].items()}
    headline["batch_worker_rss_ratio"] = report["batch"]["memory"]["ratio_max_worker_vs_single"]
    headline.update({k: report["grasps"][k] for k in ("generation_s_median", "evaluation_s_median")})
    print(json.dumps(headline, indent=2))
    return report


if __name__ == "__main__":
    main()
