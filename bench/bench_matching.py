"""Benchmark: dense matching of 5 views (20 ordered pairs) at 512x288 on a synthetic tabletop scene.

Times ``mg_factor.frontends.matching.match_predictions`` (torch, float32, vectorised over pixels and pairs)
against a naive float64 numpy implementation of the same algorithm, measured in the same run, and scores
both against ground-truth correspondences (exact depth + poses).

    python bench/bench_matching.py [--seed 0] [--runs 7] [--threads 1] [--device cpu]

``--threads`` is ``MatchingConfig.num_threads`` (default 1, the library default); the run also times 2
threads for comparison. Both are medians of ``--runs`` runs in this process after a warm-up run.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from mg_factor.datasets.synthetic import make_tabletop_scene
from mg_factor.frontends import matching as mt
from mg_factor.frontends.simulator import all_ordered_pairs, simulate_predictions
from mg_factor.types import Correspondences, sample_bilinear


# --------------------------------------------------------------------------- naive float64 numpy reference
def _np_unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _np_window_argmax(table, h, w, d_q, c, radius, subpixel=False):
    r = np.arange(-radius, radius + 1)
    n = len(r)
    S = np.empty((len(c), n, n))
    c = np.stack([np.clip(c[:, 0], radius, w - 1 - radius), np.clip(c[:, 1], radius, h - 1 - radius)], 1)
    for a, dv in enumerate(r):  # one candidate offset at a time: the naive loop
        for b, du in enumerate(r):
            S[:, a, b] = np.einsum("md,md->m", table[c[:, 1] + dv, c[:, 0] + du], d_q)
    k = S.reshape(len(c), -1).argmax(1)
    kv, ku = k // n, k % n
    best = np.stack([c[:, 0] + r[ku], c[:, 1] + r[kv]], 1)
    if not subpixel:
        return best
    m = np.arange(len(c))
    offs = []
    for pos, (dm, dp) in ((ku, ((0, -1), (0, 1))), (kv, ((-1, 0), (1, 0)))):
        inner = (pos > 0) & (pos < n - 1)
        s0 = S[m, kv, ku]
        sm = S[m, np.clip(kv + dm[0], 0, n - 1), np.clip(ku + dm[1], 0, n - 1)]
        sp = S[m, np.clip(kv + dp[0], 0, n - 1), np.clip(ku + dp[1], 0, n - 1)]
        curv = sm - 2 * s0 + sp
        with np.errstate(divide="ignore", invalid="ignore"):
            o = np.where(inner & (curv < -1e-9), 0.5 * (sm - sp) / np.minimum(curv, -1e-9), 0.0)
        offs.append(np.clip(o, -0.5, 0.5))
    return best, np.stack(offs, 1)


def _np_match_pair(pr, cfg: mt.MatchingConfig) -> Correspondences:
    H, W = pr.hw
    X_ii, X_ij = pr.X_ii.astype(np.float64), pr.X_ij.astype(np.float64)
    o = cfg.stride_px // 2
    gv, gu = np.mgrid[o:H:cfg.stride_px, o:W:cfg.stride_px]
    gu, gv = gu.ravel(), gv.ravel()
    Xq = X_ij[gv, gu]
    q = _np_unit(Xq)
    # pinhole fit of X_ii (least squares u = fx x/z + cx) -> initial guess
    vv, uu = np.mgrid[0:H:8, 0:W:8]
    Xs = X_ii[::8, ::8]
    fu = np.polyfit((Xs[..., 0] / Xs[..., 2]).ravel(), uu.ravel(), 1)
    fv = np.polyfit((Xs[..., 1] / Xs[..., 2]).ravel(), vv.ravel(), 1)
    z = Xq[:, 2]
    zc = np.maximum(z, 1e-9)
    p = np.stack([fu[0] * Xq[:, 0] / zc + fu[1], fv[0] * Xq[:, 1] / zc + fv[1]], 1)
    rays = _np_unit(X_ii)
    Gu, Gv = np.gradient(rays, axis=1), np.gradient(rays, axis=0)
    lo, hi = np.zeros(2), np.array([W - 1.0, H - 1.0])
    p = np.clip(p, lo, hi)

    def cost_at(pp):
        return np.sum((sample_bilinear(rays, pp) - q) ** 2, axis=1)
    cost = cost_at(p)
    lam = np.full(len(p), cfg.lm_lambda)
    for _ in range(cfg.lm_iters):
        res = sample_bilinear(rays, p) - q
        Ju, Jv = sample_bilinear(Gu, p), sample_bilinear(Gv, p)
        a, b, c = (Ju * Ju).sum(1), (Ju * Jv).sum(1), (Jv * Jv).sum(1)
        g1, g2 = (Ju * res).sum(1), (Jv * res).sum(1)
        a_, c_ = a * (1 + lam), c * (1 + lam)
        det = np.maximum(a_ * c_ - b * b, 1e-30)
        p_new = np.clip(p + np.stack([-(c_ * g1 - b * g2) / det, -(a_ * g2 - b * g1) / det], 1), lo, hi)
        cost_new = cost_at(p_new)
        ok = cost_new < cost
        p[ok], cost[ok] = p_new[ok], cost_new[ok]
        lam = np.clip(np.where(ok, lam * 0.1, lam * 10), 1e-8, 1e8)
    bp = cfg.border_px
    valid = (z > 0) & (np.sqrt(cost) < cfg.max_ray_residual) & (p[:, 0] >= bp) & (p[:, 0] <= W - 1 - bp) \
        & (p[:, 1] >= bp) & (p[:, 1] <= H - 1 - bp)
    valid &= np.linalg.norm(sample_bilinear(X_ii, p) - Xq, axis=1) <= cfg.max_dist_rel * np.abs(z)
    uv_i = p.copy()
    n = np.nonzero(valid)[0]
    D_i, D_j = pr.D_ii.astype(np.float64), pr.D_ij.astype(np.float64)
    pi = np.rint(p[n]).astype(int)
    pint = pi.copy()
    xj = np.stack([gu[n], gv[n]], 1)
    sub = np.zeros(pi.shape)
    windows = mt.refine_windows(cfg, (H, W))
    for k, (radius, f) in enumerate(windows):
        lo_ = (f - 1) // 2
        if f == 1:
            if cfg.subpixel_fit and all(ff > 1 for _, ff in windows[k + 1:]):
                pi, sub = _np_window_argmax(D_i, H, W, D_j[xj[:, 1], xj[:, 0]], pi, radius, subpixel=True)
            else:
                pi = _np_window_argmax(D_i, H, W, D_j[xj[:, 1], xj[:, 0]], pi, radius)
            continue
        sub = np.zeros(pi.shape)
        h, w = H // f, W // f
        P = _np_unit(D_i[:h * f, :w * f].reshape(h, f, w, f, -1).mean(axis=(1, 3)))
        blk = [D_j[np.clip(xj[:, 1] + b_ - lo_, 0, H - 1), np.clip(xj[:, 0] + a_ - lo_, 0, W - 1)]
               for a_ in range(f) for b_ in range(f)]
        d_q = _np_unit(np.mean(blk, axis=0))
        cell = np.floor_divide(pi + lo_, f)
        pi = _np_window_argmax(P, h, w, d_q, cell, radius) * f + lo_
    if windows:
        keep_sub = np.all(pi == pint, axis=1) if cfg.keep_subpixel else np.zeros(len(n), bool)
        uv_i[n] = np.where(keep_sub[:, None], p[n], pi + sub)
        valid &= (uv_i[:, 0] >= bp) & (uv_i[:, 0] <= W - 1 - bp) & (uv_i[:, 1] >= bp) & (uv_i[:, 1] <= H - 1 - bp)
    ui = np.clip(np.rint(uv_i).astype(int), 0, [W - 1, H - 1])
    if cfg.min_descriptor_score > -1:  # same descriptor validity check as the torch matcher
        valid &= np.sum(D_i[ui[:, 1], ui[:, 0]] * D_j[gv, gu], axis=1) >= cfg.min_descriptor_score
    Q = np.sqrt(pr.Q_ii[ui[:, 1], ui[:, 0]].astype(np.float64) * pr.Q_ij[gv, gu])
    k = valid & (Q > cfg.tau_Q)
    return Correspondences(pr.i, pr.j, uv_i[k], np.stack([gu, gv], 1)[k].astype(np.float64), Q[k])


# --------------------------------------------------------------------------- benchmark
def _timed(fn, runs):
    ts, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), ts, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=7, help="timed runs of the torch matcher (median reported)")
    ap.add_argument("--baseline-runs", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="MatchingConfig.num_threads (default: %(default)s)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    scene = make_tabletop_scene(args.seed).scene
    preds = simulate_predictions(scene, all_ordered_pairs(len(scene)), seed=args.seed)
    cfg = mt.MatchingConfig(device=args.device, num_threads=args.threads)
    mt.match_predictions(preds, cfg)  # warm-up (allocator, lazy init, CUDA context)

    def run_torch(c=cfg):
        out = mt.match_predictions(preds, c)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return out
    t_torch, ts, corrs = _timed(run_torch, args.runs)
    t2 = None
    if args.device == "cpu" and args.threads != 2:
        t2, _, _ = _timed(lambda: run_torch(mt.MatchingConfig(num_threads=2)), args.runs)
    t_np, _, corrs_np = _timed(lambda: [_np_match_pair(p, cfg) for p in preds], args.baseline_runs)

    acc = mt.matching_accuracy(corrs, scene)
    acc_np = mt.matching_accuracy(corrs_np, scene)
    # Agreement of the two implementations on the pixels both kept.
    agree = []
    for a, b in zip(corrs, corrs_np):
        ka = {tuple(x): y for x, y in zip(a.uv_j.astype(int).tolist(), a.uv_i)}
        for x, y in zip(b.uv_j.astype(int).tolist(), b.uv_i):
            if tuple(x) in ka:
                agree.append(np.linalg.norm(ka[tuple(x)] - y) <= 0.5)
    report = {
        "scene": scene.name, "views": len(scene), "pairs": len(preds), "resolution": f"{scene.hw[1]}x{scene.hw[0]}",
        "device": args.device, "threads": args.threads,
        "torch_median_s": round(t_torch, 4), "torch_runs_s": [round(t, 4) for t in ts],
        "torch_2_threads_median_s": None if t2 is None else round(t2, 4),
        "numpy_float64_s": round(t_np, 4), "speedup_vs_numpy": round(t_np / t_torch, 2),
        "matching": {k: round(v, 4) for k, v in acc.items()},
        "matching_numpy": {k: round(v, 4) for k, v in acc_np.items()},
        "agreement_within_0.5px": round(float(np.mean(agree)), 4) if agree else None,
    }
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
