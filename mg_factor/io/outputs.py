"""Result files of a reconstruction, all written atomically into a staging folder that is swapped in whole
(``mg_factor.io.atomic.output_folder``), so the folder holds exactly one run's files:

::

    DIR/report.json        written last: configuration, metrics, timings_s (incl. write, total), file list
    DIR/fused.ply          x y z (double), red green blue (uchar), sigma (float, m), view (int)
    DIR/fused.npz          points N x 3 f8, colors N x 3 u1, sigma N f8, view N i4, pixel N x 2 i4, view_names
    DIR/depth/<view>.npz   depth H x W f4 (m, 0 = none), sigma H x W f4 (m, 0 = unknown), valid H x W bool,
                           conf H x W f4 (C_hat), K 3 x 3, T_world_cam 4 x 4, name,
                           instance_ids H x W i4 (when the views have labels; 0 = background)
    DIR/depth_errors.png, DIR/consistency.png   only with ``OutputConfig.plots`` (``--plots``)
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.errors import InputError
from mg_factor.io.atomic import output_folder, write_json, write_npz
from mg_factor.io.ply import write_cloud_ply

CLOUD_KEYS = ("points", "colors", "sigma", "view", "pixel")


def safe_name(name: str) -> str:
    """A view name usable as a file name (anything outside [A-Za-z0-9._-] becomes '_')."""
    s = re.sub(r"[^A-Za-z0-9._-]", "_", str(name))
    return s if s.strip(".") else "_"


def write_cloud_npz(path, cloud, compresslevel: int = 0) -> None:
    write_npz(path, compresslevel, points=cloud.points, colors=cloud.colors, sigma=cloud.sigma, view=cloud.view,
              pixel=cloud.pixel, view_names=np.array(cloud.view_names, dtype=str))


def read_cloud_npz(path):
    """Read ``fused.npz`` into a ``FusedCloud`` (validated; missing keys named in the error)."""
    from mg_factor.fuse import FusedCloud

    path = Path(path)
    if not path.is_file():
        raise InputError(f"cloud file '{path}' does not exist")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # zipfile / pickle errors: not a valid npz
        raise InputError(f"cloud file '{path}' is not a readable .npz ({e})") from e
    with z:
        missing = [k for k in CLOUD_KEYS if k not in z.files]
        if missing:
            raise InputError(f"cloud file '{path}' lacks arrays {missing} (has {z.files})")
        names = tuple(z["view_names"].tolist()) if "view_names" in z.files else ()
        try:
            return FusedCloud(*(z[k] for k in CLOUD_KEYS), view_names=names)
        except InputError as e:
            raise InputError(f"cloud file '{path}': {e}") from e


def write_fused(out_dir, cloud, compresslevel: int = 0) -> dict:
    """Write DIR/fused.ply and DIR/fused.npz (zlib ``compresslevel``, 0 = stored); return their paths."""
    out_dir = Path(out_dir)
    paths = {"ply": out_dir / "fused.ply", "npz": out_dir / "fused.npz"}
    write_cloud_ply(paths["ply"], cloud)
    write_cloud_npz(paths["npz"], cloud, compresslevel)
    return paths


def write_depth_maps(out_dir, scene, depth, valid: Optional[Sequence[np.ndarray]] = None,
                     extra: Optional[Sequence[dict]] = None, compresslevel: int = 0) -> list[Path]:
    """Write DIR/depth/<view>.npz per view.

    ``valid``: per-view masks (e.g. the fusion mask V_i from ``mg_factor.fuse.valid_masks``); default
    depth > 0. ``sigma`` is zeros when ``depth.sigma`` is None. ``extra``: per-view dicts of further arrays
    stored in the same file (e.g. ``cov_world`` / ``cov_pixel`` when poses were refined). ``compresslevel``:
    zlib level of the .npz (0 = stored, the default: see ``OutputConfig.compress``).
    """
    if len(depth) != len(scene):
        raise InputError(f"write_depth_maps: {len(depth)} depth maps for {len(scene)} views")
    folder = Path(out_dir) / "depth"
    names = [safe_name(v.name) for v in scene.views]
    if len(set(names)) != len(names):
        raise InputError(f"write_depth_maps: view names {[v.name for v in scene.views]} collide as file names")
    paths = []
    for k, v in enumerate(scene.views):
        d = depth.depth[k]
        s = depth.sigma[k] if depth.sigma is not None else np.zeros_like(d)
        ok = (d > 0) if valid is None else np.asarray(valid[k], bool)
        if ok.shape != d.shape:
            raise InputError(f"write_depth_maps: valid mask of view '{v.name}' is {ok.shape}, depth is {d.shape}")
        p = folder / f"{names[k]}.npz"
        more = dict(extra[k]) if extra is not None else {}
        if v.instance_ids is not None:  # object id per pixel: `mg-factor grasps` labels cloud points with it
            more.setdefault("instance_ids", v.instance_ids)
        write_npz(p, compresslevel, depth=d.astype(np.float32), sigma=np.asarray(s, np.float32), valid=ok,
                  conf=depth.conf[k].astype(np.float32), K=v.K, T_world_cam=v.T_world_cam, name=np.array(v.name),
                  **more)
        paths.append(p)
    return paths


def read_depth_npz(path) -> dict:
    """Read one DIR/depth/<view>.npz into a dict of arrays (``name`` as str)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"depth file '{path}' does not exist")
    with np.load(path, allow_pickle=False) as z:
        need = ("depth", "sigma", "valid", "K", "T_world_cam")
        missing = [k for k in need if k not in z.files]
        if missing:
            raise InputError(f"depth file '{path}' lacks arrays {missing}")
        out = {k: z[k] for k in z.files}
    if "name" in out:
        out["name"] = str(out["name"])
    return out


