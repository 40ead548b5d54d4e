"""Extreme eigenvectors of a symmetric matrix, differentiable where only the selected ones are.

``jnp.linalg.eigh``'s derivative divides by every eigenvalue gap ``w_i - w_j``. The solvers
only use the top (or bottom) ``k`` eigenvectors, whose derivative needs only the gaps
between the selected and the other eigenvalues; the gaps among the unselected ones (which
are often exactly zero on noise-free data: repeated eigenvalues of the solvers' normal
matrices) would turn an exact zero cotangent into ``0 * inf = nan``. (The nearest rotation,
Horn's top eigenvector, has its own routine and derivative: ``_so3.nearest_rotation``.) The
JVP below uses only the cross gaps, and leaves the rotation inside the selected subspace at
zero: callers must use the subspace in a basis-invariant way when ``k > 1``.
"""

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def _select(k: int, largest: bool, size: int) -> tuple[list[int], list[int]]:
    chosen = list(range(size - k, size))[::-1] if largest else list(range(k))
    other = [i for i in range(size) if i not in chosen]
    return chosen, other


@partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def eigh_extreme(
    G: Float[Array, "*batch m m"], k: int, largest: bool
) -> tuple[Float[Array, "*batch k"], Float[Array, "*batch m k"]]:
    """The ``k`` largest (or smallest) eigenpairs of the symmetric ``G``: ``G V = V diag(w)``.

    The values are ``jnp.linalg.eigh``'s; the derivative (a custom JVP) uses only the gaps
    between the selected and the other eigenvalues, so it is finite where the unselected
    eigenvalues are repeated (see the module docstring).

    **Arguments:**

    - ``G``: symmetric matrices ``(..., m, m)``.
    - ``k``: how many eigenpairs (static).
    - ``largest``: the largest ``k`` (largest first) if true, else the smallest (smallest
      first) (static).

    **Returns:** ``(w, V)``, eigenvalues ``(..., k)`` and unit eigenvectors ``(..., m, k)``.
    """
    w, V = jnp.linalg.eigh(G)
    chosen, _ = _select(k, largest, G.shape[-1])
    idx = jnp.asarray(chosen)
    return w[..., idx], V[..., :, idx]


@eigh_extreme.defjvp
def _eigh_extreme_jvp(k, largest, primals, tangents):
    (G,) = primals
    (dG,) = tangents
    w, V = jnp.linalg.eigh(G)
    chosen, other = _select(k, largest, G.shape[-1])
    ws, Vs = w[..., jnp.asarray(chosen)], V[..., :, jnp.asarray(chosen)]
    wo, Vo = w[..., jnp.asarray(other)], V[..., :, jnp.asarray(other)]
    dG = 0.5 * (dG + jnp.swapaxes(dG, -1, -2))
    dG_s = dG @ Vs  # (..., m, k)
    dw = jnp.sum(Vs * dG_s, axis=-2)
    gap = ws[..., None, :] - wo[..., :, None]  # (..., m-k, k)
    scale = jnp.maximum(jnp.abs(ws[..., None, :]), jnp.abs(wo[..., :, None]))
    tiny = jnp.finfo(G.dtype).eps * (1.0 + scale)
    ok = jnp.abs(gap) > tiny
    inv_gap = jnp.where(ok, 1.0 / jnp.where(ok, gap, 1.0), 0.0)
    coeff = (jnp.swapaxes(Vo, -1, -2) @ dG_s) * inv_gap
    dV = Vo @ coeff
    return (ws, Vs), (dw, dV)
