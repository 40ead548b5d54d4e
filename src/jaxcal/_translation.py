"""Translations of ``A_i X = Z B_i`` by linear least squares once ``R_Z`` is known."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._small_linalg import matmul, matvec, solve_normal_equations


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
    ``S = sum_i w_i R_A_i``), formed as sums over poses. In these unknowns the matrix depends
    on ``R_Z``, so its LAPACK factorisation runs after the caller's (two batched LAPACK
    kernels at once can deadlock XLA:CPU, see _xla_workaround.py; with ``t_Z`` itself it was
    seen to run beside the eigh that computes ``R_Z``).
    """
    RA, tA, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    total = jnp.sum(w)
    c = (jnp.einsum("ij,nj->ni", R_Z, tB) - tA) * w[:, None]
    SR = matmul(jnp.einsum("n,nij->ij", w, RA).T, R_Z)
    eye = jnp.eye(3, dtype=A.dtype)
    N = jnp.block([[total * eye, -SR], [-SR.T, total * eye]])
    rhs = jnp.concatenate([jnp.einsum("nji,nj->i", RA, c), -matvec(R_Z.T, jnp.sum(c, axis=0))])
    t = solve_normal_equations(N, rhs)
    return t[:3], matvec(R_Z, t[3:])
