"""Calibration result files: :func:`save_result`, :func:`load_result`, :func:`result_to_dict`.

A result is written as JSON or YAML through plain Python data (:func:`to_builtin`): arrays
become nested lists, dataclasses and equinox Modules mappings, and a solver status
(:class:`jaxcal.RESULTS`, or optimistix's and lineax's) its name, e.g. ``"successful"``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.core
import lineax as lx
import numpy as np
import optimistix as optx

from ..calibration._status import RESULTS
from ..calibration._status import status_names as _status_names
from ._common import resolve_format
from ._errors import PoseFileError
from ._rotations import matrices_to_quaternions
from ._structured import parse_structured_text
from ._write import atomic_write, dump_json, dump_yaml, json_safe

__all__ = [
    "load_result",
    "result_to_dict",
    "save_json",
    "save_result",
    "save_yaml",
    "status_names",
    "to_builtin",
]

#: Status enumerations written by name: jaxcal's and those it extends.
STATUS_ENUMERATIONS = (RESULTS, optx.RESULTS, lx.RESULTS)


def status_names(status):
    """The name of a solver status, or the nested list of names of a batch of them, as
    plain Python data (:func:`jaxcal.status_names`, converted for JSON/YAML).

    **Arguments:** ``status``: an item of :class:`jaxcal.RESULTS` (or of optimistix's or
    lineax's ``RESULTS``, which it extends), scalar or batched; concrete, not traced.

    **Returns:** ``"successful"``, ``"degenerate"``, ...; a list (of lists) for a batch.
    """
    return np.asarray(_status_names(status)).tolist()


def to_builtin(v, where: str = "value"):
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
        return to_builtin(v.item(), where)
    if isinstance(v, Mapping):
        return {str(k): to_builtin(x, f"{where}[{k!r}]") for k, x in v.items()}
    if hasattr(v, "_asdict") and isinstance(v, tuple):  # NamedTuple
        return to_builtin(v._asdict(), where)
    if isinstance(v, (list, tuple)):
        return [to_builtin(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, STATUS_ENUMERATIONS):  # a solver status: its name(s)
        return status_names(v)
    if dataclasses.is_dataclass(v) and not isinstance(v, type):  # includes equinox Modules
        return {
            f.name: to_builtin(getattr(v, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(v)
        }
    if isinstance(v, jax.core.Tracer):
        raise TypeError(f"{where} is a traced JAX value; save results outside jit/vmap/grad")
    if isinstance(v, np.ndarray) or hasattr(v, "__array__"):
        arr = np.asarray(v)
        if arr.dtype.kind == "c":
            raise TypeError(f"{where}: complex arrays cannot be written")
        if arr.dtype.kind == "O":
            return [to_builtin(x, f"{where}[{i}]") for i, x in enumerate(arr.tolist())]
        return arr.tolist()
    if isinstance(v, complex):
        raise TypeError(f"{where}: complex numbers cannot be written")
    raise TypeError(f"{where}: cannot write a {type(v).__name__} to JSON/YAML")


def _pose_entry(T, name: str) -> dict:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(
            f"{name} must be a 4x4 homogeneous matrix (or a batch of them), got shape {T.shape}"
        )
    q = matrices_to_quaternions(T[..., :3, :3])
    return {
        "matrix": T.tolist(),
        "translation": T[..., :3, 3].tolist(),
        "quaternion_wxyz": q.tolist(),
    }


_RESERVED = ("X", "Z", "equation", "quaternion_order")


def result_to_dict(X, Z, /, **extra) -> dict:
    """A calibration result of ``A_i X = Z B_i`` as plain Python data, ready for JSON or YAML.

    **Arguments:**

    - ``X``, ``Z``: 4 x 4 poses (NumPy or JAX, or batches of them).
    - ``**extra``: fields added under their names after conversion (arrays to nested lists,
      NumPy scalars to numbers, dataclasses, equinox Modules and NamedTuples to mappings, a
      solver status to its name): e.g. ``units="mm"``, ``method="shah"``, standard
      deviations, per-pose residuals, the input conventions.

    **Returns:** ``{"equation": "A_i X = Z B_i", "quaternion_order": "wxyz", "X": ..., "Z":
    ..., **extra}``, where ``X`` and ``Z`` each become ``{"matrix": [[...]], "translation":
    [x, y, z], "quaternion_wxyz": [w, x, y, z]}``.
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
        out[k] = to_builtin(v, k)
    return out


def _result_dict(result, extra: Mapping) -> dict:
    if isinstance(result, Mapping):
        if "X" not in result or "Z" not in result:
            raise ValueError(f"a result mapping needs 'X' and 'Z' entries, got {list(result)}")
        X, Z = result["X"], result["Z"]
        if isinstance(X, Mapping) and isinstance(Z, Mapping):  # already result_to_dict's form
            out = to_builtin(dict(result))
            clash = [k for k in extra if k in _RESERVED]
            if clash:
                raise ValueError(f"extra fields may not be named {clash}")
            out.update({k: to_builtin(v, k) for k, v in extra.items()})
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


def save_json(path, data) -> Path:
    """Write ``data`` (converted as in :func:`result_to_dict`) as JSON, atomically.

    Non-finite numbers become ``null``, as standard JSON has no NaN.

    **Arguments:** ``path``, the file; ``data``, plain data, arrays, dataclasses, equinox
    Modules or statuses.

    **Returns:** the path written.
    """
    text = dump_json(json_safe(to_builtin(data))) + "\n"
    return atomic_write(path, text.encode("utf-8"))


def save_yaml(path, data) -> Path:
    """Write ``data`` (converted as in :func:`result_to_dict`) as YAML, atomically.

    Needs the optional dependency PyYAML.

    **Arguments:** ``path``, the file; ``data``, as for :func:`save_json`.

    **Returns:** the path written.
    """
    text = dump_yaml(to_builtin(data))
    return atomic_write(path, text.encode("utf-8"))


def save_result(path, result, *, format: str | None = None, **extra) -> dict:
    """Write a calibration result of ``A_i X = Z B_i`` to JSON or YAML, atomically.

    E.g. ``save_result("calib.json", cal, units="mm", method="shah")``.

    **Arguments:**

    - ``path``: the file, ``.json``, ``.yaml`` or ``.yml``.
    - ``result``: a jaxcal solution (anything with ``.X`` and ``.Z``, e.g. a
      :class:`jaxcal.Calibration`; its other dataclass fields are written too), an
      ``(X, Z)`` tuple, or a mapping with ``"X"`` and ``"Z"``.
    - ``format``: ``"json"`` or ``"yaml"`` to override the extension.
    - ``**extra``: extra fields, as for :func:`result_to_dict`.

    **Returns:** the dict written (:func:`result_to_dict`'s form).
    """
    path = Path(path)
    fmt = resolve_format(path, format)
    if fmt not in ("json", "yaml"):
        raise ValueError(f"results are written as json or yaml, not {fmt}")
    data = _result_dict(result, extra)
    (save_json if fmt == "json" else save_yaml)(path, data)
    return data


def load_result(path, *, format: str | None = None) -> dict:
    """Read a file written by :func:`save_result`.

    **Arguments:** ``path``, the file; ``format``, ``"json"`` or ``"yaml"`` to override the
    extension.

    **Returns:** the mapping, with ``"X"`` and ``"Z"`` as NumPy ``(4, 4)`` (or batched)
    matrices; the other entries as read (lists, numbers, strings; ``null`` is ``None``).

    **Raises:** :class:`PoseFileError` for a file that is not a calibration result.
    """
    path = Path(path)
    fmt = resolve_format(path, format)
    if fmt not in ("json", "yaml"):
        raise ValueError(f"results are read from json or yaml, not {fmt}")
    data = parse_structured_text(path, fmt)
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
