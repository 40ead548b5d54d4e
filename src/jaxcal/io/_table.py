"""Reading poses from tables (``.csv``, ``.tsv``, or text with a header row).

One pose per row, comma, semicolon, tab or space separated, with a header row naming the
columns (or ``columns`` naming them for a file without one). Column names are
case-insensitive; unknown columns (an index, a timestamp, an image name) are ignored and
returned as strings. Translation: ``x, y, z`` or ``tx, ty, tz`` (also ``t1..t3``,
``tvec_x..``, ``tvec_0..``). Rotation, one of: a quaternion ``qw, qx, qy, qz`` in any column
order; a quaternion ``q0..q3`` (needs ``quaternion_order``); a rotation vector (OpenCV's
``rvec``, radians) ``rx, ry, rz`` (also ``rvec_x..``, ``rvec_0..``); a rotation matrix
``r11..r33`` (or ``r00..r22``), row-major.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._common import QUATERNION_NORM_TOLERANCE, Parsed, empty, parse_number, strip_comment
from ._errors import PYTHON, PoseFileError, Spelling
from ._rotations import poses_from_rt, quaternions_to_matrices, rotation_vectors_to_matrices

_TRANSLATION_GROUPS = [
    ("x", "y", "z"),
    ("tx", "ty", "tz"),
    ("t1", "t2", "t3"),
    ("tvec_x", "tvec_y", "tvec_z"),
    ("tvec_0", "tvec_1", "tvec_2"),
]
QUATERNION_NAMED = ("qw", "qx", "qy", "qz")
_QUATERNION_GENERIC = ("q0", "q1", "q2", "q3")
_RVEC_GROUPS = [("rx", "ry", "rz"), ("rvec_x", "rvec_y", "rvec_z"), ("rvec_0", "rvec_1", "rvec_2")]
RMAT_ONE = tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
_RMAT_ZERO = tuple(f"r{i}{j}" for i in (0, 1, 2) for j in (0, 1, 2))
KNOWN_COLUMNS = frozenset(
    [n for g in _TRANSLATION_GROUPS + _RVEC_GROUPS for n in g]
    + list(QUATERNION_NAMED + _QUATERNION_GENERIC + RMAT_ONE + _RMAT_ZERO)
)


def _column_name(name: str) -> str:
    return name.strip().strip("\"'").strip().lower()


def _split_rows(path: Path, text: str) -> list[tuple[int, list[str]]]:
    rows = []
    delimiter = None
    for i, raw in enumerate(text.splitlines(), 1):
        s = strip_comment(raw)
        if not s:
            continue
        if delimiter is None:
            delimiter = "," if "," in s else ";" if ";" in s else "\t" if "\t" in s else " "
        if delimiter == " ":
            fields = s.split()
        else:
            try:
                fields = next(csv.reader([s], delimiter=delimiter, skipinitialspace=True))
            except csv.Error as e:
                raise PoseFileError(
                    path, f"cannot split the line into columns ({e})", f"line {i}"
                ) from None
            fields = [f.strip() for f in fields]
            while fields and not fields[-1]:
                fields.pop()
        rows.append((i, fields))
    return rows


def _pick_group(names: Mapping[str, int], groups, what: str, where: str, path: Path):
    full = [g for g in groups if all(n in names for n in g)]
    if len(full) > 1:
        raise PoseFileError(
            path,
            f"ambiguous {what}: both {', '.join(full[0])} and {', '.join(full[1])} columns",
            where,
        )
    if full:
        return full[0]
    for g in groups:
        present = [n for n in g if n in names]
        if present:
            missing = [n for n in g if n not in names]
            raise PoseFileError(
                path,
                f"missing {what} column(s) {', '.join(repr(m) for m in missing)} "
                f"(found {', '.join(repr(p) for p in present)})",
                where,
            )
    return None


def read_table(path: Path, text: str, columns, order, spell: Spelling = PYTHON) -> Parsed:
    """The poses of a table: a header row (or ``columns``) naming translation and rotation
    columns, one pose per row; the other columns are returned in ``Parsed.extra``."""
    rows = _split_rows(path, text)
    from_list = not (columns is None or isinstance(columns, Mapping))
    if not from_list:
        if not rows:
            return empty()
        header_line, header = rows[0]
        rows = rows[1:]
        header_where = f"line {header_line} (header)"
        if all(parse_number(h) is not None for h in header):
            raise PoseFileError(
                path,
                "expected a header row naming the columns (e.g. x,y,z,qw,qx,qy,qz), got numbers; "
                f"for a file without a header pass {spell('columns', '[...]', literal=True)}",
                header_where,
            )
    else:
        header = [str(c) for c in columns]
        header_where = spell("columns")
    names = [_column_name(h) for h in header]
    if isinstance(columns, Mapping):
        unknown = [k for k in columns if _column_name(k) not in KNOWN_COLUMNS]
        if unknown:
            raise ValueError(
                f"{spell('columns')} maps unknown jaxcal column name(s) {unknown}; "
                f"known: {sorted(KNOWN_COLUMNS)}"
            )
        for ours, theirs in columns.items():
            t = _column_name(theirs)
            if t not in names:
                raise PoseFileError(
                    path,
                    f"{spell('columns')} maps {ours!r} to {theirs!r}, but there is no such column "
                    f"(header: {header})",
                    header_where,
                )
            names[names.index(t)] = _column_name(ours)
    index: dict[str, int] = {}
    for k, n in enumerate(names):
        if n in index:
            raise PoseFileError(path, f"duplicate column {header[k]!r}", header_where)
        index[n] = k

    t_cols = _pick_group(index, _TRANSLATION_GROUPS, "translation", header_where, path)
    q_named = _pick_group(index, [QUATERNION_NAMED], "quaternion", header_where, path)
    q_generic = _pick_group(index, [_QUATERNION_GENERIC], "quaternion", header_where, path)
    rvec = _pick_group(index, _RVEC_GROUPS, "rotation vector", header_where, path)
    rmat_groups = [_RMAT_ZERO] if "r00" in index else [RMAT_ONE]
    rmat = _pick_group(index, rmat_groups, "rotation matrix", header_where, path)
    if t_cols is None:
        raise PoseFileError(
            path,
            f"no translation columns: expected x, y, z or tx, ty, tz (columns: {header})",
            header_where,
        )
    kinds = [
        (k, c) for k, c in [("q", q_named), ("q", q_generic), ("rvec", rvec), ("R", rmat)] if c
    ]
    if not kinds:
        raise PoseFileError(
            path,
            "no rotation columns: expected a quaternion qw, qx, qy, qz (any order) or q0..q3 with "
            f"{spell('quaternion_order')}, a rotation vector rx, ry, rz, or a rotation matrix "
            "r11..r33 "
            f"(columns: {header})",
            header_where,
        )
    if len(kinds) > 1:
        raise PoseFileError(
            path,
            "ambiguous rotation: columns for "
            + " and ".join(", ".join(c) for _, c in kinds)
            + "; keep one kind",
            header_where,
        )
    kind, r_cols = kinds[0]
    if r_cols is _QUATERNION_GENERIC:
        if order is None:
            raise PoseFileError(
                path,
                "columns q0..q3 do not say which component is the scalar; pass "
                f"{spell('quaternion_order', 'wxyz')} or {spell('quaternion_order', 'xyzw')} "
                "(or name them qw, qx, qy, qz)",
                header_where,
            )
        r_cols = tuple(
            _QUATERNION_GENERIC[i] for i in ((0, 1, 2, 3) if order == "wxyz" else (3, 0, 1, 2))
        )
    elif r_cols is QUATERNION_NAMED and order is not None:
        in_file = "".join(n[1] for n in sorted(QUATERNION_NAMED, key=index.__getitem__))
        if in_file != order:
            raise PoseFileError(
                path,
                f"{spell('quaternion_order', order)} contradicts the column names, which put "
                f"the components in the order {in_file!r}; the names decide, omit "
                f"{spell('quaternion_order').rstrip('=')}",
                header_where,
            )

    wanted = list(t_cols) + list(r_cols)
    numbers = np.empty((len(rows), len(wanted)))
    where = []
    source = f"{spell('columns')} list" if from_list else "header"
    for r, (line, fields) in enumerate(rows, 1):
        place = f"row {r} (line {line})"
        if len(fields) != len(names):
            raise PoseFileError(
                path,
                f"expected {len(names)} columns as in the {source}, got {len(fields)}",
                place,
            )
        for j, n in enumerate(wanted):
            tok = fields[index[n]]
            v = parse_number(tok)
            if v is None:
                raise PoseFileError(
                    path, f"column {header[index[n]]!r} is not a number: {tok!r}", place
                )
            if not math.isfinite(v):
                raise PoseFileError(
                    path, f"column {header[index[n]]!r} is not finite: {tok!r}", place
                )
            numbers[r - 1, j] = v
        where.append(place)
    t = numbers[:, :3]
    rot = numbers[:, 3:]
    if kind == "q":
        R = quaternion_block(rot, where, path)
    elif kind == "rvec":
        R = rotation_vectors_to_matrices(rot) if len(rows) else np.zeros((0, 3, 3))
    else:
        R = rot.reshape(-1, 3, 3)
    used = set(wanted)
    extra = {header[k]: [f[k] for _, f in rows] for k, n in enumerate(names) if n not in used}
    return Parsed(poses_from_rt(R, t), where, None, extra)


def quaternion_block(q_wxyz: np.ndarray, where: list[str], path: Path) -> np.ndarray:
    """Rotation matrices of quaternions read from a file (checked, normalised)."""
    if q_wxyz.shape[0] == 0:
        return np.zeros((0, 3, 3))
    norms = np.linalg.norm(q_wxyz, axis=1)
    bad = np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE
    if bad.any():
        i = int(np.argmax(bad))
        raise PoseFileError(
            path,
            f"quaternion norm {norms[i]:.6g} is not 1 (|1 - |q|| > {QUATERNION_NORM_TOLERANCE:g}): "
            "wrong columns or order, or not a unit quaternion",
            where[i],
        )
    return quaternions_to_matrices(q_wxyz / norms[:, None])
