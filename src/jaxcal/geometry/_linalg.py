"""Small dense linear algebra: products, sums and SPD normal equations.

Products of small matrices (:func:`matmul`, :func:`matvec`) are a multiply and a sum, and
sums over poses are pairwise (:func:`pairwise_sum`), which XLA:CPU compiles to its own fused
loops at every batch size; see ``docs/numerics.md``, section 18. The
normal equations are solved by LAPACK's Cholesky with a ridge and iterative refinement,
except the 6 x 6 translation systems ``[[W I, -M], [-M^T, W I]]``, inverted in closed form
(:func:`translation_pair_inverse`). In float32, where squaring a condition number costs too
many digits, least-squares rows are factored by QR instead (:func:`lstsq_by_qr`).
"""

from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve, solve_triangular
from jaxtyping import Array, ArrayLike, Float


def matvec(M: Float[Array, "*#batch p q"], x: Float[Array, "*#batch q"]) -> Float[Array, "... p"]:
    """``M x`` as products and sums over the columns (for stacks of matrices and vectors
    too)."""
    M, x = _common_batch(M, 2, x, 1)
    return _sum_over(M * x[..., None, :], -1)


def matmul(
    M: Float[Array, "*#batch p q"], P: Float[Array, "*#batch q r"]
) -> Float[Array, "... p r"]:
    """``M P`` as products and sums over the inner index (for stacks of matrices too)."""
    M, P = _common_batch(M, 2, P, 2)
    return _sum_over(M[..., :, :, None] * P[..., None, :, :], -2)


def pairwise_sum(
    x: Float[ArrayLike, "..."], axis: int | tuple[int, ...] | None = -1
) -> Float[Array, "..."]:
    """``jnp.sum(x, axis)`` by pairwise halving: each level adds the first half of the
    slices to the second (an odd last slice carried along), so the sum is elementwise
    additions that XLA fuses with the operations around it, with no reduction kernel.

    **Arguments:**

    - `x`: an array.
    - `axis`: the axis or axes summed over; ``None``: all of them.

    **Returns:**

    ``x`` summed over `axis` (those axes removed).
    """
    if axis is None:
        axis = tuple(range(x.ndim))
    axes = sorted({a % x.ndim for a in ((axis,) if isinstance(axis, int) else axis)})
    x = jnp.moveaxis(x, axes, tuple(range(len(axes))))
    x = x.reshape(-1, *x.shape[len(axes) :])
    while x.shape[0] > 1:
        half = x.shape[0] // 2
        head = x[:half] + x[half : 2 * half]
        x = head if x.shape[0] % 2 == 0 else jnp.concatenate([head, x[2 * half :]])
    return x[0]


def _common_batch(a, a_core: int, b, b_core: int):
    """``a`` and ``b`` broadcast to their common leading (batch) axes, the last ``a_core``
    and ``b_core`` axes kept: equal ranks, as strict rank promotion asks."""
    batch = jnp.broadcast_shapes(a.shape[: a.ndim - a_core], b.shape[: b.ndim - b_core])
    a = jnp.broadcast_to(a, (*batch, *a.shape[a.ndim - a_core :]))
    return a, jnp.broadcast_to(b, (*batch, *b.shape[b.ndim - b_core :]))


@partial(jax.custom_jvp, nondiff_argnums=(1,))
def _sum_over(x, axis: int):
    """``jnp.sum(x, axis)`` with the reducer ``-((-a) - b)``, which equals ``a + b`` in
    every IEEE case: XLA:CPU hands a plain ``add`` reduction of a large array to YNNPACK,
    whose kernels are slow for the short axes summed here (docs/numerics.md). Its tangent
    (and so its transpose) is the plain ``jnp.sum``."""
    return jax.lax.reduce(x, jnp.zeros((), x.dtype), _add_by_negation, (axis % x.ndim,))


def _add_by_negation(a, b):
    """``-((-a) - b)``: ``a + b`` for every IEEE value, up to the sign of an exact zero. One
    function object, so that JAX reuses the reduction's jaxpr (and an eager call its
    compiled program) from call to call."""
    return -((-a) - b)


@_sum_over.defjvp
def _sum_over_jvp(axis, primals, tangents):
    (x,), (dx,) = primals, tangents
    return _sum_over(x, axis), jnp.sum(dx, axis=axis)


#: Ridge of the normal equations relative to their largest diagonal entry (see below).
RIDGE = 1e-10


