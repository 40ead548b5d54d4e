"""Reading poses from files and writing poses and calibration results.

Poses are returned as NumPy ``float64`` arrays of 4 x 4 homogeneous matrices, shape
``(n, 4, 4)``, ``T_a<-b`` with ``x_a = R x_b + t``. Quaternions are scalar first
``(w, x, y, z)`` inside jaxcal; files may use either order, but must say which.

Formats (chosen from the file extension, or by ``format=``):

``npy``
    One array of shape ``(n, 4, 4)`` (also ``(4, 4)``, ``(n, 3, 4)``, ``(3, 4)``).
``npz``
    An archive of named arrays; ``key=`` selects one (needed when there are several).
``txt`` (``.txt``, ``.dat``)
    Whitespace-separated numbers, ``#`` starts a comment. Either one 4 x 4 matrix per
    block of 4 lines (blocks may be separated by blank lines), or one matrix per line as 16
    (4 x 4) or 12 (3 x 4) numbers, row-major. An optional first line holding a single
    integer is the pose count and is checked. A ``.txt`` file whose first line is a header
    of column names, or any text file read with ``columns=``, is read as a table (below).
``csv`` (``.csv``, ``.tsv``)
    A table, one pose per row, comma, semicolon, tab or space separated, with a header row
    naming the columns (or ``columns=[...]`` naming them for a file without one). Column
    names are case-insensitive; unknown columns (an index, a timestamp, an image name) are
    ignored. Translation: ``x, y, z`` or ``tx, ty, tz`` (also ``t1..t3``, ``tvec_x..``,
    ``tvec_0..``). Rotation, one of: a quaternion ``qw, qx, qy, qz`` in any column order;
    a quaternion ``q0..q3`` (needs ``quaternion_order=``); a rotation vector (OpenCV's
    ``rvec``, radians) ``rx, ry, rz`` (also ``rvec_x..``, ``rvec_0..``); a rotation matrix
    ``r11..r33`` (or ``r00..r22``), row-major.
``json`` / ``yaml`` (``.json``; ``.yaml``, ``.yml``; YAML needs the optional PyYAML)
    A list of poses, or a mapping ``{"poses": [...], "units": "mm", "quaternion_order":
    "wxyz"}`` (``key=`` names another entry than ``"poses"``). Each pose is a 4 x 4 (or 3 x 4)
    nested list or an object: ``{"matrix": [[...]]}``, or a translation (``"translation"``,
    ``"t"``, ``"position"``, ``"tvec"``; a list of 3 or ``{"x", "y", "z"}``) with a rotation:
    ``"quaternion"`` / ``"q"`` / ``"orientation"`` (a list of 4 in ``"quaternion_order"``,
    or ``{"w", "x", "y", "z"}``), ``"quaternion_wxyz"``, ``"quaternion_xyzw"``,
    ``"rotation_vector"`` / ``"rvec"``, or ``"rotation_matrix"`` / ``"R"`` (3 x 3).

Nothing read from a file is ever executed: ``np.load(allow_pickle=False)``,
``yaml.safe_load``, ``json``. A malformed file raises :class:`PoseFileError` (a
``ValueError``) whose message names the file, the line, row or record, and what was
expected; every loaded pose is checked to be a finite rigid transform. Quaternions are
normalised, but one whose norm is off by more than :data:`QUATERNION_NORM_TOLERANCE` is an
error (wrong columns, or not a quaternion at all).

Units are explicit: ``units=`` names the length unit of the file (``"m"`` or ``"mm"``; a JSON
or YAML file may declare it with ``"units"``), ``to_units=`` the unit wanted; only
translations are scaled. Writers write to a temporary file in the same folder and rename it,
so a failed write leaves neither a partial file nor a changed old one.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io as _stdio
import json
import math
import os
import re
import stat
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry._quaternion import quaternion_from_matrix, quaternion_to_matrix
from ..geometry._se3 import se3_inverse
from ..geometry._so3 import so3_exp, so3_log
from ..geometry._validate import RIGID_TOLERANCE, check_poses

__all__ = [
    "FORMATS",
    "QUATERNION_NORM_TOLERANCE",
    "UNITS",
    "PoseFileError",
    "load_poses",
    "load_result",
    "result_to_dict",
    "save_json",
    "save_poses",
    "save_result",
    "save_yaml",
]

#: File formats understood by :func:`load_poses` (``save_poses`` writes all of them).
FORMATS = ("npy", "npz", "txt", "csv", "json", "yaml")

#: Length units and their size in metres. Only translations are ever scaled.
UNITS = {"m": 1.0, "mm": 1e-3}
_MILLIMETRES = {"m": 1000.0, "mm": 1.0}  # exact factors: mm -> m divides by 1000

#: A quaternion read from a file must satisfy ``|1 - |q|| <= QUATERNION_NORM_TOLERANCE``.
QUATERNION_NORM_TOLERANCE = 1e-3

_EXTENSIONS = {
    ".npy": "npy",
    ".npz": "npz",
    ".txt": "txt",
    ".dat": "txt",
    ".csv": "csv",
    ".tsv": "csv",
    ".json": "json",
    ".yaml": "yaml",
    ".yml": "yaml",
}
_FORMAT_ALIASES = {"yml": "yaml", "text": "txt", "tsv": "csv"}
_UNIT_ALIASES = {
    "m": "m",
    "meter": "m",
    "meters": "m",
    "metre": "m",
    "metres": "m",
    "mm": "mm",
    "millimeter": "mm",
    "millimeters": "mm",
    "millimetre": "mm",
    "millimetres": "mm",
}
_ORDERS = ("wxyz", "xyzw")


class PoseFileError(ValueError):
    """A pose or result file that cannot be used.

    ``str(err)`` reads ``"<file> <where>: <reason>"``; the parts are also available as
    ``err.path``, ``err.where`` (e.g. ``"line 7"``, ``"row 3 (line 4)"``, ``"record 2"``,
    or ``None``) and ``err.reason``.
    """

    def __init__(self, path, reason: str, where: str | None = None):
        self.path = os.fspath(path)
        self.where = where
        self.reason = reason
        place = f"{self.path} {where}" if where else self.path
        super().__init__(f"{place}: {reason}")

    def __reduce__(self):
        return (self.__class__, (self.path, self.reason, self.where))


# ---------------------------------------------------------------------------------------
# Small helpers


@contextlib.contextmanager
def _float64():
    """Run jaxcal's JAX functions in float64 whatever the global ``jax_enable_x64`` is."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # older JAX
        from jax.experimental import enable_x64 as enable
    with enable(True):
        yield


