"""Writing pose files: :func:`save_poses`, atomically, in every format it reads."""

from __future__ import annotations

import contextlib
import io as _stdio
import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry._validate import check_poses
from ._common import normalise_order, normalise_unit, resolve_format
from ._rotations import matrices_to_quaternions, matrices_to_rotation_vectors
from ._structured import yaml_module
from ._table import RMAT_ONE

__all__ = ["atomic_write", "dump_json", "dump_yaml", "json_safe", "save_poses"]


def atomic_write(path, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` via a temporary file in the same folder and a rename,
    so that a failed write leaves neither a partial file nor a changed old one; keeps the
    old file's permissions. Returns ``path``."""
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

    Numbers are written with full precision (``repr``), so a round trip is exact for
    matrices and within rounding for quaternions and rotation vectors. The file is written
    atomically (:func:`atomic_write`).

    **Arguments:**

    - ``path``: the file.
    - ``T``: poses ``(n, 4, 4)`` or one pose ``(4, 4)``, finite rigid transforms.
    - ``format``: one of :data:`FORMATS`; default from the extension.
    - ``rotation``: how csv/json/yaml store rotations: ``"quaternion"`` (csv default),
      ``"matrix"`` (json/yaml default; the whole 4x4 matrix), or ``"rvec"``.
    - ``quaternion_order``: component order of written quaternions (csv column order;
      json/yaml lists, with ``"quaternion_order"`` recorded in the file).
    - ``units``: the poses' length unit, recorded in json/yaml (``"units"``) and as a comment
      in txt; csv and npy/npz cannot record it.
    - ``layout``: txt only: ``"blocks"`` (4 lines per pose) or ``"rows"`` (16 numbers per
      line).

    **Returns:** the path written.

    **Raises:** ``ValueError`` for poses that are not finite rigid transforms or options
    that the format cannot hold; nothing is written then.
    """
    path = Path(path)
    fmt = resolve_format(path, format)
    T = _as_pose_array_for_saving(T)
    order = normalise_order(quaternion_order)
    if units is not None:
        units = normalise_unit(units, "units")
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
        return atomic_write(path, buf.getvalue())

    if rot == "quaternion":
        q = matrices_to_quaternions(T[:, :3, :3])
        if order == "xyzw":
            q = q[:, [1, 2, 3, 0]]
    elif rot == "rvec":
        q = matrices_to_rotation_vectors(T[:, :3, :3])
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
            names, values = list(RMAT_ONE), T[:, :3, :3].reshape(n, 9)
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
        text = dump_json(doc) + "\n" if fmt == "json" else dump_yaml(doc)
    return atomic_write(path, text.encode("utf-8"))


def json_safe(v):
    """Non-finite floats become ``null`` (standard JSON has no NaN or Infinity)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [json_safe(x) for x in v]
    return v


def _is_leafy(v) -> bool:
    """A list of scalars, or of lists of scalars (a vector or a matrix): written on one line."""
    scalar = lambda x: not isinstance(x, (list, dict))
    return isinstance(v, list) and all(
        scalar(x) or (isinstance(x, list) and all(map(scalar, x))) for x in v
    )


def dump_json(obj, indent: int = 0) -> str:
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {dump_json(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and obj and not _is_leafy(obj):
        return "[\n" + ",\n".join(inner + dump_json(v, indent + 1) for v in obj) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False)


def dump_yaml(obj) -> str:
    """``obj`` as block-style YAML (PyYAML), keys in their order."""
    yaml = yaml_module()
    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=None, width=1000)