def relative_ridge(dtype, base: float = RIDGE) -> float:
    """``max(base, 16 eps)``: in float32 a ridge of ``1e-10`` is lost to round-off, and a
    singular normal matrix (degenerate poses) made the factorisation, and the solvers,
    return NaN."""
    return max(base, 16.0 * float(jnp.finfo(dtype).eps))


def ridged_cholesky(N: Float[Array, "k k"], roundoff=None, factor=None):
    """Cholesky factor of ``N + delta I`` for a symmetric positive semi-definite ``N``,
    finite also when ``N`` is singular or, by rounding, slightly indefinite: the smallest
    ridge of a short ladder that factors.

    ``delta = min(RIDGE, 16 eps) max(diag N)`` first. Where that factorisation fails (NaN)
    it is repeated with the :func:`relative_ridge` ``max(RIDGE, 16 eps)``, then, if the
    caller gives ``roundoff`` (its bound on the rounding errors of ``N``'s entries, when they
    come from a cancelling difference), with the relative ridge plus ``roundoff``. Each
    larger ridge only where the smaller failed, because a ridge biases ill-conditioned but
    valid problems beyond what iterative refinement removes: Zhuang's (noise-free, float64,
    n = 3-8) had rotation errors up to 7e-5 with the ridge 1e-10, 2e-10 with 16 eps; in
    float32 16 eps, used always, gave 8e-3 rad instead of 4e-4 near ``R_Z`` = 180 degrees;
    the Kronecker rounding bound, used always, gave noise-free float64 errors of 6e-5 at
    n = 3. Each factorisation depends on the previous one (two batched LAPACK kernels at once
    can deadlock XLA:CPU).

    **Arguments:**

    - `N`: the ``(k, k)`` matrix.
    - `roundoff`: the caller's bound on the rounding errors of ``N``'s entries, or ``None``.
    - `factor`: the factorisation, ``None`` for LAPACK's (``cho_factor``; the result is
      ``cho_solve``'s ``(c, lower)``), or e.g. :func:`upper_cholesky` (the result is its
      factor ``R``).
    """
    factor = cho_factor if factor is None else factor
    dtype = N.dtype
    scale = jnp.max(jnp.diagonal(N))
    eye = jnp.eye(N.shape[0], dtype=dtype)
    tiny = jnp.finfo(dtype).tiny
    eps16 = 16.0 * float(jnp.finfo(dtype).eps)
    first = min(RIDGE, eps16) * scale + tiny
    robust = relative_ridge(dtype) * scale + tiny
    larger = [robust] if roundoff is None else [robust, robust + roundoff]
    out = factor(N + first * eye)
    for delta in larger:
        leaves = jax.tree_util.tree_leaves(out)
        failed = ~jnp.all(jnp.isfinite(leaves[0]))
        out = factor(N + jnp.where(failed, delta, first) * eye)
    return out


def solve_normal_equations(N: Float[Array, "k k"], b: Float[Array, " k"]) -> Float[Array, " k"]:
    """``N x = b`` for symmetric positive semi-definite ``N``, finite even when ``N`` is
    singular (degenerate poses: the caller reports it, see ``calibrate``'s status).

    Cholesky of ``N + delta I`` (:func:`ridged_cholesky`) followed by two steps of iterative
    refinement ``x += (N + delta I)^-1 (b - N x)``: for a well-conditioned ``N`` the ridge's
    bias shrinks by ``delta / lambda_min`` per step (below round-off after two), and along a
    null direction of a singular ``N`` the solution stays bounded instead of NaN.
    """
    factor = ridged_cholesky(N)
    return refined_solve(lambda r: cho_solve(factor, r), N, b)


def refined_solve(
    apply_inverse: Callable[[Array], Array], N: Float[Array, "k k"], b: Float[Array, " k"]
) -> Float[Array, " k"]:
    """``x = P b`` followed by two steps of iterative refinement ``x += P (b - N x)``, where
    ``apply_inverse`` applies ``P``, an approximate (ridged) inverse of ``N``."""
    x = apply_inverse(b)
    for _ in range(2):
        x = x + apply_inverse(b - matvec(N, x))
    return x


