"""jaxcal's rotation conversions on NumPy batches read from or written to files."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry._host import float64
from ..geometry._quaternion import quaternion_from_matrix, quaternion_to_matrix
from ..geometry._so3 import so3_exp, so3_log

_JITTED = {
    "q2m": jax.jit(quaternion_to_matrix),
    "m2q": jax.jit(quaternion_from_matrix),
    "exp": jax.jit(so3_exp),
    "log": jax.jit(so3_log),
}


def _apply(name: str, x: np.ndarray, item_shape: tuple[int, ...], fill: np.ndarray) -> np.ndarray:
    """One of jaxcal's functions on a NumPy batch, in float64, as NumPy.

    The batch is padded (with a harmless ``fill`` item) to a power of two >= 8, so that files
    of any length reuse a handful of compiled functions instead of compiling one per length.
    """
    x = np.asarray(x, dtype=np.float64)
    batch = x.shape[: x.ndim - len(item_shape)]
    flat = x.reshape(-1, *item_shape)
    n = flat.shape[0]
    size = max(8, 1 << max(n - 1, 0).bit_length())
    padded = np.empty((size, *item_shape))
    padded[:] = fill
    padded[:n] = flat
    with float64():
        out = np.array(_JITTED[name](jnp.asarray(padded, dtype=jnp.float64)), dtype=np.float64)
    out = out[:n]
    return out.reshape(*batch, *out.shape[1:])


_EYE3, _Q1 = np.eye(3), np.array([1.0, 0.0, 0.0, 0.0])


def quaternions_to_matrices(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(w, x, y, z)``."""
    return _apply("q2m", q_wxyz, (4,), _Q1)


def matrices_to_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)``, scalar first, of rotation matrices ``(..., 3, 3)``."""
    return _apply("m2q", R, (3, 3), _EYE3)


def rotation_vectors_to_matrices(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (axis times angle in radians, OpenCV's rvec)."""
    return _apply("exp", rvec, (3,), np.zeros(3))


def matrices_to_rotation_vectors(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (radians) of rotation matrices."""
    return _apply("log", R, (3, 3), _EYE3)


def poses_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses ``(n, 4, 4)`` ``[R, t; 0, 1]`` from rotations ``(n, 3, 3)`` and translations."""
    n = R.shape[0]
    T = np.zeros((n, 4, 4), dtype=np.float64)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T
