"""Loaders for user-supplied ``.npy`` / ``.npz`` / ``.mat`` files that fail with one InputError naming the file.

Everything here is read with ``allow_pickle=False``; before any array is allocated its ``.npy`` header is
parsed and checked: dtype (object arrays are refused), declared byte count against what the file (or the zip
member) really holds (a truncated file, or a forged header claiming terabytes), and a hard cap on one array
(:data:`MAX_ARRAY_BYTES`). Errors say what the file is when it is not what its name claims (a text file, a
pickle, an HTML page) instead of numpy's generic "pickled data" message.
"""
from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.errors import InputError

MAX_ARRAY_BYTES = 16 * 1024 ** 3
"""Largest single array any loader allocates, bytes (16 GiB); a header claiming more is refused unread."""

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"


def _sniff(head: bytes) -> str:
    """A short description of what a file that is not the expected binary format looks like."""
    if not head:
        return "is empty"
    if head[:1] == b"\x80":
        return "holds a Python pickle (refused: pickles can run code)"
    if head.startswith(_ZIP_MAGIC):
        return "is a zip archive (.npz), not a single .npy array"
    if head.startswith(_NPY_MAGIC):
        return "is a single .npy array, not a .npz archive"
    if head.lstrip().lower().startswith((b"<!doctype", b"<html", b"<?xml")):
        return "is an HTML/XML document"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return "is not in the expected binary format (unrecognised content)"
    if all(c.isprintable() or c in "\r\n\t" for c in text):
        return "is a text file"
    return "is not in the expected binary format (unrecognised content)"


def _require(path, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} '{path}' does not exist")
    if not path.is_file():
        raise InputError(f"{what} '{path}' is not a file")
    return path


