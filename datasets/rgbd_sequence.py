"""RGB-D sequences in the 7-Scenes / tsdf-fusion layout (e.g. ``../shared/data/tabletop_box``).

Layout::

    intrinsics.K.txt                 3x3 colour intrinsics (depth registered to colour)
    frame-NNNNNN.color.png|.jpg      colour image
    frame-NNNNNN.depth.png           uint16 depth, ``depth_unit_m`` metres per unit (default mm), 0 = invalid
    frame-NNNNNN.depth.npy           optional float depth in metres (0 or NaN = invalid); used instead of
                                     the .png when present (no 1 mm quantisation)
    frame-NNNNNN.label.png           optional uint8/uint16 instance ids (0 = table/background, k > 0 = object)
    frame-NNNNNN.pose.txt            4x4 camera -> world (T_world_cam), metres
    sequence.json                    optional: {"depth_is_exact": true} marks the depth as exact ground
                                     truth (synthetic scenes written by ``write_rgbd_sequence``)

The world frame is the one of ``pose.txt``. View ids are the frame numbers (ints); view names are the
six-digit frame strings. Depth is attached as an evaluation reference only; it is sensor depth unless
``sequence.json`` declares it exact, in which case reports also carry the scale truth and the matching
accuracy (as ``mg-factor demo`` does).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from mg_factor.datasets.base import LoaderConfig, SceneLoader, format_ids, load_matrix, read_rgb, \
    read_uint16_depth
from mg_factor.errors import InputError
from mg_factor.types import View, check_intrinsics, check_rigid

_FRAME = re.compile(r"^frame-(\d+)\.pose\.txt$")


@dataclass(frozen=True)
class RGBDSequenceConfig:
    """RGB-D sequence loading."""

    intrinsics_file: str = "intrinsics.K.txt"
    """Name of the 3x3 intrinsics file inside the folder (default intrinsics.K.txt)."""
    depth_unit_m: float = 0.001
    """Metres per depth-image unit (default 0.001: millimetres)."""
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    """Working resolution (default long side 512: 640x480 -> 512x384) and reference layers."""


class RGBDSequenceLoader(SceneLoader):
    """Frames of one RGB-D sequence folder; ``view_ids()`` are frame numbers with colour and pose."""

    def __init__(self, root, config: RGBDSequenceConfig = RGBDSequenceConfig()):
        root = Path(root)
        if not root.is_dir():
            raise InputError(f"{root} is not a folder (expected an RGB-D sequence with frame-NNNNNN.* files)")
        super().__init__(root, config.loader)
        self.sconfig = config
        if not self._pose_files:
            found = sorted(p.name for p in root.iterdir())[:8]
            raise InputError(f"{root} is not an RGB-D sequence: no frame-NNNNNN.pose.txt files "
                             f"(found: {', '.join(found) or 'nothing'})")
        self.K = check_intrinsics(load_matrix(root / config.intrinsics_file, (3, 3), "intrinsics"),
                                  str(root / config.intrinsics_file))
        self.depth_is_exact = _read_metadata(root).get("depth_is_exact", False) is True
        unposed = self._unposed_frames()
        if unposed:
            import logging
            logging.getLogger(__name__).warning(
                "%s: %d colour image(s) have no pose file and are ignored (frames %s)", root, len(unposed),
                format_ids(unposed[:5]) + (", ..." if len(unposed) > 5 else ""))

    def _unposed_frames(self) -> list[int]:
        """Frame numbers with a colour image but no frame-NNNNNN.pose.txt."""
        out = set()
        for p in self.root.glob("frame-*.color.*"):
            num = p.name[len("frame-"):].split(".", 1)[0]
            if num.isdigit() and int(num) not in self._pose_files:
                out.add(int(num))
        return sorted(out)

    def check_view_ids(self, view_ids: Sequence) -> list:
        unposed = [v for v in view_ids if isinstance(v, int) and v in set(self._unposed_frames())]
        if unposed:
            raise InputError(f"{self.root}: frame(s) {format_ids(unposed)} have a colour image but no pose file "
                             f"(frame-NNNNNN.pose.txt)")
        return super().check_view_ids(view_ids)

    @property
    def name(self) -> str:
        return self.root.name

    @cached_property
    def _pose_files(self) -> dict[int, Path]:
        out = {}
        for p in self.root.iterdir():
            m = _FRAME.match(p.name)
            if m:
                out[int(m.group(1))] = p
        return dict(sorted(out.items()))

    def _stem(self, i: int) -> str:
        p = self._pose_files[i]
        return p.name[: -len(".pose.txt")]

    def _color_path(self, i: int) -> Optional[Path]:
        for ext in (".color.png", ".color.jpg"):
            p = self.root / (self._stem(i) + ext)
            if p.is_file():
                return p
        return None

    def view_ids(self) -> list[int]:
        return [i for i in self._pose_files if self._color_path(i) is not None]

    def T_world_cam(self, view_id) -> np.ndarray:
        i = int(view_id)
        if i not in self._pose_files:
            raise InputError(f"{self.root}: no pose file for frame {i} (frames with poses: "
                             f"{format_ids(list(self._pose_files)[:10])}{', ...' if len(self._pose_files) > 10 else ''})")
        path = self._pose_files[i]
        return check_rigid(load_matrix(path, (4, 4), "camera pose"), "T_world_cam", str(path))

    def load_view(self, view_id) -> View:
        i = int(view_id)
        stem = self._stem(i)
        color = self._color_path(i)
        if color is None:
            raise InputError(f"{self.root}: frame {i} has no colour image {stem}.color.png")
        rgb = read_rgb(color)
        depth = labels = None
        if self.config.load_depth:
            fpath, dpath = self.root / f"{stem}.depth.npy", self.root / f"{stem}.depth.png"
            if fpath.is_file():
                depth = read_float_depth(fpath)
            elif dpath.is_file():
                depth = read_uint16_depth(dpath, self.sconfig.depth_unit_m)
        lpath = self.root / f"{stem}.label.png"
        if self.config.load_labels and lpath.is_file():
            labels = read_labels(lpath)
        view = self._finish_view(stem[len("frame-"):], rgb, self.K, self.T_world_cam(i), depth, labels)
        return replace(view, depth_is_exact=True) if self.depth_is_exact and depth is not None else view


def _read_metadata(root: Path) -> dict:
    path = root / "sequence.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {path}: {e}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object such as {{\"depth_is_exact\": true}}")
    return meta


def read_float_depth(path: Path) -> np.ndarray:
    """H x W float depth in metres from a .npy file; NaN -> 0 (invalid); negative or inf is an error."""
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read float depth {path}: {e}") from None
    if a.ndim != 2 or a.dtype.kind != "f":
        raise InputError(f"float depth {path} is {a.dtype} with shape {a.shape}, expected H x W float metres")
    a = np.nan_to_num(a.astype(np.float32), nan=0.0, posinf=-1.0, neginf=-1.0)
    if np.any(a < 0):
        raise InputError(f"float depth {path} has negative or infinite values (expected metres, 0/NaN = invalid)")
    return a


def read_labels(path: Path) -> np.ndarray:
    """Single-channel instance-id image (uint8 / uint16) as int32."""
    lab = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if lab is None or lab.ndim != 2 or lab.dtype not in (np.uint8, np.uint16):
        raise InputError(f"label image {path} is not a single-channel uint8/uint16 image")
    return lab.astype(np.int32)


def write_rgbd_sequence(scene, folder, exact_depth: bool = True) -> Path:
    """Write ``scene`` (views with depth) as a sequence folder: colour PNG, float depth .npy (metres),
    labels when present, poses and intrinsics in full float precision, and ``sequence.json``.

    Reading it back with ``load_rgbd_sequence`` gives the same RGB, K, poses, depth and labels bit for bit
    (at the scene's own resolution, i.e. ``LoaderConfig(long_side_px=None)`` or the same long side).
    """
    from mg_factor.io.atomic import atomic_write, write_json

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    K0 = scene.views[0].K
    if any(not np.array_equal(v.K, K0) for v in scene.views):
        raise InputError(f"scene '{scene.name}': the sequence layout has one intrinsics file; views differ in K")
    with atomic_write(folder / "intrinsics.K.txt", "w") as f:
        np.savetxt(f, K0, fmt="%.17g")
    for k, v in enumerate(scene.views):
        stem = f"frame-{k:06d}"
        ok, png = cv2.imencode(".png", np.ascontiguousarray(v.rgb[..., ::-1]))
        with atomic_write(folder / f"{stem}.color.png") as f:
            f.write(png.tobytes())
        if v.depth is not None:
            with atomic_write(folder / f"{stem}.depth.npy") as f:
                np.save(f, v.depth.astype(np.float32))
        if v.instance_ids is not None:
            ok, png = cv2.imencode(".png", v.instance_ids.astype(np.uint16))
            with atomic_write(folder / f"{stem}.label.png") as f:
                f.write(png.tobytes())
        with atomic_write(folder / f"{stem}.pose.txt", "w") as f:
            np.savetxt(f, v.T_world_cam, fmt="%.17g")
    write_json(folder / "sequence.json", {"depth_is_exact": bool(exact_depth), "source": scene.source,
                                         "views": [v.name for v in scene.views]})
    return folder


def load_rgbd_sequence(root, view_ids: Optional[Sequence[int]] = None,
                       config: RGBDSequenceConfig = RGBDSequenceConfig()):
    """Convenience: load the given frames (default all) of one sequence folder."""
    return RGBDSequenceLoader(root, config).load(view_ids)
