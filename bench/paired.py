"""Paired backend timing of this checkout against another one (e.g. a worktree of the previous change set).

    python bench/paired.py --other PATH [--views 9] [--pairs 10] [--seed 0]

The machines this runs on drift by up to 2x within an hour, so two benchmark runs one after the other do not
resolve a 10-30 % change. Here two worker processes, one importing this checkout's ``mg_factor`` and one the
other checkout's (``PYTHONPATH=PATH``), each build the demo scene's front end (smooth preset, 512x288,
``--views`` views) and run ``run_pipeline`` once untimed; then they run one ``run_pipeline`` each in turn,
the order flipped every round, and report the backend time (scale recovery + refinement + uncertainty +
fusion of ``report.json`` ``timings_s``, as ``bench/bench_refine.py`` sums it). Printed: the median and range
of each, and the median and range of the paired ratios other / this (above 1: this checkout is faster).

The other checkout must import its own ``mg_factor.factors`` and ``mg_factor.datasets`` (this repository maps
them from ``factors/`` and ``datasets/`` at install time), e.g. a worktree with two links:

    git worktree add /tmp/prev COMMIT
    ln -s ../factors /tmp/prev/mg_factor/factors && ln -s ../datasets /tmp/prev/mg_factor/datasets

Each worker reports where those packages came from, and a worker that imported another checkout's is refused
(the editable install would otherwise supply this checkout's ``factors`` to the other one silently).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

STAGES = ("scale_recovery", "refinement", "uncertainty", "fusion")


def worker(n_views: int, seed: int) -> None:
    """Build the front end, warm up, then time one pipeline per line read from stdin."""
    from dataclasses import replace

    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig, demo_simulator, synthetic_frontend
    from mg_factor.pipeline import PipelineConfig, run_pipeline
    cfg = DemoConfig(seed=seed, n_views=n_views)
    scene = make_tabletop_scene(seed, replace(cfg.scene, n_views=n_views)).scene
    _, sim = demo_simulator(cfg)
    preds, matches = synthetic_frontend(scene, sim, seed, cfg.matcher, cfg.pipeline.aggregate.tau_q)

    def once() -> float:
        t = run_pipeline(scene, preds, matches, PipelineConfig()).report["timings_s"]
        return sum(float(t.get(k, 0.0)) for k in STAGES)
    once()
    import mg_factor.datasets
    import mg_factor.factors
    roots = {Path(m.__file__).resolve().parents[1] for m in (mg_factor, mg_factor.factors, mg_factor.datasets)}
    print("ready", *sorted(map(str, roots)), flush=True)
    for _ in sys.stdin:
        print(f"{once():.6f}", flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", required=True, help="root of the other checkout (its mg_factor is imported)")
    ap.add_argument("--views", type=int, default=9)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        worker(a.views, a.seed)
        return {}
    other = Path(a.other).resolve()
    if not (other / "mg_factor" / "__init__.py").is_file():
        raise SystemExit(f"paired.py: --other {other} holds no mg_factor package")
    here = Path(__file__).resolve().parents[1]
    procs = {}
    for name, root in (("this", here), ("other", other)):
        env = dict(os.environ, PYTHONPATH=str(root))
        procs[name] = subprocess.Popen([sys.executable, __file__, "--worker", "--other", str(other), "--views",
                                        str(a.views), "--seed", str(a.seed)], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, text=True, cwd=str(root), env=env)
    for name, p in procs.items():
        line = p.stdout.readline().split()
        if not line or line[0] != "ready":
            raise SystemExit(f"paired.py: the {name} worker did not start (got {' '.join(line)!r})")
        root = here if name == "this" else other
        if {Path(r) for r in line[1:]} != {root}:
            raise SystemExit(f"paired.py: the {name} worker imported mg_factor from {line[1:]}, not from {root} "
                             "(link its factors/ and datasets/ into its mg_factor/, see the docstring)")
    times = {name: [] for name in procs}
    for k in range(a.pairs):
        for name in (("this", "other") if k % 2 == 0 else ("other", "this")):
            procs[name].stdin.write("go\n")
            procs[name].stdin.flush()
            times[name].append(float(procs[name].stdout.readline()))
        print(f"pair {k + 1}/{a.pairs}: this {times['this'][-1]:.3f} s, other {times['other'][-1]:.3f} s",
              file=sys.stderr)
    for p in procs.values():
        p.stdin.close()
        p.wait()
    ratio = np.array(times["other"]) / np.array(times["this"])
    out = {"views": a.views, "pairs": a.pairs,
           **{f"{name}_s_median": float(np.median(v)) for name, v in times.items()},
           **{f"{name}_s_range": [float(min(v)), float(max(v))] for name, v in times.items()},
           "ratio_other_over_this_median": float(np.median(ratio)),
           "ratio_range": [float(ratio.min()), float(ratio.max())]}
    print(f"{a.views} views, {a.pairs} pairs: this {out['this_s_median']:.3f} s "
          f"({out['this_s_range'][0]:.3f}-{out['this_s_range'][1]:.3f}), other {out['other_s_median']:.3f} s "
          f"({out['other_s_range'][0]:.3f}-{out['other_s_range'][1]:.3f}); paired other/this "
          f"{out['ratio_other_over_this_median']:.3f}x ({out['ratio_range'][0]:.3f}-{out['ratio_range'][1]:.3f})")
    return out


if __name__ == "__main__":
    main()
