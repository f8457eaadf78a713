"""COLMAP interoperability through pycolmap: sparse models, dense workspaces, depth/normal maps, fusion.

Pixel conventions (the one thing to get right here):

* mg-factor (OpenCV): the centre of the top-left pixel is (0, 0).
* COLMAP SfM (keypoints, sparse models): the top-left pixel's *corner* is (0, 0), so its centre is
  (0.5, 0.5) and ``cx_colmap = cx + 0.5`` (:data:`SFM` convention below).
* COLMAP MVS (``patch_match_stereo``, ``stereo_fusion``) unprojects the depth at integer pixel index
  (col, row) as ``K^-1 [col, row, 1]`` with the *sparse model's* K, i.e. it treats pixel indices as
  centre coordinates without the 0.5 shift (colmap/colmap#534, #1515). A dense workspace whose
  sparse model carried ``cx + 0.5`` would therefore unproject our depth maps half a pixel off
  (2-3 mm laterally at 0.5 m on a 160 px image). :func:`write_dense_workspace` writes its cameras in
  the :data:`MVS` convention (``cx_colmap = cx``) so COLMAP's fusion sees exactly our rays, and
  :func:`colmap_depth_to_world` reads COLMAP-made depth maps with the same rule.

Depth/normal map files use COLMAP's dense array format: an ASCII header ``"width&height&channels&"``
followed by float32 little-endian data, channel planes one after another, each plane row by row
(COLMAP's ``read_write_dense.py`` writes the (W, H, C) array in Fortran order). Measured with pycolmap
4.2.1: ``stereo_fusion`` reads normal maps in this planar layout, while ``pycolmap.NormalMap.from_array`` /
``to_array`` treat the data as interleaved (H x W x 3 in C order), so normals round-tripped through
those bindings come out scrambled; this module reads and writes the files itself.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import open3d as o3d
import pycolmap

from mg_factor.errors import DegenerateError, InputError
from mg_factor.io.atomic import atomic_path, atomic_write
from mg_factor.types import (Scene, View, backproject, invert_rigid, pixel_grid, project, transform)

SFM = "sfm"
"""COLMAP SfM pixel convention: principal point = ours + 0.5 (top-left pixel corner at (0, 0))."""
MVS = "mvs"
"""COLMAP MVS pixel convention: pixel indices are coordinates, principal point = ours."""
_OFFSET = {SFM: 0.5, MVS: 0.0}


@dataclass(frozen=True)
class DenseWorkspaceConfig:
    """How :func:`write_dense_workspace` builds a workspace for COLMAP's ``stereo_fusion``."""

    input_type: str = "geometric"
    """Depth/normal map kind written and later read by fusion: 'geometric' or 'photometric' (default 'geometric')."""
    overlap_stride_px: int = 8
    """Stride of the pixel grid whose unprojected depths become the sparse points that tell COLMAP which
    views overlap (``Model::GetMaxOverlappingImages`` counts shared sparse points), pixels (default 8)."""
    overlap_max_rel_depth_error: float = 0.01
    """A grid point counts as seen by another view when its projected depth agrees with that view's depth
    map to this relative error (default 0.01, COLMAP fusion's own ``max_depth_error``)."""
    image_ext: str = ".png"
    """Image file suffix in ``images/``; PNG keeps the colours lossless (default '.png')."""
    pixel_convention: str = MVS
    """Principal point written to the workspace's cameras: 'mvs' (default; cx_colmap = cx, what COLMAP's MVS
    code needs to unproject pixel centres correctly) or 'sfm' (cx + 0.5; makes COLMAP's fusion place every
    point half a pixel off, kept only to demonstrate the effect)."""


@dataclass(frozen=True)
class FusionConfig:
    """Options for COLMAP's ``stereo_fusion`` (``pycolmap.StereoFusionOptions``)."""

    min_num_pixels: int = 2
    """Pixels (over all views) a fused point needs; COLMAP's default 5 assumes many views (default 2)."""
    max_reproj_error_px: float = 2.0
    """Reprojection gate between a reference pixel and a candidate, pixels (COLMAP default 2.0)."""
    max_depth_error: float = 0.01
    """Relative depth gate |z_proj - z| / z (COLMAP default 0.01)."""
    max_normal_error_deg: float = 10.0
    """Normal-direction gate, degrees (COLMAP default 10)."""
    num_threads: int = -1
    """Worker threads, -1 = all cores (default -1)."""


