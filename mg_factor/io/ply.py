"""PLY point clouds with extra per-vertex properties (sigma, source view), written by hand.

Open3D's writer only knows positions / colours / normals, so ``write_ply`` emits the binary little-endian
format directly with numpy: ``x y z`` (double), ``red green blue`` (uchar) and any extra scalar columns
(``sigma`` float, ``view`` int by default for a ``FusedCloud``). Any PLY reader (Open3D, CloudCompare,
MeshLab, plyfile) reads the standard properties and ignores or exposes the rest. ``read_ply`` reads vertex
elements of ascii / binary PLY files with scalar properties back into a dict of arrays.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from mg_factor.errors import InputError
from mg_factor.io.atomic import atomic_write

# PLY scalar type names <-> numpy dtypes (both the classic and the sized spellings).
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
                 "f4": "float", "f8": "double"}


def write_ply(path, points: np.ndarray, colors: Optional[np.ndarray] = None,
              extra: Optional[Mapping[str, np.ndarray]] = None, comments: tuple[str, ...] = ()) -> None:
    """Write a binary little-endian PLY point cloud atomically.

    Args:
        points: N x 3 positions (written as double).
        colors: optional N x 3 uint8 RGB (``red green blue`` uchar).
        extra: optional name -> length-N scalar array; dtype kept when PLY has it (int64 -> int, float64 ->
            double, bool -> uchar).
        comments: header comment lines (one line each, no newlines).
    """
    pts = np.asarray(points, dtype="<f8")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"write_ply '{path}': points have shape {pts.shape}, expected N x 3")
    n = pts.shape[0]
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (n, 3):
            raise InputError(f"write_ply '{path}': colors have shape {c.shape}, expected {n} x 3")
        c = np.clip(c, 0, 255).astype("u1")
        for k, name in enumerate(("red", "green", "blue")):
            fields.append((name, "u1"))
            cols[name] = c[:, k]
    for name, arr in (extra or {}).items():
        a = np.asarray(arr)
        if a.shape != (n,):
            raise InputError(f"write_ply '{path}': extra property '{name}' has shape {a.shape}, expected ({n},)")
        if not name.isidentifier() or name in cols:
            raise InputError(f"write_ply '{path}': bad or duplicate property name '{name}'")
        if a.dtype == bool:
            a = a.astype("u1")
        elif a.dtype.kind in "iu" and a.dtype.itemsize > 4:
            a = a.astype("<i4" if a.dtype.kind == "i" else "<u4")
        elif a.dtype.kind == "f" and a.dtype.itemsize not in (4, 8):
            a = a.astype("<f4")
        elif a.dtype.kind not in "iuf":
            raise InputError(f"write_ply '{path}': property '{name}' has non-numeric dtype {a.dtype}")
        dt = a.dtype.newbyteorder("<").str
        fields.append((name, dt))
        cols[name] = a
    rec = np.empty(n, dtype=np.dtype(fields))
    for name, _ in fields:
        rec[name] = cols[name]
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header.append(f"element vertex {n}")
    header += [f"property {_NUMPY_TO_PLY[np.dtype(dt).str[1:]]} {name}" for name, dt in fields]
    header.append("end_header")
    with atomic_write(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())


def write_cloud_ply(path, cloud) -> None:
    """Write a ``FusedCloud``: x y z, red green blue, sigma (float, metres), view (int)."""
    names = ", ".join(f"{k}={n}" for k, n in enumerate(cloud.view_names))
    comments = ("mg-factor fused cloud, world frame, metres",
                "sigma: standard deviation along the viewing ray (m), 0 = unknown",
                f"view: source view index{(' (' + names + ')') if names else ''}")
    write_ply(path, cloud.points, cloud.colors,
              {"sigma": cloud.sigma.astype("<f4"), "view": cloud.view.astype("<i4")}, comments)


def _parse_header(f, path) -> tuple[str, list, int]:
    first = f.readline()
    if first.strip() != b"ply":
        raise InputError(f"'{path}' is not a PLY file (first line {first[:20]!r})")
    fmt, elements = None, []
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"'{path}': PLY header has no end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            if not elements:
                raise InputError(f"'{path}': PLY property before any element")
            if tok[1] == "list":
                elements[-1][2].append((tok[4], None))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise InputError(f"'{path}': unknown PLY type '{tok[1]}'")
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        elif tok[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"'{path}': unsupported PLY format '{fmt}'")
    return fmt, elements, f.tell()


def read_ply(path) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file: property name -> array (only scalar properties).

    Elements before ``vertex`` must have scalar properties (binary) so they can be skipped; list
    properties in the vertex element are not supported (point clouds have none).
    """
    path = Path(path)
    with open(path, "rb") as f:
        fmt, elements, offset = _parse_header(f, path)
        data = f.read()
    endian = ">" if fmt == "binary_big_endian" else "<"
    pos = 0
    lines = data.decode("ascii", "replace").split("\n") if fmt == "ascii" else None
    for name, count, props in elements:
        if any(dt is None for _, dt in props):
            if name == "vertex":
                raise InputError(f"'{path}': list properties in the vertex element are not supported")
            if fmt != "ascii":
                raise InputError(f"'{path}': cannot skip element '{name}' with list properties before 'vertex'")
        if fmt == "ascii":
            if name == "vertex":
                rows = [ln.split() for ln in lines[pos:pos + count]]
                if len(rows) != count or any(len(r) != len(props) for r in rows):
                    raise InputError(f"'{path}': ascii vertex block is truncated or malformed")
                table = np.array(rows, dtype=np.float64).reshape(count, len(props))
                return {p: table[:, k].astype(dt) for k, (p, dt) in enumerate(props)}
            pos += count
            continue
        dtype = np.dtype([(p, endian + dt) for p, dt in props])
        nbytes = dtype.itemsize * count
        if pos + nbytes > len(data):
            raise InputError(f"'{path}': element '{name}' is truncated ({len(data) - pos} of {nbytes} bytes)")
        if name == "vertex":
            rec = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
            return {p: rec[p].astype(rec[p].dtype.newbyteorder("=")) for p, _ in props}
        pos += nbytes
    raise InputError(f"'{path}': PLY file has no vertex element")


def read_cloud_ply(path):
    """Read a PLY written by ``write_cloud_ply`` (or any PLY with x y z) back into a ``FusedCloud``.

    Missing colour / sigma / view become 0; pixel is not stored in PLY and reads as -1.
    """
    from mg_factor.fuse import FusedCloud

    v = read_ply(path)
    for k in ("x", "y", "z"):
        if k not in v:
            raise InputError(f"'{path}': PLY vertices have no '{k}' property")
    pts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    n = len(pts)
    cols = (np.stack([v["red"], v["green"], v["blue"]], axis=1) if all(c in v for c in ("red", "green", "blue"))
            else np.zeros((n, 3), np.uint8))
    sigma = v.get("sigma", np.zeros(n)).astype(np.float64)
    view = v.get("view", np.zeros(n)).astype(np.int32)
    return FusedCloud(pts, cols, sigma, view, np.full((n, 2), -1, np.int32))
