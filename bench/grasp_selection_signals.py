"""Which uncertainty signal predicts grasp failure, and what each selection rule does to grasp AP.

    python bench/grasp_selection_signals.py --out DIR [--seeds 0 1 2] [--families smooth pixel_noise ...]
                                            [--views 5]

Per family and seed: the AB cloud of ``mg-factor demo`` (triangulated scale + refinement) on its grasp surface
(``grasp_surface``: plus the dense depth's object pixels), its antipodal grasps
(``mg_factor.evaluation.grasp_ap.cloud_grasps``) and every grasp's GraspNet score on the exact meshes (not
only the evaluated top 50). Per grasp signals: the worse finger's contact-patch sigma and the
closing-region point count (``filter_grasps``), the sigma-weighted support n_eff
(``mg_factor.grasping.selection.effective_support``). Printed and written to DIR/selection_signals.{json,md}:

* AUC per family: the probability that a failing grasp (score -1 at mu = 1.2) has the larger contact sigma,
  the smaller point count, the smaller n_eff (0.5 = no information);
* AP / precision@10 of the AB grasps under each rule, through ``SceneGraspEvaluator.evaluate``.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mg_factor.config import PipelineConfig
from mg_factor.datasets.synthetic import make_tabletop_scene
from mg_factor.demo import DemoConfig, run_demo
from mg_factor.evaluation.grasp_ap import GraspBenchConfig, cloud_grasps, grasp_surface
from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator, grasp_score
from mg_factor.grasping.selection import SigmaRankConfig, effective_support, rank_by_sigma
from mg_factor.grasps import GraspFilterConfig, filter_grasps
from mg_factor.io.atomic import write_json

RULES = {
    "as generated": lambda g, c: g,
    "ranked by support (default)": lambda g, c: rank_by_sigma(g, c),
    "ranked by point count (sigma ignored)": lambda g, c: rank_by_sigma(g, _no_sigma(c)),
    "ranked by contact sigma 3 mm (former)": lambda g, c: rank_by_sigma(
        g, c, SigmaRankConfig(support_ref_points=1e-9, contact_sigma_ref_m=0.003)),
    "filter, default": lambda g, c: filter_grasps(g, c).kept,
    "filter, contact sigma <= 5 mm (former)": lambda g, c: filter_grasps(g, c, GraspFilterConfig(
        max_contact_sigma_m=0.005)).kept,
    "filter, contact sigma <= 20 mm": lambda g, c: filter_grasps(g, c, GraspFilterConfig(
        max_contact_sigma_m=0.02)).kept,
}


def _no_sigma(cloud):
    return replace(cloud, sigma=np.zeros_like(cloud.sigma))


def _demo_config(family: str, seed: int, n_views: int) -> DemoConfig:
    pipeline = replace(PipelineConfig(), scale_source="triangulation")
    if family in ("smooth", "pixel_noise"):
        return DemoConfig(seed=seed, n_views=n_views, preset=family, pipeline=pipeline)
    return DemoConfig(seed=seed, n_views=n_views, family=family, pipeline=pipeline)


def auc(x: np.ndarray, fail: np.ndarray) -> float | None:
    """P(x of a failing grasp > x of a succeeding one), ties count half; None (JSON null) without both kinds."""
    ok = np.isfinite(x)
    a, b = x[ok & fail], x[ok & ~fail]
    if len(a) == 0 or len(b) == 0:
        return None
    return float(np.mean((a[:, None] > b[None]) + 0.5 * (a[:, None] == b[None])))


def scene_rows(family: str, seed: int, n_views: int, config: GraspBenchConfig) -> dict:
    syn = make_tabletop_scene(seed, replace(DemoConfig().scene, n_views=n_views))
    ev = SceneGraspEvaluator(syn.object_meshes, config.evaluation)
    res = run_demo(_demo_config(family, seed, n_views))
    cloud = grasp_surface(res.cloud, syn.scene, res.depth_refined, config)    # what the grasps were made on
    g = cloud_grasps(cloud, syn.scene, config, res.depth_refined).grasps
    # every grasp's own score (the evaluator's assignment, collision / empty test and force closure)
    gc = g.copy()
    gc[:, 1] = np.clip(gc[:, 1], 0, ev.config.gripper.max_width)
    obj = ev.seg[ev.tree.query(gc[:, 13:16])[1]] if len(g) else np.zeros(0, int)
    score = np.full(len(g), -1.0)
    for i in range(len(g)):
        if not ev.collision_and_empty(gc[i], int(obj[i]))[0]:
            score[i] = grasp_score(ev.sdf(int(obj[i])), gc[i], ev.config.friction_coefs)
    fr = filter_grasps(g, cloud, GraspFilterConfig(min_points=0))
    signals = {"contact_sigma": np.fmax(fr.contact_sigma_m[:, 0], fr.contact_sigma_m[:, 1]),   # worse finger
               "n_points": fr.n_points.astype(float), "n_eff": effective_support(g, cloud)}
    rules = {}
    for name, fn in RULES.items():
        r = ev.evaluate(fn(g, cloud))
        rules[name] = [r["ap"], r["precision_at_10"]]
    return {"family": family, "seed": seed, "fail": (score <= 0).tolist(),
            "signals": {k: v.tolist() for k, v in signals.items()}, "rules": rules}


def summarise(rows: list) -> dict:
    out = {}
    for fam in dict.fromkeys(r["family"] for r in rows):
        rr = [r for r in rows if r["family"] == fam]
        fail = np.concatenate([np.asarray(r["fail"], bool) for r in rr])
        sig = {k: np.concatenate([np.asarray(r["signals"][k], float) for r in rr]) for k in rr[0]["signals"]}
        out[fam] = {"n_grasps": int(len(fail)), "n_fail": int(fail.sum()),
                    "auc_contact_sigma": auc(sig["contact_sigma"], fail),
                    "auc_few_points": auc(-sig["n_points"], fail), "auc_low_n_eff": auc(-sig["n_eff"], fail),
                    "rules": {k: np.mean([r["rules"][k] for r in rr], axis=0).tolist() for k in RULES},
                    "n_scenes": len(rr)}
    return out


def markdown(summary: dict) -> str:
    L = ["# Grasp selection signals (AB cloud)", "", "| family | grasps (failing) | AUC contact sigma | "
         "AUC few points | AUC low n_eff |", "|---|---|---|---|---|"]
    for f, s in summary.items():
        a = {k: "n/a" if s[k] is None else f"{s[k]:.2f}" for k in ("auc_contact_sigma", "auc_few_points", "auc_low_n_eff")}
        L.append(f"| {f} | {s['n_grasps']} ({s['n_fail']}) | {a['auc_contact_sigma']} | {a['auc_few_points']} | "
                 f"{a['auc_low_n_eff']} |")
    L += ["", "AP / precision@10 (percent, mean over seeds):", "", "| rule | " + " | ".join(summary) + " |",
          "|---|" + "---|" * len(summary)]
    for k in RULES:
        L.append(f"| {k} | " + " | ".join(f"{s['rules'][k][0]:.1f} / {s['rules'][k][1]:.1f}"
                                         for s in summary.values()) + " |")
    return "\n".join(L) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--families", nargs="+", default=["smooth", "pixel_noise", "flat_descriptors", "heavy_tail",
                                                       "warp_bias", "edge_bleed", "weak_conf", "mixed"])
    ap.add_argument("--views", type=int, default=5)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config, rows = GraspBenchConfig(), []
    for fam in a.families:
        for seed in a.seeds:
            t = time.perf_counter()
            rows.append(scene_rows(fam, seed, a.views, config))
            summary = summarise(rows)
            write_json(out / "selection_signals.json", {"summary": summary, "scenes": rows})
            (out / "selection_signals.md").write_text(markdown(summary))
            print(f"{fam} seed {seed}: {len(rows[-1]['fail'])} grasps ({time.perf_counter() - t:.0f} s)", flush=True)
    print(markdown(summary))
    return summary


if __name__ == "__main__":
    main()
