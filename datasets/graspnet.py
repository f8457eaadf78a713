"""GraspNet-1Billion scenes (official on-disk layout), the table frame as world.

Layout of one scene (``<root>/scenes/scene_XXXX``)::

    object_id_list.txt, rs_wrt_kn.npy (256x4x4: X_kinect_i = rs_wrt_kn[i] @ X_realsense_i)
    {realsense,kinect}/camK.npy            3x3 intrinsics at 1280x720
    {realsense,kinect}/camera_poses.npy    256x4x4, camera i -> camera 0 (T_cam0_cami)
    {realsense,kinect}/cam0_wrt_table.npy  4x4, camera 0 -> table (T_table_cam0)
    {realsense,kinect}/{rgb,depth,label}/NNNN.png, meta/NNNN.mat (factor_depth)

Pose of view i in the table frame: ``T_table_cam_i = cam0_wrt_table @ camera_poses[i]``.
Sensor depth is ``depth.png / factor_depth`` (metres; evaluation reference only). Labels are
object id + 1 (0 = background and table) and become ``View.instance_ids``.

``camera='both'`` loads the RealSense and Kinect images of the same view ids into one Scene (both are
1280x720, so one working resolution fits both; each view keeps its own K). The Kinect poses come
from the Kinect files; each RealSense pose is expressed through the per-view hand-eye relation
``T_table_rs_i = T_table_kn_i @ rs_wrt_kn[i]`` so both cameras share one consistent frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from mg_factor.datasets.base import LoaderConfig, SceneLoader, format_ids, load_matrix, read_rgb, \
    read_uint16_depth, require_file
from mg_factor.errors import InputError
from mg_factor.types import View, check_intrinsics

CAMERAS = ("realsense", "kinect")

GRASPNET_SPLITS = {
    "train": range(0, 100),
    "test_seen": range(100, 130),
    "test_similar": range(130, 160),
    "test_novel": range(160, 190),
}
"""Official GraspNet-1Billion scene splits (scene ids)."""


def graspnet_split(name: str) -> list[int]:
    """Scene ids of an official split: 'train', 'test_seen', 'test_similar', 'test_novel' or 'test' (all three)."""
    if name == "test":
        return [s for k in ("test_seen", "test_similar", "test_novel") for s in GRASPNET_SPLITS[k]]
    if name not in GRASPNET_SPLITS:
        raise InputError(f"unknown GraspNet split '{name}', choose from {sorted(GRASPNET_SPLITS) + ['test']}")
    return list(GRASPNET_SPLITS[name])


def split_of_scene(scene_id: int) -> str:
    """Official split name of a scene id (0-189)."""
    for k, r in GRASPNET_SPLITS.items():
        if scene_id in r:
            return k
    raise InputError(f"GraspNet scene id {scene_id} is outside the official splits (0-189)")


@dataclass(frozen=True)
class GraspNetConfig:
    """GraspNet-1Billion loading."""

    camera: Literal["realsense", "kinect", "both"] = "realsense"
    """Which camera's images to load; 'both' loads RealSense and Kinect views into one Scene (default realsense)."""
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    """Working resolution (default long side 512: 1280x720 -> 512x288) and reference layers."""


