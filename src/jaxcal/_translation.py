"""Translations of ``A_i X = Z B_i`` by linear least squares once ``R_Z`` is known."""

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
from jaxtyping import Array, Float


def translations_given_rotation(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], R_Z: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(t_X, t_Z)`` minimising ``sum_i |R_A_i t_X - t_Z - (R_Z t_B_i - t_A_i)|^2``.

    The translation rows of ``A_i X = Z B_i`` are ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z``;
    ``R_X`` does not appear in them. Solved through the 6 x 6 normal equations
    ``[[n I, -sum R_A^T], [-sum R_A, n I]]``, formed as sums over poses.
    """
    RA, tA, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    n = A.shape[0]
    c = jnp.einsum("ij,nj->ni", R_Z, tB) - tA
    SA = jnp.sum(RA, axis=0)
    eye = jnp.eye(3, dtype=A.dtype)
    N = jnp.block([[n * eye, -SA.T], [-SA, n * eye]])
    rhs = jnp.concatenate([jnp.einsum("nji,nj->i", RA, c), -jnp.sum(c, axis=0)])
    t = cho_solve(cho_factor(N), rhs)
    return t[:3], t[3:]