_JITTED = {
    "q2m": jax.jit(quaternion_to_matrix),
    "m2q": jax.jit(quaternion_from_matrix),
    "exp": jax.jit(so3_exp),
    "log": jax.jit(so3_log),
    "inv": jax.jit(se3_inverse),
}


def _apply(name: str, x: np.ndarray, item_shape: tuple[int, ...], fill: np.ndarray) -> np.ndarray:
    """One of jaxcal's functions on a NumPy batch, in float64, as NumPy.

    The batch is padded (with a harmless ``fill`` item) to a power of two >= 8, so files of
    any length reuse a handful of compiled functions instead of compiling per length.
    """
    x = np.asarray(x, dtype=np.float64)
    batch = x.shape[: x.ndim - len(item_shape)]
    flat = x.reshape(-1, *item_shape)
    n = flat.shape[0]
    size = max(8, 1 << max(n - 1, 0).bit_length())
    padded = np.empty((size, *item_shape))
    padded[:] = fill
    padded[:n] = flat
    with _float64():
        out = np.array(_JITTED[name](jnp.asarray(padded, dtype=jnp.float64)), dtype=np.float64)
    out = out[:n]
    return out.reshape(*batch, *out.shape[1:])


_EYE3, _EYE4, _Q1 = np.eye(3), np.eye(4), np.array([1.0, 0.0, 0.0, 0.0])


def _quaternions_to_matrices(q_wxyz: np.ndarray) -> np.ndarray:
    return _apply("q2m", q_wxyz, (4,), _Q1)


def _matrices_to_quaternions(R: np.ndarray) -> np.ndarray:
    return _apply("m2q", R, (3, 3), _EYE3)


def _rotation_vectors_to_matrices(rvec: np.ndarray) -> np.ndarray:
    return _apply("exp", rvec, (3,), np.zeros(3))


def _matrices_to_rotation_vectors(R: np.ndarray) -> np.ndarray:
    return _apply("log", R, (3, 3), _EYE3)


def _invert(T: np.ndarray) -> np.ndarray:
    return _apply("inv", T, (4, 4), _EYE4)


def _poses_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    n = R.shape[0]
    T = np.zeros((n, 4, 4), dtype=np.float64)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _normalise_unit(unit, what: str) -> str:
    if not isinstance(unit, str) or unit.strip().lower() not in _UNIT_ALIASES:
        raise ValueError(
            f"{what} must be one of {sorted(UNITS)} (metres or millimetres), got {unit!r}"
        )
    return _UNIT_ALIASES[unit.strip().lower()]


def _normalise_order(order, what: str = "quaternion_order") -> str | None:
    if order is None:
        return None
    if not isinstance(order, str) or order.strip().lower() not in _ORDERS:
        raise ValueError(
            f"{what} must be 'wxyz' (scalar first) or 'xyzw' (scalar last), got {order!r}"
        )
    return order.strip().lower()


def _resolve_format(path: Path, fmt: str | None) -> str:
    if fmt is not None:
        f = str(fmt).strip().lower().lstrip(".")
        f = _FORMAT_ALIASES.get(f, f)
        if f not in FORMATS:
            raise ValueError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
        return f
    ext = path.suffix.lower()
    if ext not in _EXTENSIONS:
        raise ValueError(
            f"{path}: cannot tell the format from the extension {ext or '(none)'!r}; "
            f"pass format= one of {list(FORMATS)}"
        )
    return _EXTENSIONS[ext]


def _parse_number(token: str) -> float | None:
    try:
        return float(token)
    except ValueError:
        return None


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise PoseFileError(path, "is a folder, not a file") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise PoseFileError(
            path, f"not a UTF-8 text file (byte {e.start} cannot be decoded)", f"line {line}"
        ) from None


def _strip_comment(line: str) -> str:
    i = line.find("#")
    return (line if i < 0 else line[:i]).strip()


@dataclasses.dataclass
class _Parsed:
    poses: np.ndarray  # (n, 4, 4)
    where: list[str] | None  # location of each pose ("line 7"), None: "pose i" is enough
    units: str | None = None  # declared by the file
    extra: dict[str, list[str]] = dataclasses.field(default_factory=dict)  # table columns


def _validate(parsed: _Parsed, path: Path, atol: float) -> None:
    """Every pose finite and rigid; the error names the pose's place in the file."""
    T = parsed.poses
    try:
        check_poses(T, "pose", atol)
        return
    except ValueError:
        pass
    for i in range(T.shape[0]):
        try:
            check_poses(T[i : i + 1], "pose", atol)
        except ValueError as e:
            message, prefix = str(e), "pose[0] (pose 0)"
            detail = message[len(prefix) :].lstrip(": ") if message.startswith(prefix) else message
            where = f"pose {i}" if parsed.where is None else f"{parsed.where[i]} (pose {i})"
            raise PoseFileError(path, detail, where) from None
    raise PoseFileError(path, "poses are not rigid transforms")  # pragma: no cover


# ---------------------------------------------------------------------------------------
# Loading


