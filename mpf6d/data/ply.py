"""A fast reader of PLY vertices (positions and optional colours), ASCII or binary.

Readers need only the vertices of a model (the mesh itself is left to the renderer, which loads
``mesh_path`` with trimesh). Parsing the vertex block straight into numpy is ~20x faster than a full
mesh load on the LineMOD models. Files whose layout this reader does not handle (a list property before
the vertices in a binary file) fall back to trimesh.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpf6d.errors import DataError

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class PlyVertices:
    """Vertices of a PLY file, in the file's unit.

    Attributes:
        points: ``(P, 3)`` float64 positions.
        colors: ``(P, 3)`` uint8 RGB, or ``None`` when the file has no vertex colours.
    """

    points: np.ndarray
    colors: np.ndarray | None


@dataclass
class _Element:
    name: str
    count: int
    properties: list[tuple[str, str, str | None]]  # (name, type, list count type or None)


def _parse_header(data: bytes, path: Path) -> tuple[str, list[_Element], int]:
    if not data.startswith(b"ply"):
        raise DataError("not a PLY file (no 'ply' magic)", path)
    end = data.find(b"end_header")
    if end < 0:
        raise DataError("malformed PLY: no end_header", path)
    body_start = data.index(b"\n", end) + 1
    fmt = ""
    elements: list[_Element] = []
    for raw in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1].properties.append((words[4], words[3], words[2]))
            else:
                elements[-1].properties.append((words[2], words[1], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DataError(f"malformed PLY: unknown format '{fmt}'", path)
    return fmt, elements, body_start


def _columns(props: list[tuple[str, str, str | None]], names: list[str], row: np.ndarray) -> np.ndarray:
    index = {p[0]: i for i, p in enumerate(props)}
    return np.stack([row[:, index[n]] for n in names], axis=1)


def read_ply_vertices(path: str | Path) -> PlyVertices:
    """Vertex positions (and RGB colours when present) of a PLY file, in the file's unit."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError("model PLY file not found", path) from None
    except OSError as e:
        raise DataError(f"cannot read model PLY file: {e.strerror}", path) from None
    fmt, elements, body = _parse_header(data, path)
    vertex_pos = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if vertex_pos is None:
        raise DataError("malformed PLY: no vertex element", path)
    vertex = elements[vertex_pos]
    names = [p[0] for p in vertex.properties]
    if not {"x", "y", "z"} <= set(names):
        raise DataError("malformed PLY: vertices lack x/y/z", path)
    has_color = {"red", "green", "blue"} <= set(names)
    if any(p[2] is not None for p in vertex.properties) or (
        fmt != "ascii" and any(e.properties and e.properties[0][2] is not None for e in elements[:vertex_pos])
    ):
        return _read_with_trimesh(path)
    n = vertex.count
    if fmt == "ascii":
        # Skip lines of elements that come before the vertices (rare), then take n lines.
        skip = sum(e.count for e in elements[:vertex_pos])
        lines = data[body:].split(b"\n", skip + n)
        rows = lines[skip : skip + n]
        if len(rows) < n or (n and len(lines) <= skip + n and not rows[-1].strip()):
            raise DataError(f"truncated PLY: {len(rows)} of {n} vertex lines", path)
        try:
            values = np.array(b" ".join(rows).split(), dtype=np.float64)
            values = values.reshape(n, len(names))
        except ValueError:
            raise DataError("malformed PLY: vertex lines do not match the header", path) from None
        points = _columns(vertex.properties, ["x", "y", "z"], values)
        colors = _columns(vertex.properties, ["red", "green", "blue"], values) if has_color else None
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in vertex.properties])
        offset = body + sum(e.count * np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in e.properties]).itemsize
                            for e in elements[:vertex_pos])
        if len(data) < offset + n * dtype.itemsize:
            raise DataError(f"truncated PLY: file ends inside the {n} vertices", path)
        rec = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
        points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        colors = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1) if has_color else None
    if colors is not None:
        colors = np.clip(colors, 0, 255).astype(np.uint8)
    return PlyVertices(points.astype(np.float64), colors)


def _read_with_trimesh(path: Path) -> PlyVertices:
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise DataError(f"cannot read model PLY file: {e}", path) from None
    colors = None
    vc = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if getattr(mesh.visual, "kind", None) == "vertex" and vc is not None and len(vc) == len(mesh.vertices):
        colors = np.asarray(vc)[:, :3].astype(np.uint8)
    return PlyVertices(np.asarray(mesh.vertices, dtype=np.float64), colors)
