"""Benchmark of the backend: scale recovery, refinement, marginal variances and fusion (issues 3, 4, 11).

    python bench/bench_refine.py --out DIR [--seed 0] [--reps 5] [--views 2,3,5,7,9] [--quick]

Writes DIR/bench.json, DIR/backend_time_vs_views.png and DIR/backend_time_vs_correspondences.png. Every
scene is the default synthetic one (``mg-factor demo`` defaults: smooth preset, 512x288) with the given
number of views; its front end (simulated predictions and the dense matcher) runs once per view count, and
the backend stages are timed on those same inputs:
* backend: ``run_pipeline`` per view count, median over --reps runs (fewer for counts without a goal) of
  each stage of ``report.json`` ``timings_s`` and of their sum (scale recovery + refinement + uncertainty
  + fusion; the marginals run on a second thread during the refinement's last part, and ``uncertainty``
  is the wall time after the refinement, so the sum is the backend's wall time), with issue 11's goals (5 views <= 0.6 s, 9 views <= 2.0 s) and whether they are met; one
  untimed run first (``first_run_s``: it also loads the compiled loops);
* refine_s_median / modes: refinement wall time of the 5-view scene (per-pixel default, superpixel);
* ratio_vs_scipy: the same refinement with SciPy as the linear solver (``RefineConfig.solver='scipy'``:
  SuperLU for the data-only and uncoupled systems, SciPy's dense Cholesky for the coupled graph's node system; the same
  objective, steps and iterations) over ours, whole refinement and linear solves, runs interleaved;
* ratio_vs_no_chord_steps: the same refinement with every coupled LM step linearised and factored anew
  (``RefineConfig.chord_steps=False``) over ours, runs interleaved with the SciPy ones, with the Stage I
  iterations and chord steps of each;
* ratio_vs_naive_gtsam: the data-only Stage I objective as gtsam.CustomFactors optimised by
  LevenbergMarquardtOptimizer (capped at 2 iterations) on a random subset of correspondences (the naive
  path is too slow for the full graph), over our path on the same subset, per iteration;
* correspondences: refinement + variances for 25 / 50 / 100 % of the matches, and the growth exponent
  (slope of log time against log correspondences; at most 1 is at most linear);
* variances_s and ratio_vs_perkey_marginals: all depth-variable variances vs
  gtsam.Marginals.marginalCovariance per scalar key of the uncoupled graph, timed on 30 keys and
  extrapolated to all variables.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


BACKEND_STAGES = ("scale_recovery", "refinement", "uncertainty", "fusion")
BACKEND_GOALS_S = {5: 0.6, 9: 2.0}
"""Issue 11's wall-time goals for the whole backend, per view count (2 cores)."""


def _frontend(seed, n_views, preset="smooth"):
    """(scene, predictions, matches) of the default demo scene with ``n_views`` views."""
    from dataclasses import replace

    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig, demo_simulator, synthetic_frontend
    cfg = DemoConfig(seed=seed, n_views=n_views, preset=preset)
    scene = make_tabletop_scene(seed, replace(cfg.scene, n_views=n_views)).scene
    _, sim = demo_simulator(cfg)
    preds, matches = synthetic_frontend(scene, sim, seed, cfg.matcher, cfg.pipeline.aggregate.tau_q)
    return scene, preds, matches


def backend_timing(inputs, reps: int):
    """Median wall time per backend stage and of their sum over ``reps`` pipeline runs on ``inputs``, and
    the last run's ``PipelineResult`` (its scaled depth and matches feed the refinement-only timings)."""
    from mg_factor.pipeline import PipelineConfig, run_pipeline
    scene, preds, matches = inputs
    runs = []
    for _ in range(reps):
        res = run_pipeline(scene, preds, matches, PipelineConfig())
        t = res.report["timings_s"]
        runs.append({k: float(t.get(k, 0.0)) for k in BACKEND_STAGES})
    out = {k: float(np.median([r[k] for r in runs])) for k in BACKEND_STAGES}
    out["backend_s_median"] = float(np.median([sum(r.values()) for r in runs]))
    out["backend_s_runs"] = [sum(r.values()) for r in runs]
    out["n_correspondences"] = int(sum(len(m) for m in matches))
    out["n_variables"] = int(res.report["refinement"]["n_variables"])
    goal = BACKEND_GOALS_S.get(len(scene))
    if goal is not None:
        out["goal_s"], out["goal_met"] = goal, out["backend_s_median"] <= goal
    return out, res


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