@dataclass(frozen=True)
class ColmapCloud:
    """Output of :func:`run_stereo_fusion`.

    Attributes:
        points: N x 3 float64 world points, metres.
        colors: N x 3 uint8 RGB.
        normals: N x 3 float64 unit normals (world frame).
        visibility: list of N arrays of view indices (scene order) that contributed to each point.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    visibility: list

    def __len__(self) -> int:
        return int(self.points.shape[0])


# --------------------------------------------------------------------------- cameras and poses
def _check_convention(convention: str) -> float:
    if convention not in _OFFSET:
        raise InputError(f"pixel convention '{convention}' is not one of {sorted(_OFFSET)}")
    return _OFFSET[convention]


def camera_from_K(K: np.ndarray, hw: tuple[int, int], camera_id: int, convention: str = SFM) -> pycolmap.Camera:
    """A COLMAP PINHOLE camera for our intrinsics ``K`` at image size ``hw`` = (H, W)."""
    off = _check_convention(convention)
    if abs(K[0, 1]) > 1e-9:
        raise InputError(f"camera {camera_id}: K has skew {K[0, 1]}; COLMAP's PINHOLE model has none")
    H, W = hw
    return pycolmap.Camera(model="PINHOLE", width=int(W), height=int(H), camera_id=int(camera_id),
                           params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + off, float(K[1, 2]) + off])


def K_from_camera(camera: pycolmap.Camera, convention: str = SFM, where: str = "") -> np.ndarray:
    """Our 3x3 K (pixel centres at integers) from a COLMAP PINHOLE / SIMPLE_PINHOLE camera."""
    off = _check_convention(convention)
    model = camera.model.name
    p = np.asarray(camera.params, dtype=np.float64)
    if model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_PINHOLE":
        fx, cx, cy = p
        fy = fx
    else:
        raise InputError(f"{where or 'camera'} {camera.camera_id}: model {model} has lens distortion; "
                         "undistort first (pycolmap.undistort_images / colmap image_undistorter)")
    return np.array([[fx, 0.0, cx - off], [0.0, fy, cy - off], [0.0, 0.0, 1.0]])


def rigid_from_T(T_cam_world: np.ndarray) -> pycolmap.Rigid3d:
    """pycolmap ``cam_from_world`` from a 4x4 world -> camera transform."""
    return pycolmap.Rigid3d(np.ascontiguousarray(T_cam_world[:3, :4], dtype=np.float64))


def T_world_cam_from_image(image: pycolmap.Image) -> np.ndarray:
    """4x4 camera -> world transform of a registered COLMAP image (inverse of its ``cam_from_world``)."""
    T_cam_world = np.eye(4)
    T_cam_world[:3, :4] = np.asarray(image.cam_from_world().matrix())
    return invert_rigid(T_cam_world)


def image_file_name(view: View, ext: str = ".png") -> str:
    """File name of a view's image inside a COLMAP ``images/`` folder."""
    return f"{view.name}{ext}"


def scene_to_reconstruction(scene: Scene, convention: str = SFM, ext: str = ".png",
                            keypoints: Optional[Sequence[np.ndarray]] = None) -> pycolmap.Reconstruction:
    """Registered COLMAP reconstruction with one PINHOLE camera per view (ids = view index + 1).

    ``keypoints`` (optional, per view N x 2 in *our* pixel convention) become the images' points2D.
    """
    off = _check_convention(convention)
    rec = pycolmap.Reconstruction()
    for k, v in enumerate(scene.views):
        rec.add_camera_with_trivial_rig(camera_from_K(v.K, v.hw, k + 1, convention))
        kp = np.zeros((0, 2)) if keypoints is None else np.asarray(keypoints[k], dtype=np.float64) + off
        image = pycolmap.Image(name=image_file_name(v, ext), keypoints=kp, camera_id=k + 1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, rigid_from_T(v.T_cam_world))
    return rec


