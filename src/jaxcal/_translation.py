"""Translations of ``A_i X = Z B_i`` by linear least squares once ``R_Z`` is known."""

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
from jaxtyping import Array, Float

#: Ridge of the normal equations relative to their largest diagonal entry (see below).
RIDGE = 1e-10


def solve_normal_equations(N: Float[Array, "k k"], b: Float[Array, " k"]) -> Float[Array, " k"]:
    """``N x = b`` for symmetric positive semi-definite ``N``, finite even when ``N`` is
    singular (degenerate poses: the caller reports it, see ``calibrate``'s status).

    Cholesky of ``N + delta I`` (``delta = RIDGE max(diag N)``) followed by two steps of
    iterative refinement ``x += (N + delta I)^-1 (b - N x)``: for a well-conditioned ``N`` the
    ridge's bias shrinks by ``delta / lambda_min`` per step (below round-off after two), and
    along a null direction of a singular ``N`` the solution stays bounded instead of NaN.
    """
    delta = RIDGE * jnp.max(jnp.diagonal(N)) + jnp.finfo(N.dtype).tiny
    factor = cho_factor(N + delta * jnp.eye(N.shape[0], dtype=N.dtype))
    x = cho_solve(factor, b)
    for _ in range(2):
        x = x + cho_solve(factor, b - N @ x)
    return x


def translations_given_rotation(
    A: Float[Array, "n 4 4"],
    B: Float[Array, "n 4 4"],
    R_Z: Float[Array, "3 3"],
    w: Float[Array, " n"],
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(t_X, t_Z)`` minimising ``sum_i w_i |R_A_i t_X - t_Z - (R_Z t_B_i - t_A_i)|^2``.

    The translation rows of ``A_i X = Z B_i`` are ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z``;
    ``R_X`` does not appear in them. Solved through the 6 x 6 normal equations
    ``[[W I, -sum w R_A^T], [-sum w R_A, W I]]`` (``W = sum_i w_i``), formed as sums over
    poses.
    """
    RA, tA, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    total = jnp.sum(w)
    c = (jnp.einsum("ij,nj->ni", R_Z, tB) - tA) * w[:, None]
    SA = jnp.einsum("n,nij->ij", w, RA)
    eye = jnp.eye(3, dtype=A.dtype)
    N = jnp.block([[total * eye, -SA.T], [-SA, total * eye]])
    rhs = jnp.concatenate([jnp.einsum("nji,nj->i", RA, c), -jnp.sum(c, axis=0)])
    t = solve_normal_equations(N, rhs)
    return t[:3], t[3:]
