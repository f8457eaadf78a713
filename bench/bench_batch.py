"""Many scenes and output writing (issue 13), every ratio against a baseline timed in the same run.

1. ``write``: writing all outputs of the 5-view demo (clouds, depth npz, report) with the defaults, vs the
   previous behaviour (deflated npz + the two matplotlib figures), median of ``--reps``.
2. ``throughput``: scenes per hour of ``mg-factor batch`` (embedded LocalCluster, one worker per core) vs a plain
   loop of single commands (``mg-factor demo`` / ``mg-factor reconstruct``), both as subprocesses, so each
   pays its own process start-up; for the synthetic demo scene and for tabletop_box (5 views).
3. ``memory``: per-worker peak RSS of a 20-scene synthetic batch on 2 workers vs a 1-scene batch.

``python bench/bench_batch.py --out DIR [--only write throughput memory] [--scenes K]`` -> DIR/bench_batch.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TABLETOP = REPO.parent / "shared" / "data" / "tabletop_box"
MG_FACTOR = str(Path(sys.executable).with_name("mg-factor"))


def bench_write(reps: int) -> dict:
    from mg_factor.demo import DemoConfig, run_demo
    from mg_factor.io.outputs import OutputConfig, write_result_folder

    res = run_demo(DemoConfig())  # the 5-view demo
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in (("default", OutputConfig()), ("previous", OutputConfig(plots=True, compress=True))):
            ts = []
            for k in range(reps):
                t = time.perf_counter()
                write_result_folder(res, Path(tmp) / f"{name}{k}", cfg)
                ts.append(time.perf_counter() - t)
            size = sum(p.stat().st_size for p in (Path(tmp) / f"{name}0").rglob("*") if p.is_file())
            out[name] = {"median_s": statistics.median(ts), "all_s": ts, "bytes": size}
    out["speedup"] = out["previous"]["median_s"] / out["default"]["median_s"]
    out["goal_s"] = 1.0
    out["meets_goal"] = out["default"]["median_s"] <= 1.0
    return out


def _run(cmd) -> float:
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode not in (0,):
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return time.perf_counter() - t


def bench_throughput(n_scenes: int, workers: int, cases=("synthetic", "tabletop_box")) -> dict:
    """Scenes per hour, loop of single commands vs one batch command, same scenes, same machine, same run."""
    out = {}
    for case in cases:
        if case == "tabletop_box" and not TABLETOP.is_dir():
            out[case] = {"skipped": f"{TABLETOP} not present"}
            continue
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            if case == "synthetic":
                single = [[MG_FACTOR, "demo", "--seed", str(s), "--out", str(tmp / f"loop{s}"), "--quiet"]
                          for s in range(n_scenes)]
                source = f"synthetic:{n_scenes}"
            else:
                single = [[MG_FACTOR, "reconstruct", str(TABLETOP), "--views", "5", "--out", str(tmp / f"loop{s}"),
                           "--quiet"] for s in range(n_scenes)]
                source = str(tmp / "list.txt")
                (tmp / "list.txt").write_text("\n".join([str(TABLETOP)] * n_scenes) + "\n")
            loop_s = sum(_run(c) for c in single)
            batch_cmd = [MG_FACTOR, "batch", source, "--out", str(tmp / "batch"), "--views", "5", "--quiet",
                         "--workers", str(workers)]
            batch_s = _run(batch_cmd)
            summary = json.loads((tmp / "batch" / "summary.json").read_text())
            noop_s = _run(batch_cmd)  # everything up to date: must not start a cluster
            out[case] = {"n_scenes": n_scenes, "workers": workers, "loop_s": loop_s, "batch_s": batch_s,
                         "loop_scenes_per_hour": n_scenes / loop_s * 3600,
                         "batch_scenes_per_hour": n_scenes / batch_s * 3600,
                         "ratio": loop_s / batch_s, "goal_ratio": 1.6, "n_ok": summary["n_ok"],
                         "rerun_noop_s": noop_s}
    return out


def bench_memory(n_scenes: int = 20, workers: int = 2, size=(512, 288), n_views: int = 5) -> dict:
    from mg_factor.apps.batch import BatchConfig, ExecutorConfig, parse_source, run_batch

    cfg = BatchConfig(n_views=n_views, synthetic_size=tuple(size))

    ex1 = ExecutorConfig(n_workers=1, dashboard_address=":0", progress=False)
    exn = ExecutorConfig(n_workers=workers, dashboard_address=":0", progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        one = run_batch(parse_source("synthetic:1"), Path(tmp) / "one", cfg, ex1)
        many = run_batch(parse_source(f"synthetic:{n_scenes}"), Path(tmp) / "many", cfg, exn)
    single = one["scenes"][0]["worker_peak_rss_mb"]
    per_worker: dict = {}
    for r in many["scenes"]:
        if r["worker_pid"] is not None:
            per_worker.setdefault(str(r["worker_pid"]), []).append(r["worker_peak_rss_mb"])
    peaks = {w: max(v) for w, v in per_worker.items()}
    return {"single_scene_peak_rss_mb": single, "n_scenes": n_scenes, "workers": workers, "size": list(size),
            "n_views": n_views,
            "per_worker_peak_rss_mb": peaks, "per_worker_peak_after_each_task_mb": per_worker,
            "ratio_max_worker_vs_single": max(peaks.values()) / single, "goal_ratio": 1.2,
            "n_ok": many["n_ok"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write DIR/bench_batch.json")
    ap.add_argument("--only", nargs="+", default=["write", "throughput", "memory"],
                    choices=["write", "throughput", "memory"])
    ap.add_argument("--reps", type=int, default=5, help="write: repetitions (median)")
    ap.add_argument("--scenes", type=int, default=6, help="throughput: scenes per case (default 6)")
    ap.add_argument("--memory-scenes", type=int, default=20, help="memory: scenes of the long batch (default 20)")
    ap.add_argument("--cases", nargs="+", default=["synthetic", "tabletop_box"], choices=["synthetic", "tabletop_box"],
                    help="throughput: which scenes (default both)")
    ap.add_argument("--memory-size", default="512x288", help="memory: synthetic WxH (default 512x288)")
    ap.add_argument("--memory-views", type=int, default=5, help="memory: views per scene (default 5)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="batch workers (default: cores)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 reps, 2 scenes, 4-scene memory batch")
    a = ap.parse_args(argv)
    if a.quick:
        a.reps, a.scenes, a.memory_scenes = 2, 2, 4
    report = {"cpu_count": os.cpu_count()}
    for section in a.only:  # in the order given; each is written as soon as it is measured
        if section == "write":
            report["write"] = bench_write(a.reps)
        elif section == "throughput":
            report["throughput"] = bench_throughput(a.scenes, a.workers, tuple(a.cases))
        else:
            w, h = (int(x) for x in a.memory_size.split("x"))
            report["memory"] = bench_memory(a.memory_scenes, min(2, a.workers), (w, h), a.memory_views)
        if a.out:
            from mg_factor.io.atomic import write_json

            Path(a.out).mkdir(parents=True, exist_ok=True)
            write_json(Path(a.out) / "bench_batch.json", report)
    print(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()
