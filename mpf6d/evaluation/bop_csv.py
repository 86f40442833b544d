"""BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time``, one pose estimate per row.

``R`` is the model→camera rotation, 9 values row-major separated by spaces; ``t`` the translation,
3 values in **millimetres**; ``time`` the seconds the method took for the whole image (the same for
all estimates of an image; -1 when unknown). Inside mpf6d translations are metres: the reader divides
by 1000 and the writer multiplies, so the file can be scored by the official BOP toolkit unchanged.
"""
from __future__ import annotations

import csv
import io
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpf6d.errors import DataError

HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
#: Largest accepted ``max |RᵀR − I|`` of a rotation read from a file (values written with ≥ 4 decimals pass).
ROTATION_TOLERANCE = 1e-3
_MM_PER_M = 1000.0


@dataclass
class PoseEstimate:
    """One pose estimate of one object in one image.

    Attributes:
        scene_id, im_id: the image, as in the dataset (BOP numbering).
        obj_id: the object's id.
        score: confidence (higher = better); used to rank estimates of the same object in an image.
        R: rotation model → camera ``(3, 3)`` float64.
        t: translation model → camera ``(3,)`` float64, **metres**.
        time: seconds spent on the image (-1 when unknown).
        line: the CSV line it was read from (1-based), or ``None`` when made in memory.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0
    line: int | None = None


def rotation_defect(R: np.ndarray) -> float:
    """``max |RᵀR − I|`` of a ``(3, 3)`` matrix (0 for an exact rotation)."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.abs(R.T @ R - np.eye(3)).max())


def check_rotation(R: np.ndarray, where: str, path: str | Path | None = None) -> None:
    """Raise :class:`DataError` naming ``where`` unless ``R`` is a finite rotation (orthonormal, det +1)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise DataError(f"{where}: R must be 9 finite numbers", path)
    defect = rotation_defect(R)
    det = float(np.linalg.det(R))
    if defect > ROTATION_TOLERANCE or det <= 0.0:
        raise DataError(
            f"{where}: R is not a rotation matrix (max |RᵀR − I| = {defect:.3g}, tolerance "
            f"{ROTATION_TOLERANCE:g}; det = {det:.4g})",
            path,
        )


def _parse_row(fields: list[str], columns: dict[str, int], line: int, path: Path) -> PoseEstimate:
    where = f"line {line}"
    if len(fields) != len(HEADER):
        raise DataError(f"{where}: expected {len(HEADER)} comma-separated fields ({','.join(HEADER)}), got {len(fields)}", path)
    get = {name: fields[i].strip() for name, i in columns.items()}
    try:
        scene_id, im_id, obj_id = int(get["scene_id"]), int(get["im_id"]), int(get["obj_id"])
    except ValueError:
        raise DataError(f"{where}: scene_id, im_id and obj_id must be integers, got "
                        f"{get['scene_id']!r}, {get['im_id']!r}, {get['obj_id']!r}", path) from None
    try:
        score = float(get["score"])
        time = float(get["time"])
    except ValueError:
        raise DataError(f"{where}: score and time must be numbers, got {get['score']!r}, {get['time']!r}", path) from None
    try:
        R = np.array([float(v) for v in get["R"].split()], dtype=np.float64)
        t = np.array([float(v) for v in get["t"].split()], dtype=np.float64)
    except ValueError:
        raise DataError(f"{where}: R and t must be space-separated numbers", path) from None
    if R.size != 9:
        raise DataError(f"{where}: R must have 9 values (row-major 3×3), got {R.size}", path)
    if t.size != 3:
        raise DataError(f"{where}: t must have 3 values (millimetres), got {t.size}", path)
    if not (np.isfinite(score) and np.all(np.isfinite(t))):
        raise DataError(f"{where}: score and t must be finite", path)
    R = R.reshape(3, 3)
    check_rotation(R, where, path)
    return PoseEstimate(scene_id, im_id, obj_id, score, R, t / _MM_PER_M, time, line)


def read_bop_results(path: str | Path) -> list[PoseEstimate]:
    """Read a BOP results CSV; translations come back in metres.

    The header line is optional (a file without one must use the standard column order). Blank lines
    are skipped. Raises :class:`DataError` naming the file and line for a missing file, a malformed
    row, or an R that is not a rotation.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError("results file not found", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read results file ({e})", path) from None
    estimates: list[PoseEstimate] = []
    columns = {name: i for i, name in enumerate(HEADER)}
    first = True
    for line_no, fields in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not fields or all(not f.strip() for f in fields):
            continue
        if first:
            first = False
            names = [f.strip() for f in fields]
            if names and names[0] in HEADER:  # a header line (any column order)
                if sorted(names) != sorted(HEADER):
                    raise DataError(f"line {line_no}: header must name the columns {','.join(HEADER)}, got {','.join(names)}", path)
                columns = {name: i for i, name in enumerate(names)}
                continue
        estimates.append(_parse_row(fields, columns, line_no, path))
    return estimates


def _fmt(x: float) -> str:
    # repr round-trips a float64 exactly.
    return repr(float(x))


def write_bop_results(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write estimates (t in metres) as a BOP results CSV (t in mm), with the header line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(HEADER)]
    for e in estimates:
        R = np.asarray(e.R, dtype=np.float64).reshape(9)
        t = np.asarray(e.t, dtype=np.float64).reshape(3) * _MM_PER_M
        lines.append(
            f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},"
            f"{' '.join(_fmt(v) for v in R)},{' '.join(_fmt(v) for v in t)},{_fmt(e.time)}"
        )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
