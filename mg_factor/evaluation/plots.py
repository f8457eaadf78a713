"""Figures written next to the numbers: per-view depth error maps per stage, before/after consistency."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mg_factor.io.atomic import atomic_path  # noqa: E402
from mg_factor.types import DepthMaps, Scene, backproject, transform  # noqa: E402


def plot_depth_errors(scene: Scene, stages: Mapping[str, DepthMaps], path, masks: Optional[Sequence[np.ndarray]] = None,
                      vmax_mm: float = 10.0) -> Optional[Path]:
    """Grid of |Z - Z_ref| maps (mm), one row per view, one column per stage. None without reference depth."""
    if all(v.depth is None for v in scene.views):
        return None
    n, m = len(scene), len(stages)
    fig, axes = plt.subplots(n, m + 1, figsize=(3.2 * (m + 1), 1.9 * n), squeeze=False)
    for k, v in enumerate(scene.views):
        axes[k, 0].imshow(v.rgb)
        axes[k, 0].set_ylabel(v.name)
        for c, (name, dm) in enumerate(stages.items(), start=1):
            ok = (dm.depth[k] > 0) & (v.depth is not None) & (v.depth > 0 if v.depth is not None else False)
            if masks is not None:
                ok &= masks[k]
            err = np.full(v.hw, np.nan)
            err[ok] = np.abs(dm.depth[k][ok] - v.depth[ok]) * 1000
            im = axes[k, c].imshow(err, vmin=0, vmax=vmax_mm, cmap="magma")
            med = np.nanmedian(err) if ok.any() else np.nan
            if k == 0:
                axes[k, c].set_title(name)
            axes[k, c].set_xlabel(f"median {med:.1f} mm", fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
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
            sc = ax.scatter(uv[:, 0], uv[:, 1], c=np.minimum(gap, 10), s=0.5, cmap="inferno", vmin=0, vmax=10)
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