def _growth_exponent(n, t) -> float:
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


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
    views = [2, 3, 5] if a.quick else sorted({int(v) for v in a.views.split(",")} | {5})
    report = {"load_avg_1min": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    backend, result5 = {}, None
    for n in views:
        t = time.perf_counter()
        inp = _frontend(a.seed, n)
        print(f"{n} views: front end {time.perf_counter() - t:.1f} s (not timed below)", file=sys.stderr)
        if n == views[0]:
            # the first backend run of a process loads the compiled loops from Numba's cache (about 0.5 s, once
            # per process; a few seconds to compile after installing): reported, not counted in the medians
            report["first_run_s"] = backend_timing(inp, 1)[0]["backend_s_median"]
        backend[str(n)], res = backend_timing(inp, reps if n in BACKEND_GOALS_S else max(1, reps // 2))
        print(f"{n} views: backend {backend[str(n)]['backend_s_median']:.2f} s", file=sys.stderr)
        if n == 5:
            result5 = res
    report["backend"] = backend
    scene, depth, matches = result5.scene, result5.depth_scaled, result5.matches
    report["scene"] = {"seed": a.seed, "n_views": 5, "n_correspondences": int(sum(len(m) for m in matches))}
    modes = {}
    for mode in ("pixel", "superpixel"):
        t, res = _time(lambda: refine_depths(scene, depth, matches, RefineConfig(mode=mode)), max(1, reps // 2))
        modes[mode] = {"refine_s_median": t, "iterations": res.stats["iterations"],
                       "timings_s": res.stats["timings_s"], "n_variables": res.stats["n_variables"]}
        if mode == "pixel":
            default_res = res
        print(f"{mode}: {t:.3f} s", file=sys.stderr)
    report["modes"] = modes
    report["refine_s_median"] = modes["pixel"]["refine_s_median"]
    configs = {"gtsam": RefineConfig(), "scipy": RefineConfig(solver="scipy"),
               "no_chord_steps": RefineConfig(chord_steps=False)}
    runs, iters = {k: [] for k in configs}, {}
    for _ in range(max(1, reps // 2)):                   # interleaved: all see the same machine load
        for name, cfg in configs.items():
            t = time.perf_counter()
            res = refine_depths(scene, depth, matches, cfg)
            runs[name].append((time.perf_counter() - t, res.stats["timings_s"]["linear_solve"]))
            st = res.stats["stage1"]
            iters[name] = {"iterations": st["iterations"], "chord_steps": st["chord_steps"]}
    med = {k: np.median(np.array(v), axis=0) for k, v in runs.items()}
    report["scipy"] = {k: {"refine_s_median": float(med[k][0]), "linear_solve_s_median": float(med[k][1])}
                       for k in ("gtsam", "scipy")}
    report["scipy_s_median"] = float(med["scipy"][0])
    report["ratio_vs_scipy"] = float(med["scipy"][0] / med["gtsam"][0])
    report["ratio_vs_scipy_linear_solve"] = float(med["scipy"][1] / med["gtsam"][1])
    report["no_chord_steps"] = {k: {"refine_s_median": float(med[k][0]), **iters[k]}
                                for k in ("gtsam", "no_chord_steps")}
    report["ratio_vs_no_chord_steps"] = float(med["no_chord_steps"][0] / med["gtsam"][0])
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

        def backend_part():
            r = refine_depths(scene, depth, sub, RefineConfig())
            depth_sigmas(r)
        t, _ = _time(backend_part, max(1, reps // 2))
        corr[str(share)] = {"n_correspondences": int(sum(len(m) for m in sub)), "refine_and_variances_s": t}
    report["correspondences"] = corr
    report["correspondence_growth_exponent"] = _growth_exponent(
        [c["n_correspondences"] for c in corr.values()], [c["refine_and_variances_s"] for c in corr.values()])
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ns = [int(k) for k in backend]
    bottom = np.zeros(len(ns))
    for st in BACKEND_STAGES:
        h = np.array([backend[str(n)][st] for n in ns])
        ax.bar(ns, h, bottom=bottom, label=st)
        bottom += h
    for n, g in BACKEND_GOALS_S.items():
        ax.plot([n - 0.4, n + 0.4], [g, g], "k-", lw=2)
    ax.plot([], [], "k-", lw=2, label="goal (issue 11)")
    ax.set_xlabel("views"); ax.set_ylabel("backend wall time, median (s)"); ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_write(out / "backend_time_vs_views.png") as f:
        fig.savefig(f, format="png", dpi=120)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    nc = np.array([c["n_correspondences"] for c in corr.values()])
    tc = np.array([c["refine_and_variances_s"] for c in corr.values()])
    ax.loglog(nc, tc, "o-", label=f"measured (slope {report['correspondence_growth_exponent']:.2f})")
    ax.loglog(nc, tc[-1] * nc / nc[-1], "k--", label="linear")
    ax.set_xlabel("correspondences"); ax.set_ylabel("refinement + variances (s)"); ax.legend()
    fig.tight_layout()
    with atomic_write(out / "backend_time_vs_correspondences.png") as f:
        fig.savefig(f, format="png", dpi=120)
    report["plots"] = ["backend_time_vs_views.png", "backend_time_vs_correspondences.png"]
    with atomic_write(out / "bench.json", "w") as f:
        json.dump(report, f, indent=2, default=float)
    print(json.dumps({"backend_s_median": {k: v["backend_s_median"] for k, v in backend.items()},
                      **{k: report[k] for k in ("refine_s_median", "ratio_vs_naive_gtsam", "ratio_vs_scipy",
                                                "ratio_vs_no_chord_steps",
                                                "ratio_vs_scipy_linear_solve", "variances_s",
                                                "ratio_vs_perkey_marginals", "correspondence_growth_exponent")}},
                     indent=2))


if __name__ == "__main__":
    main()
