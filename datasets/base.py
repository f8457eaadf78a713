"""Loader base class for posed RGB(-D) captures (in the spirit of gtsfm's ``LoaderBase``).

A loader indexes one capture folder, knows which view ids exist (pose known) and which have images,
and turns a selection of view ids into a :class:`mg_factor.types.Scene` at the working resolution:

* RGB is resized with area averaging to the working size (long side ``long_side_px``, MASt3R: 512);
* ``K`` is rescaled with the pixel-centre convention of :mod:`mg_factor.types` (centre of the top-left
  pixel at (0, 0)): ``fx' = fx * sx`` and ``cx' = (cx + 0.5) * sx - 0.5`` (same for y);
* sensor depth (metres) and label images are resized with nearest neighbour on pixel centres, so no
  value is ever interpolated across a depth edge or between two instance ids. Sensor depth is exposed
  as ``View.depth`` with ``depth_is_exact=False``: an evaluation reference, never an input.
"""
from __future__ import annotations

import abc
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from mg_factor.errors import InputError
from mg_factor.types import Scene, View


@dataclass(frozen=True)
class LoaderConfig:
    """Working resolution and which reference layers to load."""

    long_side_px: Optional[int] = 512
    """Long image side after resizing, pixels (default 512, MASt3R's working size; None = native)."""
    load_depth: bool = True
    """Attach sensor depth as ``View.depth`` (evaluation reference only; default True)."""
    load_labels: bool = True
    """Attach label images as ``View.instance_ids`` where the format has them (default True)."""


_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- resolution helpers
def working_size(hw: tuple[int, int], long_side_px: Optional[int]) -> tuple[int, int]:
    """(H', W') with the long side equal to ``long_side_px`` and the aspect ratio kept (rounded)."""
    H, W = hw
    if long_side_px is None or max(H, W) == long_side_px:
        return H, W
    s = long_side_px / max(H, W)
    return (long_side_px, max(1, int(round(W * s)))) if H >= W else (max(1, int(round(H * s))), long_side_px)


