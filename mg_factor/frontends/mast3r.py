"""MASt3R front end: the prediction file format (writer + validating loader) and optional live inference.

The file format is documented in ``docs/mast3r_format.md``. In short: one ``.npz`` per scene (all ordered
pairs stacked on a leading axis) or one per ordered pair, holding MASt3R's two-view outputs at the network's
working resolution (e.g. 512x288 for 1280x720 input) together with the mapping from the original image
resolution to the working one, so intrinsics can be carried over exactly.

Live inference (``run_mast3r``) imports ``mast3r`` lazily: it is not on PyPI and mg-factor never needs it
unless asked to run the network. Tests pass a stand-in model with the same call interface as
``mast3r.model.AsymmetricMASt3R``: ``pred1, pred2 = model(view1, view2)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from mg_factor.errors import InputError, MGFactorError
from mg_factor.io.atomic import atomic_write
from mg_factor.progress import Progress
from mg_factor.types import PairPrediction, Scene, check_intrinsics

FORMAT_NAME = "mg-factor/mast3r-predictions"
FORMAT_VERSION = 1
DESC_DIM = 24  # MASt3R's "pts3d+desc24" head


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class MASt3RConfig:
    """Live MASt3R inference settings.

    Attributes:
        long_edge_px: working resolution's long edge in pixels (MASt3R's 512 checkpoints). Default 512.
        patch_px: working width/height are centre-cropped to a multiple of this (ViT patch size). Default 16.
        batch_size: ordered pairs per forward pass. Default 4.
        descriptor_dtype: dtype descriptors are stored with in the file ("float16" halves the file,
            norms stay within 1e-3 of 1; "float32" is exact). Default "float16".
        compress: zip-compress the ``.npz`` (smaller, slower to write). Default False.
    """

    long_edge_px: int = 512
    patch_px: int = 16
    batch_size: int = 4
    descriptor_dtype: str = "float16"
    compress: bool = False


class MASt3RUnavailableError(MGFactorError, ImportError):
    """The optional ``mast3r`` package (or its checkpoint) could not be loaded."""


INSTALL_HINT = (
    "MASt3R is optional and not on PyPI. Install it with: "
    "git clone --recursive https://github.com/naver/mast3r && "
    "pip install -r mast3r/requirements.txt -r mast3r/dust3r/requirements.txt && "
    "export PYTHONPATH=$PWD/mast3r:$PYTHONPATH; then download the weights, e.g. "
    "https://download.europe.naverlabs.com/ComputerVision/MASt3R/"
    "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth, and pass --checkpoint PATH "
    "(or a Hugging Face name such as naver/MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric). "
    "See docs/mast3r_format.md."
)


# --------------------------------------------------------------------------- resolution mapping
@dataclass(frozen=True)
class ResizeSpec:
    """How an original image maps to MASt3R's working resolution: resize, then centre crop.

    A pixel centre (u, v) of the original image maps to
    ``u' = (u + 0.5) / scale_xy[0] - 0.5 - crop_xy[0]`` (same for v), i.e. for 1280x720 -> 512x288
    ``scale = 2.5``, ``crop = 0`` and ``cx' = (cx + 0.5) / 2.5 - 0.5``.

    Attributes:
        orig_hw: original (H, W) in pixels.
        work_hw: working (H', W') in pixels (after resize and crop).
        scale_xy: original pixels per resized pixel along x and y (W / W_resized, H / H_resized).
        crop_xy: left/top crop offset in resized pixels.
    """

    orig_hw: tuple[int, int]
    work_hw: tuple[int, int]
    scale_xy: tuple[float, float]
    crop_xy: tuple[float, float]

    @property
    def resized_hw(self) -> tuple[int, int]:
        return (int(round(self.orig_hw[0] / self.scale_xy[1])), int(round(self.orig_hw[1] / self.scale_xy[0])))

    def K_to_work(self, K: np.ndarray) -> np.ndarray:
        """Intrinsics at the original resolution -> intrinsics at the working resolution."""
        sx, sy = self.scale_xy
        Kw = np.array(K, dtype=np.float64).copy()
        Kw[0, 0] /= sx
        Kw[0, 1] /= sx
        Kw[1, 1] /= sy
        Kw[0, 2] = (K[0, 2] + 0.5) / sx - 0.5 - self.crop_xy[0]
        Kw[1, 2] = (K[1, 2] + 0.5) / sy - 0.5 - self.crop_xy[1]
        return Kw

    def uv_to_orig(self, uv_work: np.ndarray) -> np.ndarray:
        """Working-resolution pixels (..., 2) -> original-resolution pixels."""
        uv = np.asarray(uv_work, dtype=np.float64)
        s = np.asarray(self.scale_xy)
        return (uv + np.asarray(self.crop_xy) + 0.5) * s - 0.5

    def uv_to_work(self, uv_orig: np.ndarray) -> np.ndarray:
        """Original-resolution pixels (..., 2) -> working-resolution pixels."""
        uv = np.asarray(uv_orig, dtype=np.float64)
        return (uv + 0.5) / np.asarray(self.scale_xy) - 0.5 - np.asarray(self.crop_xy)


def resize_spec(orig_hw: Sequence[int], long_edge_px: int = 512, patch_px: int = 16) -> ResizeSpec:
    """MASt3R's preprocessing (dust3r ``load_images``): long edge -> ``long_edge_px``, centre crop to patches."""
    H, W = int(orig_hw[0]), int(orig_hw[1])
    if H < 1 or W < 1:
        raise InputError(f"image size {H}x{W} is not positive")
    s = max(H, W) / float(long_edge_px)
    Wr, Hr = int(round(W / s)), int(round(H / s))
    half = patch_px // 2
    halfw, halfh = (Wr // patch_px) * half, (Hr // patch_px) * half
    if Wr == Hr:  # dust3r turns square inputs into 4:3
        halfh = (3 * halfw // 4 // half) * half
    Wc, Hc = 2 * halfw, 2 * halfh
    if Wc < patch_px or Hc < patch_px:
        raise InputError(f"image size {H}x{W} is too small for a {long_edge_px}px working resolution")
    crop = ((Wr - Wc) // 2, (Hr - Hc) // 2)
    return ResizeSpec((H, W), (Hc, Wc), (W / Wr, H / Hr), (float(crop[0]), float(crop[1])))


def resize_image(img: np.ndarray, spec: ResizeSpec) -> np.ndarray:
    """Resize + crop an H x W [x C] image to the working resolution (area filter when shrinking)."""
    Hr, Wr = spec.resized_hw
    shrink = Wr < img.shape[1]
    out = cv2.resize(img, (Wr, Hr), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    x0, y0 = int(spec.crop_xy[0]), int(spec.crop_xy[1])
    H, W = spec.work_hw
    return np.ascontiguousarray(out[y0:y0 + H, x0:x0 + W])


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class PredictionSet:
    """All pair predictions of one scene at MASt3R's working resolution, with the resolution mapping.

    Attributes:
        predictions: one ``PairPrediction`` per ordered pair, arrays at ``spec.work_hw``.
        spec: original -> working resolution mapping.
        K_orig: N x 3 x 3 intrinsics of the scene's views at the original resolution.
        K_work: N x 3 x 3 intrinsics at the working resolution (``spec.K_to_work(K_orig[k])``).
        view_names: the N view names, in scene order (pair indices refer to this order).
        source: where the predictions came from (file path or model name).
    """

    predictions: tuple[PairPrediction, ...]
    spec: ResizeSpec
    K_orig: np.ndarray
    K_work: np.ndarray
    view_names: tuple[str, ...]
    source: str = ""

    @property
    def pairs(self) -> list[tuple[int, int]]:
        return [(p.i, p.j) for p in self.predictions]

    def __len__(self) -> int:
        return len(self.predictions)


# --------------------------------------------------------------------------- writer
_PER_PAIR = ("X_ii", "X_ij", "C_ii", "C_ij", "Q_ii", "Q_ij", "D_ii", "D_ij")


def _header(pset: PredictionSet) -> dict:
    return dict(
        format=np.array(FORMAT_NAME), format_version=np.array(FORMAT_VERSION, dtype=np.int32),
        view_names=np.array(list(pset.view_names)),
        orig_hw=np.array(pset.spec.orig_hw, dtype=np.int32), work_hw=np.array(pset.spec.work_hw, dtype=np.int32),
        scale_xy=np.array(pset.spec.scale_xy, dtype=np.float64), crop_xy=np.array(pset.spec.crop_xy, dtype=np.float64),
        K_orig=np.asarray(pset.K_orig, dtype=np.float64), K_work=np.asarray(pset.K_work, dtype=np.float64),
    )


def _check_writable(pset: PredictionSet) -> None:
    if len(pset.predictions) == 0:
        raise InputError("prediction set is empty: nothing to write")
    for p in pset.predictions:
        if p.hw != tuple(pset.spec.work_hw):
            raise InputError(f"prediction ({p.i}, {p.j}) is {p.hw}, working resolution is {pset.spec.work_hw}")
        if p.D_ii is None:
            raise InputError(f"prediction ({p.i}, {p.j}) has no descriptors; the MASt3R format needs D_ii, D_ij")


def _write_npz(path: Path, arrays: dict, compress: bool) -> None:
    with atomic_write(path, "wb") as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)


def write_predictions(path, pset: PredictionSet, descriptor_dtype: str = "float16", compress: bool = False) -> Path:
    """Write one per-scene ``.npz`` (pairs stacked on axis 0); atomic. Returns the path."""
    _check_writable(pset)
    path = Path(path)
    arrays = _header(pset)
    arrays["pairs"] = np.array(pset.pairs, dtype=np.int32).reshape(-1, 2)
    for key in _PER_PAIR:
        dt = descriptor_dtype if key.startswith("D") else np.float32
        arrays[key] = np.stack([getattr(p, key) for p in pset.predictions]).astype(dt)
    _write_npz(path, arrays, compress)
    return path


def write_pair_predictions(folder, pset: PredictionSet, descriptor_dtype: str = "float16",
                           compress: bool = False) -> list[Path]:
    """Write one ``.npz`` per ordered pair (``pair_{i:03d}_{j:03d}.npz``) into ``folder``; atomic per file."""
    _check_writable(pset)
    folder = Path(folder)
    out = []
    for p in pset.predictions:
        arrays = _header(pset)
        arrays["pairs"] = np.array([[p.i, p.j]], dtype=np.int32)
        for key in _PER_PAIR:
            dt = descriptor_dtype if key.startswith("D") else np.float32
            arrays[key] = getattr(p, key)[None].astype(dt)
        path = folder / f"pair_{p.i:03d}_{p.j:03d}.npz"
        _write_npz(path, arrays, compress)
        out.append(path)
    return out


# --------------------------------------------------------------------------- loader
_HEADER_KEYS = ("format", "format_version", "view_names", "orig_hw", "work_hw", "scale_xy", "crop_xy",
                "K_orig", "K_work", "pairs")


class _File:
    """Key access to an opened ``.npz`` with errors naming the file and key. Each array's header is checked
    against the expected shape (sizes declared by the header keys) before the array is allocated, so a
    forged or corrupt header is refused without reading it."""

    def __init__(self, path: Path):
        from mg_factor.io.safe_load import NpzReader

        self.path = path
        if not Path(path).exists():
            raise InputError(f"{path}: prediction file not found")
        self.z = NpzReader(path, "prediction file")
        missing = [k for k in _HEADER_KEYS + _PER_PAIR if k not in self.z.files]
        if missing:
            raise InputError(f"{path}: missing key(s) {missing} (see docs/mast3r_format.md)")

    def err(self, key: str, msg: str) -> InputError:
        return InputError(f"{self.path}: key '{key}' {msg}")

    def get(self, key: str, shape: Sequence[Optional[int]], kind: str = "f") -> np.ndarray:
        hshape, hdtype = self.z.header(key)
        if len(hshape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, hshape)):
            want = "x".join("*" if s is None else str(s) for s in shape)
            raise self.err(key, f"has shape {hshape}, expected {want} (from the file's header keys)")
        a = self.z.get(key)
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            want = "x".join("*" if s is None else str(s) for s in shape)
            raise self.err(key, f"has shape {a.shape}, expected {want}")
        if kind == "f" and not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise self.err(key, f"has dtype {a.dtype}, expected a number type")
        if kind == "i" and not np.issubdtype(a.dtype, np.integer):
            raise self.err(key, f"has dtype {a.dtype}, expected integers")
        if kind == "f" and np.issubdtype(a.dtype, np.floating):
            bad = ~np.isfinite(a)
            if bad.any():
                raise self.err(key, f"contains {int(bad.sum())} non-finite values (NaN/inf)")
        return a


def _check_header(f: _File, scene: Optional[Scene]):
    fmt = str(f.get("format", (), kind="s"))
    if fmt != FORMAT_NAME:
        raise f.err("format", f"is '{fmt}', expected '{FORMAT_NAME}'")
    ver = int(f.get("format_version", (), kind="i"))
    if ver != FORMAT_VERSION:
        raise f.err("format_version", f"is {ver}; this mg-factor reads version {FORMAT_VERSION}")
    names = tuple(str(n) for n in f.get("view_names", (None,), kind="s"))
    N = len(names)
    orig_hw = tuple(int(x) for x in f.get("orig_hw", (2,), kind="i"))
    work_hw = tuple(int(x) for x in f.get("work_hw", (2,), kind="i"))
    if min(orig_hw) < 1 or min(work_hw) < 1:
        raise f.err("orig_hw", f"/ 'work_hw' must be positive, got {orig_hw} / {work_hw}")
    scale = tuple(float(x) for x in f.get("scale_xy", (2,)))
    crop = tuple(float(x) for x in f.get("crop_xy", (2,)))
    if min(scale) <= 0:
        raise f.err("scale_xy", f"must be positive, got {scale}")
    spec = ResizeSpec(orig_hw, work_hw, scale, crop)
    # The working image must be the crop of the resized original: catches a resolution that does not
    # match the stated scale (e.g. 1280x720 with scale 2.5 must give at most 512x288).
    Hr, Wr = orig_hw[0] / scale[1], orig_hw[1] / scale[0]
    if crop[0] < 0 or crop[1] < 0 or crop[0] + work_hw[1] > Wr + 0.5 or crop[1] + work_hw[0] > Hr + 0.5:
        raise f.err("work_hw", f"{work_hw} with crop_xy {crop} does not fit the original {orig_hw} "
                               f"resized by 1/{scale} (= {Hr:.1f}x{Wr:.1f})")
    K_orig = f.get("K_orig", (N, 3, 3)).astype(np.float64)
    K_work = f.get("K_work", (N, 3, 3)).astype(np.float64)
    for k in range(N):
        try:
            check_intrinsics(K_orig[k], f"{f.path}: K_orig[{k}]")
            check_intrinsics(K_work[k], f"{f.path}: K_work[{k}]")
        except InputError as e:
            raise InputError(str(e)) from None
        want = spec.K_to_work(K_orig[k])
        if not np.allclose(K_work[k], want, rtol=1e-5, atol=1e-3):
            raise f.err(f"K_work[{k}]", f"(view '{names[k]}') = {K_work[k].round(3).tolist()} does not match K_orig "
                                  f"mapped to the working resolution {want.round(3).tolist()}")
        for key, K, (H, W) in (("K_orig", K_orig[k], orig_hw), ("K_work", K_work[k], work_hw)):
            # A principal point far from the image centre means K belongs to another resolution.
            if not (0.25 * W < K[0, 2] < 0.75 * W and 0.25 * H < K[1, 2] < 0.75 * H):
                raise f.err(f"{key}[{k}]", f"(view '{names[k]}') has principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) "
                                 f"far from the centre of the {W}x{H} image: K does not match this resolution")
    if scene is not None:
        _check_against_scene(f, scene, names, spec, K_orig)
    return names, spec, K_orig, K_work


def _check_against_scene(f: _File, scene: Scene, names, spec: ResizeSpec, K_orig) -> None:
    """The scene may be at the original resolution (compare K_orig) or at the working one (K_work)."""
    snames = tuple(v.name for v in scene.views)
    if snames != names:
        raise f.err("view_names", f"{list(names)} do not match the scene's views {list(snames)}")
    if tuple(scene.hw) == tuple(spec.orig_hw):
        key, Ks = "K_orig", K_orig
    elif tuple(scene.hw) == tuple(spec.work_hw):
        key, Ks = "K_work", [spec.K_to_work(K) for K in K_orig]
    else:
        raise f.err("orig_hw", f"is {spec.orig_hw} (working {spec.work_hw}) but the scene's images are {scene.hw}")
    for k, v in enumerate(scene.views):
        if not np.allclose(v.K, Ks[k], rtol=1e-4, atol=1e-2):
            raise f.err(f"{key}[{k}]", f"{np.round(Ks[k], 3).tolist()} does not match view '{v.name}' K "
                                       f"{v.K.round(3).tolist()} at {scene.hw[1]}x{scene.hw[0]}")


MAX_ABS_POINT = 1e6
"""Largest pointmap coordinate accepted from a prediction file; MASt3R's outputs are metres or normalised, so a
larger value is corruption or a unit error (and would overflow float32 products in matching)."""


def _read_pairs(f: _File, N: int, work_hw) -> list[PairPrediction]:
    pairs = f.get("pairs", (None, 2), kind="i")
    P = pairs.shape[0]
    if P == 0:
        raise f.err("pairs", "is empty")
    if pairs.min() < 0 or pairs.max() >= N:
        raise f.err("pairs", f"has view indices outside [0, {N - 1}]")
    if np.any(pairs[:, 0] == pairs[:, 1]):
        raise f.err("pairs", "contains a pair (i, i)")
    H, W = work_hw
    arr = {}
    for key in ("X_ii", "X_ij"):
        a = f.get(key, (P, H, W, 3))
        big = float(np.abs(a).max()) if a.size else 0.0
        if big > MAX_ABS_POINT:
            raise f.err(key, f"holds absurd coordinates (max |X| = {big:.3g}, above {MAX_ABS_POINT:g}): not a pointmap "
                             "in scene units (MASt3R writes metres or a normalised scale)")
        arr[key] = a.astype(np.float32)
    for key in ("C_ii", "C_ij", "Q_ii", "Q_ij"):
        a = f.get(key, (P, H, W))
        if np.any(a < 0):
            raise f.err(key, f"has {int((a < 0).sum())} negative confidences")
        if a.size and float(a.max()) > 1e30:
            raise f.err(key, f"holds absurd confidences (max {float(a.max()):.3g})")
        a = a.astype(np.float32)
        arr[key] = a
    D = f.get("D_ii", (P, H, W, None))
    d = D.shape[3]
    arr["D_ii"] = D.astype(np.float32)
    arr["D_ij"] = f.get("D_ij", (P, H, W, d)).astype(np.float32)
    for key in ("D_ii", "D_ij"):
        n = np.linalg.norm(arr[key], axis=-1)
        bad = np.abs(n - 1.0) > 1e-2
        if bad.any():
            raise f.err(key, f"is not L2-normalised: {int(bad.sum())} descriptors have norm outside 1 +- 0.01 "
                             f"(range {n.min():.3f}..{n.max():.3f})")
    for key in ("X_ii",):
        nz = arr[key][..., 2] <= 0
        if nz.any():
            p = int(np.nonzero(nz.reshape(P, -1).any(1))[0][0])
            raise f.err(key, f"has {int(nz.sum())} points with z <= 0 (first in pair {pairs[p].tolist()})")
    out = []
    for p in range(P):
        try:
            out.append(PairPrediction(int(pairs[p, 0]), int(pairs[p, 1]), **{k: arr[k][p] for k in _PER_PAIR}))
        except InputError as e:
            raise InputError(f"{f.path}: {e}") from None
    return out


def load_predictions(path, scene: Optional[Scene] = None) -> PredictionSet:
    """Load and validate a per-scene ``.npz``, a per-pair ``.npz`` or a folder of per-pair files.

    With ``scene`` given, the view names, original resolution and intrinsics must match it.
    Raises ``InputError`` naming the file and key on any problem.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.npz"))
        if not files:
            raise InputError(f"{path}: folder holds no .npz prediction files")
    else:
        files = [path]
    preds: list[PairPrediction] = []
    first = None
    for fp in files:
        f = _File(fp)
        header = _check_header(f, scene)
        if first is None:
            first = header
        elif header[0] != first[0] or header[1] != first[1] or not np.allclose(header[2], first[2]):
            raise InputError(f"{fp}: header (views, resolution or K) differs from {files[0]}")
        preds.extend(_read_pairs(f, len(header[0]), header[1].work_hw))
    seen = set()
    for p in preds:
        if (p.i, p.j) in seen:
            raise InputError(f"{path}: ordered pair ({p.i}, {p.j}) appears more than once")
        seen.add((p.i, p.j))
    names, spec, K_orig, K_work = first
    return PredictionSet(tuple(preds), spec, K_orig, K_work, names, source=str(path))


# --------------------------------------------------------------------------- live inference
def all_ordered_pairs(n_views: int) -> list[tuple[int, int]]:
    return list(permutations(range(n_views), 2))


def load_mast3r_model(checkpoint: str, device: str = "cpu"):
    """Import MASt3R lazily and load ``checkpoint`` (local ``.pth`` or Hugging Face name)."""
    try:
        from mast3r.model import AsymmetricMASt3R  # noqa: WPS433 (optional dependency)
    except ImportError as e:
        raise MASt3RUnavailableError(f"cannot import mast3r ({e}). {INSTALL_HINT}") from None
    ckpt = str(checkpoint)
    looks_like_hub_name = ckpt.count("/") == 1 and not ckpt.endswith((".pth", ".pt", ".ckpt"))
    if not Path(ckpt).exists() and not looks_like_hub_name:
        raise InputError(f"MASt3R checkpoint '{ckpt}' not found. {INSTALL_HINT}")
    try:
        model = AsymmetricMASt3R.from_pretrained(str(checkpoint))
    except Exception as e:  # network / format errors from huggingface_hub or torch.load
        raise MASt3RUnavailableError(f"cannot load MASt3R checkpoint '{checkpoint}': {e}. {INSTALL_HINT}") from None
    return model.to(device).eval()


def _view_batch(imgs: list[np.ndarray], idx: list[int], torch, device) -> dict:
    """Batch dict as dust3r's ``load_images`` + collate builds it: img in [-1, 1], B x 3 x H x W."""
    x = np.stack(imgs).astype(np.float32) / 127.5 - 1.0
    H, W = imgs[0].shape[:2]
    return {"img": torch.from_numpy(x).permute(0, 3, 1, 2).contiguous().to(device),
            "true_shape": torch.tensor([[H, W]] * len(imgs), dtype=torch.int32),
            "idx": list(idx), "instance": [str(k) for k in idx]}


def _np(t) -> np.ndarray:
    return t.detach().float().cpu().numpy()


def _pair_from_output(i: int, j: int, pred1: dict, pred2: dict, b: int) -> PairPrediction:
    """Map MASt3R's outputs for (view1 = i, view2 = j) to the paper's notation."""
    try:
        return PairPrediction(
            i, j, X_ii=_np(pred1["pts3d"][b]), X_ij=_np(pred2["pts3d_in_other_view"][b]),
            C_ii=_np(pred1["conf"][b]), C_ij=_np(pred2["conf"][b]),
            Q_ii=_np(pred1["desc_conf"][b]), Q_ij=_np(pred2["desc_conf"][b]),
            D_ii=_np(pred1["desc"][b]), D_ij=_np(pred2["desc"][b]))
    except KeyError as e:
        raise InputError(f"MASt3R output for pair ({i}, {j}) lacks key {e}; expected pred1 "
                         "{pts3d, conf, desc, desc_conf} and pred2 {pts3d_in_other_view, conf, desc, desc_conf} "
                         "(a checkpoint with the 'pts3d+desc24' head)") from None


def run_mast3r(scene: Scene, checkpoint: Optional[str] = None, pairs: Optional[Sequence[tuple[int, int]]] = None,
               batch_size: int = 4, device: str = "cpu", progress: Optional[Progress] = None, model=None,
               out_path=None, config: MASt3RConfig = MASt3RConfig()) -> PredictionSet:
    """Run MASt3R on the ordered ``pairs`` of ``scene`` (default: all) and optionally write the file format.

    ``model`` is anything with MASt3R's call interface ``pred1, pred2 = model(view1, view2)``; when None the
    real network is imported lazily and loaded from ``checkpoint``. Images are resized to the working
    resolution (``config.long_edge_px``), pairs run ``batch_size`` at a time under ``torch.no_grad``.
    """
    import torch

    progress = progress or Progress(quiet=True)
    if batch_size < 1:
        raise InputError(f"batch_size must be >= 1, got {batch_size}")
    n = len(scene.views)
    pairs = all_ordered_pairs(n) if pairs is None else [(int(i), int(j)) for i, j in pairs]
    for i, j in pairs:
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise InputError(f"pair ({i}, {j}) is not an ordered pair of distinct views of the {n}-view scene")
    if model is None:
        if checkpoint is None:
            raise InputError(f"no MASt3R checkpoint given. {INSTALL_HINT}")
        with progress.stage("load MASt3R"):
            model = load_mast3r_model(checkpoint, device)
    spec = resize_spec(scene.hw, config.long_edge_px, config.patch_px)
    imgs = [resize_image(v.rgb, spec) for v in scene.views]
    preds: list[PairPrediction] = []
    batches = [pairs[k:k + batch_size] for k in range(0, len(pairs), batch_size)]
    with torch.no_grad():
        for batch in progress.iterate(batches, f"MASt3R batches ({len(pairs)} pairs, {spec.work_hw[1]}x"
                                               f"{spec.work_hw[0]})"):
            v1 = _view_batch([imgs[i] for i, _ in batch], [i for i, _ in batch], torch, device)
            v2 = _view_batch([imgs[j] for _, j in batch], [j for _, j in batch], torch, device)
            pred1, pred2 = model(v1, v2)
            preds.extend(_pair_from_output(i, j, pred1, pred2, b) for b, (i, j) in enumerate(batch))
    K_orig = np.stack([v.K for v in scene.views])
    pset = PredictionSet(tuple(preds), spec, K_orig, np.stack([spec.K_to_work(K) for K in K_orig]),
                         tuple(v.name for v in scene.views), source=str(checkpoint or type(model).__name__))
    if out_path is not None:
        with progress.stage(f"write {out_path}"):
            write_predictions(out_path, pset, config.descriptor_dtype, config.compress)
    return pset