# --- one run's output folder ---------------------------------------------------------------------------

@dataclass(frozen=True)
class OutputConfig:
    """Which result files a run writes besides report.json, fused.ply / fused.npz and depth/<view>.npz."""

    plots: bool = False
    """Also render depth_errors.png and consistency.png with matplotlib (needs reference depth for the
    first). Off by default: the two figures cost seconds for 5 views, 10x all other files together
    (``mg-factor evaluate`` always draws them). CLI: ``--plots``."""
    compress: bool = False
    """Deflate-compress the .npz files. Off by default: float depth / sigma maps shrink only ~25 % and zlib
    makes writing them 5-10x slower. CLI: ``--compress``."""


def write_result(result, folder, config: OutputConfig = OutputConfig(), t_start: Optional[float] = None) -> dict:
    """Write one run's result files into ``folder`` (normally the staging folder of ``output_folder``).

    report.json is written last and records the files; ``timings_s['write']`` is the time spent here and,
    when ``t_start`` (a ``time.perf_counter()`` value taken when the command began) is given,
    ``timings_s['total']`` covers the whole command up to the report. Returns the report.
    """
    folder = Path(folder)
    t0 = time.perf_counter()
    level = 1 if config.compress else 0
    report = result.report
    outputs = report.setdefault("outputs", {})
    if result.cloud is not None:
        paths = write_fused(folder, result.cloud, level)
        outputs.update({k: str(v.relative_to(folder)) for k, v in paths.items()})
    if result.depth_refined is not None:
        scene = result.scene_refined or result.scene
        paths = write_depth_maps(folder, scene, result.depth_refined, result.fusion_masks, result.cov_world, level)
        outputs["depth"] = [str(p.relative_to(folder)) for p in paths]
    if config.plots:
        _write_plots(result, folder)
    timings = report.setdefault("timings_s", {})
    timings["write"] = time.perf_counter() - t0
    if t_start is not None:
        timings["total"] = time.perf_counter() - t_start
    write_json(folder / "report.json", report)
    return report


def _write_plots(result, folder: Path) -> None:
    from mg_factor.evaluation.plots import plot_consistency, plot_depth_errors

    # The same pixel sets as report.json's metrics (fused V_i, matched, fused_propagated, gt_covered).
    plot = plot_depth_errors(result.scene, result.depth_stages(), result.pixel_sets, folder / "depth_errors.png")
    if plot is not None:
        result.report.setdefault("plots", {})["depth_errors"] = plot.name
    if result.depth_stage1 is not None:
        plot = plot_consistency(result.scene, result.depth_scaled, result.depth_refined, result.matches,
                                folder / "consistency.png")
        result.report.setdefault("plots", {})["consistency"] = plot.name


def write_result_folder(result, out_dir, config: OutputConfig = OutputConfig(),
                        t_start: Optional[float] = None) -> dict:
    """``write_result`` into a staging folder swapped in as ``out_dir`` (see ``atomic.output_folder``).

    Commands should rather hold ``output_folder`` around the whole run, so a bad or busy ``--out`` fails before
    any work; this is for callers that already have a result.
    """
    with output_folder(out_dir) as staging:
        return write_result(result, staging, config, t_start)