def load_poses(
    path,
    *,
    format: str | None = None,
    units: str | None = None,
    to_units: str | None = None,
    invert: bool = False,
    quaternion_order: str | None = None,
    columns: Sequence[str] | Mapping[str, str] | None = None,
    key: str | None = None,
    atol: float = RIGID_TOLERANCE,
) -> np.ndarray:
    """Read poses from a file as a ``float64`` array of shape ``(n, 4, 4)``.

    Args:
      path: the file; its extension picks the format (see the module docstring).
      format: one of :data:`FORMATS` to override the extension.
      units: length unit of the file, ``"m"`` or ``"mm"``. Needed only with ``to_units`` (a
        JSON/YAML file may declare its unit with ``"units"``; passing a different one is an
        error).
      to_units: convert translations to this unit; ``None`` keeps the file's numbers.
      invert: return ``T^-1`` for every pose (e.g. ``T_base<-tcp`` from a controller into
        the ``T_tcp<-base`` an equation wants, or a PnP ``T_camera<-board`` into
        ``T_board<-camera``).
      quaternion_order: ``"wxyz"`` or ``"xyzw"`` for quaternions whose components are not
        named in the file (``q0..q3`` columns, JSON lists). Named columns (``qw, qx, ...``)
        define the order themselves; a contradicting ``quaternion_order`` is an error.
      columns: for tables: a list naming the columns of a file without a header row (use
        any name, e.g. ``"index"``, for columns to ignore), or a mapping from jaxcal's
        column names to the file's header names, e.g. ``{"x": "pos_x", "qw": "rot_w"}``.
      key: the array of an ``.npz`` archive, or the entry of a JSON/YAML mapping holding
        the poses (default ``"poses"``).
      atol: tolerance of the rigidity check (see :func:`jaxcal.check_pose_pairs`).

    Raises:
      PoseFileError: (a ``ValueError``) the file is malformed, holds no poses, a value is not
        a finite number, a pose is not a rigid transform, or a quaternion is not unit.
    """
    return _load(
        path,
        format=format,
        units=units,
        to_units=to_units,
        invert=invert,
        quaternion_order=quaternion_order,
        columns=columns,
        key=key,
        atol=atol,
    ).poses


def _load(
    path,
    *,
    format=None,
    units=None,
    to_units=None,
    invert=False,
    quaternion_order=None,
    columns=None,
    key=None,
    atol=RIGID_TOLERANCE,
) -> _Parsed:
    path = Path(path)
    fmt = _resolve_format(path, format)
    order = _normalise_order(quaternion_order)
    units = None if units is None else _normalise_unit(units, "units")
    to_units = None if to_units is None else _normalise_unit(to_units, "to_units")
    if key is not None and fmt not in ("npz", "json", "yaml"):
        raise ValueError(
            f"key= selects an array of an .npz file or an entry of JSON/YAML; not for {fmt}"
        )
    if columns is not None and fmt not in ("csv", "txt"):
        raise ValueError(f"columns= describes a table (csv or txt); not for {fmt}")
    if columns is not None and isinstance(columns, str):
        raise TypeError("columns= must be a list of column names or a mapping, not a string")

    if fmt in ("npy", "npz"):
        parsed = _read_numpy(path, key)
    elif fmt == "txt":
        parsed = _read_text_poses(path, _read_text(path), columns, order)
    elif fmt == "csv":
        parsed = _read_table(path, _read_text(path), columns, order)
    else:
        parsed = _read_structured(path, fmt, key, order)

    if parsed.poses.shape[0] == 0:
        raise PoseFileError(path, "no poses found (is the file empty?)")
    _validate(parsed, path, atol)

    if parsed.units is not None and units is not None and parsed.units != units:
        raise PoseFileError(
            path, f"the file declares units {parsed.units!r} but units={units!r} was passed"
        )
    file_units = units if units is not None else parsed.units
    T = parsed.poses
    if to_units is not None:
        if file_units is None:
            raise ValueError(
                f"{path}: to_units={to_units!r} needs the file's unit; pass units='m' or units='mm'"
            )
        T = T.copy()
        T[:, :3, 3] = T[:, :3, 3] * _MILLIMETRES[file_units] / _MILLIMETRES[to_units]
        file_units = to_units
    if invert:
        T = _invert(T)
    parsed.poses = np.ascontiguousarray(T, dtype=np.float64)
    parsed.units = file_units
    return parsed


def _pose_array(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    if arr.dtype.kind not in "fiu":
        raise PoseFileError(
            path, f"{what}: expected a numeric array of shape (n, 4, 4), got dtype {arr.dtype}"
        )
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] not in ((4, 4), (3, 4)):
        raise PoseFileError(
            path,
            f"{what}: expected an array of shape (n, 4, 4) (or (n, 3, 4)), got shape {arr.shape}",
        )
    if arr.shape[1] == 3:
        full = np.zeros((arr.shape[0], 4, 4))
        full[:, :3] = arr
        full[:, 3, 3] = 1.0
        arr = full
    return arr


