"""NumPy-side helpers for code that works on concrete poses (files, reports, checks)."""

import contextlib

import jax
import numpy as np


@contextlib.contextmanager
def float64():
    """Run jaxcal's JAX functions in float64 inside the block, whatever ``jax_enable_x64``
    is outside it (``jax.enable_x64`` is scoped to the block and the thread)."""
    with jax.enable_x64(True):
        yield


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Rigid inverse ``[R^T, -R^T t; 0, 1]`` of ``(..., 4, 4)`` NumPy poses.

    **Arguments:** ``T``, poses ``T_a<-b`` (rigid: the rotation block orthonormal).

    **Returns:** ``T_b<-a`` with the same shape, as float64 NumPy.
    """
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
