"""PLY point clouds: the vertices of one (``sparse_pc.ply`` of nerfstudio's ``ns-process-data``,
the point clouds COLMAP, OpenMVS and Meshroom export), and a coloured cloud written as one.

Reading takes only what an importer needs: the ``x y z`` of the ``vertex`` element, in ``ascii``,
``binary_little_endian`` or ``binary_big_endian``. A file is data: its header is bounded, the
vertex count is checked against the file's size before anything is allocated, and every
failure is a :class:`SourceError` naming the file and what is wrong.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import SourceError
from .textio import listed_file

__all__ = ["MAX_PLY_BYTES", "read_ply_vertices", "write_ply_vertices"]

#: PLY files larger than this are refused before reading (a 1 GiB binary cloud holds about
#: 40 million coloured points).
MAX_PLY_BYTES = 1 << 30
#: How far the header may run before ``end_header``.
_MAX_HEADER_BYTES = 64 << 10
_SCALARS = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
            "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
            "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
            "float64": "f8"}
_ENCODINGS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _Element:
    name: str
    count: int
    #: (property name, numpy scalar code); a list property has the code ``"list"``.
    properties: list[tuple[str, str]]


def read_ply_vertices(path: Path) -> NDArray[np.float64]:
    """The cloud's vertex positions (N, 3), finite ones only."""
    if not listed_file(path):
        raise SourceError(f"{str(path)[:300]}: no such file")
    size = path.stat().st_size
    if size > MAX_PLY_BYTES:
        raise SourceError(f"{path}: larger than {MAX_PLY_BYTES >> 20} MB")
    with open(path, "rb") as f:
        encoding, elements = _header(f, path)
        body = size - f.tell()
        first = elements[0] if elements else None
        if first is None or first.name != "vertex":
            raise SourceError(f"{path}: the first element is not 'vertex' (sfmap reads the "
                              "vertices that lead the file)")
        names = [name for name, _ in first.properties]
        if not {"x", "y", "z"} <= set(names):
            raise SourceError(f"{path}: the vertex element has no x, y and z properties")
        if any(code == "list" for _, code in first.properties):
            raise SourceError(f"{path}: the vertex element has a list property")
        if encoding == "ascii":
            xyz = _ascii(f, path, first, body)
        else:
            dtype = np.dtype([(name, _ENCODINGS[encoding] + code)
                              for name, code in first.properties])
            if first.count * dtype.itemsize > body:
                raise SourceError(f"{path}: the header declares {first.count} vertices of "
                                  f"{dtype.itemsize} bytes; the file holds {body} bytes after it")
            rows = np.frombuffer(f.read(first.count * dtype.itemsize), dtype=dtype)
            with np.errstate(invalid="ignore", over="ignore"):  # garbage is dropped below
                xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]


def write_ply_vertices(path: Path, points: NDArray[np.floating],
                       colours: NDArray[np.uint8]) -> None:
    """Write points (N, 3) with their RGB colours (N, 3) as a binary little-endian PLY
    (``x y z`` float, ``red green blue`` uchar: what nerfstudio and the splatting tools read)."""
    rows = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, axis in enumerate("xyz"):
        rows[axis] = np.asarray(points, np.float64)[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        rows[channel] = np.asarray(colours, np.uint8)[:, k]
    header = (f"ply\nformat binary_little_endian 1.0\ncomment written by sfmap\n"
              f"element vertex {len(rows)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\n"
              "property uchar blue\nend_header\n")
    path.write_bytes(header.encode("ascii") + rows.tobytes())


def _header(f: io.BufferedReader, path: Path) -> tuple[str, list[_Element]]:
    """The encoding and the elements the header declares."""
    if f.readline(8).rstrip(b"\r\n") != b"ply":
        raise SourceError(f"{path}: not a PLY file (no 'ply' line first)")
    encoding, elements = None, []
    while True:
        if f.tell() > _MAX_HEADER_BYTES:
            raise SourceError(f"{path}: no end_header in the first "
                              f"{_MAX_HEADER_BYTES >> 10} kB")
        raw = f.readline(_MAX_HEADER_BYTES)
        if not raw:
            raise SourceError(f"{path}: the header has no end_header")
        words = raw.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format" and len(words) == 3 and words[1] in _ENCODINGS:
            encoding = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 \
                and words[1] in _SCALARS:
            elements[-1].properties.append((words[2], _SCALARS[words[1]]))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
            elements[-1].properties.append((words[4], "list"))
        else:
            raise SourceError(f"{path}: header line {raw[:80]!r} is not PLY")
    if encoding is None:
        raise SourceError(f"{path}: the header names no format (ascii or binary)")
    return encoding, elements


def _ascii(f: io.BufferedReader, path: Path, vertex: _Element, body: int
           ) -> NDArray[np.float64]:
    """The x, y, z columns of the ascii vertex lines."""
    if vertex.count * 2 * len(vertex.properties) > body:  # a number and a separator each
        raise SourceError(f"{path}: the header declares {vertex.count} vertices; the file is "
                          "too short to hold them")
    if vertex.count == 0:
        return np.zeros((0, 3))
    names = [name for name, _ in vertex.properties]
    lines = f.read().decode("ascii", "replace").splitlines()[:vertex.count]
    try:
        table = np.loadtxt(lines, dtype=np.float64, ndmin=2,
                           usecols=[names.index(axis) for axis in "xyz"])
    except ValueError as exc:
        raise SourceError(f"{path}: vertex lines are not numbers ({str(exc)[:120]})") from None
    if len(table) < vertex.count:
        raise SourceError(f"{path}: {len(table)} vertex lines, the header declares "
                          f"{vertex.count}")
    return table