def upper_cholesky(G: Float[Array, "k k"], floor=None) -> Float[Array, "k k"]:
    """Upper-triangular ``R`` with ``R^T R = G`` (positive definite), row by row in plain
    array operations (NaN where ``G`` is not positive definite, as LAPACK's; with ``floor``
    every squared pivot is at least ``floor``, which keeps ``R`` finite and invertible for a
    singular or slightly indefinite ``G``).

    No LAPACK kernel, so it can never run beside another batched LAPACK kernel under
    ``vmap`` (see ``docs/design-refinement.md``).
    """
    k = G.shape[-1]
    idx = jnp.arange(k)

    def row(j, R):
        v = G[j] - matvec(R.T, R[:, j])  # G[j, :] minus the rows already done (zero rows beyond)
        pivot = jnp.sqrt(v[j] if floor is None else jnp.maximum(v[j], floor))
        return R.at[j].set(jnp.where(idx >= j, v / pivot, 0.0))

    return jax.lax.fori_loop(0, k, row, jnp.zeros_like(G))


def cholesky_solve(R: Float[Array, "k k"], b: Float[Array, " k"]) -> Float[Array, " k"]:
    """``x`` with ``R^T R x = b`` for the factor ``R`` of :func:`upper_cholesky`: forward and
    back substitution in array operations (no LAPACK ``trsm``)."""
    k = R.shape[-1]

    def forward(j, z):  # R^T z = b
        return z.at[j].set((b[j] - pairwise_sum(R[:, j] * z)) / R[j, j])

    z = jax.lax.fori_loop(0, k, forward, jnp.zeros_like(b))

    def backward(i, x):  # R x = z
        j = k - 1 - i
        return x.at[j].set((z[j] - pairwise_sum(R[j] * x)) / R[j, j])

    return jax.lax.fori_loop(0, k, backward, jnp.zeros_like(b))


def ridged_inverse(H: Float[Array, "k k"], floor=None) -> Float[Array, "k k"]:
    """``(H_s + ridge I)^-1`` of a symmetric positive semi-definite ``H``, ``H_s = (H + H^T) / 2``,
    the ridge ``1e-12`` of its largest diagonal entry (at least 16 eps: :func:`relative_ridge`)
    plus the smallest normal number, by :func:`upper_cholesky` (``floor`` as there) and
    :func:`cholesky_solve`: array operations, no LAPACK kernel that could run beside another
    batched one (docs/design-refinement.md)."""
    dtype = H.dtype
    Hs = 0.5 * (H + H.T)
    ridge = relative_ridge(dtype, base=1e-12) * jnp.max(jnp.diagonal(Hs)) + jnp.finfo(dtype).tiny
    eye = jnp.eye(H.shape[-1], dtype=dtype)
    R_H = upper_cholesky(Hs + ridge * eye, floor=floor)
    return jax.vmap(partial(cholesky_solve, R_H))(eye)  # rows = columns: symmetric


def symmetric_3x3_adjugate(C: Float[Array, "*batch 3 3"]) -> tuple[Array, Array]:
    """``(adj C, det C)`` of symmetric 3 x 3 matrices by cofactors."""
    a, b, c = C[..., 0, 0], C[..., 0, 1], C[..., 0, 2]
    d, e, f = C[..., 1, 1], C[..., 1, 2], C[..., 2, 2]
    adj = jnp.stack(
        [
            jnp.stack([d * f - e * e, c * e - b * f, b * e - c * d], axis=-1),
            jnp.stack([c * e - b * f, a * f - c * c, b * c - a * e], axis=-1),
            jnp.stack([b * e - c * d, b * c - a * e, a * d - b * b], axis=-1),
        ],
        axis=-2,
    )
    return adj, a * adj[..., 0, 0] + b * adj[..., 0, 1] + c * adj[..., 0, 2]


#: :func:`translation_pair_inverse` takes its larger ridge where the smallest eigenvalue of
#: ``I - m^T m`` is below this (float64: 16 eps keeps ``C^-1`` to ``eps / 1e-9 = 2e-7`` above).
NEAR_SINGULAR = 1e-9


def translation_pair_matrix(W: Float[Array, ""], M: Float[Array, "3 3"]) -> Float[Array, "6 6"]:
    """``N = [[W I, -M], [-M^T, W I]]``, the normal matrix inverted by
    :func:`translation_pair_inverse`."""
    eye = jnp.eye(3, dtype=M.dtype)
    return jnp.block([[W * eye, -M], [-M.T, W * eye]])


