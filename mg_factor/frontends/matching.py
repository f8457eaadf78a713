"""Dense two-view matching from MASt3R-style predictions (paper §III-B, "following MASt3R-SLAM").

For an ordered pair (i, j) both pointmaps live in camera i's frame, so every pixel x_j of image j has a ray
``normalize(X_ij(x_j))`` that can be looked up in the *ray image* ``r_i(p) = normalize(X_ii(p))`` of image i:

1. **Projective matching.** Find the continuous pixel p of image i minimising ``|r_i(p) - ray_j|^2`` by
   per-pixel Levenberg-Marquardt on bilinearly interpolated rays and their image gradients (central
   differences, also interpolated). Rays do not depend on depth, so the ray image is smooth across depth
   edges and the solve converges in a few iterations from a pinhole fit of ``X_ii`` (initial guess).
2. **3D validity.** Keep p only if ``|X_ii(p) - X_ij(x_j)| <= max_dist_rel * z_ij``: rejects occluded and
   out-of-overlap pixels, whose ray hits another surface in image i.
3. **Descriptor refinement.** Move p to the argmax of ``D_ij(x_j) . D_ii(q)`` over a (2r+1)^2 window
   around it, coarse to fine: windows of shrinking dilation (at 512x288: +-6 px in steps of 2 on 2x2-averaged
   descriptors, then +-2 px at full resolution with a parabolic sub-pixel fit of the peak); the argmax
   replaces the projective location only when its similarity beats the projective location's by
   ``refine_margin`` (flat descriptors: the argmax is noise); keep the match only when the similarity at
   the final location is at least ``min_descriptor_score`` (a low peak is no match).
4. **Confidence.** ``Q = sqrt(Q_ii(x_i) Q_ij(x_j))`` (paper eq. 3); keep ``Q > tau_Q``.

Everything is vectorised over all query pixels and over several pairs at once in torch (CPU or CUDA).
Query pixels of image j are taken on a grid with step ``stride_px``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from mg_factor.errors import InputError
from mg_factor.types import Correspondences, PairPrediction, Scene, backproject, invert_rigid, project, transform


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class MatchingConfig:
    """Dense matching settings.

    Attributes:
        tau_Q: keep matches with confidence Q = sqrt(Q_ii Q_ij) above this (paper: 3.0 synthetic/GraspNet,
            1.0 real robot). Default 3.0.
        stride_px: query pixels of image j on a grid with this step, in pixels (1 = every pixel). Default 4.
        lm_iters: Levenberg-Marquardt iterations of the projective step. Default 4.
        lm_lambda: initial LM damping (relative to the Gauss-Newton diagonal). Default 1e-3.
        max_ray_residual: reject when the converged ray error |r_i(p) - ray_j| exceeds this (radians). Default 0.01.
        max_dist_rel: 3D validity check: reject when |X_ii(p) - X_ij(x_j)| > max_dist_rel * z_ij. Default 0.05.
        refine_windows: descriptor refinement, coarse to fine: (radius r, dilation f) per step, each a
            (2r+1)^2 window with f pixels between samples around the current match, on descriptors
            averaged over f x f blocks when f > 1 (anti-aliased); () disables; None = by resolution:
            ((3, 2), (2, 1)) when the long image side is >= 384 px (+-6 px in steps of 2, then +-2 px at
            full resolution: reach 8 px, 74 descriptor dots), else ((3, 1),) (+-3 px). The reach must cover
            the projective step's error, which scales with resolution. Default None.
        keep_subpixel: when the descriptor argmax is the pixel nearest to the projective solution, keep the
            sub-pixel projective location (exact when pointmaps are; carries their error otherwise). Default False.
        subpixel_fit: otherwise refine the descriptor argmax to sub-pixel precision with a parabola through
            its neighbours' scores (last full-resolution window). Default True.
        border_px: reject matches whose pixel in image i lies closer than this to the border, pixels. Default 1.
        min_descriptor_score: descriptor validity: after refinement keep a match only when the cosine
            similarity D_ij(x_j) . D_ii(x_i) (nearest pixel of x_i, L2-normalised descriptors) is at least
            this; ignored without descriptors; -1 = off. The refinement's argmax is a match only if it is
            similar at all: where the true match lies outside the refinement's reach (projective step pulled
            off by a flying pixel or a misaligned layer of X_ij, near-occlusions the 3D check lets through)
            the argmax is a spurious local peak of low similarity. Measured on the simulator (pixel_noise,
            seed 0): true matches (< 1 px) have median similarity 0.91 (10th percentile 0.79), matches 5+ px
            off 0.45; 0.6 removes 80 % of the matches > 2 px off and 1 % of those within. Default 0.6.
        refine_margin: the descriptor-refined location replaces the projective one only when its cosine
            similarity beats the projective location's by at least this much (unitless); otherwise the
            projective (sub-pixel) location is kept. Where descriptors are locally flat (constant over a
            surface patch, noisy), the window argmax is noise and its similarity is within noise of the
            projective location's: the margin keeps the projective match there, and still takes the
            descriptor step where the projective location is clearly off (similarity 0.45 -> 0.9). 0 =
            always take the argmax (the previous behaviour); measured in ``bench/bench_matching.py``.
            Default 0.05.
        pairs_per_batch: ordered pairs processed together (memory ~ 60 MB per pair at 512x288). Default 10.
        device: torch device, "cpu", "cuda" or "auto" (cuda when available). Default "cpu".
        num_threads: torch CPU threads while matching (restored afterwards; 0 = leave torch's setting).
            The work is memory-bound: on the 2-core target 1 thread is about as fast as 2 and, unlike 2,
            does not slow down 5-10x when other processes compete for the cores. Default 1.
    """

    tau_Q: float = 3.0
    stride_px: int = 4
    lm_iters: int = 4
    lm_lambda: float = 1e-3
    max_ray_residual: float = 0.01
    max_dist_rel: float = 0.05
    refine_windows: Optional[tuple[tuple[int, int], ...]] = None
    keep_subpixel: bool = False
    subpixel_fit: bool = True
    border_px: int = 1
    min_descriptor_score: float = 0.6
    refine_margin: float = 0.05
    pairs_per_batch: int = 10
    device: str = "cpu"
    num_threads: int = 1


def refine_windows(config: MatchingConfig, hw: tuple[int, int]) -> tuple[tuple[int, int], ...]:
    """The descriptor-refinement windows used at image size ``hw`` (resolves ``refine_windows=None``)."""
    if config.refine_windows is not None:
        return tuple(config.refine_windows)
    return ((3, 2), (2, 1)) if max(hw) >= 384 else ((3, 1),)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


# --------------------------------------------------------------------------- helpers
def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _ray_stack(X: torch.Tensor) -> torch.Tensor:
    """B x H x W x 3 pointmaps -> B x 9 x H x W image of unit rays and their d/du, d/dv (central differences)."""
    B, H, W, _ = X.shape
    x = X.permute(0, 3, 1, 2)
    out = torch.empty((B, 9, H, W), dtype=X.dtype, device=X.device)  # channel-first for grid_sample
    r, gu, gv = out[:, 0:3], out[:, 3:6], out[:, 6:9]
    torch.div(x, x.norm(dim=1, keepdim=True).clamp_min(1e-12), out=r)
    torch.sub(r[..., 2:], r[..., :-2], out=gu[..., 1:-1])
    gu[..., 1:-1] *= 0.5
    gu[..., 0] = r[..., 1] - r[..., 0]
    gu[..., -1] = r[..., -1] - r[..., -2]
    torch.sub(r[..., 2:, :], r[..., :-2, :], out=gv[..., 1:-1, :])
    gv[..., 1:-1, :] *= 0.5
    gv[..., 0, :] = r[..., 1, :] - r[..., 0, :]
    gv[..., -1, :] = r[..., -1, :] - r[..., -2, :]
    return out


def _sample(img: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of B x C x H x W ``img`` at B x N x 2 pixels (u, v) -> B x N x C (border clamped)."""
    H, W = img.shape[-2:]
    g = torch.stack([p[..., 0] * (2.0 / (W - 1)) - 1.0, p[..., 1] * (2.0 / (H - 1)) - 1.0], dim=-1)
    out = F.grid_sample(img, g[:, None], mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].transpose(1, 2)


def _pinhole_fit(X: torch.Tensor, step: int = 8) -> torch.Tensor:
    """Least-squares pinhole (fx, cx, fy, cy) per pointmap, u = fx x/z + cx: the LM initial guess."""
    B, H, W, _ = X.shape
    Xs = X[:, ::step, ::step]
    v, u = torch.meshgrid(torch.arange(0, H, step, device=X.device, dtype=X.dtype),
                          torch.arange(0, W, step, device=X.device, dtype=X.dtype), indexing="ij")
    z = Xs[..., 2].clamp_min(1e-9)
    out = []
    for a, c in ((Xs[..., 0] / z, u), (Xs[..., 1] / z, v)):
        a = a.reshape(B, -1)
        c = c.reshape(1, -1).expand(B, -1)
        am, cm = a.mean(1, keepdim=True), c.mean(1, keepdim=True)
        f = ((a - am) * (c - cm)).sum(1) / ((a - am) ** 2).sum(1).clamp_min(1e-12)
        out += [f, cm[:, 0] - f * am[:, 0]]
    return torch.stack(out, dim=1)  # B x 4: fx, cx, fy, cy


def _query_grid(H: int, W: int, stride: int, device) -> torch.Tensor:
    """N x 2 integer pixels (u, v) of image j on a stride grid, offset to the middle of each cell."""
    o = stride // 2
    v, u = torch.meshgrid(torch.arange(o, H, stride, device=device), torch.arange(o, W, stride, device=device),
                          indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=1)


def _lm_rays(rays: torch.Tensor, q: torch.Tensor, p: torch.Tensor, iters: int, lam0: float):
    """Per-pixel LM: minimise |r(p) - q|^2 over p (B x N x 2). Returns p and the final residual norm."""
    H, W = rays.shape[-2:]
    lo = p.new_tensor([0.0, 0.0])
    hi = p.new_tensor([W - 1.0, H - 1.0])
    p = torch.minimum(torch.maximum(p, lo), hi)
    s = _sample(rays, p)
    cost = ((s[..., :3] - q) ** 2).sum(-1)
    lam = torch.full_like(cost, lam0)
    for _ in range(iters):
        res = s[..., :3] - q
        Ju, Jv = s[..., 3:6], s[..., 6:9]
        a = (Ju * Ju).sum(-1)
        b = (Ju * Jv).sum(-1)
        c = (Jv * Jv).sum(-1)
        gu, gv = (Ju * res).sum(-1), (Jv * res).sum(-1)
        a_, c_ = a * (1 + lam), c * (1 + lam)
        det = (a_ * c_ - b * b).clamp_min(1e-30)
        step = torch.stack([-(c_ * gu - b * gv) / det, -(a_ * gv - b * gu) / det], dim=-1)
        p_new = torch.minimum(torch.maximum(p + step, lo), hi)
        s_new = _sample(rays, p_new)
        cost_new = ((s_new[..., :3] - q) ** 2).sum(-1)
        ok = cost_new < cost
        p = torch.where(ok[..., None], p_new, p)
        s = torch.where(ok[..., None], s_new, s)
        cost = torch.where(ok, cost_new, cost)
        lam = torch.where(ok, lam * 0.1, lam * 10.0).clamp(1e-8, 1e8)
    return p, cost.sqrt()


# --------------------------------------------------------------------------- matching
def _to(a: np.ndarray, dev) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(dev)


@torch.no_grad()
def _solve(preds: Sequence[PairPrediction], query: torch.Tensor, config: MatchingConfig, dev):
    """Steps 1-4 for B pairs and B x N integer query pixels (u, v) of image j.

    Returns (uv_i B x N x 2 float, valid B x N bool: projective, 3D and border checks, Q B x N).
    """
    H, W = preds[0].hw
    X_ii = torch.stack([_to(p.X_ii, dev) for p in preds])
    Q_ii = torch.stack([_to(p.Q_ii, dev) for p in preds])
    B = len(preds)
    bidx = torch.arange(B, device=dev)[:, None].expand(query.shape[:2])
    gu, gv = query[..., 0], query[..., 1]
    Xq = torch.stack([_to(p.X_ij, dev) for p in preds])[bidx, gv, gu]  # B x N x 3
    Qq = torch.stack([_to(p.Q_ij, dev) for p in preds])[bidx, gv, gu]
    q = _unit(Xq)

    # 1. projective matching, initialised by projecting with a pinhole fitted to X_ii.
    pin = _pinhole_fit(X_ii)
    z = Xq[..., 2]
    zc = z.clamp_min(1e-9)
    p0 = torch.stack([pin[:, 0:1] * Xq[..., 0] / zc + pin[:, 1:2], pin[:, 2:3] * Xq[..., 1] / zc + pin[:, 3:4]], -1)
    rays = _ray_stack(X_ii)
    p, resid = _lm_rays(rays, q, p0, config.lm_iters, config.lm_lambda)
    bp = float(config.border_px)
    valid = ((z > 0) & (resid < config.max_ray_residual)
             & (p[..., 0] >= bp) & (p[..., 0] <= W - 1 - bp) & (p[..., 1] >= bp) & (p[..., 1] <= H - 1 - bp))

    # 2. 3D validity: the point seen at p in image i must be the point seen at x_j.
    X_at = _sample(X_ii.permute(0, 3, 1, 2), p)
    dist = (X_at - Xq).norm(dim=-1)
    valid &= dist <= config.max_dist_rel * z.abs()

    # 3. descriptor refinement (only where valid, to save work), pair by pair to avoid stacking D maps.
    uv_i = p
    windows = refine_windows(config, (H, W))
    if windows and preds[0].D_ii is not None:
        uv_i = p.clone()
        p_int = p.round().long()
        for b, pr in enumerate(preds):
            n = torch.nonzero(valid[b], as_tuple=True)[0]
            if n.numel() == 0:
                continue
            D_ii = torch.from_numpy(pr.D_ii).to(dev)
            D_ij = torch.from_numpy(pr.D_ij).to(dev)
            ref, sub = _refine(D_ii, D_ij, query[b, n], p_int[b, n], windows, config.subpixel_fit)
            pf = ref.to(p.dtype) + sub
            if config.keep_subpixel:
                same = (ref == p_int[b, n]).all(dim=-1)
                pf = torch.where(same[:, None], p[b, n], pf)
            xq = query[b, n]
            d_q = D_ij[xq[:, 1], xq[:, 0]]

            def _score(loc):
                pn = loc.round().long()
                pn[:, 0].clamp_(0, W - 1)
                pn[:, 1].clamp_(0, H - 1)
                return (D_ii[pn[:, 1], pn[:, 0]] * d_q).sum(-1)
            score = _score(pf)
            if config.refine_margin > 0:
                # take the descriptor step only when it is clearly better than the projective location
                s_proj = _score(p[b, n])
                take = score >= s_proj + config.refine_margin
                pf = torch.where(take[:, None], pf, p[b, n])
                score = torch.where(take, score, s_proj)
            uv_i[b, n] = pf
            if config.min_descriptor_score > -1:
                valid[b, n] &= score >= config.min_descriptor_score
        valid &= ((uv_i[..., 0] >= bp) & (uv_i[..., 0] <= W - 1 - bp)
                  & (uv_i[..., 1] >= bp) & (uv_i[..., 1] <= H - 1 - bp))

    # 4. confidence Q = sqrt(Q_ii(x_i) Q_ij(x_j)), nearest pixel of x_i.
    ui = uv_i.round().long()
    ui_u = ui[..., 0].clamp(0, W - 1)
    ui_v = ui[..., 1].clamp(0, H - 1)
    Q = torch.sqrt(Q_ii[bidx, ui_v, ui_u] * Qq)
    return uv_i, valid, Q


@torch.no_grad()
def _match_batch(preds: Sequence[PairPrediction], config: MatchingConfig, dev) -> list[Correspondences]:
    H, W = preds[0].hw
    grid = _query_grid(H, W, config.stride_px, dev)  # N x 2
    uv_i, valid, Q = _solve(preds, grid[None].expand(len(preds), -1, -1), config, dev)
    keep = valid & (Q > config.tau_Q)
    out = []
    uv_j = grid.to(torch.float64)
    for b, pr in enumerate(preds):
        k = keep[b]
        out.append(Correspondences(pr.i, pr.j, uv_i[b][k].double().cpu().numpy(),
                                   uv_j[k].cpu().numpy(), Q[b][k].double().cpu().numpy()))
    return out


def _window_offsets(radius: int, dilation: int, device) -> torch.Tensor:
    r = torch.arange(-radius, radius + 1, device=device) * dilation
    dv, du = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([du.reshape(-1), dv.reshape(-1)], dim=-1)  # K x 2 (du, dv)


def _pooled(D: torch.Tensor, f: int) -> torch.Tensor:
    """H x W x d descriptors -> (H // f) x (W // f) x d means over f x f blocks, re-normalised."""
    H, W, d = D.shape
    h, w = H // f, W // f
    x = D[:h * f, :w * f].reshape(h, f, w * f * d)  # sums over contiguous runs: fast on CPU
    rows = x[:, 0].clone()
    for a in range(1, f):
        rows += x[:, a]
    x = rows.reshape(h, w, f * d)
    P = x[..., :d].clone()
    for b in range(1, f):
        P += x[..., b * d:(b + 1) * d]
    return _unit(P)


_CHUNK = 512  # queries per descriptor gather in the refinement


def _argmax_window(table: torch.Tensor, h: int, w: int, d_q: torch.Tensor, c: torch.Tensor, radius: int,
                   subpixel: bool = False):
    """Best of the (2r+1)^2 cells around integer cells c (M x 2) of an (h*w) x d table, by dot with d_q.

    Windows are shifted (not cut) to stay inside the image. With ``subpixel`` also returns a float M x 2
    offset in [-0.5, 0.5] from a 1D parabola through the best score and its two neighbours along u and
    along v (0 where the best is on the window's edge).
    """
    n = 2 * radius + 1  # score index k = dv_index * n + du_index
    offs = _window_offsets(radius, 1, c.device)  # K x 2
    cc = torch.stack([c[:, 0].clamp(radius, w - 1 - radius), c[:, 1].clamp(radius, h - 1 - radius)], dim=1)
    idx = (cc[:, 1] * w + cc[:, 0])[:, None] + (offs[:, 1] * w + offs[:, 0])[None]
    score = torch.empty(idx.shape, dtype=table.dtype, device=table.device)
    for a in range(0, len(idx), _CHUNK):  # chunks keep the gathered descriptors in cache (1.6x on CPU)
        torch.matmul(F.embedding(idx[a:a + _CHUNK], table), d_q[a:a + _CHUNK, :, None],
                     out=score[a:a + _CHUNK, :, None])
    best = score.argmax(dim=1)
    out = cc + offs[best]
    if not subpixel:
        return out
    bv, bu = torch.div(best, n, rounding_mode="floor"), best % n
    sub = []
    s0 = score.gather(1, best[:, None])[:, 0]
    for axis_pos, step in ((bu, 1), (bv, n)):
        inner = (axis_pos > 0) & (axis_pos < n - 1)
        sm = score.gather(1, (best - step).clamp(0, n * n - 1)[:, None])[:, 0]
        sp = score.gather(1, (best + step).clamp(0, n * n - 1)[:, None])[:, 0]
        curv = sm - 2 * s0 + sp  # < 0 at a strict maximum
        o = torch.where(inner & (curv < -1e-9), 0.5 * (sm - sp) / curv.clamp(max=-1e-9), torch.zeros_like(s0))
        sub.append(o.clamp(-0.5, 0.5))
    return out, torch.stack(sub, dim=1)


def _refine(D_i: torch.Tensor, D_j: torch.Tensor, x_j: torch.Tensor, p: torch.Tensor,
            windows: Sequence[tuple[int, int]], subpixel: bool):
    """Move integer pixels p (M x 2) of image i to the best descriptor match, window by window.

    ``D_i``, ``D_j``: H x W x d descriptors of images i and j; ``x_j``: M x 2 integer query pixels of j.
    A window (r, f) with f > 1 searches +-r cells of f x f pooled descriptors (a dilated window on
    anti-aliased descriptors, so the fine-scale descriptor content cannot alias into false peaks); the
    query descriptor is the mean over the same f x f block around x_j. f = 1 is a plain full-resolution
    window. Returns the integer pixels and, with ``subpixel``, a parabolic sub-pixel offset from the
    last full-resolution window (zeros otherwise).
    """
    H, W, d = D_i.shape
    offset = torch.zeros(p.shape, dtype=D_i.dtype, device=p.device)
    for k, (radius, f) in enumerate(windows):
        lo = (f - 1) // 2  # block of x_j: [x_j - lo, x_j - lo + f - 1]
        if f == 1:
            d_q = D_j[x_j[:, 1], x_j[:, 0]]
            last = subpixel and all(ff > 1 for _, ff in windows[k + 1:])
            if last:
                p, offset = _argmax_window(D_i.reshape(H * W, d), H, W, d_q, p, radius, subpixel=True)
            else:
                p = _argmax_window(D_i.reshape(H * W, d), H, W, d_q, p, radius)
            continue
        o = torch.arange(f, device=p.device) - lo
        bu = (x_j[:, 0:1] + o.repeat(f)[None]).clamp(0, W - 1)
        bv = (x_j[:, 1:2] + o.repeat_interleave(f)[None]).clamp(0, H - 1)
        d_q = _unit(D_j[bv, bu].mean(dim=1))
        P = _pooled(D_i, f)
        h, w = P.shape[:2]
        c = torch.div(p + lo, f, rounding_mode="floor")  # cell whose block [f c - lo, ...] holds p
        c = _argmax_window(P.reshape(h * w, d), h, w, d_q, c, radius)
        p = c * f + lo
        offset = torch.zeros(p.shape, dtype=D_i.dtype, device=p.device)
    return p, offset


def _check_preds(preds: Sequence[PairPrediction]) -> None:
    if len(preds) == 0:
        raise InputError("dense matching: no pair predictions given")
    hw = preds[0].hw
    for p in preds:
        if p.hw != hw:
            raise InputError(f"dense matching: prediction ({p.i}, {p.j}) is {p.hw}, ({preds[0].i}, {preds[0].j}) "
                             f"is {hw}; all pairs must share one working resolution")
        if min(p.hw) < 4:
            raise InputError(f"dense matching: prediction ({p.i}, {p.j}) is only {p.hw}")
        if (p.D_ii is None) != (preds[0].D_ii is None):
            raise InputError(f"dense matching: prediction ({p.i}, {p.j}) descriptors present/absent unlike others")


def match_predictions(preds: Sequence[PairPrediction], config: MatchingConfig = MatchingConfig()
                      ) -> list[Correspondences]:
    """Dense matches ``Correspondences(i, j, uv_i, uv_j, conf)`` for every prediction, in order."""
    preds = list(preds)
    _check_preds(preds)
    if config.stride_px < 1:
        raise InputError(f"MatchingConfig.stride_px must be >= 1, got {config.stride_px}")
    dev = _device(config.device)
    out: list[Correspondences] = []
    n = max(1, config.pairs_per_batch)
    threads = torch.get_num_threads()
    if config.num_threads > 0 and dev.type == "cpu":
        torch.set_num_threads(config.num_threads)
    try:
        for k in range(0, len(preds), n):
            out.extend(_match_batch(preds[k:k + n], config, dev))
    finally:
        torch.set_num_threads(threads)
    return out


def match_pair(pred: PairPrediction, config: MatchingConfig = MatchingConfig()) -> Correspondences:
    """Dense matches of one ordered pair (see module docstring)."""
    return match_predictions([pred], config)[0]


# --------------------------------------------------------------------------- ground-truth scoring
def true_correspondence(scene: Scene, i: int, j: int, uv_j: np.ndarray, occlusion_rel: float = 0.02):
    """True pixels in view i of pixels ``uv_j`` of view j, from exact depth and poses.

    ``uv_j`` are looked up in view j's depth at the nearest pixel. Returns (uv_i N x 2, ok N bool), ``ok``
    False where view j has no depth, the point is behind / outside camera i, or occluded in view i
    (no depth of the 2x2 neighbourhood within ``occlusion_rel`` of the projected depth).
    """
    vi, vj = scene.views[i], scene.views[j]
    if vi.depth is None or vj.depth is None:
        raise InputError(f"scene '{scene.name}': views {i} and {j} need depth to score matches")
    H, W = vj.hw
    uv_j = np.asarray(uv_j, dtype=np.float64).reshape(-1, 2)
    uj = np.clip(np.round(uv_j[:, 0]).astype(int), 0, W - 1)
    vj_ = np.clip(np.round(uv_j[:, 1]).astype(int), 0, H - 1)
    zj = vj.depth[vj_, uj].astype(np.float64)
    p_world = transform(vj.T_world_cam, backproject(uv_j, zj, vj.K))
    p_i = transform(invert_rigid(vi.T_world_cam), p_world)
    uv_i, zi = project(p_i, vi.K)
    ok = (zj > 0) & (zi > 0)
    ok &= (uv_i[:, 0] >= 0) & (uv_i[:, 0] <= W - 1) & (uv_i[:, 1] >= 0) & (uv_i[:, 1] <= H - 1)
    u0 = np.clip(np.floor(uv_i[:, 0]).astype(int), 0, W - 2)
    v0 = np.clip(np.floor(uv_i[:, 1]).astype(int), 0, H - 2)
    vis = np.zeros(len(uv_j), dtype=bool)
    for du in (0, 1):
        for dv in (0, 1):
            d = vi.depth[v0 + dv, u0 + du]
            vis |= (d > 0) & (np.abs(d - zi) <= occlusion_rel * np.abs(zi))
    return uv_i, ok & vis


def match_errors_px(corr: Correspondences, scene: Scene) -> np.ndarray:
    """Per-match distance (pixels) from ``uv_i`` to the true correspondence of ``uv_j``; inf where none exists."""
    uv_true, ok = true_correspondence(scene, corr.i, corr.j, corr.uv_j)
    err = np.linalg.norm(corr.uv_i - uv_true, axis=1)
    err[~ok] = np.inf
    return err


def matching_accuracy(corrs: Sequence[Correspondences], scene: Scene, px: float = 2.0,
                      stride_px: Optional[int] = 4) -> dict:
    """``{n_matches, within_2px, median_error_px, no_true_match, recall_2px}`` over all matches of ``corrs``.

    ``within_2px`` (key named after ``px``) is the fraction of matches within ``px`` pixels of the true
    correspondence (the precision); matches without one (occluded in view i, no depth) count as wrong and
    their share is ``no_true_match``. ``recall_2px``: correct matches over the query pixels of the matcher's
    grid (``stride_px``, as ``MatchingConfig``; None: not computed) that have a true correspondence, over
    the pairs of ``corrs``. ``scene`` must be at the matches' resolution, with exact depth.
    """
    errs = np.concatenate([match_errors_px(c, scene) for c in corrs]) if corrs else np.zeros(0)
    n = int(errs.size)
    finite = errs[np.isfinite(errs)]
    out = {"n_matches": n,
           f"within_{px:g}px": float(np.mean(errs <= px)) if n else 0.0,
           "median_error_px": float(np.median(finite)) if finite.size else float("nan"),
           "no_true_match": float(np.mean(~np.isfinite(errs))) if n else 0.0}
    if stride_px:
        H, W = scene.hw
        o = stride_px // 2
        v, u = np.mgrid[o:H:stride_px, o:W:stride_px]
        grid = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
        possible = sum(int(true_correspondence(scene, c.i, c.j, grid)[1].sum()) for c in corrs)
        out[f"recall_{px:g}px"] = float(np.sum(errs <= px) / possible) if possible else 0.0
    return out
