"""Reading poses from files: :func:`load_poses`.

Poses are returned as NumPy ``float64`` arrays of 4 x 4 homogeneous matrices, shape
``(n, 4, 4)``, ``T_a<-b`` with ``x_a = R x_b + t``. Quaternions are scalar first
``(w, x, y, z)`` inside jaxcal; files may use either order, but must say which.

Formats (chosen from the file extension, or by ``format=``):

``npy``
    One array of shape ``(n, 4, 4)`` (also ``(4, 4)``, ``(n, 3, 4)``, ``(3, 4)``).
``npz``
    An archive of named arrays; ``key=`` selects one (needed when there are several).
``txt`` (``.txt``, ``.dat``)
    4 x 4 blocks of 4 lines, or 16 or 12 numbers per line (see :mod:`jaxcal.io._text`); a
    file whose first line is a header of column names, or any text file read with
    ``columns=``, is read as a table.
``csv`` (``.csv``, ``.tsv``)
    A table, one pose per row, with a header row naming the columns (or ``columns=[...]``
    for a file without one); see :mod:`jaxcal.io._table` for the column names.
``json`` / ``yaml`` (``.json``; ``.yaml``, ``.yml``; YAML needs the optional PyYAML)
    A list of poses or a mapping with a ``"poses"`` entry; see
    :mod:`jaxcal.io._structured`.

Nothing read from a file is ever executed: ``np.load(allow_pickle=False)``,
``yaml.safe_load``, ``json``. A malformed file raises :class:`PoseFileError` (a
``ValueError``) whose message names the file, the line, row or record, and what was
expected; every loaded pose is checked to be a finite rigid transform. Quaternions are
normalised, but one whose norm is off by more than :data:`QUATERNION_NORM_TOLERANCE` is an
error (wrong columns, or not a quaternion at all).

Units are explicit: ``units=`` names the length unit of the file (``"m"`` or ``"mm"``; a JSON
or YAML file may declare it with ``"units"``), ``to_units=`` the unit wanted; only
translations are scaled.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..geometry._host import rigid_inverse
from ..geometry._validate import RIGID_TOLERANCE
from ._common import (
    MILLIMETRES,
    Parsed,
    normalise_order,
    normalise_unit,
    read_text,
    resolve_format,
    validate,
)
from ._errors import PYTHON, PoseFileError, Spelling
from ._numpy_files import read_numpy
from ._structured import read_structured
from ._table import read_table
from ._text import read_text_poses

__all__ = ["load", "load_poses", "read_pose_table"]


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
    """Read poses ``T_a<-b`` from a file as a ``float64`` array of shape ``(n, 4, 4)``.

    **Arguments:**

    - ``path``: the file; its extension picks the format (see :mod:`jaxcal.io`).
    - ``format``: one of :data:`FORMATS` to override the extension.
    - ``units``: length unit of the file, ``"m"`` or ``"mm"``. Needed only with ``to_units``
      (a JSON/YAML file may declare its unit with ``"units"``; passing a different one is an
      error).
    - ``to_units``: convert translations to this unit; ``None`` keeps the file's numbers.
    - ``invert``: return ``T^-1 = T_b<-a`` for every pose (e.g. ``T_base<-tcp`` from a
      controller into the ``T_tcp<-base`` an equation wants, or a PnP ``T_camera<-board``
      into ``T_board<-camera``).
    - ``quaternion_order``: ``"wxyz"`` or ``"xyzw"`` for quaternions whose components are not
      named in the file (``q0..q3`` columns, JSON lists). Named columns (``qw, qx, ...``)
      define the order themselves; a contradicting ``quaternion_order`` is an error.
    - ``columns``: for tables: a list naming the columns of a file without a header row (use
      any name, e.g. ``"index"``, for columns to ignore), or a mapping from jaxcal's column
      names to the file's header names, e.g. ``{"x": "pos_x", "qw": "rot_w"}``.
    - ``key``: the array of an ``.npz`` archive, or the entry of a JSON/YAML mapping holding
      the poses (default ``"poses"``).
    - ``atol``: tolerance of the rigidity check (see :func:`jaxcal.check_pose_pairs`).

    **Returns:** the poses, ``(n, 4, 4)`` NumPy ``float64``, ``n >= 1``.

    **Raises:** :class:`PoseFileError` (a ``ValueError``): the file is malformed, truncated
    or corrupted, holds no poses, a value is not a finite number, a pose is not a rigid
    transform, or a quaternion is not unit. ``FileNotFoundError`` for a missing file.
    """
    return load(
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


def load(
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
    spell: Spelling = PYTHON,
) -> Parsed:
    """:func:`load_poses`, returning the :class:`~jaxcal.io._common.Parsed` file (with the
    declared units and a table's other columns); messages name options as ``spell`` does."""
    path = Path(path)
    fmt = resolve_format(path, format, spell)
    order = normalise_order(quaternion_order)
    units = None if units is None else normalise_unit(units, "units")
    to_units = None if to_units is None else normalise_unit(to_units, "to_units")
    if key is not None and fmt not in ("npz", "json", "yaml"):
        raise ValueError(
            f"{spell('key')} selects an array of an .npz file or an entry of JSON/YAML; "
            f"not for {fmt}"
        )
    if columns is not None and fmt not in ("csv", "txt"):
        raise ValueError(
            f"{spell('columns')} describes a table (csv or txt); not for {fmt} ({path})"
        )
    if columns is not None and isinstance(columns, str):
        raise TypeError("columns= must be a list of column names or a mapping, not a string")

    if fmt in ("npy", "npz"):
        parsed = read_numpy(path, key, spell)
    elif fmt == "txt":
        parsed = read_text_poses(path, read_text(path), columns, order, spell)
    elif fmt == "csv":
        parsed = read_table(path, read_text(path), columns, order, spell)
    else:
        parsed = read_structured(path, fmt, key, order, spell)

    if parsed.poses.shape[0] == 0:
        raise PoseFileError(path, "no poses found (is the file empty?)")
    validate(parsed, path, atol)

    if parsed.units is not None and units is not None and parsed.units != units:
        raise PoseFileError(
            path,
            f"the file declares units {parsed.units!r} but {spell('units', units)} was passed",
        )
    file_units = units if units is not None else parsed.units
    T = parsed.poses
    if to_units is not None:
        if file_units is None:
            raise ValueError(
                f"{path}: {spell('to_units', to_units)} needs the file's unit; pass "
                f"{spell('units', 'm')} or {spell('units', 'mm')}"
            )
        T = T.copy()
        T[:, :3, 3] = T[:, :3, 3] * MILLIMETRES[file_units] / MILLIMETRES[to_units]
        file_units = to_units
    if invert:
        T = rigid_inverse(T)
    parsed.poses = np.ascontiguousarray(T, dtype=np.float64)
    parsed.units = file_units
    return parsed


def read_pose_table(path, *, columns, quaternion_order=None, atol=RIGID_TOLERANCE, units=None):
    """``(poses, other_columns)`` of a table: the poses as :func:`load_poses` reads them
    (``format="csv"``), the ignored columns as ``{header name: [string per row]}``."""
    parsed = load(
        path,
        format="csv",
        columns=columns,
        quaternion_order=quaternion_order,
        atol=atol,
        units=units,
    )
    return parsed.poses, parsed.extra
