"""Atomic file writes and atomic output folders.

* ``atomic_path`` / ``atomic_write``: write to a temporary file in the same folder, then rename over the
  target, so a crash or error mid-write never leaves a half-written file under the final name. Files get
  the permissions the process umask allows (``tempfile`` alone would make every result 0600).
* ``output_folder``: a run writes into a fresh hidden staging folder beside ``--out`` and swaps it in on
  success, so after a run the folder holds exactly that run's files (none of an earlier run with other
  views), and after a failure or a kill the previous complete result is untouched. While a run writes,
  a lock file beside the folder makes a second writer fail at once with a one-line error; hidden
  temporaries left by killed runs are removed by the next run into the same folder.
* ``check_output_dir``: the cheap checks (not a file, writable, not someone else's folder) that every
  command runs before any pipeline work.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
import threading
import zipfile
from contextlib import contextmanager
from glob import escape as glob_escape
from pathlib import Path

import numpy as np

from mg_factor.errors import InputError

_UMASK_LOCK = threading.Lock()


def process_umask() -> int:
    """The process umask, read without changing it where the OS allows (``/proc``; thread-safe)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    with _UMASK_LOCK:  # portable fallback: set and restore
        old = os.umask(0o022)
        os.umask(old)
    return old


@contextmanager
def atomic_path(path):
    """Yield a temporary *path* (same folder and suffix) that replaces ``path`` on success, vanishes on error.

    For writers that need a file name (Open3D, matplotlib, rerun); ``atomic_write`` builds on it. The temporary
    is flock-ed while in use, so temporaries of the same target left by a killed process (no lock) are removed
    here, and a live writer's never are.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.stem}.mgtmp-"
    _remove_unlocked(path.parent.glob(f"{glob_escape(prefix)}*{glob_escape(path.suffix)}"))
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=path.suffix, dir=path.parent)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.fchmod(fd, 0o666 & ~process_umask())  # as open() would create it, not mkstemp's 0600
        try:
            yield Path(tmp)
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
    finally:
        os.close(fd)


def _remove_unlocked(paths) -> None:
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            p.unlink(missing_ok=True)  # nobody holds it: a killed writer's leftover
        except BlockingIOError:
            pass
        finally:
            os.close(fd)


@contextmanager
def atomic_write(path, mode: str = "wb"):
    """Yield an open file; on success it replaces ``path`` atomically, on error it is removed."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def _jsonable(o):
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_json(path, obj) -> None:
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=2, default=_jsonable, allow_nan=False)
        f.write("\n")


def write_npz(path, compresslevel: int = 0, **arrays) -> None:
    """An .npz (``np.load`` reads it) with members stored (``compresslevel`` 0, default) or deflated at that level.

    Stored by default: depth / sigma maps are float noise that zlib shrinks by only ~25 % while making the
    write 5-10x slower (numpy's ``savez_compressed`` has a fixed level 6).
    """
    method = zipfile.ZIP_DEFLATED if compresslevel > 0 else zipfile.ZIP_STORED
    with atomic_write(path, "wb") as f:
        with zipfile.ZipFile(f, "w", compression=method, compresslevel=compresslevel or None) as zf:
            for name, a in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(a), allow_pickle=False)


# --- output folders ------------------------------------------------------------------------------------

_STAGING, _OLD, _LOCK = "staging", "old", "lock"


def _sibling(out: Path, kind: str, tag: str = "") -> Path:
    return out.parent / f".{out.name}.mg-{kind}{('-' + tag) if tag else ''}"


def check_creatable(target: Path, shown: str) -> Path:
    """The nearest existing parent of ``target`` if files can be created there, else ``InputError`` (``shown``
    names the option and path). Creation is tried, because ``os.access`` says yes to root even where nothing
    can be created (/proc, read-only mounts)."""
    parent = target.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{shown}: '{parent}' is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{shown}: no write permission in '{parent}'")
    try:
        fd, probe = tempfile.mkstemp(prefix=".mg-probe-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{shown}: cannot create files in '{parent}' ({e.strerror or e})") from None
    return parent


def check_output_dir(path, markers: tuple = ("report.json",)) -> Path:
    """Validate an output folder before any work; return it as an absolute path.

    Refuses (``InputError``, one line naming the path) when the path or a parent is a file, when the folder
    (or the nearest existing parent, where it would be created) is not writable, or when it is an existing
    non-empty folder that holds none of ``markers`` (default ``report.json``: not an mg-factor result), whose
    files a swap would otherwise replace.
    """
    out = Path(path).expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise InputError(f"output folder '{path}' is a file; give a folder path")
    check_creatable(out, f"output folder '{path}'")
    if Path.cwd() == out or out in Path.cwd().parents:
        raise InputError(f"output folder '{path}' is (or holds) the current folder; a run replaces the whole folder")
    if out.is_dir():
        if not os.access(out, os.R_OK | os.W_OK | os.X_OK):
            raise InputError(f"output folder '{path}' is not writable")
        visible = [p.name for p in out.iterdir() if not p.name.startswith(".")]
        if visible and not set(markers) & set(visible):
            raise InputError(f"output folder '{path}' is not empty and holds no mg-factor result (no "
                             f"{' or '.join(markers)}); give a new or empty folder")
    return out


class _FolderLock:
    """An exclusive ``flock`` on ``.<name>.mg-lock`` beside the output folder (released by the OS on a kill)."""

    def __init__(self, out: Path):
        self.path = _sibling(out, _LOCK)
        self.fd = None

    def acquire(self, shown) -> None:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as e:  # os.access says yes to root even where nothing can be created (/proc, read-only mounts)
                raise InputError(f"output folder '{shown}': cannot create files in '{self.path.parent}' "
                                 f"({e.strerror or e})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise InputError(f"output folder '{shown}' is being written by another mg-factor run (pid {holder}); "
                                 "wait for it to finish or choose another --out") from None
            # The previous holder may have unlinked the file between our open and flock: retry on a fresh one.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, str(os.getpid()).encode())
                self.fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.unlink(self.path)  # while still held, so no one else can have locked this inode
            except FileNotFoundError:
                pass
            os.close(self.fd)
            self.fd = None


def _remove_stale(out: Path) -> None:
    """Staging / old folders of killed runs (we hold the lock, so none is live)."""
    for p in out.parent.glob(f".{out.name}.mg-{_STAGING}-*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in out.parent.glob(f".{out.name}.mg-{_OLD}-*"):
        shutil.rmtree(p, ignore_errors=True)


@contextmanager
def output_folder(path):
    """Lock ``path``, yield a fresh staging folder to write the run into, swap it in as ``path`` on success.

    On error (or a kill) the staging folder is dropped and ``path`` keeps the previous complete result. Call
    it before the pipeline runs: the checks and the lock then fail fast, not after minutes of work.
    """
    out = check_output_dir(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = _FolderLock(out)
    lock.acquire(path)
    try:
        _remove_stale(out)
        staging = _sibling(out, _STAGING, str(os.getpid()))
        staging.mkdir()
        try:
            yield staging
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        old = _sibling(out, _OLD, str(os.getpid()))
        if out.exists():
            os.replace(out, old)
        os.replace(staging, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        lock.release()
