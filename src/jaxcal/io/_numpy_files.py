"""Reading poses from NumPy's ``.npy`` and ``.npz`` files, never unpickling anything.

A file is recognised by its first bytes (NumPy's ``\\x93NUMPY`` or a zip archive's ``PK``),
so random bytes, a pickle or an empty file get a message saying so instead of NumPy's
advice to pass ``allow_pickle``; a truncated or corrupted file (a short array, a broken zip
directory, a member whose CRC does not match) is a :class:`PoseFileError` naming the file.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from ._common import Parsed
from ._errors import PYTHON, PoseFileError, Spelling

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a member first, or an empty archive
_PICKLE_PROTOCOL = b"\x80"
_OBJECT_ARRAY = "object arrays"
_NEVER_PICKLED = (
    "it holds Python objects (an object array), which could only be read by unpickling; "
    "jaxcal never unpickles files: save a numeric array of shape (n, 4, 4)"
)
#: What NumPy, zipfile and zlib raise for a file that is short or damaged.
_DAMAGED = (ValueError, EOFError, OSError, zipfile.BadZipFile, zlib.error, KeyError)


def pose_array(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    """A numeric ``(n, 4, 4)`` or ``(n, 3, 4)`` array (or one matrix) as ``(n, 4, 4)``."""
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


def _kind(path: Path) -> str:
    """``"npy"`` or ``"npz"`` by the file's first bytes; :class:`PoseFileError` for others."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(_NPY_MAGIC))
    except IsADirectoryError:
        raise PoseFileError(path, "is a folder, not a file") from None
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head.startswith(_ZIP_MAGICS):
        return "npz"
    if not head:
        raise PoseFileError(path, "the file is empty (no NumPy array)")
    if head.startswith(_PICKLE_PROTOCOL):
        raise PoseFileError(
            path, "holds pickled Python data, not a NumPy array; jaxcal never unpickles files"
        )
    raise PoseFileError(
        path,
        "not a NumPy .npy or .npz file (it starts with neither NumPy's header nor a zip "
        "signature): corrupted, or another format",
    )


def _damaged(path: Path, kind: str, err: BaseException, member: str | None = None) -> PoseFileError:
    detail = " ".join(str(err).split()) or type(err).__name__
    if _OBJECT_ARRAY in detail.lower():
        what = f"array {member!r}: " if member is not None else ""
        return PoseFileError(path, what + _NEVER_PICKLED)
    if kind == "npz":
        what = f" (array {member!r})" if member is not None else ""
        return PoseFileError(path, f"truncated or corrupted .npz archive{what}: {detail}")
    return PoseFileError(path, f"truncated or corrupted .npy file: {detail}")


def read_numpy(path: Path, key: str | None, spell: Spelling = PYTHON) -> Parsed:
    """The poses of an ``.npy`` file, or of one array (``key``) of an ``.npz`` archive."""
    kind = _kind(path)
    try:
        loaded = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except _DAMAGED as e:
        raise _damaged(path, kind, e) from None
    if isinstance(loaded, np.ndarray):
        if key is not None:
            raise PoseFileError(
                path, f"{spell('key', key)} given, but the file holds a single array (.npy)"
            )
        return Parsed(pose_array(loaded, path, "array"), None)
    with loaded as archive:
        names = list(archive.files)
        if key is None:
            if len(names) != 1:
                raise PoseFileError(
                    path,
                    f"holds {len(names)} arrays; choose one with {spell('key')} "
                    f"(available: {names})"
                    if names
                    else "no poses found (the archive is empty)",
                )
            key = names[0]
        elif key not in names:
            raise PoseFileError(path, f"no array named {key!r} (available: {names})")
        try:
            arr = archive[key]
        except _DAMAGED as e:
            raise _damaged(path, "npz", e, key) from None
        return Parsed(pose_array(arr, path, f"array {key!r}"), None)