def _read_numpy(path: Path, key: str | None) -> _Parsed:
    try:
        loaded = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise PoseFileError(
            path, f"cannot read the array ({e}); pickled or object arrays are never loaded"
        ) from None
    except (OSError, EOFError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise PoseFileError(path, f"not a valid NumPy .npy/.npz file ({e})") from None
    if isinstance(loaded, np.ndarray):
        if key is not None:
            raise PoseFileError(
                path, f"key={key!r} given, but the file holds a single array (.npy)"
            )
        return _Parsed(_pose_array(loaded, path, "array"), None)
    with loaded as archive:
        names = list(archive.files)
        if key is None:
            if len(names) != 1:
                raise PoseFileError(
                    path,
                    f"holds {len(names)} arrays; choose one with key= (available: {names})"
                    if names
                    else "no poses found (the archive is empty)",
                )
            key = names[0]
        elif key not in names:
            raise PoseFileError(path, f"no array named {key!r} (available: {names})")
        try:
            arr = archive[key]
        except ValueError as e:
            raise PoseFileError(
                path,
                f"array {key!r}: cannot be read ({e}); pickled or object arrays are never loaded",
            ) from None
        return _Parsed(_pose_array(arr, path, f"array {key!r}"), None)


# --- text matrices ---------------------------------------------------------------------


def _numbers(path: Path, line_no: int, tokens: list[str]) -> list[float]:
    values = []
    for k, tok in enumerate(tokens, 1):
        v = _parse_number(tok)
        if v is None:
            raise PoseFileError(path, f"value {k} is not a number: {tok!r}", f"line {line_no}")
        if not math.isfinite(v):
            raise PoseFileError(path, f"value {k} is not finite: {tok!r}", f"line {line_no}")
        values.append(v)
    return values


_SPLIT = re.compile(r"[\s,;]+")


def _read_text_poses(path: Path, text: str, columns, order) -> _Parsed:
    # (line number, tokens); blank lines separate matrices, comment-only lines are dropped
    lines = [
        (i, [t for t in _SPLIT.split(_strip_comment(raw)) if t])
        for i, raw in enumerate(text.splitlines(), 1)
        if not raw.lstrip().startswith("#")
    ]
    data = [(i, toks) for i, toks in lines if toks]
    if columns is not None:
        return _read_table(path, text, columns, order)
    if data and any(_parse_number(t) is None for t in data[0][1]):
        if len(data[0][1]) >= 4:  # a header row: x y z qw qx qy qz ...
            return _read_table(path, text, columns, order)
        bad = next(t for t in data[0][1] if _parse_number(t) is None)
        raise PoseFileError(
            path,
            f"expected numbers (or a header row of column names), got {bad!r}",
            f"line {data[0][0]}",
        )
    if not data:
        return _Parsed(np.zeros((0, 4, 4)), [])

    count = count_line = None
    if len(data[0][1]) == 1:
        count_line, (tok,) = data[0]
        value = _parse_number(tok)
        if value is None or value != int(value) or value < 0 or not re.fullmatch(r"\+?\d+", tok):
            raise PoseFileError(
                path,
                "a line holding a single number must be the pose count (an integer >= 0), "
                f"got {tok!r}",
                f"line {count_line}",
            )
        count = int(value)
        lines = [(i, toks) for i, toks in lines if i > count_line]
        data = data[1:]
    if not data:
        if count:
            raise PoseFileError(
                path, f"the count says {count} poses but the file holds none", f"line {count_line}"
            )
        return _Parsed(np.zeros((0, 4, 4)), [])

    first_line, first = data[0]
    width = len(first)
    poses: list[list[float]] = []
    where: list[str] = []
    if width == 4:
        block: list[list[float]] = []
        block_lines: list[int] = []
        for i, toks in [*lines, (None, [])]:
            if not toks:
                if block:
                    span = (
                        block_lines[0] if len(block) == 1 else f"{block_lines[0]}-{block_lines[-1]}"
                    )
                    raise PoseFileError(
                        path,
                        f"incomplete matrix: {len(block)} row(s) of 4 numbers, expected 4 "
                        "(one 4x4 matrix per block of 4 lines)",
                        f"line{'s' if len(block) > 1 else ''} {span}",
                    )
                continue
            if len(toks) != 4:
                raise PoseFileError(
                    path, f"expected 4 numbers per matrix row, got {len(toks)}", f"line {i}"
                )
            block.append(_numbers(path, i, toks))
            block_lines.append(i)
            if len(block) == 4:
                poses.append([v for row in block for v in row])
                where.append(f"lines {block_lines[0]}-{block_lines[-1]}")
                block, block_lines = [], []
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    elif width in (12, 16):
        shape = "3x4" if width == 12 else "4x4"
        for i, toks in data:
            if len(toks) != width:
                raise PoseFileError(
                    path,
                    f"expected {width} numbers (one {shape} matrix per line, row-major, as on "
                    f"line {first_line}), got {len(toks)}",
                    f"line {i}",
                )
            poses.append(_numbers(path, i, toks))
            where.append(f"line {i}")
        M = np.asarray(poses, dtype=np.float64).reshape(-1, width // 4, 4)
        T = _pose_array(M, path, "matrices")
    else:
        raise PoseFileError(
            path,
            f"expected 4 numbers per matrix row, or 16 (4x4) or 12 (3x4) numbers per line, got "
            f"{width}; for a table with other columns (an index, a timestamp) pass columns=[...]",
            f"line {first_line}",
        )
    if count is not None and count != T.shape[0]:
        raise PoseFileError(
            path,
            f"the count says {count} poses but the file holds {T.shape[0]}",
            f"line {count_line}",
        )
    return _Parsed(T, where)


# --- tables ----------------------------------------------------------------------------

_TRANSLATION_GROUPS = [
    ("x", "y", "z"),
    ("tx", "ty", "tz"),
    ("t1", "t2", "t3"),
    ("tvec_x", "tvec_y", "tvec_z"),
    ("tvec_0", "tvec_1", "tvec_2"),
]
_QUATERNION_NAMED = ("qw", "qx", "qy", "qz")
_QUATERNION_GENERIC = ("q0", "q1", "q2", "q3")
_RVEC_GROUPS = [("rx", "ry", "rz"), ("rvec_x", "rvec_y", "rvec_z"), ("rvec_0", "rvec_1", "rvec_2")]
_RMAT_ONE = tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
_RMAT_ZERO = tuple(f"r{i}{j}" for i in (0, 1, 2) for j in (0, 1, 2))
_KNOWN_COLUMNS = frozenset(
    [n for g in _TRANSLATION_GROUPS + _RVEC_GROUPS for n in g]
    + list(_QUATERNION_NAMED + _QUATERNION_GENERIC + _RMAT_ONE + _RMAT_ZERO)
)


def _column_name(name: str) -> str:
    return name.strip().strip("\"'").strip().lower()


def _split_rows(path: Path, text: str) -> list[tuple[int, list[str]]]:
    rows = []
    delimiter = None
    for i, raw in enumerate(text.splitlines(), 1):
        s = _strip_comment(raw)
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


def _read_table(path: Path, text: str, columns, order) -> _Parsed:
    rows = _split_rows(path, text)
    if columns is None or isinstance(columns, Mapping):
        if not rows:
            return _Parsed(np.zeros((0, 4, 4)), [])
        header_line, header = rows[0]
        rows = rows[1:]
        header_where = f"line {header_line} (header)"
        if all(_parse_number(h) is not None for h in header):
            raise PoseFileError(
                path,
                "expected a header row naming the columns (e.g. x,y,z,qw,qx,qy,qz), got numbers; "
                "for a file without a header pass columns=[...]",
                header_where,
            )
    else:
        header = [str(c) for c in columns]
        header_where = "columns="
    names = [_column_name(h) for h in header]
    if isinstance(columns, Mapping):
        unknown = [k for k in columns if _column_name(k) not in _KNOWN_COLUMNS]
        if unknown:
            raise ValueError(
                f"columns= maps unknown jaxcal column name(s) {unknown}; "
                f"known: {sorted(_KNOWN_COLUMNS)}"
            )
        for ours, theirs in columns.items():
            t = _column_name(theirs)
            if t not in names:
                raise PoseFileError(
                    path,
                    f"columns= maps {ours!r} to {theirs!r}, but there is no such column "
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
    q_named = _pick_group(index, [_QUATERNION_NAMED], "quaternion", header_where, path)
    q_generic = _pick_group(index, [_QUATERNION_GENERIC], "quaternion", header_where, path)
    rvec = _pick_group(index, _RVEC_GROUPS, "rotation vector", header_where, path)
    rmat_groups = [_RMAT_ZERO] if "r00" in index else [_RMAT_ONE]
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
            "quaternion_order=, a rotation vector rx, ry, rz, or a rotation matrix r11..r33 "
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
                "quaternion_order='wxyz' or 'xyzw' (or name them qw, qx, qy, qz)",
                header_where,
            )
        r_cols = tuple(
            _QUATERNION_GENERIC[i] for i in ((0, 1, 2, 3) if order == "wxyz" else (3, 0, 1, 2))
        )
    elif r_cols is _QUATERNION_NAMED and order is not None:
        in_file = "".join(n[1] for n in sorted(_QUATERNION_NAMED, key=index.__getitem__))
        if in_file != order:
            raise PoseFileError(
                path,
                f"quaternion_order={order!r} contradicts the column names, which put the "
                f"components in the order {in_file!r}; the names decide, omit quaternion_order",
                header_where,
            )

    wanted = list(t_cols) + list(r_cols)
    numbers = np.empty((len(rows), len(wanted)))
    where = []
    source = "columns= list" if header_where == "columns=" else "header"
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
            v = _parse_number(tok)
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
        R = _quaternion_block(rot, where, path)
    elif kind == "rvec":
        R = _rotation_vectors_to_matrices(rot) if len(rows) else np.zeros((0, 3, 3))
    else:
        R = rot.reshape(-1, 3, 3)
    used = set(wanted)
    extra = {header[k]: [f[k] for _, f in rows] for k, n in enumerate(names) if n not in used}
    return _Parsed(_poses_from_rt(R, t), where, None, extra)


def _quaternion_block(q_wxyz: np.ndarray, where: list[str], path: Path) -> np.ndarray:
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
    return _quaternions_to_matrices(q_wxyz / norms[:, None])


# --- JSON / YAML -----------------------------------------------------------------------


def _yaml():
    try:
        import yaml
    except ImportError:
        raise ImportError(
            "reading or writing YAML needs the optional dependency PyYAML: pip install pyyaml"
        ) from None
    return yaml


def _parse_structured_text(path: Path, fmt: str):
    text = _read_text(path)
    if not text.strip():
        return None
    if fmt == "json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise PoseFileError(
                path, f"invalid JSON: {e.msg} (column {e.colno})", f"line {e.lineno}"
            ) from None
    yaml = _yaml()
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e)
        where = f"line {mark.line + 1}" if mark is not None else None
        raise PoseFileError(path, f"invalid YAML: {problem}", where) from None


