"""What every pose-file reader shares: formats, units, text helpers and the rigidity check."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry._validate import check_poses
from ._errors import PYTHON, PoseFileError, Spelling

#: File formats understood by :func:`jaxcal.io.load_poses` (``save_poses`` writes all of them).
FORMATS = ("npy", "npz", "txt", "csv", "json", "yaml")

#: Length units and their size in metres. Only translations are ever scaled.
UNITS = {"m": 1.0, "mm": 1e-3}
#: Exact factors to millimetres: mm -> m divides by 1000 instead of multiplying by 1e-3.
MILLIMETRES = {"m": 1000.0, "mm": 1.0}

#: A quaternion read from a file must satisfy ``|1 - |q|| <= QUATERNION_NORM_TOLERANCE``.
QUATERNION_NORM_TOLERANCE = 1e-3

EXTENSIONS = {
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
ORDERS = ("wxyz", "xyzw")


@dataclasses.dataclass
class Parsed:
    """What a reader found in a file.

    ``poses``: ``(n, 4, 4)``; ``where``: the place of each pose in the file (``"line 7"``),
    or ``None`` when ``"pose i"`` is enough; ``units``: the unit the file declares;
    ``extra``: a table's other columns, as strings.
    """

    poses: np.ndarray
    where: list[str] | None
    units: str | None = None
    extra: dict[str, list[str]] = dataclasses.field(default_factory=dict)


def empty() -> Parsed:
    """A file without poses."""
    return Parsed(np.zeros((0, 4, 4)), [])


def normalise_unit(unit, what: str) -> str:
    """``"m"`` or ``"mm"`` for any spelling of metres or millimetres; ``ValueError`` else."""
    if not isinstance(unit, str) or unit.strip().lower() not in _UNIT_ALIASES:
        raise ValueError(
            f"{what} must be one of {sorted(UNITS)} (metres or millimetres), got {unit!r}"
        )
    return _UNIT_ALIASES[unit.strip().lower()]


def normalise_order(order, what: str = "quaternion_order") -> str | None:
    """``"wxyz"``, ``"xyzw"`` or ``None``; ``ValueError`` for anything else."""
    if order is None:
        return None
    if not isinstance(order, str) or order.strip().lower() not in ORDERS:
        raise ValueError(
            f"{what} must be 'wxyz' (scalar first) or 'xyzw' (scalar last), got {order!r}"
        )
    return order.strip().lower()


def resolve_format(path: Path, fmt: str | None, spell: Spelling = PYTHON) -> str:
    """The format ``fmt`` names, else the one of ``path``'s extension; ``ValueError`` else."""
    if fmt is not None:
        f = str(fmt).strip().lower().lstrip(".")
        f = _FORMAT_ALIASES.get(f, f)
        if f not in FORMATS:
            name = spell("format").rstrip("=")
            raise ValueError(f"{name} must be one of {list(FORMATS)}, got {fmt!r}")
        return f
    ext = path.suffix.lower()
    if ext not in EXTENSIONS:
        raise ValueError(
            f"{path}: cannot tell the format from the extension {ext or '(none)'!r}; "
            f"pass {spell('format')} one of {list(FORMATS)}"
        )
    return EXTENSIONS[ext]


def parse_number(token: str) -> float | None:
    """``float(token)``, or ``None`` if it is not a number."""
    try:
        return float(token)
    except ValueError:
        return None


def read_text(path: Path) -> str:
    """The file as UTF-8 text; :class:`PoseFileError` for a folder or a binary file."""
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


def strip_comment(line: str) -> str:
    """``line`` without its ``#`` comment and surrounding white space."""
    i = line.find("#")
    return (line if i < 0 else line[:i]).strip()


def validate(parsed: Parsed, path: Path, atol: float) -> None:
    """Every pose finite and rigid; the :class:`PoseFileError` names the pose's place."""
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