def translation_pair_inverse(W: Float[Array, ""], M: Float[Array, "3 3"]) -> Float[Array, "6 6"]:
    """Closed-form inverse of ``N + delta I`` for ``N = [[W I, -M], [-M^T, W I]]``.

    These are the normal equations of the translation rows ``R_A_i t_X - t_Z = ...`` (and
    of their rotated forms): ``W = sum_i w_i`` and ``M`` a weighted sum of rotations, so
    ``||M||_2 <= W`` and ``N`` is positive semi-definite, singular exactly when the
    rotations share an axis (then the translation along it is unobservable). With
    ``V = W + delta`` and ``m = M / V``, ``(N + delta I)^-1 = [[I + m C^-1 m^T, m C^-1],
    [C^-1 m^T, C^-1]] / V`` for the 3 x 3 Schur complement ``C = I - m^T m >= 2 delta / V``,
    inverted by its adjugate (array operations, no LAPACK). The ridge is ``delta = 16 eps W``,
    or the :func:`relative_ridge` ``max(1e-10, 16 eps) W`` where ``C``'s smallest eigenvalue
    (without ridge) is below :data:`NEAR_SINGULAR`: the small one keeps ``C >= 32 eps``, so
    ``C^-1`` is finite for singular ``N`` but, there, only to a few percent; the larger one
    leaves it exact to ~1e-6 for singular ``N`` (degenerate poses), and callers refine
    against ``N``. The larger ridge, used always, biased nearly singular problems beyond
    what refinement removes: in float64 the Kronecker solve's Schur complement (which holds
    ``N_zt (N + delta I)^-1 N_zt^T``) had its smallest eigenvalue 9x too large on noise-free
    problems whose rotations nearly share an axis (n = 3, ``lambda_min(C) = 7e-7``), leaving
    rotations 1e-3 rad off (now 6e-9).
    """
    dtype = M.dtype
    eye = jnp.eye(3, dtype=dtype)
    W_safe = jnp.where(W > 0, W, 1.0)
    tiny = jnp.finfo(dtype).tiny
    # Eigenvalues l1 <= l2 <= l3 of I - m0^T m0 (in [0, 1]): l1 ~ det / e2 with
    # e2 = tr(adj) = l1 l2 + l1 l3 + l2 l3 >= l2 l3; e2 < T^2 means l2 < T as well. Below
    # T = NEAR_SINGULAR the 16 eps ridge would leave C^-1 to round-off. (A ridge size, not
    # differentiated.)
    m0 = jax.lax.stop_gradient(M / W_safe)
    adj0, det0 = symmetric_3x3_adjugate(eye - matmul(m0.T, m0))
    e2 = jnp.trace(adj0)
    singular = (det0 < NEAR_SINGULAR * e2) | (e2 < NEAR_SINGULAR**2)
    rho = jnp.where(singular, relative_ridge(dtype), relative_ridge(dtype, base=0.0))
    V = W_safe * (1.0 + rho)
    m = M / V
    adj, det = symmetric_3x3_adjugate(eye - matmul(m.T, m))
    C_inv = adj / jnp.maximum(det, tiny)
    mC = matmul(m, C_inv)
    top = jnp.concatenate([eye + matmul(mC, m.T), mC], axis=1)
    bottom = jnp.concatenate([mC.T, C_inv], axis=1)
    return jnp.concatenate([top, bottom], axis=0) / V


def lstsq_by_qr(M: Float[Array, "m k"], r: Float[Array, " m"]) -> Float[Array, " k"]:
    """``u`` minimising ``|M u - r|^2 + lambda^2 |u|^2`` from the QR factorisation of
    ``[[M, r], [lambda I, 0]]`` (the last column of ``R`` holds ``Q^T r``), without forming
    ``M^T M``, whose condition number is the square of ``M``'s: float32 cannot spare it.

    ``lambda = 16 eps`` times the RMS column norm of ``M`` keeps ``R`` invertible for a
    rank-deficient ``M`` (degenerate poses), a bias of order ``lambda^2``, far below round-off,
    for a well-posed one.
    """
    k = M.shape[1]
    dtype = M.dtype
    # A ridge size, not differentiated (the square root's derivative is infinite at 0).
    lam = 16.0 * jnp.finfo(dtype).eps * jnp.sqrt(jax.lax.stop_gradient(jnp.sum(M**2)) / k)
    top = jnp.concatenate([M, r[:, None]], axis=1)
    ridge = jnp.concatenate([lam * jnp.eye(k, dtype=dtype), jnp.zeros((k, 1), dtype)], axis=1)
    R = jnp.linalg.qr(jnp.concatenate([top, ridge], axis=0), mode="r")
    return solve_triangular(R[:k, :k], R[:k, k], lower=False)
