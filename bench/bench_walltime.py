"""Wall-time goals that used to be asserted inside unit tests (where a loaded machine made them flaky and a
fast one made them meaningless), measured here as medians with the goal beside each figure:

    python bench/bench_walltime.py --out DIR [--reps 3]

* ``scene_render``: ``make_tabletop_scene(0)`` (5 views, 512x288); goal < 10 s (about 1 s on 2 idle cores).
* ``pose_refinement``: refinement with pose priors (1 deg / 10 mm, the noisy-pose unit test's setting) on
  the 5-view 256x144 demo, against the same refinement with fixed poses timed in the same run; goal < 20 s.
* ``reconstruct_graspnet`` / ``reconstruct_tabletop_box``: ``mg-factor reconstruct`` on the sample real
  captures when ``../shared/data`` is present; goals total < 30 s / < 60 s, tabletop refinement < 10 s.

Writes DIR/walltime.json and prints it; ``goal_met`` flags each figure (nothing is asserted: the numbers
depend on the machine and its load, which the report records as the 1-minute load average).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _median_s(fn, reps: int) -> float:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return float(np.median(out))


def scene_render(reps: int) -> dict:
    from mg_factor.datasets.synthetic import make_tabletop_scene

    s = _median_s(lambda: make_tabletop_scene(0), reps)
    return {"median_s": s, "goal_s": 10.0, "goal_met": s < 10.0}


def pose_refinement(reps: int) -> dict:
    import math

    from mg_factor.demo import DemoConfig, run_demo

    base = DemoConfig(seed=0, n_views=5)
    base = replace(base, scene=replace(base.scene, width=256, height=144))
    free = replace(base, pipeline=replace(base.pipeline, refine=replace(
        base.pipeline.refine, pose_sigma=(math.radians(1.0), 0.01))))
    t_fixed = [run_demo(base).report["timings_s"]["refinement"] for _ in range(reps)]
    t_free = [run_demo(free).report["timings_s"]["refinement"] for _ in range(reps)]
    s = float(np.median(t_free))
    return {"median_s": s, "fixed_poses_median_s": float(np.median(t_fixed)),
            "ratio_to_fixed_poses": s / float(np.median(t_fixed)), "goal_s": 20.0, "goal_met": s < 20.0}


def reconstruct_capture(name: str, args: list, goal_total_s: float, goal_refinement_s=None) -> dict:
    from mg_factor.cli import main

    root = DATA / name
    if not root.is_dir():
        return {"skipped": f"{root} not found"}
    with tempfile.TemporaryDirectory() as tmp:
        rc = main(["reconstruct", str(root), "--out", str(Path(tmp) / "out"), "--quiet", *args])
        rep = json.loads((Path(tmp) / "out" / "report.json").read_text()) if rc == 0 else {}
    if rc != 0:
        return {"failed": f"exit status {rc}"}
    t = rep["timings_s"]
    out = {"total_s": t["total"], "refinement_s": t.get("refinement"), "goal_total_s": goal_total_s,
           "goal_met": t["total"] < goal_total_s}
    if goal_refinement_s is not None:
        out["goal_refinement_s"] = goal_refinement_s
        out["goal_met"] = out["goal_met"] and t.get("refinement", np.inf) < goal_refinement_s
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    from mg_factor.io.atomic import write_json

    res = {"load_avg_1min": os.getloadavg()[0], "cpu_count": os.cpu_count(),
           "scene_render": scene_render(a.reps), "pose_refinement": pose_refinement(a.reps),
           "reconstruct_graspnet": reconstruct_capture("graspnet", ["--camera", "both", "--view-ids", "16,135"], 30.0),
           "reconstruct_tabletop_box": reconstruct_capture("tabletop_box", ["--views", "5", "--seed", "0"], 60.0, 10.0)}
    Path(a.out).mkdir(parents=True, exist_ok=True)
    write_json(Path(a.out) / "walltime.json", res)
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