def rescale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``src_hw`` to ``dst_hw`` (pixel centres at integer coordinates).

    Pixel u (centre) covers [u - 0.5, u + 0.5]; the continuous coordinate x = u + 0.5 scales by s,
    so ``u' = (u + 0.5) * s - 0.5`` and hence ``cx' = (cx + 0.5) * s - 0.5``, ``fx' = fx * s``.
    """
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K = np.asarray(K, dtype=np.float64).copy()
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


def resize_rgb(rgb: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
    """Area-average downsampling (pixel-centre consistent); linear when upsampling."""
    if rgb.shape[:2] == tuple(dst_hw):
        return rgb
    interp = cv2.INTER_AREA if dst_hw[0] < rgb.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(rgb, (dst_hw[1], dst_hw[0]), interpolation=interp)


def resize_nearest(img: np.ndarray, dst_hw: tuple[int, int]) -> np.ndarray:
    """Nearest neighbour on pixel centres: destination u' takes source floor((u' + 0.5) / s).

    (cv2.INTER_NEAREST uses floor(u' / s), a shift of up to half a destination pixel.)
    """
    H, W = img.shape[:2]
    if (H, W) == tuple(dst_hw):
        return img
    rows = np.minimum(((np.arange(dst_hw[0]) + 0.5) * (H / dst_hw[0])).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(dst_hw[1]) + 0.5) * (W / dst_hw[1])).astype(np.int64), W - 1)
    return img[rows[:, None], cols[None, :]]


# --------------------------------------------------------------------------- file helpers
def require_file(path: Path, what: str) -> Path:
    """Return ``path`` if it is a file, else raise one clear InputError naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing {what}: {path}")
    return path


MAX_IMAGE_PIXELS = 64_000_000
"""Largest image decoded, pixels (64 MP, e.g. 8000 x 8000): larger headers are refused before decoding."""


def _decode_image(path: Path, what: str, flags: int) -> np.ndarray:
    """Decode an image file with OpenCV, or InputError naming it. The decoder's own complaints (libpng
    "Read Error", libjpeg warnings) are muted: the one-line error says what went wrong."""
    path = require_file(path, what)
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise InputError(f"cannot read {what} {path}: {e.strerror or e}") from None
    if buf.size == 0:
        raise InputError(f"{what} {path} is empty")
    with _muted_stderr():
        try:
            ok = cv2.haveImageReader(str(path))
            img = cv2.imdecode(buf, flags) if ok else None
        except cv2.error as e:
            raise InputError(f"cannot decode {what} {path}: {' '.join(str(e).split())[:160]}") from None
    if img is None:
        raise InputError(f"cannot decode {what} {path}: not an image OpenCV reads, or truncated")
    if img.shape[0] * img.shape[1] > MAX_IMAGE_PIXELS:
        raise InputError(f"{what} {path} is {img.shape[1]}x{img.shape[0]}, above {MAX_IMAGE_PIXELS // 10**6} MP")
    return img


class _muted_stderr:
    """Redirect file descriptor 2 to /dev/null inside the block (C libraries print there directly)."""

    def __enter__(self):
        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        except OSError:
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)


def read_rgb(path: Path) -> np.ndarray:
    img = _decode_image(path, "colour image", cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def read_uint16_depth(path: Path, metres_per_unit: float) -> np.ndarray:
    raw = _decode_image(path, "depth image", cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(f"depth image {path} is {raw.dtype} with shape {raw.shape}, expected single-channel uint16")
    return raw.astype(np.float32) * np.float32(metres_per_unit)


def load_matrix(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    """Load a .npy or whitespace text matrix and check its shape and finiteness."""
    from mg_factor.io.safe_load import load_npy, text_matrix

    path = require_file(path, what)
    a = load_npy(path, what) if path.suffix == ".npy" else text_matrix(path, what)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise InputError(f"{what} {path} has dtype {a.dtype}, expected real numbers")
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise InputError(f"{what} {path} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} {path} contains NaN/inf")
    return a


def format_ids(ids: Sequence) -> str:
    ids = list(ids)
    return ", ".join(str(i) for i in ids) if ids else "none"


# --------------------------------------------------------------------------- base class
class SceneLoader(abc.ABC):
    """One capture folder: view ids with known poses, a subset with images, views on demand.

    Subclasses implement :meth:`view_ids`, :meth:`T_world_cam` and :meth:`load_view`; :meth:`load`
    builds the Scene. ``view_ids()`` lists only views that can actually be loaded (images present).
    """

    def __init__(self, root, config: LoaderConfig = LoaderConfig()):
        self.root = Path(root)
        self.config = config

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """Scene name used in reports."""

    @abc.abstractmethod
    def view_ids(self) -> list:
        """Ids of the views that have images, ascending."""

    @abc.abstractmethod
    def T_world_cam(self, view_id) -> np.ndarray:
        """4x4 camera -> world pose of ``view_id`` (metres), without reading images."""

    @abc.abstractmethod
    def load_view(self, view_id) -> View:
        """The view at the working resolution."""

    def __len__(self) -> int:
        return len(self.view_ids())

    def poses(self, view_ids: Optional[Sequence] = None) -> list[np.ndarray]:
        return [self.T_world_cam(v) for v in (self.view_ids() if view_ids is None else view_ids)]

    def check_view_ids(self, view_ids: Sequence) -> list:
        """Raise one InputError naming every requested view without images (and listing what is there)."""
        have = self.view_ids()
        missing = [v for v in view_ids if v not in have]
        if missing:
            raise InputError(f"{self.root}: requested view(s) {format_ids(missing)} have no images; "
                             f"views with images: {format_ids(have)}")
        if len(set(view_ids)) != len(view_ids):
            raise InputError(f"{self.root}: duplicate view ids in {list(view_ids)}")
        return list(view_ids)

    def load(self, view_ids: Optional[Sequence] = None) -> Scene:
        """Scene of the requested views (default: all views with images)."""
        ids = self.check_view_ids(list(self.view_ids() if view_ids is None else view_ids))
        return Scene(self.name, tuple(self.load_view(v) for v in ids), source=str(self.root))

    # shared by subclasses
    def _finish_view(self, name: str, rgb: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                     depth: Optional[np.ndarray] = None, labels: Optional[np.ndarray] = None) -> View:
        src_hw = rgb.shape[:2]
        dst_hw = working_size(src_hw, self.config.long_side_px)
        K = np.asarray(K, dtype=np.float64)
        H, W = src_hw
        # A principal point far from the image centre means K belongs to another resolution (e.g. a 640x360
        # image with the 1280x720 K): blame the image here, not the stereo stage later.
        if not (0.2 * W < K[0, 2] < 0.8 * W and 0.2 * H < K[1, 2] < 0.8 * H):
            raise InputError(f"view '{name}': colour image is {W}x{H} but its intrinsics have the principal point at "
                             f"({K[0, 2]:.1f}, {K[1, 2]:.1f}), far from the image centre: the image does not have the "
                             f"resolution K was calibrated for (about {2 * K[0, 2] + 1:.0f}x{2 * K[1, 2] + 1:.0f})")
        if depth is not None and not np.any(np.isfinite(depth) & (depth > 0)):
            # Sensor depth is an evaluation reference only: a blank one must not stop the reconstruction.
            _log.warning("view '%s': sensor depth has no valid pixel; it is only an evaluation reference, so the "
                         "depth metrics skip this view", name)
            depth = None
        for what, a in (("depth", depth), ("label", labels)):
            if a is not None and a.shape[:2] != src_hw:
                raise InputError(f"view '{name}': {what} image is {a.shape[:2]}, colour image is {src_hw}")
        return View(name=name, rgb=resize_rgb(rgb, dst_hw), K=rescale_intrinsics(K, src_hw, dst_hw),
                    T_world_cam=T_world_cam,
                    depth=None if depth is None else resize_nearest(depth, dst_hw),
                    instance_ids=None if labels is None else resize_nearest(labels, dst_hw).astype(np.int32),
                    depth_is_exact=False)


# --------------------------------------------------------------------------- opening a capture
FORMATS = ("auto", "graspnet", "rgbd-sequence")


def detect_format(path) -> str:
    """'graspnet' for a GraspNet scene (or a root with one scene), 'rgbd-sequence' for frame-*.pose.txt files."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path} is not a folder (expected a GraspNet-1Billion scene or an RGB-D sequence)")
    if (path / "realsense").is_dir() or (path / "kinect").is_dir() or (path / "scenes").is_dir():
        return "graspnet"
    if any(path.glob("frame-*.pose.txt")):
        return "rgbd-sequence"
    found = sorted(p.name for p in path.iterdir())[:8]
    raise InputError(f"{path} is neither a GraspNet-1Billion scene (realsense/, kinect/ or scenes/ inside) nor an "
                     f"RGB-D sequence (frame-NNNNNN.pose.txt files); found: {', '.join(found) or 'nothing'}")


def open_capture(path, fmt: str = "auto", camera: str = "realsense",
                 loader: LoaderConfig = LoaderConfig()) -> SceneLoader:
    """The loader for ``path``: ``fmt`` is 'auto', 'graspnet' or 'rgbd-sequence'; ``camera`` is GraspNet's."""
    from mg_factor.datasets.graspnet import GraspNetConfig, GraspNetLoader
    from mg_factor.datasets.rgbd_sequence import RGBDSequenceConfig, RGBDSequenceLoader

    if fmt not in FORMATS:
        raise InputError(f"unknown capture format '{fmt}', choose from {', '.join(FORMATS)}")
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "graspnet":
        return GraspNetLoader(path, GraspNetConfig(camera=camera, loader=loader))
    return RGBDSequenceLoader(path, RGBDSequenceConfig(loader=loader))
