"""RGB-D sequences in the 7-Scenes / tsdf-fusion layout (e.g. ``../shared/data/tabletop_box``).

Layout::

    intrinsics.K.txt                 3x3 colour intrinsics (depth registered to colour)
    frame-NNNNNN.color.png|.jpg      colour image
    frame-NNNNNN.depth.png           uint16 depth, ``depth_unit_m`` metres per unit (default mm), 0 = invalid
    frame-NNNNNN.pose.txt            4x4 camera -> world (T_world_cam), metres

The world frame is the one of ``pose.txt``. View ids are the frame numbers (ints); view names are the
six-digit frame strings. Sensor depth is attached as an evaluation reference only.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.datasets.base import LoaderConfig, SceneLoader, format_ids, load_matrix, read_rgb, \
    read_uint16_depth
from mg_factor.errors import InputError
from mg_factor.types import View, check_rigid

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
        self.K = load_matrix(root / config.intrinsics_file, (3, 3), "intrinsics")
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
        depth = None
        if self.config.load_depth:
            dpath = self.root / f"{stem}.depth.png"
            depth = read_uint16_depth(dpath, self.sconfig.depth_unit_m) if dpath.is_file() else None
        return self._finish_view(stem[len("frame-"):], rgb, self.K, self.T_world_cam(i), depth, None)


def load_rgbd_sequence(root, view_ids: Optional[Sequence[int]] = None,
                       config: RGBDSequenceConfig = RGBDSequenceConfig()):
    """Convenience: load the given frames (default all) of one sequence folder."""
    return RGBDSequenceLoader(root, config).load(view_ids)