def read_npy_header(fp, where: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) from an open binary stream at a ``.npy`` start."""
    head = fp.read(6)
    if head != _NPY_MAGIC:
        raise InputError(f"{where} {_sniff(head + fp.read(64))}, not a .npy array")
    try:
        major, minor = fp.read(2)
        version = (major, minor)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp, max_header_size=10000)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp, max_header_size=10000)
        else:
            raise ValueError(f"unknown .npy format version {version}")
    except Exception as e:  # noqa: BLE001 -- numpy parses the header dict with ast/tokenize: any error type
        raise InputError(f"{where}: unreadable .npy header ({type(e).__name__}: {_one_line(e)})") from None
    if dtype.hasobject:
        raise InputError(f"{where}: holds an object array (pickled Python objects), refused; save plain numeric "
                         "arrays (np.save(..., allow_pickle=False))")
    if any(int(s) < 0 for s in shape):
        raise InputError(f"{where}: .npy header has negative dimensions {shape}")
    return tuple(int(s) for s in shape), bool(fortran), dtype


def declared_nbytes(shape: Sequence[int], dtype: np.dtype) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n * int(dtype.itemsize)


def _check_size(where: str, shape, dtype, available: Optional[int]) -> None:
    nbytes = declared_nbytes(shape, dtype)
    if nbytes > MAX_ARRAY_BYTES:
        raise InputError(f"{where}: header declares a {'x'.join(map(str, shape))} {dtype} array "
                         f"({_human(nbytes)}), above the {_human(MAX_ARRAY_BYTES)} limit; the file is corrupt or "
                         "not meant for mg-factor")
    if available is not None and nbytes > available:
        raise InputError(f"{where}: truncated or corrupt: header declares {'x'.join(map(str, shape))} {dtype} "
                         f"({_human(nbytes)}) but only {_human(available)} of data follow")


def _human(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    return f"{n} B"


def _one_line(e: BaseException) -> str:
    s = " ".join(str(e).split())
    return (s[:200] + "...") if len(s) > 200 else (s or type(e).__name__)


def load_npy(path, what: str = "array file") -> np.ndarray:
    """A ``.npy`` array, header-checked before allocation; InputError naming ``what`` and the file otherwise."""
    path = _require(path, what)
    where = f"{what} '{path}'"
    size = path.stat().st_size
    with open(path, "rb") as f:
        shape, _, dtype = read_npy_header(f, where)
        data_at = f.tell()
        _check_size(where, shape, dtype, size - data_at)
        f.seek(0)
        try:
            return np.load(f, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{where}: cannot be read ({_one_line(e)})") from None


class NpzReader:
    """Key access to a ``.npz`` archive; each member's header is checked before its array is allocated.

    ``header(key)`` gives (shape, dtype) without reading data, so callers can compare shapes against sizes
    declared elsewhere in the file first. Errors name the file and the key.
    """

    def __init__(self, path, what: str = "archive"):
        self.path = _require(path, what)
        self.what = what
        self.where = f"{what} '{self.path}'"
        with open(self.path, "rb") as f:
            head = f.read(64)
        if not head.startswith(_ZIP_MAGIC) and not head.startswith(b"PK\x05\x06"):
            raise InputError(f"{self.where} {_sniff(head)}, not a .npz archive")
        try:
            self._zip = zipfile.ZipFile(self.path)
            names = self._zip.namelist()
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
            raise InputError(f"{self.where}: corrupt .npz archive ({_one_line(e)})") from None
        self._members = {n[:-4] if n.endswith(".npy") else n: n for n in names}
        self.files = list(self._members)

    def close(self) -> None:
        self._zip.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __contains__(self, key: str) -> bool:
        return key in self._members

    def err(self, key: str, msg: str) -> InputError:
        return InputError(f"{self.where}: key '{key}' {msg}")

    def _member(self, key: str) -> zipfile.ZipInfo:
        if key not in self._members:
            raise self.err(key, f"is missing (has {sorted(self.files)})")
        return self._zip.getinfo(self._members[key])

    def header(self, key: str) -> tuple[tuple[int, ...], np.dtype]:
        info = self._member(key)
        try:
            with self._zip.open(info) as f:
                shape, _, dtype = read_npy_header(f, f"{self.where} key '{key}'")
                header_len = f.tell() if f.seekable() else 0
        except InputError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, RuntimeError) as e:
            raise self.err(key, f"cannot be read ({_one_line(e)})") from None
        _check_size(f"{self.where} key '{key}'", shape, dtype, max(info.file_size - header_len, 0))
        return shape, dtype

    def get(self, key: str) -> np.ndarray:
        self.header(key)
        try:
            with self._zip.open(self._member(key)) as f:
                return np.lib.format.read_array(f, allow_pickle=False)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, RuntimeError) as e:
            raise self.err(key, f"cannot be read ({_one_line(e)})") from None

    def __getitem__(self, key: str) -> np.ndarray:
        return self.get(key)


def load_npz(path, what: str = "archive") -> dict:
    """All arrays of a ``.npz`` archive (header-checked, no pickles), as a dict."""
    with NpzReader(path, what) as z:
        return {k: z.get(k) for k in z.files}


def load_mat(path, keys: Sequence[str], what: str = "MATLAB file") -> dict:
    """The named variables of a ``.mat`` file; InputError naming the file and the missing/corrupt key."""
    from scipy.io import loadmat

    path = _require(path, what)
    where = f"{what} '{path}'"
    try:
        m = loadmat(str(path), variable_names=list(keys))
    except NotImplementedError:
        raise InputError(f"{where}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from None
    except Exception as e:  # noqa: BLE001 -- scipy raises many types (ValueError, TypeError, OSError, ...) on bad files
        raise InputError(f"{where}: not a readable .mat file ({_one_line(e)})") from None
    missing = [k for k in keys if k not in m]
    if missing:
        raise InputError(f"{where}: no variable {', '.join(repr(k) for k in missing)}")
    for k in keys:
        if getattr(m[k], "dtype", None) is not None and m[k].dtype.hasobject:
            raise InputError(f"{where}: variable '{k}' is a cell/struct, expected a numeric array")
    return {k: m[k] for k in keys}


def text_matrix(path, what: str) -> np.ndarray:
    """A whitespace-separated numeric text matrix (``np.loadtxt``), InputError on any parse failure."""
    import warnings

    path = _require(path, what)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below instead
            a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise InputError(f"{what} '{path}': not a numeric text matrix ({_one_line(e)})") from None
    if a.size == 0:
        raise InputError(f"{what} '{path}' holds no numbers")
    return a


def check_npz_headers(path, what: str = "archive", numeric: Sequence[str] = ()) -> list[str]:
    """Check every member header of a ``.npz`` (no object arrays, sizes consistent; the keys in ``numeric``,
    when present, hold real numbers) without reading the data; returns the keys. For files another reader
    loads afterwards."""
    with NpzReader(path, what) as z:
        for k in z.files:
            _, dtype = z.header(k)
            if k in numeric and dtype.kind not in "biuf":
                raise z.err(k, f"has dtype {dtype}, expected real numbers")
        return list(z.files)
