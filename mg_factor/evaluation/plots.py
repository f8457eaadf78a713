"""Figures written next to the numbers: per-view depth error maps per stage on the report's pixel sets,
before/after consistency."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mg_factor.evaluation.metrics import PixelSets  # noqa: E402
from mg_factor.io.atomic import atomic_path  # noqa: E402
from mg_factor.types import DepthMaps, Scene, backproject, transform  # noqa: E402


def _median_abs_mm(est: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    ok = mask & (est > 0) & (ref > 0)  # the evaluation-pixel rule of mg_factor.evaluation.metrics
    return float(np.median(np.abs(est[ok].astype(np.float64) - ref[ok])) * 1000) if ok.any() else float("nan")


def plot_depth_errors(scene: Scene, stages: Mapping[str, DepthMaps], sets: PixelSets, path,
                      vmax_mm: float = 10.0) -> Optional[Path]:
    """Grid of |Z - Z_ref| maps (mm) on the fused pixels V_i, one row per view, one column per stage.

    The same pixel sets as report.json (``sets``): the map shows ``fused``; each panel lists the median on
    ``matched``, ``fused`` and ``fused_propagated``; reference pixels the cloud does not cover (the complement
    of ``gt_covered``) are grey. None without reference depth.
    """
    if sets.reference is None or all(v.depth is None for v in scene.views):
        return None
    n, m = len(scene), len(stages)
    fig, axes = plt.subplots(n, m + 1, figsize=(3.4 * (m + 1), 2.3 * n), squeeze=False)
    grey = np.array([0.72, 0.72, 0.72, 1.0])
    cmap = plt.get_cmap("magma").with_extremes(bad=(1, 1, 1, 0))
    for k, v in enumerate(scene.views):
        ref = v.depth if v.depth is not None else np.zeros(v.hw, np.float32)
        gt = sets.reference[k]
        axes[k, 0].imshow(v.rgb)
        axes[k, 0].set_ylabel(v.name)
        cov = gt & sets.fused[k]
        axes[k, 0].set_xlabel(f"gt_covered {cov.sum() / max(gt.sum(), 1):.0%} of {int(gt.sum())} px", fontsize=7)
        for c, (name, dm) in enumerate(stages.items(), start=1):
            est = dm.depth[k]
            ok = sets.fused[k] & (est > 0) & (ref > 0)
            err = np.full(v.hw, np.nan)
            err[ok] = np.abs(est[ok].astype(np.float64) - ref[ok]) * 1000
            ax = axes[k, c]
            back = np.ones(v.hw + (4,))
            back[gt & ~ok] = grey
            ax.imshow(back)
            im = ax.imshow(np.ma.masked_invalid(err), vmin=0, vmax=vmax_mm, cmap=cmap)
            if k == 0:
                ax.set_title(f"{name}: fused pixels V_i", fontsize=9)
            meds = [_median_abs_mm(est, ref, msk[k]) for msk in (sets.matched, sets.fused, sets.propagated)]
            ax.set_xlabel("median mm: matched {:.2f}\nfused {:.2f}, fused_propagated {:.2f}".format(*meds),
                          fontsize=6.5)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("|Z - Z_ref| on the report.json pixel sets (fused = V_i, the pixels in the cloud); "
                 "grey: ground-truth pixels not covered (gt_covered)", fontsize=9)
    fig.colorbar(im, ax=axes[:, 1:].ravel().tolist(), shrink=0.6, label="|depth error| (mm)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return Path(path)


def correspondence_gaps(scene: Scene, depth: DepthMaps, matches, view: int):
    """(uv, gap_mm) for view's matched pixels: distance between the two back-projected 3D points."""
    uvs, gaps = [], []
    H, W = scene.hw
    for m in matches:
        for a, b, uva, uvb in ((m.i, m.j, m.uv_i, m.uv_j), (m.j, m.i, m.uv_j, m.uv_i)):
            if a != view:
                continue
            ia = np.clip(np.rint(uva).astype(int), 0, [W - 1, H - 1])
            ib = np.clip(np.rint(uvb).astype(int), 0, [W - 1, H - 1])
            za = depth.depth[a][ia[:, 1], ia[:, 0]].astype(np.float64)
            zb = depth.depth[b][ib[:, 1], ib[:, 0]].astype(np.float64)
            ok = (za > 0) & (zb > 0)
            pa = transform(scene.views[a].T_world_cam, backproject(uva[ok], za[ok], scene.views[a].K))
            pb = transform(scene.views[b].T_world_cam, backproject(uvb[ok], zb[ok], scene.views[b].K))
            uvs.append(uva[ok])
            gaps.append(np.linalg.norm(pa - pb, axis=1) * 1000)
    if not uvs:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(uvs), np.concatenate(gaps)


def consistency_figure(scene: Scene, before: DepthMaps, after: DepthMaps, matches):
    """Per view (first three): matched pixels coloured by their 3D gap before / after refinement, and histograms."""
    n = min(len(scene), 3)
    fig, axes = plt.subplots(n, 3, figsize=(12, 2.6 * n), squeeze=False)
    for k in range(n):
        for c, (name, d) in enumerate((("before refinement", before), ("after refinement", after))):
            uv, gap = correspondence_gaps(scene, d, matches, k)
            ax = axes[k, c]
            ax.imshow(scene.views[k].rgb, alpha=0.35)
            # A raster of the matched pixels, not a scatter: drawing ~10^5 markers per panel was most of the
            # output writing time (issue 13).
            H, W = scene.hw
            img = np.full((H, W), np.nan)
            px = np.clip(np.rint(uv).astype(int), 0, [W - 1, H - 1])
            img[px[:, 1], px[:, 0]] = np.minimum(gap, 10)
            sc = ax.imshow(np.ma.masked_invalid(img), cmap="inferno", vmin=0, vmax=10, interpolation="nearest")
            ax.set_title(f"view {scene.views[k].name} {name}: median {np.median(gap) if len(gap) else np.nan:.2f} mm",
                         fontsize=8)
            ax.axis("off")
            axes[k, 2].hist(np.minimum(gap, 20), bins=60, histtype="step", label=name)
        axes[k, 2].set_xlabel("correspondence 3D gap (mm, clipped at 20)")
        axes[k, 2].legend(fontsize=7)
    fig.colorbar(sc, ax=axes[:, :2].ravel().tolist(), shrink=0.6, label="gap (mm)")
    return fig


def plot_consistency(scene: Scene, before: DepthMaps, after: DepthMaps, matches, path) -> Path:
    """Write ``consistency_figure`` to ``path`` (atomically)."""
    fig = consistency_figure(scene, before, after, matches)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)