def read_image_rgb(path: Path) -> np.ndarray:
    """H x W x 3 uint8 RGB, or InputError naming the file."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot read image (missing or not an image)")
    return np.ascontiguousarray(img[..., ::-1])


def reconstruction_to_scene(rec: pycolmap.Reconstruction, image_dir, name: str = "colmap",
                            convention: str = SFM) -> Scene:
    """A Scene from a COLMAP reconstruction's registered images (sorted by name) and ``image_dir``.

    Raises InputError for distorted camera models, missing images or image sizes that disagree with
    their cameras.
    """
    image_dir = Path(image_dir)
    views = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        im = rec.image(image_id)
        cam = rec.camera(im.camera_id)
        rgb = read_image_rgb(image_dir / im.name)
        if rgb.shape[:2] != (cam.height, cam.width):
            raise InputError(f"{image_dir / im.name}: image is {rgb.shape[1]}x{rgb.shape[0]}, its COLMAP camera "
                             f"{cam.camera_id} says {cam.width}x{cam.height}")
        views.append(View(Path(im.name).stem, rgb, K_from_camera(cam, convention, f"image '{im.name}' camera"),
                          T_world_cam_from_image(im)))
    if len(views) < 2:
        raise InputError(f"COLMAP model for '{name}' has {len(views)} registered images; need at least 2")
    return Scene(name, tuple(views), str(image_dir))


def write_images(scene: Scene, image_dir, ext: str = ".png") -> list[str]:
    """Write every view's RGB into ``image_dir`` (atomically); returns the file names."""
    image_dir = Path(image_dir)
    names = []
    for v in scene.views:
        name = image_file_name(v, ext)
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(v.rgb[..., ::-1]))
        if not ok:
            raise InputError(f"view '{v.name}': OpenCV cannot encode its image as '{ext}'")
        with atomic_write(image_dir / name) as f:
            f.write(buf.tobytes())
        names.append(name)
    return names


