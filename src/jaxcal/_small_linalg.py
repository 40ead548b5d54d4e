"""Small dense linear algebra for the linear solvers: products and SPD normal equations.

Under ``vmap`` on CPU a batched ``dot`` of tiny matrices runs slower than the same product
written as a multiply and a sum, which XLA fuses with the operations around it; the
normal equations are solved by LAPACK's Cholesky with a ridge and iterative refinement.
"""

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
from jaxtyping import Array, Float


def matvec(M: Float[Array, "p q"], x: Float[Array, " q"]) -> Float[Array, " p"]:
    """``M x`` as a multiply and a sum."""
    return jnp.sum(M * x[None, :], axis=-1)


def matmul(M: Float[Array, "p q"], P: Float[Array, "q r"]) -> Float[Array, "p r"]:
    """``M P`` as a multiply and a sum."""
    return jnp.sum(M[:, :, None] * P[None, :, :], axis=1)


#: Ridge of the normal equations relative to their largest diagonal entry (see below).
RIDGE = 1e-10


def ridged_cholesky(N: Float[Array, "k k"]) -> tuple[Array, bool]:
    """Cholesky factor (for ``cho_solve``) of ``N + delta I``, ``delta = RIDGE max(diag N)``:
    finite for a singular positive semi-definite ``N``."""
    delta = RIDGE * jnp.max(jnp.diagonal(N)) + jnp.finfo(N.dtype).tiny
    return cho_factor(N + delta * jnp.eye(N.shape[0], dtype=N.dtype))


def solve_normal_equations(N: Float[Array, "k k"], b: Float[Array, " k"]) -> Float[Array, " k"]:
    """``N x = b`` for symmetric positive semi-definite ``N``, finite even when ``N`` is
    singular (degenerate poses: the caller reports it, see ``calibrate``'s status).

    Cholesky of ``N + delta I`` (:func:`ridged_cholesky`) followed by two steps of iterative
    refinement ``x += (N + delta I)^-1 (b - N x)``: for a well-conditioned ``N`` the ridge's
    bias shrinks by ``delta / lambda_min`` per step (below round-off after two), and along a
    null direction of a singular ``N`` the solution stays bounded instead of NaN.
    """
    factor = ridged_cholesky(N)
    x = cho_solve(factor, b)
    for _ in range(2):
        x = x + cho_solve(factor, b - matvec(N, x))
    return x
