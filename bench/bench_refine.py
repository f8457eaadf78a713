"""Benchmark of the two-stage refinement and of the marginal variances (issues 3 and 4).

    python bench/bench_refine.py --out DIR [--seed 0] [--reps 5] [--views 2,3,5,7,9] [--quick]

Writes DIR/bench.json and DIR/refine_time_vs_views.png. Everything runs on the default synthetic scene
(``mg-factor demo`` defaults: 5 views, smooth preset) unless noted:
* refine_s_median: Stage I + II wall time, default config (per-pixel), median over --reps runs;
  per-mode medians in ``modes``;
* ratio_vs_naive_gtsam: the same Stage I objective as gtsam.CustomFactors optimised by
  LevenbergMarquardtOptimizer (capped at 2 iterations), on a random subset of correspondences (the naive
  path is too slow for the full graph), divided by our path on the same subset, per iteration;
* ratio_vs_scipy: the full default refinement with SciPy SuperLU as the linear solver (same objective,
  same iterations) over ours;
* views: refine time for 2, 3, 5, 7, 9 views; correspondences: time for 25 / 50 / 100 % of the matches;
* variances_s and ratio_vs_perkey_marginals: all depth-variable variances (one GTSAM elimination +
  selected inversion) vs gtsam.Marginals.marginalCovariance per scalar key, timed on 30 keys and
  extrapolated to all variables.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _scene(seed, n_views, preset="smooth"):
    from mg_factor.demo import DemoConfig, run_demo
    res = run_demo(DemoConfig(seed=seed, n_views=n_views, preset=preset))
    return res.scene, res.depth_scaled, res.matches


def _time(fn, reps):
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); out = fn(); ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def _naive_vs_ours(scene, depth, matches, n_sub=2000, seed=0):
    import gtsam
    from mg_factor.factors import solver as fs
    from mg_factor.factors.consistency import Endpoint, make_stage1_factor
    from mg_factor.refine import RefineConfig, build_graph
    rng = np.random.default_rng(seed)
    subs = []
    total = sum(len(m) for m in matches)
    for m in matches:
        k = max(1, int(round(len(m) * n_sub / total)))
        subs.append(m.subset(rng.choice(len(m), min(k, len(m)), replace=False)))
    cfg = RefineConfig()
    g, _ = build_graph(scene, depth, subs, cfg)
    V, o = g.vars, g.obs
    nfg, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in range(V.n_vars):
        vals.insert(k, np.array([V.theta0[k]]))
    # the naive path shares our variables (pixel-centre depth); offsets are folded into the endpoint rays' z
    for k in range(len(o)):
        a = Endpoint(o.ray_a[k], T_world_cam=scene.views[o.view_a[k]].T_world_cam)
        b = Endpoint(o.ray_b[k], T_world_cam=scene.views[o.view_b[k]].T_world_cam)
        nfg.add(make_stage1_factor(int(V.var_a[k]), int(V.var_b[k]), a, b, float(o.q[k]), cfg.delta_3d_m))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(2)
    t = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(nfg, vals, params)
    opt.optimize()
    naive_s = time.perf_counter() - t
    naive_it = max(opt.iterations(), 1)
    t = time.perf_counter()
    _, _, rep = fs.levenberg_marquardt(g, 1, V.theta0, g.poses0, fs.LMSettings(2), V.component)
    ours_s = time.perf_counter() - t
    return {"n_correspondences": len(o), "n_variables": int(V.n_vars), "naive_s": naive_s, "naive_iterations": naive_it,
            "ours_s": ours_s, "ours_iterations": rep.iterations,
            "ratio_per_iteration": (naive_s / naive_it) / (ours_s / max(rep.iterations, 1))}


def _perkey_baseline(result, n_keys=30):
    import gtsam

    from mg_factor.uncertainty import _information_graph
    g = result.graph
    g1 = type(g)(g.scene, g.obs, g.vars, g.delta_3d, g.delta_2d, g.pose_sigma, g.prior_sigma, key_dim=1)
    gfg, layout, _, _, _ = _information_graph(g1, result.theta, list(result.T_world_cam_refined), 1e-12)
    t = time.perf_counter()
    marg = gtsam.Marginals(gfg, gfg.optimize())
    build = time.perf_counter() - t
    keys = np.random.default_rng(0).choice(layout.n_keys, n_keys, replace=False)
    t = time.perf_counter()
    for k in keys:
        marg.marginalCovariance(int(k))
    per_key = (time.perf_counter() - t) / n_keys
    return {"marginals_build_s": build, "per_key_s": per_key, "n_keys_timed": n_keys,
            "extrapolated_all_s": build + per_key * g.vars.n_vars}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--views", default="2,3,5,7,9")
    ap.add_argument("--quick", action="store_true", help="fewer reps and views (smoke run)")
    a = ap.parse_args(argv)
    from mg_factor.io.atomic import atomic_write
    from mg_factor.refine import RefineConfig, refine_depths
    from mg_factor.uncertainty import depth_sigmas
    out = Path(a.out); out.mkdir(parents=True, exist_ok=True)
    reps = 2 if a.quick else a.reps
    views = [2, 3, 5] if a.quick else [int(v) for v in a.views.split(",")]
    scene, depth, matches = _scene(a.seed, 5)
    report = {"scene": {"seed": a.seed, "n_views": 5, "n_correspondences": int(sum(len(m) for m in matches))}}
    modes = {}
    for mode in ("pixel", "superpixel"):
        t, res = _time(lambda: refine_depths(scene, depth, matches, RefineConfig(mode=mode)), reps)
        modes[mode] = {"refine_s_median": t, "iterations": res.stats["iterations"],
                       "timings_s": res.stats["timings_s"], "n_variables": res.stats["n_variables"]}
        if mode == "pixel":
            default_res = res
        print(f"{mode}: {t:.3f} s", file=sys.stderr)
    report["modes"] = modes
    report["refine_s_median"] = modes["pixel"]["refine_s_median"]
    t_scipy, _ = _time(lambda: refine_depths(scene, depth, matches, RefineConfig(solver="scipy")), max(1, reps // 2))
    report["scipy_s_median"] = t_scipy
    report["ratio_vs_scipy"] = t_scipy / report["refine_s_median"]
    naive = _naive_vs_ours(scene, depth, matches, 1000 if a.quick else 2000)
    report["naive_gtsam"] = naive
    report["ratio_vs_naive_gtsam"] = naive["ratio_per_iteration"]
    tv, u = _time(lambda: depth_sigmas(default_res), reps)
    report["variances_s"] = tv
    base = _perkey_baseline(default_res)
    report["perkey_marginals"] = base
    report["ratio_vs_perkey_marginals"] = base["extrapolated_all_s"] / tv
    corr = {}
    rng = np.random.default_rng(0)
    for share in (0.25, 0.5, 1.0):
        sub = [m.subset(rng.random(len(m)) < share) for m in matches]
        t, _ = _time(lambda: refine_depths(scene, depth, sub, RefineConfig()), max(1, reps // 2))
        corr[str(share)] = {"n_correspondences": int(sum(len(m) for m in sub)), "refine_s": t}
    report["correspondences"] = corr
    vt = {}
    for n in views:
        sc, dz, mt = (scene, depth, matches) if n == 5 else _scene(a.seed, n)
        t, res = _time(lambda: refine_depths(sc, dz, mt, RefineConfig()), max(1, reps // 2))
        vt[str(n)] = {"refine_s": t, "n_correspondences": int(sum(len(m) for m in mt)),
                      "n_variables": res.stats["n_variables"]}
        print(f"{n} views: {t:.3f} s", file=sys.stderr)
    report["views"] = vt
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ns = [int(k) for k in vt]
    ax.plot(ns, [vt[str(n)]["refine_s"] for n in ns], "o-", label="per-pixel (default)")
    ax.axhline(1.34, color="gray", ls="--", label="paper, RTX 4090 (1.34 s)")
    ax.set_xlabel("views"); ax.set_ylabel("Stage I + II wall time (s)"); ax.legend(); fig.tight_layout()
    with atomic_write(out / "refine_time_vs_views.png") as f:
        fig.savefig(f, format="png", dpi=120)
    report["plot"] = "refine_time_vs_views.png"
    with atomic_write(out / "bench.json", "w") as f:
        json.dump(report, f, indent=2, default=float)
    print(json.dumps({k: report[k] for k in ("refine_s_median", "ratio_vs_naive_gtsam", "ratio_vs_scipy",
                                             "variances_s", "ratio_vs_perkey_marginals")}, indent=2))


if __name__ == "__main__":
    main()