def write_reconstruction(rec: pycolmap.Reconstruction, model_dir) -> Path:
    """Write a binary model into ``model_dir``, replacing it only once all files are written."""
    model_dir = Path(model_dir)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{model_dir.name}.", dir=model_dir.parent))
    try:
        rec.write(str(tmp))
        if model_dir.exists():
            shutil.rmtree(model_dir)
        os.replace(tmp, model_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return model_dir


def write_sparse_workspace(scene: Scene, out_dir, ext: str = ".png") -> Path:
    """``out_dir/images/`` + ``out_dir/sparse/`` (SfM convention, no points): the input COLMAP's
    ``point_triangulator`` / ``image_undistorter`` expect for a capture with known K and poses."""
    out_dir = Path(out_dir)
    write_images(scene, out_dir / "images", ext)
    write_reconstruction(scene_to_reconstruction(scene, SFM, ext), out_dir / "sparse")
    return out_dir


def read_colmap_model(model_dir) -> pycolmap.Reconstruction:
    """Read a COLMAP sparse model folder (binary or text), or InputError naming the folder / file / field.

    The files are checked first (:func:`check_model_files`): pycolmap aborts the whole process (glog fatal)
    or allocates without bound on some truncated or garbage files, so they must never reach it unchecked."""
    model_dir = Path(model_dir)
    have = {p.name for p in model_dir.glob("*")} if model_dir.is_dir() else set()
    if not ({"cameras.bin", "images.bin"} <= have or {"cameras.txt", "images.txt"} <= have):
        raise InputError(f"{model_dir}: not a COLMAP sparse model (needs cameras.bin/images.bin or .txt)")
    check_model_files(model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001 -- pycolmap raises ValueError / IndexError / RuntimeError on bad models
        raise InputError(f"{model_dir}: COLMAP cannot read this model ({' '.join(str(e).split())[:200]})") from None


# --------------------------------------------------------------------------- checking user-supplied models
_CAMERA_MODEL_PARAMS: dict = {}


def _camera_model_params() -> dict:
    """{COLMAP camera model id: number of parameters}, from pycolmap itself."""
    if not _CAMERA_MODEL_PARAMS:
        for name, model in pycolmap.CameraModelId.__members__.items():
            if name != "INVALID":
                _CAMERA_MODEL_PARAMS[int(model.value)] = len(pycolmap.Camera.create_from_model_id(1, model, 1.0, 1, 1).params)
    return _CAMERA_MODEL_PARAMS


class _Reader:
    """Little-endian cursor over one binary model file; every read past the end is an InputError."""

    def __init__(self, path: Path):
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def fail(self, what: str) -> InputError:
        return InputError(f"{self.path}: {what} (at byte {self.pos} of {len(self.data)}); not a valid COLMAP "
                          "binary model file")

    def take(self, fmt: str, field: str):
        import struct
        n = struct.calcsize("<" + fmt)
        if self.pos + n > len(self.data):
            raise self.fail(f"truncated while reading {field}")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += n
        return out if len(out) > 1 else out[0]

    def count(self, field: str, min_record_bytes: int) -> int:
        n = self.take("Q", field)
        if n * min_record_bytes > len(self.data) - self.pos:
            raise self.fail(f"{field} = {n} cannot fit in the remaining {len(self.data) - self.pos} bytes")
        return n

    def name(self, field: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self.fail(f"truncated while reading {field}")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail(f"{field} is not UTF-8 text") from None

    def done(self) -> None:
        if self.pos != len(self.data):
            raise self.fail(f"{len(self.data) - self.pos} bytes left over after the last record")


def check_model_files(model_dir) -> None:
    """Structural check of a COLMAP model's files (binary or text): record layout, counts against file
    sizes, camera model ids, and that every id a record refers to exists. InputError naming the file and field."""
    model_dir = Path(model_dir)
    if (model_dir / "cameras.bin").is_file():
        _check_binary_model(model_dir)
    else:
        _check_text_model(model_dir)


def _check_binary_model(d: Path) -> None:
    nparams = _camera_model_params()
    r = _Reader(d / "cameras.bin")
    cams = set()
    for k in range(r.count("number of cameras", 24)):
        cid, model, w, h = r.take("IiQQ", f"camera #{k}")
        if model not in nparams:
            raise r.fail(f"camera {cid}: unknown camera model id {model}")
        if not (0 < w <= 1_000_000 and 0 < h <= 1_000_000):
            raise r.fail(f"camera {cid}: image size {w}x{h} is not plausible")
        if cid in cams:
            raise r.fail(f"camera id {cid} appears twice")
        cams.add(cid)
        r.take("d" * nparams[model], f"camera {cid} parameters")
    r.done()
    rigs = set()
    if (d / "rigs.bin").is_file():
        r = _Reader(d / "rigs.bin")
        for k in range(r.count("number of rigs", 16)):
            rig_id, n_sensors = r.take("II", f"rig #{k}")
            if n_sensors < 1 or n_sensors * 8 > len(r.data) - r.pos + 8:
                raise r.fail(f"rig {rig_id}: {n_sensors} sensors")
            sensors = [r.take("iI", f"rig {rig_id} reference sensor")]
            for s in range(n_sensors - 1):
                sensors.append(r.take("iI", f"rig {rig_id} sensor #{s + 1}"))
                if r.take("B", f"rig {rig_id} sensor pose flag"):
                    r.take("d" * 7, f"rig {rig_id} sensor pose")
            for typ, sid in sensors:
                if typ == 0 and sid not in cams:
                    raise r.fail(f"rig {rig_id} refers to camera {sid}, which cameras.bin lacks")
            rigs.add(rig_id)
        r.done()
    r = _Reader(d / "images.bin")
    images = {}
    for k in range(r.count("number of images", 73)):
        iid = r.take("I", f"image #{k} id")
        r.take("d" * 7, f"image {iid} pose")
        cid = r.take("I", f"image {iid} camera id")
        if cid not in cams:
            raise r.fail(f"image {iid} refers to camera {cid}, which cameras.bin lacks")
        r.name(f"image {iid} name")
        n2d = r.count(f"image {iid} number of 2D points", 24)
        r.pos += 24 * n2d
        if iid in images:
            raise r.fail(f"image id {iid} appears twice")
        images[iid] = n2d
    r.done()
    if (d / "frames.bin").is_file():
        r = _Reader(d / "frames.bin")
        for k in range(r.count("number of frames", 68)):
            fid, rig_id = r.take("II", f"frame #{k}")
            if rigs and rig_id not in rigs:
                raise r.fail(f"frame {fid} refers to rig {rig_id}, which rigs.bin lacks")
            r.take("d" * 7, f"frame {fid} pose")
            n = r.take("I", f"frame {fid} number of data ids")
            for _ in range(n):
                typ, sid, data_id = r.take("iIQ", f"frame {fid} data id")
                if typ == 0 and (sid not in cams or data_id not in images):
                    raise r.fail(f"frame {fid} refers to camera {sid} / image {data_id}, which the model lacks")
        r.done()
    if (d / "points3D.bin").is_file():
        r = _Reader(d / "points3D.bin")
        for k in range(r.count("number of 3D points", 43)):
            pid = r.take("Q", f"point #{k} id")
            r.take("dddBBBd", f"point {pid} position / colour / error")
            for _ in range(r.count(f"point {pid} track length", 8)):
                iid, idx = r.take("II", f"point {pid} track")
                if iid not in images or idx >= images[iid]:
                    raise r.fail(f"point {pid} refers to 2D point {idx} of image {iid}, which images.bin lacks")
        r.done()


def _check_text_model(d: Path) -> None:
    """Text models: every record line has the right number of fields of the right type."""
    nparams = {pycolmap.CameraModelId.__members__[n].name: v for n, v in
               ((n, _camera_model_params()[int(m.value)]) for n, m in pycolmap.CameraModelId.__members__.items()
                if n != "INVALID")}

    def lines(name):
        path = d / name
        if not path.is_file():
            return path, []
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError) as e:
            raise InputError(f"{path}: not a COLMAP text model file ({e})") from None
        return path, [(n + 1, ln.split()) for n, ln in enumerate(text.splitlines()) if ln.strip() and
                      not ln.lstrip().startswith("#")]

    def nums(path, n, fields, kinds):
        try:
            return [int(f) if k == "i" else float(f) for f, k in zip(fields, kinds)]
        except ValueError:
            raise InputError(f"{path} line {n}: expected numbers, got {' '.join(fields)[:80]!r}") from None

    path, rows = lines("cameras.txt")
    cams = set()
    for n, f in rows:
        if len(f) < 4 or f[1] not in nparams or len(f) != 4 + nparams[f[1]]:
            raise InputError(f"{path} line {n}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]' with a known model")
        cid, w, h = nums(path, n, [f[0], f[2], f[3]], "iii")
        nums(path, n, f[4:], "f" * len(f[4:]))
        if not (0 < w <= 1_000_000 and 0 < h <= 1_000_000):
            raise InputError(f"{path} line {n}: camera {cid} size {w}x{h} is not plausible")
        cams.add(cid)
    path = d / "images.txt"
    try:
        raw = [ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.lstrip().startswith("#")]
    except (UnicodeDecodeError, OSError) as e:
        raise InputError(f"{path}: not a COLMAP text model file ({e})") from None
    while raw and not raw[-1].strip():
        raw.pop()
    images = {}
    for k in range(0, len(raw), 2):
        f = raw[k].split()
        if len(f) < 10:
            raise InputError(f"{path}: image record {k // 2 + 1}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                             f"NAME', got {raw[k][:80]!r}")
        vals = nums(path, k + 1, f[:9], "ifffffffi")
        if vals[8] not in cams:
            raise InputError(f"{path}: image {vals[0]} refers to camera {vals[8]}, which cameras.txt lacks")
        pts = raw[k + 1].split() if k + 1 < len(raw) else []
        if len(pts) % 3:
            raise InputError(f"{path}: image {vals[0]}: 2D-point line is not 'X Y POINT3D_ID' triples")
        nums(path, k + 2, pts, "ffi" * (len(pts) // 3))
        images[vals[0]] = len(pts) // 3
    path, rows = lines("points3D.txt")
    for n, f in rows:
        if len(f) < 8 or (len(f) - 8) % 2:
            raise InputError(f"{path} line {n}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[]'")
        vals = nums(path, n, f, "ifffiiif" + "ii" * ((len(f) - 8) // 2))
        for iid, idx in zip(vals[8::2], vals[9::2]):
            if iid not in images or not 0 <= idx < images[iid]:
                raise InputError(f"{path} line {n}: point {vals[0]} refers to 2D point {idx} of image {iid}, "
                                 "which images.txt lacks")


# --------------------------------------------------------------------------- dense arrays
def write_colmap_array(path, array: np.ndarray) -> None:
    """Write an H x W (depth) or H x W x C (normal) float array in COLMAP's dense ``.bin`` format."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise InputError(f"{path}: COLMAP dense arrays are H x W or H x W x C, got shape {np.shape(array)}")
    H, W, C = a.shape
    with atomic_write(path, "wb") as f:
        f.write(f"{W}&{H}&{C}&".encode("ascii"))
        f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())  # plane by plane, row by row


def read_colmap_array(path) -> np.ndarray:
    """Read a COLMAP dense ``.bin`` array: H x W for one channel, else H x W x C (float32)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read COLMAP dense array ({e.strerror})") from None
    parts = data.split(b"&", 3)
    try:
        W, H, C = (int(p) for p in parts[:3])
    except (ValueError, IndexError):
        raise InputError(f"{path}: no 'width&height&channels&' header; not a COLMAP dense array") from None
    body = parts[3] if len(parts) > 3 else b""
    if W <= 0 or H <= 0 or C <= 0 or len(body) != 4 * W * H * C:
        raise InputError(f"{path}: header says {W}x{H}x{C} floats ({4 * W * H * C} bytes), body has {len(body)} bytes")
    a = np.frombuffer(body, dtype="<f4").reshape(C, H, W).transpose(1, 2, 0).astype(np.float32)
    return a[..., 0] if C == 1 else a


def _central_difference(P: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Derivative of the point map along ``axis`` (1 = u, 0 = v): central where both neighbours are valid,
    one-sided where only one is; returns (H x W x 3 difference per pixel step, H x W ok)."""
    nxt = [slice(None)] * 2
    prv = [slice(None)] * 2
    nxt[axis], prv[axis] = slice(1, None), slice(None, -1)
    step = P[tuple(nxt)] - P[tuple(prv)]            # P[k+1] - P[k], stored at k
    ok_step = valid[tuple(nxt)] & valid[tuple(prv)]
    fwd, ok_f = np.zeros_like(P), np.zeros(valid.shape, bool)
    bwd, ok_b = np.zeros_like(P), np.zeros(valid.shape, bool)
    fwd[tuple(prv)], ok_f[tuple(prv)] = step, ok_step   # forward difference of pixel k
    bwd[tuple(nxt)], ok_b[tuple(nxt)] = step, ok_step   # backward difference of pixel k+1
    d = np.where((ok_f & ok_b)[..., None], 0.5 * (fwd + bwd), np.where(ok_f[..., None], fwd, bwd))
    return d, ok_f | ok_b


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """H x W x 3 unit normals in the camera frame, facing the camera (n . ray < 0), from a z-depth map.

    Cross product of the back-projected point map's central differences (one-sided at borders and holes);
    pixels without a valid neighbour in both directions get the reversed viewing ray.
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    P = backproject(pixel_grid(H, W), depth, K)
    valid = depth > 0
    du, ok_u = _central_difference(P, valid, 1)
    dv, ok_v = _central_difference(P, valid, 0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ray = backproject(pixel_grid(H, W), np.ones((H, W)), K)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    good = (ok_u & ok_v & valid)[..., None] & (norm > 0)
    n = np.where(good, n / np.maximum(norm, 1e-300), -ray)
    n[np.sum(n * ray, axis=-1) > 0] *= -1
    return n.astype(np.float32)


# --------------------------------------------------------------------------- dense workspace
def _overlap_tracks(scene: Scene, depths: Sequence[np.ndarray], config: DenseWorkspaceConfig):
    """Sparse points from the depth maps: (xyz list, per view list of uv (ours), track lists)."""
    H, W = scene.hw
    s = config.overlap_stride_px
    grid = pixel_grid(H, W)[s // 2::s, s // 2::s].reshape(-1, 2)
    cols, rows = grid[:, 0].astype(int), grid[:, 1].astype(int)
    xyz_all, tracks, kps = [], [], [[] for _ in scene.views]
    for i, vi in enumerate(scene.views):
        z = depths[i][rows, cols].astype(np.float64)
        ok = z > 0
        Xw = transform(vi.T_world_cam, backproject(grid[ok], z[ok], vi.K))
        obs = [[(i, uv)] for uv in grid[ok]]
        for j, vj in enumerate(scene.views):
            if j == i:
                continue
            uv, zc = project(transform(vj.T_cam_world, Xw), vj.K)
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            inb = (zc > 0) & (u >= 0) & (v >= 0) & (u < W) & (v < H)
            zj = np.zeros_like(zc)
            zj[inb] = depths[j][v[inb], u[inb]]
            seen = inb & (zj > 0) & (np.abs(zj - zc) <= config.overlap_max_rel_depth_error * np.maximum(zj, 1e-12))
            for k in np.flatnonzero(seen):
                obs[k].append((j, uv[k]))
        for X, o in zip(Xw, obs):
            if len(o) < 2:
                continue
            xyz_all.append(X)
            t = []
            for view, uv in o:
                t.append((view, len(kps[view])))
                kps[view].append(uv)
            tracks.append(t)
    return xyz_all, [np.array(k).reshape(-1, 2) for k in kps], tracks


def _check_depths(scene: Scene, depths: Sequence[np.ndarray], what: str = "depth") -> list[np.ndarray]:
    if len(depths) != len(scene):
        raise InputError(f"{len(depths)} {what} maps for {len(scene)} views of scene '{scene.name}'")
    out = []
    for v, d in zip(scene.views, depths):
        d = np.asarray(d, dtype=np.float32)
        if d.shape != v.hw:
            raise InputError(f"view '{v.name}': {what} map is {d.shape}, image is {v.hw}")
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise InputError(f"view '{v.name}': {what} map has NaN/inf or negative values")
        out.append(d)
    return out


def write_dense_workspace(scene: Scene, depths: Sequence[np.ndarray], out_dir,
                          normals: Optional[Sequence[np.ndarray]] = None,
                          config: DenseWorkspaceConfig = DenseWorkspaceConfig()) -> Path:
    """A COLMAP dense workspace holding our depth maps, ready for ``pycolmap.stereo_fusion``.

    Layout (as ``pycolmap.undistort_images(output_type='COLMAP')`` + ``patch_match_stereo`` leave it)::

        images/NAME.png                         the views' RGB
        sparse/{cameras,images,points3D,...}.bin  PINHOLE cameras in the MVS convention (see module doc),
                                                poses, and sparse points from the depth maps (overlap graph)
        stereo/depth_maps/NAME.png.<type>.bin   z-depth, metres, 0 = none
        stereo/normal_maps/NAME.png.<type>.bin  camera-frame unit normals (from depth when not given)
        stereo/consistency_graphs/              (empty)
        stereo/patch-match.cfg, stereo/fusion.cfg
    """
    out_dir = Path(out_dir)
    depths = _check_depths(scene, depths)
    if normals is not None and len(normals) != len(scene):
        raise InputError(f"{len(normals)} normal maps for {len(scene)} views of scene '{scene.name}'")
    if config.input_type not in ("geometric", "photometric"):
        raise InputError(f"DenseWorkspaceConfig.input_type '{config.input_type}' is not 'geometric' or 'photometric'")
    names = write_images(scene, out_dir / "images", config.image_ext)
    xyz, kps, tracks = _overlap_tracks(scene, depths, config)
    rec = scene_to_reconstruction(scene, config.pixel_convention, config.image_ext, keypoints=kps)
    for X, t in zip(xyz, tracks):
        track = pycolmap.Track()
        for view, idx in t:
            track.add_element(view + 1, idx)
        rec.add_point3D(np.asarray(X, dtype=np.float64), track)
    write_reconstruction(rec, out_dir / "sparse")
    stereo = out_dir / "stereo"
    (stereo / "consistency_graphs").mkdir(parents=True, exist_ok=True)
    for k, (v, name) in enumerate(zip(scene.views, names)):
        write_colmap_array(stereo / "depth_maps" / f"{name}.{config.input_type}.bin", depths[k])
        n = normals_from_depth(depths[k], v.K) if normals is None else np.asarray(normals[k], np.float32)
        if n.shape != v.hw + (3,):
            raise InputError(f"view '{v.name}': normal map is {n.shape}, expected {v.hw + (3,)}")
        write_colmap_array(stereo / "normal_maps" / f"{name}.{config.input_type}.bin", n)
    with atomic_write(stereo / "patch-match.cfg", "w") as f:
        f.write("".join(f"{n}\n__auto__, {min(20, len(names) - 1)}\n" for n in names))
    with atomic_write(stereo / "fusion.cfg", "w") as f:
        f.write("".join(f"{n}\n" for n in names))
    return out_dir


def read_dense_depth_maps(workspace, input_type: str = "geometric") -> dict:
    """{image name: H x W depth} for every depth map in ``workspace/stereo/depth_maps``."""
    d = Path(workspace) / "stereo" / "depth_maps"
    suffix = f".{input_type}.bin"
    files = sorted(d.glob(f"*{suffix}")) if d.is_dir() else []
    if not files:
        raise InputError(f"{d}: no '*{suffix}' depth maps (run patch_match_stereo or write_dense_workspace first)")
    return {p.name[: -len(suffix)]: read_colmap_array(p) for p in files}


def colmap_depth_to_world(depth: np.ndarray, camera: pycolmap.Camera, image: pycolmap.Image) -> np.ndarray:
    """N x 3 world points of a COLMAP-made depth map's valid pixels, unprojected as COLMAP's MVS does
    (integer pixel index with the camera's K, see module doc), so they match COLMAP's own fusion."""
    K = K_from_camera(camera, MVS, f"image '{image.name}' camera")
    H, W = depth.shape
    sx, sy = W / camera.width, H / camera.height  # depth maps may be downsized (max_image_size)
    K = np.diag([sx, sy, 1.0]) @ K
    ok = depth > 0
    p = backproject(pixel_grid(H, W)[ok], depth[ok].astype(np.float64), K)
    return transform(T_world_cam_from_image(image), p)


def run_stereo_fusion(workspace, config: FusionConfig = FusionConfig(), input_type: str = "geometric",
                      scene: Optional[Scene] = None, output_ply=None) -> ColmapCloud:
    """Run COLMAP's ``stereo_fusion`` (CPU) on a dense workspace; optionally also write ``output_ply``.

    ``scene`` maps COLMAP's image indices back to scene view order in ``visibility``.
    """
    workspace = Path(workspace)
    for need in ("sparse", "images", "stereo/fusion.cfg"):
        if not (workspace / need).exists():
            raise InputError(f"{workspace}: not a COLMAP dense workspace (missing '{need}')")
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels = int(config.min_num_pixels)
    opts.max_reproj_error = float(config.max_reproj_error_px)
    opts.max_depth_error = float(config.max_depth_error)
    opts.max_normal_error = float(config.max_normal_error_deg)
    opts.num_threads = int(config.num_threads)
    with tempfile.TemporaryDirectory(prefix="mgf_fusion_") as tmp, quiet_colmap():
        out = Path(tmp) / "fused.ply"
        pycolmap.stereo_fusion(str(out), str(workspace), workspace_format="COLMAP", input_type=input_type,
                               options=opts, output_type="PLY")
        if not out.exists():
            raise DegenerateError(f"{workspace}: COLMAP stereo_fusion wrote no output")
        pcd = o3d.io.read_point_cloud(str(out))
        vis_path = Path(str(out) + ".vis")
        visibility = _read_visibility(vis_path) if vis_path.exists() else []
        if output_ply is not None:
            with atomic_path(output_ply) as p:
                shutil.copyfile(out, p)
    xyz = np.asarray(pcd.points, dtype=np.float64)
    if len(xyz) == 0:
        raise DegenerateError(f"{workspace}: COLMAP stereo_fusion fused no points (depth maps inconsistent "
                              "across views, or no overlap between views)")
    rgb = (np.asarray(pcd.colors) * 255).round().astype(np.uint8) if pcd.has_colors() else np.zeros_like(xyz, np.uint8)
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else np.zeros_like(xyz)
    if scene is not None and visibility:
        visibility = _colmap_index_to_view(workspace, scene, visibility)
    return ColmapCloud(xyz, rgb, normals, visibility)


@contextmanager
def quiet_colmap(level: int = 2):
    """Silence COLMAP's glog INFO/WARNING lines (stderr) inside the block; mg-factor reports progress itself."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _colmap_index_to_view(workspace: Path, scene: Scene, visibility: list) -> list:
    # COLMAP's MVS image index is the position in the sparse model's registered image list.
    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    by_stem = {v.name: k for k, v in enumerate(scene.views)}
    order = [by_stem.get(Path(rec.image(i).name).stem, -1) for i in rec.reg_image_ids()]
    return [np.array([order[k] for k in vis], dtype=int) for vis in visibility]


def _read_visibility(path: Path) -> list:
    data = path.read_bytes()
    n = int(np.frombuffer(data, "<u8", 1)[0])
    out, off = [], 8
    for _ in range(n):
        k = int(np.frombuffer(data, "<u4", 1, off)[0])
        out.append(np.frombuffer(data, "<u4", k, off + 4).astype(int))
        off += 4 + 4 * k
    return out
