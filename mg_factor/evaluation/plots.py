"""Figures written next to the numbers: per-view depth error maps per stage."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional, Sequence

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mg_factor.io.atomic import atomic_path  # noqa: E402
from mg_factor.types import DepthMaps, Scene  # noqa: E402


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