class _Record:
    """Parses one pose record of a JSON/YAML file, raising errors naming it."""

    def __init__(self, path: Path, where: str, lenient: bool):
        self.path, self.where, self.lenient = path, where, lenient

    def fail(self, message: str):
        raise PoseFileError(self.path, message, self.where)

    def number(self, v, what: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            self.fail(f"{what} is not a number: {v!r}")
        if isinstance(v, str):
            x = _parse_number(v) if self.lenient else None
            if x is None:
                self.fail(f"{what} is not a number: {v!r}")
        else:
            x = float(v)
        if not math.isfinite(x):
            self.fail(f"{what} is not finite: {v!r}")
        return x

    def vector(self, v, n: int, what: str, names: str | None = None) -> list[float]:
        if isinstance(v, Mapping) and names is not None:
            lower = {str(k).lower(): val for k, val in v.items()}
            if names == "wxyz":  # a quaternion's entries may also be named qw, qx, qy, qz
                lower = {k[1:] if k in _QUATERNION_NAMED else k: val for k, val in lower.items()}
            if sorted(lower) != sorted(names):
                self.fail(f"{what} must have the entries {list(names)}, got {list(v)}")
            return [self.number(lower[c], f"{what}[{c!r}]") for c in names]
        if not isinstance(v, (list, tuple)) or len(v) != n:
            self.fail(f"{what} must be a list of {n} numbers, got {v!r}")
        return [self.number(x, f"{what}[{k}]") for k, x in enumerate(v)]

    def matrix(self, v, what: str, shapes=((4, 4), (3, 4))) -> np.ndarray:
        expected = " or ".join(f"{r}x{c}" for r, c in shapes)
        ok = isinstance(v, (list, tuple)) and all(isinstance(row, (list, tuple)) for row in v)
        shape = (len(v), len(v[0])) if ok and v else None
        if not ok or shape not in shapes or any(len(row) != shape[1] for row in v):
            got = (
                f"{len(v)} rows of {sorted({len(row) for row in v})} numbers"
                if ok and v
                else repr(v)
                if not isinstance(v, (list, tuple))
                else f"a list of {len(v)} items"
            )
            self.fail(
                f"expected a {expected} matrix{' in ' + what if what else ''} "
                f"(nested list of rows), got {got}"
            )
        return np.asarray(
            [
                [self.number(x, f"{what or 'matrix'}[{i}][{j}]") for j, x in enumerate(row)]
                for i, row in enumerate(v)
            ]
        )


_MATRIX_KEYS = ("matrix", "T", "pose")
_TRANSLATION_KEYS = ("translation", "t", "position", "tvec")
_QUATERNION_KEYS = ("quaternion", "q", "orientation")
_RVEC_KEYS = ("rotation_vector", "rvec")
_RMAT_KEYS = ("rotation_matrix", "R")


def _first_key(record: Mapping, keys) -> str | None:
    found = [k for k in keys if k in record]
    return found[0] if found else None


def _read_structured(path: Path, fmt: str, key: str | None, order: str | None) -> _Parsed:
    data = _parse_structured_text(path, fmt)
    declared_units = None
    file_order = None
    if data is None:
        return _Parsed(np.zeros((0, 4, 4)), [])
    if isinstance(data, Mapping):
        entry = "poses" if key is None else key
        if entry not in data:
            raise PoseFileError(
                path,
                f"expected a list of poses or a mapping with a {entry!r} entry; "
                f"got entries {list(data)}",
            )
        if "units" in data and data["units"] is not None:
            try:
                declared_units = _normalise_unit(data["units"], "entry 'units'")
            except ValueError as e:
                raise PoseFileError(path, str(e)) from None
        if data.get("quaternion_order") is not None:
            try:
                file_order = _normalise_order(data["quaternion_order"], "entry 'quaternion_order'")
            except ValueError as e:
                raise PoseFileError(path, str(e)) from None
        records = data[entry]
    elif isinstance(data, list):
        if key is not None:
            raise PoseFileError(
                path, f"key={key!r} given, but the file holds a list, not a mapping"
            )
        records = data
    else:
        raise PoseFileError(
            path,
            "expected a list of poses or a mapping with a 'poses' entry, "
            f"got {type(data).__name__}",
        )
    if isinstance(records, Mapping):
        records = [records]  # one pose (e.g. key="X" of a result file)
    elif (
        isinstance(records, list)
        and len(records) in (3, 4)
        and all(
            isinstance(r, list) and len(r) == 4 and all(not isinstance(x, (list, dict)) for x in r)
            for r in records
        )
    ):
        records = [records]  # a single matrix
    if not isinstance(records, list):
        raise PoseFileError(path, f"the poses must be a list, got {type(records).__name__}")
    if order is not None and file_order is not None and order != file_order:
        raise PoseFileError(
            path,
            f"the file declares quaternion_order {file_order!r} but "
            f"quaternion_order={order!r} was passed",
        )
    file_order = file_order or order

    lenient = fmt == "yaml"  # YAML 1.1 reads 1e-5 (no dot) as a string
    T = np.zeros((len(records), 4, 4))
    T[:, 3, 3] = 1.0
    where = [f"record {r}" for r in range(1, len(records) + 1)]
    q_rows, q_index, v_rows, v_index = [], [], [], []
    for i, rec in enumerate(records):
        p = _Record(path, where[i], lenient)
        if isinstance(rec, list):
            M = p.matrix(rec, "")
            T[i, : M.shape[0]] = M
            continue
        if not isinstance(rec, Mapping):
            p.fail(f"expected a 4x4 matrix or an object, got {type(rec).__name__} {rec!r}")
        mk = _first_key(rec, _MATRIX_KEYS)
        if mk is not None:
            M = p.matrix(rec[mk], repr(mk))
            T[i, : M.shape[0]] = M
            continue
        tk = _first_key(rec, _TRANSLATION_KEYS)
        rotation_keys = [
            k
            for k in (
                *_QUATERNION_KEYS,
                "quaternion_wxyz",
                "quaternion_xyzw",
                *_RVEC_KEYS,
                *_RMAT_KEYS,
            )
            if k in rec
        ]
        if tk is None or not rotation_keys:
            p.fail(
                "expected a 4x4 matrix, an object with 'matrix', or 'translation' with a rotation "
                "('quaternion', 'quaternion_wxyz', 'rotation_vector' or 'rotation_matrix'); "
                f"got entries {list(rec)}"
            )
        if len(rotation_keys) > 1:
            p.fail(f"ambiguous rotation: entries {rotation_keys}; keep one")
        T[i, :3, 3] = p.vector(rec[tk], 3, repr(tk), "xyz")
        rk = rotation_keys[0]
        value = rec[rk]
        if rk in _RVEC_KEYS:
            v_rows.append(p.vector(value, 3, repr(rk)))
            v_index.append(i)
        elif rk in _RMAT_KEYS:
            T[i, :3, :3] = p.matrix(value, repr(rk), shapes=((3, 3),))
        else:
            if isinstance(value, Mapping):
                q = p.vector(value, 4, repr(rk), "wxyz")  # named: order is explicit
            else:
                rec_order = {"quaternion_wxyz": "wxyz", "quaternion_xyzw": "xyzw"}.get(rk)
                if rec.get("quaternion_order") is not None:
                    try:
                        declared = _normalise_order(
                            rec["quaternion_order"], "entry 'quaternion_order'"
                        )
                    except ValueError as e:
                        p.fail(str(e))
                    if rec_order is not None and declared != rec_order:
                        p.fail(f"{rk!r} contradicts quaternion_order {declared!r}")
                    if order is not None and declared != order:
                        p.fail(
                            f"the record declares quaternion_order {declared!r} but "
                            f"quaternion_order={order!r} was passed"
                        )
                    rec_order = declared
                elif rec_order is not None and order is not None and rec_order != order:
                    p.fail(f"{rk!r} contradicts quaternion_order={order!r}")
                rec_order = rec_order or file_order
                if rec_order is None:
                    p.fail(
                        f"{rk!r} is a list, which does not say which component is the scalar; add "
                        '"quaternion_order": "wxyz" (or "xyzw") or pass quaternion_order='
                    )
                q = p.vector(value, 4, repr(rk))
                if rec_order == "xyzw":
                    q = q[3:] + q[:3]
            q_rows.append(q)
            q_index.append(i)
    if q_rows:
        T[q_index, :3, :3] = _quaternion_block(
            np.asarray(q_rows), [where[i] for i in q_index], path
        )
    if v_rows:
        T[v_index, :3, :3] = _rotation_vectors_to_matrices(np.asarray(v_rows))
    return _Parsed(T, where, declared_units)


def _read_pose_table(path, *, columns, quaternion_order=None, atol=RIGID_TOLERANCE, units=None):
    """``(poses, other_columns)`` of a table: the ignored columns as lists of strings."""
    parsed = _load(
        path,
        format="csv",
        columns=columns,
        quaternion_order=quaternion_order,
        atol=atol,
        units=units,
    )
    return parsed.poses, parsed.extra


# ---------------------------------------------------------------------------------------
# Writing


def _atomic_write(path, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    directory = path.parent
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        try:
            mode = stat.S_IMODE(os.stat(path).st_mode)
        except FileNotFoundError:
            mode = 0o644
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _float_text(x: float) -> str:
    return repr(float(x))


def _as_pose_array_for_saving(T) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(
            f"T must be an array of 4x4 poses with shape (n, 4, 4), got shape {T.shape}"
        )
    check_poses(T, "T")
    return T


def save_poses(
    path,
    T,
    *,
    format: str | None = None,
    rotation: str | None = None,
    quaternion_order: str = "wxyz",
    units: str | None = None,
    layout: str = "blocks",
) -> Path:
    """Write poses ``T`` (``(n, 4, 4)``) so that :func:`load_poses` reads them back.

    Args:
      format: one of :data:`FORMATS`; default from the extension.
      rotation: how csv/json/yaml store rotations: ``"quaternion"`` (csv default),
        ``"matrix"`` (json/yaml default; the whole 4x4 matrix), or ``"rvec"``.
      quaternion_order: component order of written quaternions (csv column order; json/yaml
        lists, with ``"quaternion_order"`` recorded in the file).
      units: the poses' length unit, recorded in json/yaml (``"units"``) and as a comment in
        txt; csv and npy/npz cannot record it.
      layout: txt only: ``"blocks"`` (4 lines per pose) or ``"rows"`` (16 numbers per line).

    Numbers are written with full precision (``repr``), so a round trip is exact for
    matrices and within rounding for quaternions and rotation vectors. The file is written
    atomically. Poses that are not finite rigid transforms are refused (``ValueError``).
    """
    path = Path(path)
    fmt = _resolve_format(path, format)
    T = _as_pose_array_for_saving(T)
    order = _normalise_order(quaternion_order)
    if units is not None:
        units = _normalise_unit(units, "units")
        if fmt in ("npy", "npz", "csv"):
            raise ValueError(
                f"a {fmt} file cannot record units; use json, yaml or txt, or omit units"
            )
    defaults = {"csv": "quaternion", "json": "matrix", "yaml": "matrix"}
    rot = rotation if rotation is not None else defaults.get(fmt, "matrix")
    if rot not in ("matrix", "quaternion", "rvec"):
        raise ValueError(f"rotation must be 'matrix', 'quaternion' or 'rvec', got {rotation!r}")
    if fmt in ("npy", "npz", "txt") and rot != "matrix":
        raise ValueError(
            f"a {fmt} file stores whole matrices; rotation={rotation!r} is not possible"
        )
    if layout not in ("blocks", "rows"):
        raise ValueError(f"layout must be 'blocks' or 'rows', got {layout!r}")

    n = T.shape[0]
    if fmt in ("npy", "npz"):
        buf = _stdio.BytesIO()
        if fmt == "npy":
            np.save(buf, T, allow_pickle=False)
        else:
            np.savez(buf, poses=T)
        return _atomic_write(path, buf.getvalue())

    if rot == "quaternion":
        q = _matrices_to_quaternions(T[:, :3, :3])
        if order == "xyzw":
            q = q[:, [1, 2, 3, 0]]
    elif rot == "rvec":
        q = _matrices_to_rotation_vectors(T[:, :3, :3])
    else:
        q = None

    if fmt == "txt":
        out = [f"# {n} poses, 4x4 homogeneous matrices, row-major (jaxcal)"]
        if units is not None:
            out.append(f"# units: {units}")
        for i in range(n):
            if layout == "rows":
                out.append(" ".join(_float_text(v) for v in T[i].ravel()))
            else:
                out.extend(" ".join(_float_text(v) for v in row) for row in T[i])
                out.append("")
        text = "\n".join(out).rstrip("\n") + "\n"
    elif fmt == "csv":
        if rot == "quaternion":
            names = ["qw", "qx", "qy", "qz"] if order == "wxyz" else ["qx", "qy", "qz", "qw"]
            values = q
        elif rot == "rvec":
            names, values = ["rx", "ry", "rz"], q
        else:
            names, values = list(_RMAT_ONE), T[:, :3, :3].reshape(n, 9)
        lines = [",".join(["x", "y", "z", *names])]
        for i in range(n):
            lines.append(",".join(_float_text(v) for v in [*T[i, :3, 3], *values[i]]))
        text = "\n".join(lines) + "\n"
    else:
        records = []
        for i in range(n):
            if rot == "matrix":
                records.append({"matrix": T[i].tolist()})
            elif rot == "quaternion":
                records.append({"translation": T[i, :3, 3].tolist(), "quaternion": q[i].tolist()})
            else:
                records.append(
                    {"translation": T[i, :3, 3].tolist(), "rotation_vector": q[i].tolist()}
                )
        doc: dict[str, Any] = {}
        if units is not None:
            doc["units"] = units
        if rot == "quaternion":
            doc["quaternion_order"] = order
        doc["poses"] = records
        text = _dump_json(doc) + "\n" if fmt == "json" else _dump_yaml(doc)
    return _atomic_write(path, text.encode("utf-8"))


def _to_builtin(v, where: str = "value"):
    """Plain Python data (dict, list, str, int, float, bool, None) for JSON/YAML."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return float(v)
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    if isinstance(v, np.generic):
        return _to_builtin(v.item(), where)
    if isinstance(v, Mapping):
        return {str(k): _to_builtin(x, f"{where}[{k!r}]") for k, x in v.items()}
    if hasattr(v, "_asdict") and isinstance(v, tuple):  # NamedTuple
        return _to_builtin(v._asdict(), where)
    if isinstance(v, (list, tuple)):
        return [_to_builtin(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if hasattr(v, "_enumeration") and hasattr(v, "_value"):  # an equinox Enumeration item
        return _enumeration_names(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):  # includes equinox Modules
        return {
            f.name: _to_builtin(getattr(v, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(v)
        }
    if isinstance(v, jax.core.Tracer):
        raise TypeError(f"{where} is a traced JAX value; save results outside jit/vmap/grad")
    if isinstance(v, np.ndarray) or hasattr(v, "__array__"):
        arr = np.asarray(v)
        if arr.dtype.kind == "c":
            raise TypeError(f"{where}: complex arrays cannot be written")
        if arr.dtype.kind == "O":
            return [_to_builtin(x, f"{where}[{i}]") for i, x in enumerate(arr.tolist())]
        return arr.tolist()
    if isinstance(v, complex):
        raise TypeError(f"{where}: complex numbers cannot be written")
    raise TypeError(f"{where}: cannot write a {type(v).__name__} to JSON/YAML")


def _enumeration_names(item):
    """Name(s) of an ``equinox.Enumeration`` item (e.g. a solver status): ``"successful"``."""
    values = np.asarray(item._value)
    names: dict[int, str] = {}
    for name, member in getattr(item._enumeration, "_name_to_item", {}).items():
        names.setdefault(int(np.asarray(member._value)), name)
    if values.dtype.kind not in "iu" or not names:
        return values.tolist()
    return np.vectorize(lambda k: names.get(int(k), str(int(k))), otypes=[object])(values).tolist()


def _pose_entry(T, name: str) -> dict:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(
            f"{name} must be a 4x4 homogeneous matrix (or a batch of them), got shape {T.shape}"
        )
    q = _matrices_to_quaternions(T[..., :3, :3])
    return {
        "matrix": T.tolist(),
        "translation": T[..., :3, 3].tolist(),
        "quaternion_wxyz": q.tolist(),
    }


_RESERVED = ("X", "Z", "equation", "quaternion_order")


def result_to_dict(X, Z, /, **extra) -> dict:
    """A calibration result as plain Python data, ready for JSON or YAML.

    ``X`` and ``Z`` (4 x 4, NumPy or JAX, or batches of them) each become ``{"matrix":
    [[...]], "translation": [x, y, z], "quaternion_wxyz": [w, x, y, z]}``. Every keyword
    argument is added under its name after conversion (arrays to nested lists, NumPy scalars
    to numbers, dataclasses, equinox Modules and NamedTuples to mappings): e.g. ``units="mm"``,
    ``method="shah"``, ``status=0``, standard deviations, per-pose residuals, the input
    conventions. The result also records ``"equation": "A_i X = Z B_i"`` and
    ``"quaternion_order": "wxyz"``.
    """
    clash = [k for k in extra if k in _RESERVED]
    if clash:
        raise ValueError(f"extra fields may not be named {clash}: {list(_RESERVED)} are reserved")
    out: dict[str, Any] = {
        "equation": "A_i X = Z B_i",
        "quaternion_order": "wxyz",
        "X": _pose_entry(X, "X"),
        "Z": _pose_entry(Z, "Z"),
    }
    for k, v in extra.items():
        out[k] = _to_builtin(v, k)
    return out


def _result_dict(result, extra: Mapping) -> dict:
    if isinstance(result, Mapping):
        if "X" not in result or "Z" not in result:
            raise ValueError(f"a result mapping needs 'X' and 'Z' entries, got {list(result)}")
        X, Z = result["X"], result["Z"]
        if isinstance(X, Mapping) and isinstance(Z, Mapping):  # already result_to_dict's form
            out = _to_builtin(dict(result))
            clash = [k for k in extra if k in _RESERVED]
            if clash:
                raise ValueError(f"extra fields may not be named {clash}")
            out.update({k: _to_builtin(v, k) for k, v in extra.items()})
            return out
        rest = {
            k: v for k, v in result.items() if k not in ("X", "Z", "equation", "quaternion_order")
        }
        return result_to_dict(X, Z, **{**rest, **extra})
    if isinstance(result, tuple) and not hasattr(result, "_asdict"):
        if len(result) != 2:
            raise ValueError(f"a result tuple must be (X, Z), got {len(result)} items")
        return result_to_dict(result[0], result[1], **extra)
    if hasattr(result, "X") and hasattr(result, "Z"):
        fields: dict[str, Any] = {}
        if hasattr(result, "_asdict"):
            fields = dict(result._asdict())
        elif dataclasses.is_dataclass(result):
            fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
        rest = {k: v for k, v in fields.items() if k not in ("X", "Z")}
        return result_to_dict(result.X, result.Z, **{**rest, **extra})
    raise TypeError(
        "result must be a mapping with 'X' and 'Z', an (X, Z) tuple, or an object with .X and .Z "
        f"(e.g. a jaxcal solution); got {type(result).__name__}"
    )


def _json_safe(v):
    """Non-finite floats become ``null`` (standard JSON has no NaN or Infinity)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    return v


def _is_leafy(v) -> bool:
    """A list of scalars, or of lists of scalars (a vector or a matrix): written on one line."""
    scalar = lambda x: not isinstance(x, (list, dict))
    return isinstance(v, list) and all(
        scalar(x) or (isinstance(x, list) and all(map(scalar, x))) for x in v
    )


def _dump_json(obj, indent: int = 0) -> str:
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_dump_json(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and obj and not _is_leafy(obj):
        return "[\n" + ",\n".join(inner + _dump_json(v, indent + 1) for v in obj) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False)


def _dump_yaml(obj) -> str:
    yaml = _yaml()
    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=None, width=1000)


def save_json(path, data) -> Path:
    """Write ``data`` (converted as in :func:`result_to_dict`) as JSON, atomically.

    Non-finite numbers become ``null``, as standard JSON has no NaN.
    """
    text = _dump_json(_json_safe(_to_builtin(data))) + "\n"
    return _atomic_write(path, text.encode("utf-8"))


def save_yaml(path, data) -> Path:
    """Write ``data`` (converted as in :func:`result_to_dict`) as YAML, atomically.

    Needs the optional dependency PyYAML.
    """
    text = _dump_yaml(_to_builtin(data))
    return _atomic_write(path, text.encode("utf-8"))


def save_result(path, result, *, format: str | None = None, **extra) -> dict:
    """Write a calibration result to JSON or YAML (by extension or ``format=``); return the dict.

    ``result`` is a jaxcal solution (anything with ``.X`` and ``.Z``; its other dataclass
    fields are written too), an ``(X, Z)`` tuple, or a mapping with ``"X"`` and ``"Z"``.
    Keyword arguments are extra fields, as for :func:`result_to_dict`, e.g.
    ``save_result("calib.json", sol, units="mm", method="shah", residuals=res)``.
    """
    path = Path(path)
    fmt = _resolve_format(path, format)
    if fmt not in ("json", "yaml"):
        raise ValueError(f"results are written as json or yaml, not {fmt}")
    data = _result_dict(result, extra)
    (save_json if fmt == "json" else save_yaml)(path, data)
    return data


def load_result(path, *, format: str | None = None) -> dict:
    """Read a file written by :func:`save_result`; ``"X"`` and ``"Z"`` become NumPy matrices.

    The other entries are returned as read (lists, numbers, strings; ``null`` is ``None``).
    """
    path = Path(path)
    fmt = _resolve_format(path, format)
    if fmt not in ("json", "yaml"):
        raise ValueError(f"results are read from json or yaml, not {fmt}")
    data = _parse_structured_text(path, fmt)
    if not isinstance(data, Mapping) or "X" not in data or "Z" not in data:
        raise PoseFileError(
            path, "expected a mapping with 'X' and 'Z' entries (a calibration result)"
        )
    out = dict(data)
    for name in ("X", "Z"):
        entry = data[name]
        M = entry.get("matrix") if isinstance(entry, Mapping) else entry
        try:
            arr = np.array(M, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.ndim < 2 or arr.shape[-2:] != (4, 4):
            raise PoseFileError(path, f"entry {name!r}: expected a 4x4 matrix (under 'matrix')")
        out[name] = arr
    return out
