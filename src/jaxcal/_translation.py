"""Translations of ``A_i X = Z B_i`` by linear least squares once ``R_Z`` is known."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._small_linalg import (
    lstsq_by_qr,
    matmul,
    matvec,
    refined_solve,
    translation_pair_inverse,
    translation_pair_matrix,
)


def translations_given_rotation(
    A: Float[Array, "n 4 4"],
    B: Float[Array, "n 4 4"],
    R_Z: Float[Array, "3 3"],
    w: Float[Array, " n"],
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(t_X, t_Z)`` minimising ``sum_i w_i |R_A_i t_X - t_Z - (R_Z t_B_i - t_A_i)|^2``.

    The translation rows of ``A_i X = Z B_i`` are ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z``;
    ``R_X`` does not appear in them. Solved in the unknowns ``(t_X, u = R_Z^T t_Z)`` (an
    orthogonal change of variables: the same solution and conditioning) through the 6 x 6
    normal equations ``[[W I, -S^T R_Z], [-R_Z^T S, W I]]`` (``W = sum_i w_i``,
    ``S = sum_i w_i R_A_i``), formed as sums over poses and inverted in closed form
    (:func:`translation_pair_inverse`, with a ridge), then two steps of iterative refinement
    against the exact matrix. In float64 no LAPACK kernel: it used to be a Cholesky, which had
    to wait for the caller's (two batched LAPACK kernels at once can deadlock XLA:CPU, see
    _xla_workaround.py). float32 solves the rows by QR instead (:func:`_translations_by_qr`),
    a LAPACK kernel that depends on the caller's ``R_Z``, so it runs after the caller's.
    """
    RA, tA, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    if A.dtype != jnp.float64:
        return _translations_by_qr(RA, tA, tB, R_Z, w)
    total = jnp.sum(w)
    # Products as multiplies and sums (see _small_linalg): batched dots of these tiny
    # shapes ran slower under vmap.
    c = (jnp.sum(R_Z[None] * tB[:, None, :], axis=-1) - tA) * w[:, None]
    SR = matmul(jnp.sum(w[:, None, None] * RA, axis=0).T, R_Z)
    N = translation_pair_matrix(total, SR)
    rhs_x = jnp.sum(RA * c[:, :, None], axis=(0, 1))
    rhs = jnp.concatenate([rhs_x, -matvec(R_Z.T, jnp.sum(c, axis=0))])
    N_inv = translation_pair_inverse(total, SR)
    t = refined_solve(lambda r: matvec(N_inv, r), N, rhs)
    return t[:3], matvec(R_Z, t[3:])


def _translations_by_qr(RA, tA, tB, R_Z, w):
    """float32: the rows ``sqrt(w_i) [R_A_i, -I] (t_X, t_Z) = sqrt(w_i) (R_Z t_B_i - t_A_i)``
    solved by QR (:func:`lstsq_by_qr`). Their normal matrix squares the rows' condition
    number (up to 8e2 at n = 3, rotations near a common axis), which in float32 left ``t_X``
    up to 17 mm off on noise-free problems of the paper's distribution (n = 3, 1000
    problems, given the true ``R_Z``; 0.02 mm by QR)."""
    n = RA.shape[0]
    sqrt_w = jnp.sqrt(w)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=RA.dtype), RA.shape)
    M = jnp.concatenate([RA, -eye], axis=2) * sqrt_w[:, None, None]
    c = (jnp.sum(R_Z[None] * tB[:, None, :], axis=-1) - tA) * sqrt_w[:, None]
    t = lstsq_by_qr(M.reshape(3 * n, 6), c.reshape(3 * n))
    return t[:3], t[3:]
