"""``mg-factor grasps OUT_DIR``: grasps for a demo / reconstruct output folder, and graspnetAPI dump files.

Reads ``OUT_DIR/fused.npz`` and ``OUT_DIR/depth/<view>.npz`` (poses, depth, ``instance_ids`` when the views
had labels) and writes, atomically::

    OUT_DIR/grasps.npy    N x 17 GraspGroup array in the world (cloud) frame, best first (may be 0 x 17)
    OUT_DIR/grasps.json   counts, timings, messages, the support plane, the conventions

GraspNet dump layout (``write_graspnet_dump``): ``ROOT/scene_XXXX/<camera>/<ann_id:04d>.npy``, one file per
view whose name is an annotation id (``0012`` or ``realsense_0012``), the grasps in that camera's frame
(``GraspGroup.from_npy`` reads them; ``GraspNetEval`` evaluates them, see docs/grasps.md).
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

import numpy as np

from mg_factor.errors import InputError
from mg_factor.grasping.antipodal import AntipodalConfig, GraspSet
from mg_factor.grasping.scene import (antipodal_obstacles, antipodal_surface, background_points, depth_obstacles,
                                      fit_support_plane, grasps_for_views)
from mg_factor.io.atomic import atomic_write, write_json

CONVENTIONS = ("GraspGroup rows [score, width, height, depth, R row-major (9), t (3), object_id], world frame; "
               "R columns = gripper x (approach), y (closing), z; fingertips at x = depth, palm at x = -0.02; "
               "score = antipodal quality from the cloud's normals (sigma not included)")


def load_run_folder(out_dir):
    """(cloud, depth records in cloud view order) of an output folder; InputError naming what is missing."""
    from mg_factor.io.outputs import read_cloud_npz, read_depth_npz, safe_name

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"grasps: output folder '{out_dir}' does not exist")
    cloud = read_cloud_npz(out_dir / "fused.npz")
    names = cloud.view_names
    if not names:
        raise InputError(f"grasps: '{out_dir / 'fused.npz'}' has no view_names, cannot find the views' poses")
    recs = []
    for n in names:
        p = out_dir / "depth" / f"{safe_name(n)}.npz"
        recs.append(read_depth_npz(p))
    return cloud, recs


DETECTORS = ("antipodal", "contact-graspnet")
"""Grasp detectors of ``mg-factor grasps --detector``: the weight-free antipodal generator (default) and the
learned Contact-GraspNet (optional extra 'cgn', ``mg_factor.grasping.contact_graspnet``)."""


SURFACES = ("dense", "fused")
"""What the antipodal generator works on (``mg-factor grasps --surface``): the fused cloud plus every object
pixel of the dense depth maps (default, ``mg_factor.grasping.scene.dense_surface``), or the fused cloud alone;
either less the points another view sees through (``mg_factor.grasping.scene.antipodal_surface``)."""


def grasps_for_folder(out_dir, config: AntipodalConfig = AntipodalConfig(),
                      detector: str = "antipodal", rank_by_support: bool = False,
                      surface: str = "dense") -> tuple[GraspSet, Optional[np.ndarray]]:
    """Grasps on an output folder's cloud; returns (GraspSet, support plane or None). ``rank_by_support``:
    scores multiplied by the sigma-weighted support factor and by the contact-angle factor measured on the
    cloud, then re-sorted (``mg_factor.grasping.selection.rank_by_sigma``; measured to raise AP on every
    simulator family, docs/grasps.md). ``surface``: see ``SURFACES`` (the antipodal detector only)."""
    if detector not in DETECTORS:
        raise InputError(f"grasps: unknown detector '{detector}', choose from {', '.join(DETECTORS)}")
    if surface not in SURFACES:
        raise InputError(f"grasps: unknown surface '{surface}', choose from {', '.join(SURFACES)}")
    if detector == "contact-graspnet":
        from mg_factor.grasping.contact_graspnet import unavailable_reason

        why = unavailable_reason()     # before reading the folder: the one-line reason, not a stack trace
        if why is not None:
            raise InputError(f"grasps: {why}")
    cloud, recs = load_run_folder(out_dir)
    inst = [r.get("instance_ids") for r in recs]
    have_ids = all(m is not None for m in inst)
    Ts = [r["T_world_cam"] for r in recs]
    # background: unlabelled pixels (instance 0) or, without labels, pixels outside the fusion mask
    masks = [(np.asarray(m) == 0) if have_ids else ~np.asarray(r["valid"], bool) for m, r in zip(inst, recs)]
    bg = background_points([r["depth"] for r in recs], [r["K"] for r in recs], Ts, masks)
    plane = fit_support_plane(bg, cloud.points if len(cloud) else None)
    depths, Ks = [r["depth"] for r in recs], [r["K"] for r in recs]
    inst_or_none = inst if have_ids else []
    if detector == "contact-graspnet":
        from mg_factor.grasping.contact_graspnet import detect_for_views

        obs = depth_obstacles(depths, Ks, Ts, inst, cloud.points, plane)
        gs = detect_for_views(cloud.points, cloud.view, cloud.pixel, Ts, inst_or_none, plane, bg, obs)
    else:
        confs = [r.get("conf") for r in recs]
        obs = antipodal_obstacles(depths, Ks, Ts, inst, cloud.points, plane, config)
        cloud, n_seen = antipodal_surface(cloud, depths, Ks, Ts, inst_or_none, plane, config, surface == "dense",
                                          [r["sigma"] for r in recs],
                                          confs if all(c is not None for c in confs) else None)
        gs = grasps_for_views(cloud.points, cloud.view, cloud.pixel, Ts, inst_or_none, plane, config, obs)
        gs = GraspSet(gs.grasps, gs.messages, {**gs.stats, "surface": surface, "n_seen_through": n_seen})
    if plane is None:
        gs = GraspSet(gs.grasps, gs.messages + ("no support plane found in the depth maps: the table is not an "
                                                "obstacle",), gs.stats)
    if rank_by_support:
        from mg_factor.grasping.selection import rank_by_sigma

        gs = GraspSet(rank_by_sigma(gs.grasps, cloud), gs.messages, {**gs.stats, "ranking": "support"})
    return gs, plane


def write_grasps(out_dir, gs: GraspSet, plane: Optional[np.ndarray]) -> dict:
    out_dir = Path(out_dir)
    with atomic_write(out_dir / "grasps.npy", "wb") as f:
        np.save(f, gs.grasps.astype(np.float64), allow_pickle=False)
    conventions = CONVENTIONS
    if gs.stats.get("detector") == "contact-graspnet":
        conventions = CONVENTIONS.split("; score")[0] + "; score = Contact-GraspNet's confidence (sigma not included)"
    if gs.stats.get("ranking") == "support":
        from mg_factor.grasping.selection import SigmaRankConfig

        rc = SigmaRankConfig()
        conventions = (conventions.replace(" (sigma not included)", "")
                       + f", multiplied by 1 - exp(-n_eff / {rc.support_ref_points:g}), n_eff = "
                       "sigma-weighted cloud points between the fingers"
                       + (f", and by 1 / (1 + (tan(beta) / {rc.contact_angle_mu:g})^2), beta = the worse finger's "
                          "contact angle measured on the cloud" if rc.contact_angle_mu is not None else "")
                       + " (mg_factor.grasping.selection)")
    info = {"n_grasps": int(len(gs.grasps)), "messages": list(gs.messages), "stats": gs.stats,
            "support_plane": None if plane is None else [float(x) for x in plane], "conventions": conventions,
            "files": {"grasps": "grasps.npy"}}
    write_json(out_dir / "grasps.json", info)
    return info


_ANN = re.compile(r"^(?:(realsense|kinect)_)?(\d{4})$")


def write_graspnet_dump(out_dir, dump_root, scene_id: int, camera: str = "realsense",
                        grasps: Optional[np.ndarray] = None) -> list[Path]:
    """graspnetAPI dump files for the views of ``out_dir`` named by annotation id (see the module doc)."""
    from mg_factor.io.outputs import read_depth_npz

    out_dir = Path(out_dir)
    if grasps is None:
        p = out_dir / "grasps.npy"
        if not p.is_file():
            raise InputError(f"grasps: '{p}' does not exist (run `mg-factor grasps {out_dir}` first)")
        grasps = np.load(p, allow_pickle=False)
    if not 0 <= int(scene_id) <= 9999:
        raise InputError(f"--scene-id {scene_id} must be in 0..9999")
    written = []
    for p in sorted((out_dir / "depth").glob("*.npz")):
        rec = read_depth_npz(p)
        m = _ANN.match(rec.get("name", p.stem))
        if m is None:
            continue
        cam = m.group(1) or camera
        T = np.asarray(rec["T_world_cam"], float)
        Rcw, tcw = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
        g = np.asarray(grasps, np.float64).copy()
        if len(g):
            R = g[:, 4:13].reshape(-1, 3, 3)
            g[:, 4:13] = np.einsum("ij,njk->nik", Rcw, R).reshape(-1, 9)
            g[:, 13:16] = g[:, 13:16] @ Rcw.T + tcw
        dst = Path(dump_root) / f"scene_{int(scene_id):04d}" / cam / f"{int(m.group(2)):04d}.npy"
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(dst, "wb") as f:
            np.save(f, g, allow_pickle=False)
        written.append(dst)
    if not written:
        raise InputError(f"grasps: no view of '{out_dir}' is named by a GraspNet annotation id (0000-0255)")
    return written


def summary_json(info: dict) -> str:
    return json.dumps({k: info[k] for k in ("n_grasps", "messages", "support_plane")}, indent=2)