def resolve_scene_dir(path) -> Path:
    """Accept a scene folder, or a dataset root with ``scenes/`` holding exactly one scene."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path} is not a folder (expected a GraspNet-1Billion scene folder scenes/scene_XXXX)")
    if any((path / c).is_dir() for c in CAMERAS):
        return path
    scenes = sorted(p for p in (path / "scenes").glob("scene_*") if p.is_dir()) if (path / "scenes").is_dir() else []
    if len(scenes) == 1:
        return scenes[0]
    if len(scenes) > 1:
        raise InputError(f"{path} holds {len(scenes)} scenes ({', '.join(p.name for p in scenes[:5])}"
                         f"{', ...' if len(scenes) > 5 else ''}); pass one scene folder, e.g. {scenes[0]}")
    found = sorted(p.name for p in path.iterdir())[:8]
    raise InputError(f"{path} is not a GraspNet-1Billion scene: no realsense/ or kinect/ folder "
                     f"and no scenes/scene_XXXX inside (found: {', '.join(found) or 'nothing'})")


def load_pose_stack(path: Path, what: str) -> np.ndarray:
    """An N x 4 x 4 float pose array (.npy, no pickles, header checked before reading), finite."""
    from mg_factor.io.safe_load import load_npy

    a = load_npy(require_file(path, what), what)
    if a.ndim != 3 or a.shape[1:] != (4, 4) or a.shape[0] < 1:
        raise InputError(f"{what} {path} have shape {a.shape}, expected N x 4 x 4")
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise InputError(f"{what} {path} have dtype {a.dtype}, expected real numbers")
    a = a.astype(np.float64)
    bad = ~np.all(np.isfinite(a), axis=(1, 2))
    if bad.any():
        raise InputError(f"{what} {path}: pose(s) {np.flatnonzero(bad)[:5].tolist()} contain NaN/inf")
    return a


class _CameraFiles:
    """One camera folder of a scene: intrinsics, poses, image paths."""

    def __init__(self, scene_dir: Path, camera: str):
        self.dir = scene_dir / camera
        if not self.dir.is_dir():
            have = [c for c in CAMERAS if (scene_dir / c).is_dir()]
            raise InputError(f"{scene_dir}: no {camera}/ folder (cameras present: {format_ids(have)})")
        self.camera = camera
        self.K = check_intrinsics(load_matrix(self.dir / "camK.npy", (3, 3), "intrinsics"),
                                  str(self.dir / "camK.npy"))
        self.T_cam0_cam = load_pose_stack(self.dir / "camera_poses.npy", "camera poses")
        self.T_table_cam0 = load_matrix(self.dir / "cam0_wrt_table.npy", (4, 4), "camera-0-to-table pose")

    @cached_property
    def all_image_ids(self) -> list[int]:
        """Ids of every rgb/NNNN.png, with or without a pose."""
        rgb = self.dir / "rgb"
        return sorted(int(p.stem) for p in rgb.glob("*.png") if p.stem.isdigit()) if rgb.is_dir() else []

    @cached_property
    def image_ids(self) -> list[int]:
        """Ids of the images that have a pose in camera_poses.npy (a note is logged for those without)."""
        ids = self.all_image_ids
        unposed = [i for i in ids if i >= len(self.T_cam0_cam)]
        if unposed:
            import logging
            logging.getLogger(__name__).warning(
                "%s holds %d poses but rgb/ has %d image(s) beyond them (%s); those views are ignored",
                self.dir / "camera_poses.npy", len(self.T_cam0_cam), len(unposed), format_ids(f"{i:04d}" for i in unposed[:5])
                + (", ..." if len(unposed) > 5 else ""))
        return [i for i in ids if i < len(self.T_cam0_cam)]

    def T_table_cam(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.T_cam0_cam):
            raise InputError(f"{self.dir / 'camera_poses.npy'}: view {i} out of range (0-{len(self.T_cam0_cam) - 1})")
        return self.T_table_cam0 @ self.T_cam0_cam[i]

    def factor_depth(self, i: int) -> float:
        meta = self.dir / "meta" / f"{i:04d}.mat"
        if not meta.is_file():
            return 1000.0  # GraspNet-1Billion stores millimetres everywhere; the .mat only confirms it
        from mg_factor.io.safe_load import load_mat

        raw = np.asarray(load_mat(meta, ["factor_depth"], "GraspNet meta file")["factor_depth"])
        if raw.size != 1 or not np.issubdtype(raw.dtype, np.number):
            raise InputError(f"{meta}: factor_depth is a {raw.dtype} array of shape {raw.shape}, expected one number")
        f = float(raw.ravel()[0])
        if not (f > 0 and np.isfinite(f)):
            raise InputError(f"{meta}: factor_depth = {f}, expected > 0")
        return f


class GraspNetLoader(SceneLoader):
    """A GraspNet-1Billion scene. View ids are ints (0-255); with camera='both' they are
    ``('realsense', i)`` / ``('kinect', i)`` tuples, and ``load`` also accepts plain ints (both cameras)."""

    def __init__(self, scene_dir, config: GraspNetConfig = GraspNetConfig()):
        if config.camera not in (*CAMERAS, "both"):
            raise InputError(f"unknown GraspNet camera '{config.camera}', choose realsense, kinect or both")
        super().__init__(resolve_scene_dir(scene_dir), config.loader)
        self.gconfig = config
        cams = CAMERAS if config.camera == "both" else (config.camera,)
        self.cams = {c: _CameraFiles(self.root, c) for c in cams}
        self.T_kn_rs = None
        if config.camera == "both":
            self.T_kn_rs = load_pose_stack(self.root / "rs_wrt_kn.npy", "RealSense-to-Kinect poses")

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def scene_id(self) -> Optional[int]:
        tail = self.root.name.rsplit("_", 1)[-1]
        return int(tail) if tail.isdigit() else None

    def object_ids(self) -> list[int]:
        """0-based object ids from object_id_list.txt (label value = id + 1)."""
        path = require_file(self.root / "object_id_list.txt", "object id list")
        try:
            ids = [int(x) for x in path.read_text().split()]
        except (ValueError, UnicodeDecodeError) as e:
            raise InputError(f"object id list {path}: expected whitespace-separated integers ({e})") from None
        if any(i < 0 for i in ids):
            raise InputError(f"object id list {path}: negative object ids {[i for i in ids if i < 0][:5]}")
        return ids

    # ids ---------------------------------------------------------------
    def view_ids(self) -> list:
        if self.gconfig.camera != "both":
            return list(self.cams[self.gconfig.camera].image_ids)
        common = sorted(set(self.cams["realsense"].image_ids) & set(self.cams["kinect"].image_ids))
        return [(c, i) for i in common for c in CAMERAS]

    def _split_id(self, view_id) -> tuple[str, int]:
        if isinstance(view_id, tuple):
            cam, i = view_id
            if cam not in self.cams:
                raise InputError(f"{self.root}: camera '{cam}' not loaded (camera={self.gconfig.camera})")
            return cam, int(view_id[1])
        if self.gconfig.camera == "both":
            raise InputError(f"view id {view_id!r}: with camera='both' use ('realsense', i) or ('kinect', i)")
        return self.gconfig.camera, int(view_id)

    def expand_ids(self, ids: Sequence) -> list:
        """Plain ints become one view per loaded camera (camera='both' -> realsense and kinect)."""
        if self.gconfig.camera != "both":
            return [int(i) for i in ids]
        out = []
        for i in ids:
            out.extend([i] if isinstance(i, tuple) else [(c, int(i)) for c in CAMERAS])
        return out

    def check_view_ids(self, view_ids: Sequence) -> list:
        ids = self.expand_ids(view_ids)
        have = set(self.view_ids())
        missing = [v for v in ids if v not in have]
        if missing:
            show = sorted({(v[1] if isinstance(v, tuple) else v) for v in missing})
            for cf in self.cams.values():
                unposed = [i for i in show if i in cf.all_image_ids and i >= len(cf.T_cam0_cam)]
                if unposed:
                    raise InputError(f"{cf.dir / 'camera_poses.npy'} holds only {len(cf.T_cam0_cam)} poses (views "
                                     f"0000-{len(cf.T_cam0_cam) - 1:04d}); requested view(s) "
                                     f"{format_ids(f'{i:04d}' for i in unposed)} have an image but no pose")
            cams = ", ".join(f"{c}: {format_ids(f'{i:04d}' for i in cf.image_ids)}" for c, cf in self.cams.items())
            raise InputError(f"{self.root}: requested view(s) {format_ids(f'{i:04d}' for i in show)} have no "
                             f"images (rgb/NNNN.png); views with images -- {cams}")
        return super().check_view_ids(ids)

    # poses / views -----------------------------------------------------------
    def T_world_cam(self, view_id) -> np.ndarray:
        cam, i = self._split_id(view_id)
        if cam == "realsense" and self.T_kn_rs is not None:
            if i >= len(self.T_kn_rs):
                raise InputError(f"{self.root / 'rs_wrt_kn.npy'}: view {i} out of range")
            return self.cams["kinect"].T_table_cam(i) @ self.T_kn_rs[i]
        return self.cams[cam].T_table_cam(i)

    def view_name(self, view_id) -> str:
        cam, i = self._split_id(view_id)
        return f"{cam}_{i:04d}" if self.gconfig.camera == "both" else f"{i:04d}"

    def load_view(self, view_id) -> View:
        cam, i = self._split_id(view_id)
        cf = self.cams[cam]
        stem = f"{i:04d}.png"
        rgb = read_rgb(cf.dir / "rgb" / stem)
        depth = read_uint16_depth(cf.dir / "depth" / stem, 1.0 / cf.factor_depth(i)) if self.config.load_depth else None
        labels = None
        if self.config.load_labels:
            lab = cv2.imread(str(require_file(cf.dir / "label" / stem, "label image")), cv2.IMREAD_UNCHANGED)
            if lab is None or lab.ndim != 2:
                raise InputError(f"label image {cf.dir / 'label' / stem} is not a single-channel image")
            labels = lab.astype(np.int32)
        return self._finish_view(self.view_name(view_id), rgb, cf.K, self.T_world_cam(view_id), depth, labels)


def load_graspnet_scene(scene_dir, view_ids: Optional[Sequence[int]] = None, camera: str = "realsense",
                        loader: LoaderConfig = LoaderConfig()):
    """Convenience: load views (ints; default all with images) of one camera or of both."""
    gl = GraspNetLoader(scene_dir, GraspNetConfig(camera=camera, loader=loader))
    return gl.load(view_ids)
