"""Coloured point clouds as binary little-endian PLY (what Open3D, CloudCompare, MeshLab and PCL read).

``ply_bytes(points, rgb)`` / ``write_ply(path, points, rgb)`` write one ``vertex`` element with ``float x, y, z``
(metres, camera frame: x right, y down, z forward) and ``uchar red, green, blue``; ``read_ply`` reads such a file
back (and any binary little-endian or ASCII PLY whose first element is ``vertex`` with scalar properties), so a
test can check a cloud without Open3D.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dex_edge.calib.atomic import atomic_path
from dex_edge.calib.errors import DexError

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PlyError(DexError, ValueError):
    """A PLY file this reader cannot parse (named in the message)."""


def cloud_from_prediction(points_m: np.ndarray, valid: np.ndarray, rgb: np.ndarray,
                          stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 points and (N, 3) uint8 colours of the valid, finite pixels (every ``stride``-th row and
    column), in row-major pixel order. ``points_m`` (H, W, 3), ``valid`` (H, W), ``rgb`` (H, W, 3) uint8 RGB."""
    p = points_m[::stride, ::stride]
    ok = valid[::stride, ::stride] & np.isfinite(p).all(axis=-1)
    return np.ascontiguousarray(p[ok], dtype=np.float32), np.ascontiguousarray(rgb[::stride, ::stride][ok])


def ply_bytes(points: np.ndarray, rgb: np.ndarray, comment: str | None = None) -> bytes:
    """The PLY file of ``points`` (N, 3) and ``rgb`` (N, 3) uint8."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    col = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(pts) != len(col):
        raise ValueError(f"ply: {len(pts)} points but {len(col)} colours")
    v = np.empty(len(pts), dtype=_VERTEX)
    v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    v["red"], v["green"], v["blue"] = col[:, 0], col[:, 1], col[:, 2]
    head = ["ply", "format binary_little_endian 1.0"]
    if comment:
        head.append("comment " + comment.replace("\n", " "))
    head += [f"element vertex {len(pts)}", "property float x", "property float y", "property float z",
             "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    return ("\n".join(head) + "\n").encode("ascii") + v.tobytes()


def write_ply(path: str | os.PathLike, points: np.ndarray, rgb: np.ndarray, comment: str | None = None) -> Path:
    """Write ``points`` and ``rgb`` to ``path`` atomically (see :func:`ply_bytes`)."""
    data = ply_bytes(points, rgb, comment)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) float64 points and (N, 3) uint8 colours (None without red/green/blue) of a PLY file's vertices."""
    p = Path(path)
    data = p.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyError(f"{p}: not a PLY file (no 'ply' magic / 'end_header')")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, count, props, in_vertex, first = None, 0, [], False, True
    for line in lines:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            if in_vertex or not first:
                break  # only the first element (vertex) is read
            in_vertex, first, count = w[1] == "vertex", False, int(w[2])
            if not in_vertex:
                raise PlyError(f"{p}: the first element is {w[1]!r}, expected 'vertex'")
        elif w[0] == "property" and in_vertex:
            if w[1] == "list" or w[1] not in _PLY_TYPES:
                raise PlyError(f"{p}: vertex property {' '.join(w[1:])!r} is not supported")
            props.append((w[2], _PLY_TYPES[w[1]]))
    names = [n for n, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise PlyError(f"{p}: vertex element lacks x, y, z")
    if fmt == "binary_little_endian":
        dt = np.dtype([(n, "<" + t) for n, t in props])
        if len(data) - body_start < count * dt.itemsize:
            raise PlyError(f"{p}: truncated ({len(data) - body_start} bytes of vertex data, expected "
                           f"{count * dt.itemsize})")
        v = np.frombuffer(data, dtype=dt, count=count, offset=body_start)
        cols = {n: v[n] for n in names}
    elif fmt == "ascii":
        rows = np.loadtxt(data[body_start:].decode("ascii").splitlines()[:count], ndmin=2)
        cols = {n: rows[:, i] for i, n in enumerate(names)}
    else:
        raise PlyError(f"{p}: format {fmt!r} is not supported (binary_little_endian or ascii)")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    rgb = (np.stack([cols["red"], cols["green"], cols["blue"]], axis=1).astype(np.uint8)
           if {"red", "green", "blue"} <= set(names) else None)
    return xyz, rgb


__all__ = ["PlyError", "cloud_from_prediction", "ply_bytes", "write_ply", "read_ply"]
