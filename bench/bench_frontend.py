"""Front-end wall time on a real capture: the multi-view stereo front end beside rectified SGBM, same run.

``python bench/bench_frontend.py [--views 5 8] [--long-side 640] [--reps 3] [--stereo-reps 1] [--device cpu]``:
tabletop_box (../shared/data) at 640x480 by default, coverage-sampled views (seed 0, as ``mg-factor
reconstruct``). Reports the median seconds of each front end per view count (all runs listed), their ratio,
the MVS time against the goals of issue 15 (5 views <= 8 s, 8 views <= 15 s on 2 cores), and the MVS front
end's depth against the sensor depth (median error and share of pixels with a verified depth), so a speed-up
that costs accuracy shows in the same table. SGBM, minutes per run, is timed ``--stereo-reps`` times.
Skips with a reason when the capture is absent.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tabletop_box"


def _depth_quality(scene, depth) -> dict:
    med, frac = [], []
    for v, d in zip(scene.views, depth):
        m = (d > 0) & (v.depth > 0)
        frac.append(float((d > 0).mean()))
        if m.any():
            med.append(float(np.median(np.abs(d[m] - v.depth[m])) * 1000))
    return {"median_error_mm": float(np.median(med)) if med else None, "depth_fraction": float(np.mean(frac))}


GOALS_S = {5: 8.0, 8: 15.0}
"""Issue 15's front-end wall-time goals at 640x480 on 2 cores, seconds per view count."""


def bench(views=(5, 8), long_side: int = 640, reps: int = 3, device: str = "cpu", stereo: bool = True,
          stereo_reps: int = 1) -> dict:
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.frontends.mvs import MVSConfig, run_mvs_frontend
    from mg_factor.frontends.stereo import StereoConfig, stereo_predictions

    if not DATA.is_dir():
        return {"skipped": f"{DATA} is absent"}
    loader = open_capture(str(DATA), "auto", "realsense", LoaderConfig(long_side_px=long_side))
    out = {"capture": str(DATA), "device": device, "runs": []}
    for n in views:
        scene = loader.load(choose_view_ids(loader, None, n, 0))
        row = {"n_views": n, "hw": list(scene.hw)}
        t_mvs, res = [], None
        for _ in range(reps):
            t = time.perf_counter()
            res = run_mvs_frontend(scene, MVSConfig(device=device))
            t_mvs.append(time.perf_counter() - t)
        row["mvs_s"] = float(np.median(t_mvs))
        row["mvs_runs_s"] = [round(x, 3) for x in t_mvs]
        if n in GOALS_S:
            row["mvs_goal_s"] = GOALS_S[n]
            row["mvs_goal_met"] = bool(row["mvs_s"] <= GOALS_S[n])
        row["mvs_stages_s"] = res.seconds
        row["mvs_depth"] = _depth_quality(scene, res.depth)
        if stereo:
            t_st = []
            for _ in range(stereo_reps):
                t = time.perf_counter()
                stereo_predictions(scene, config=StereoConfig())
                t_st.append(time.perf_counter() - t)
            row["stereo_s"] = float(np.median(t_st))
            row["stereo_over_mvs"] = row["stereo_s"] / row["mvs_s"]
        out["runs"].append(row)
        print(json.dumps(row), flush=True)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[5, 8], help="view counts (default: 5 8)")
    ap.add_argument("--long-side", type=int, default=640, help="working long side, px (default: 640 = 640x480)")
    ap.add_argument("--reps", type=int, default=3, help="MVS repetitions per view count, median reported (default 3)")
    ap.add_argument("--stereo-reps", type=int, default=1, help="SGBM repetitions per view count (default 1: minutes each)")
    ap.add_argument("--device", default="cpu", help="mvs torch device (default cpu)")
    ap.add_argument("--no-stereo", action="store_true", help="skip the SGBM baseline (it takes minutes)")
    a = ap.parse_args(argv)
    return bench(tuple(a.views), a.long_side, a.reps, a.device, not a.no_stereo, a.stereo_reps)


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
