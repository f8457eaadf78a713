"""Grasp generation and GraspNet-style evaluation speed on one 5-view synthetic scene (demo seed 0).

    python bench/bench_grasps.py [--reps 5] [--quick]

Goals (issue 12): generation <= 1.0 s for one 5-view scene, evaluation of 50 grasps <= 2 s on 2 cores.
Reported: medians of wall time and of process CPU time (less sensitive to other load on a shared machine),
and ratios against baselines timed in the same run:

* generation (as ``mg-factor grasps`` runs it: the grasp surface = fused cloud plus the dense depth's object
  pixels, depth obstacles, outlier removal, normals, pairs, collision checks, NMS) vs one Open3D normal
  estimation of the whole fused cloud (radius 1 cm, 30 neighbours), and vs generation on the fused cloud
  alone (``--surface fused``);
* evaluation (lazy SDF nodes) vs the same evaluation on eagerly computed full 100^3 SDF grids of the evaluated
  objects (what a precomputed dex-net SDF costs), timed once.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _timed(fn, reps: int):
    wall, cpu, out = [], [], None
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu)), out


def main(argv=None) -> dict:
    import open3d as o3d

    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig, run_demo
    from mg_factor.evaluation.grasp_ap import GraspBenchConfig, cloud_grasps, grasp_surface
    from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    reps = 2 if a.quick else a.reps
    res = run_demo(DemoConfig(seed=0))
    syn = make_tabletop_scene(0)
    cloud = res.cloud

    def normals():
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=30))

    n_wall, n_cpu, _ = _timed(normals, reps)
    depth = res.depth_refined
    g_wall, g_cpu, gs = _timed(lambda: cloud_grasps(grasp_surface(cloud, syn.scene, depth), syn.scene, depth=depth),
                               reps)
    fused = GraspBenchConfig(surface="fused")
    f_wall, _, _ = _timed(lambda: cloud_grasps(cloud, syn.scene, fused, depth), reps)
    grasps = gs.grasps

    def evaluate(eager: bool):
        ev = SceneGraspEvaluator(syn.object_meshes)
        if eager:
            for k in np.unique(r_lazy["object_index"]):
                s = ev.sdf(k)
                idx = np.stack(np.unravel_index(np.arange(np.prod(s.dims)), tuple(s.dims)), 1)
                s._nodes(idx)
        return ev.evaluate(grasps)

    r_lazy = SceneGraspEvaluator(syn.object_meshes).evaluate(grasps)
    e_wall, e_cpu, r = _timed(lambda: evaluate(False), reps)
    b_wall, b_cpu, rb = _timed(lambda: evaluate(True), 1)
    assert np.array_equal(r["scores"], rb["scores"])  # lazy and eager grids give the same scores
    report = {
        "n_points": len(cloud), "n_grasps": int(len(grasps)), "n_evaluated": int(len(r["scores"])),
        "generation_s_median": g_wall, "generation_cpu_s_median": g_cpu,
        "generation_goal_s": 1.0, "generation_vs_open3d_normals": g_wall / n_wall,
        "generation_fused_only_s_median": f_wall, "generation_vs_fused_only": g_wall / f_wall,
        "evaluation_s_median": e_wall, "evaluation_cpu_s_median": e_cpu, "evaluation_goal_s": 2.0,
        "evaluation_eager_sdf_s_median": b_wall, "evaluation_speedup_vs_eager_sdf": b_wall / e_wall,
        "ap": r["ap"],
    }
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
