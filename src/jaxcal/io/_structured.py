"""Reading poses from JSON and YAML files (YAML needs the optional PyYAML).

A list of poses, or a mapping ``{"poses": [...], "units": "mm", "quaternion_order": "wxyz"}``
(``key`` names another entry than ``"poses"``). Each pose is a 4 x 4 (or 3 x 4) nested list or
an object: ``{"matrix": [[...]]}``, or a translation (``"translation"``, ``"t"``,
``"position"``, ``"tvec"``; a list of 3 or ``{"x", "y", "z"}``) with a rotation:
``"quaternion"`` / ``"q"`` / ``"orientation"`` (a list of 4 in ``"quaternion_order"``, or
``{"w", "x", "y", "z"}``), ``"quaternion_wxyz"``, ``"quaternion_xyzw"``, ``"rotation_vector"``
/ ``"rvec"``, or ``"rotation_matrix"`` / ``"R"`` (3 x 3). Files are read with ``json`` and
``yaml.safe_load``: nothing in them is executed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._common import Parsed, empty, normalise_order, normalise_unit, parse_number, read_text
from ._errors import PYTHON, PoseFileError, Spelling
from ._rotations import rotation_vectors_to_matrices
from ._table import QUATERNION_NAMED, quaternion_block


def yaml_module():
    """PyYAML, or an ``ImportError`` saying how to install it."""
    try:
        import yaml
    except ImportError:
        raise ImportError(
            "reading or writing YAML needs the optional dependency PyYAML: pip install pyyaml"
        ) from None
    return yaml


def parse_structured_text(path: Path, fmt: str):
    """The data of a JSON or YAML file (``None`` if it is empty); :class:`PoseFileError` for
    a syntax error, naming its line."""
    text = read_text(path)
    if not text.strip():
        return None
    if fmt == "json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise PoseFileError(
                path, f"invalid JSON: {e.msg} (column {e.colno})", f"line {e.lineno}"
            ) from None
    yaml = yaml_module()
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
            x = parse_number(v) if self.lenient else None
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
                lower = {k[1:] if k in QUATERNION_NAMED else k: val for k, val in lower.items()}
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


def read_structured(
    path: Path, fmt: str, key: str | None, order: str | None, spell: Spelling = PYTHON
) -> Parsed:
    """The poses of a JSON or YAML file (see the module docstring)."""
    data = parse_structured_text(path, fmt)
    declared_units = None
    file_order = None
    if data is None:
        return empty()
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
                declared_units = normalise_unit(data["units"], "entry 'units'")
            except ValueError as e:
                raise PoseFileError(path, str(e)) from None
        if data.get("quaternion_order") is not None:
            try:
                file_order = normalise_order(data["quaternion_order"], "entry 'quaternion_order'")
            except ValueError as e:
                raise PoseFileError(path, str(e)) from None
        records = data[entry]
    elif isinstance(data, list):
        if key is not None:
            raise PoseFileError(
                path, f"{spell('key', key)} given, but the file holds a list, not a mapping"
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
            f"{spell('quaternion_order', order)} was passed",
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
                        declared = normalise_order(
                            rec["quaternion_order"], "entry 'quaternion_order'"
                        )
                    except ValueError as e:
                        p.fail(str(e))
                    if rec_order is not None and declared != rec_order:
                        p.fail(f"{rk!r} contradicts quaternion_order {declared!r}")
                    if order is not None and declared != order:
                        p.fail(
                            f"the record declares quaternion_order {declared!r} but "
                            f"{spell('quaternion_order', order)} was passed"
                        )
                    rec_order = declared
                elif rec_order is not None and order is not None and rec_order != order:
                    p.fail(f"{rk!r} contradicts {spell('quaternion_order', order)}")
                rec_order = rec_order or file_order
                if rec_order is None:
                    p.fail(
                        f"{rk!r} is a list, which does not say which component is the scalar; add "
                        '"quaternion_order": "wxyz" (or "xyzw") or pass '
                        + spell("quaternion_order")
                    )
                q = p.vector(value, 4, repr(rk))
                if rec_order == "xyzw":
                    q = q[3:] + q[:3]
            q_rows.append(q)
            q_index.append(i)
    if q_rows:
        T[q_index, :3, :3] = quaternion_block(np.asarray(q_rows), [where[i] for i in q_index], path)
    if v_rows:
        T[v_index, :3, :3] = rotation_vectors_to_matrices(np.asarray(v_rows))
    return Parsed(T, where, declared_units)
