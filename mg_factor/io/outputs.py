"""Result files of a reconstruction, all written atomically.

::

    DIR/fused.ply          x y z (double), red green blue (uchar), sigma (float, m), view (int)
    DIR/fused.npz          points N x 3 f8, colors N x 3 u1, sigma N f8, view N i4, pixel N x 2 i4, view_names
    DIR/depth/<view>.npz   depth H x W f4 (m, 0 = none), sigma H x W f4 (m, 0 = unknown), valid H x W bool,
                           conf H x W f4 (C_hat), K 3 x 3, T_world_cam 4 x 4, name
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.errors import InputError
from mg_factor.io.atomic import write_npz
from mg_factor.io.ply import write_cloud_ply

CLOUD_KEYS = ("points", "colors", "sigma", "view", "pixel")


def safe_name(name: str) -> str:
    """A view name usable as a file name (anything outside [A-Za-z0-9._-] becomes '_')."""
    s = re.sub(r"[^A-Za-z0-9._-]", "_", str(name))
    return s if s.strip(".") else "_"


def write_cloud_npz(path, cloud) -> None:
    write_npz(path, points=cloud.points, colors=cloud.colors, sigma=cloud.sigma, view=cloud.view,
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


def write_fused(out_dir, cloud) -> dict:
    """Write DIR/fused.ply and DIR/fused.npz; return their paths."""
    out_dir = Path(out_dir)
    paths = {"ply": out_dir / "fused.ply", "npz": out_dir / "fused.npz"}
    write_cloud_ply(paths["ply"], cloud)
    write_cloud_npz(paths["npz"], cloud)
    return paths


def write_depth_maps(out_dir, scene, depth, valid: Optional[Sequence[np.ndarray]] = None,
                     extra: Optional[Sequence[dict]] = None) -> list[Path]:
    """Write DIR/depth/<view>.npz per view.

    ``valid``: per-view masks (e.g. the fusion mask V_i from ``mg_factor.fuse.valid_masks``); default
    depth > 0. ``sigma`` is zeros when ``depth.sigma`` is None. ``extra``: per-view dicts of further arrays
    stored in the same file (e.g. ``cov_world`` / ``cov_pixel`` when poses were refined).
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
        write_npz(p, depth=d.astype(np.float32), sigma=np.asarray(s, np.float32), valid=ok,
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
