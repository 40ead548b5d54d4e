"""Statistics of a fit linearised at its optimum: information, covariance, objective and
first-order leave-one-out residuals."""

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array

from ..geometry._linalg import cholesky_solve, matmul, pairwise_sum, ridged_inverse, upper_cholesky
from ._loop import log_residuals_and_jacobian_at_start, residuals
from ._paper import paper_jacobian


def linearised_statistics(
    A,
    B,
    X,
    Z,
    W,
    w,
    model_is_exact: bool,
    leave_one_out: bool | Array = False,
    n_eff=None,
    estimated_scales: bool = False,
):
    """``(H, Cov, objective, loo, ratios)`` of the whitened, weighted problem linearised at
    ``(X, Z)``.

    ``H = sum_i J_i^T J_i`` over the per-pose residual Jacobians with respect to the
    right-multiplied tangent ``(dx, dz)``. ``Cov = H^-1 M H^-1`` with
    ``M = sum_i J_i^T S J_i`` (the sandwich form), where ``S`` is the pooled covariance of the
    residuals at the optimum, or the identity when the residual model is given
    (``model_is_exact``), in which case ``Cov = H^-1``. ``H^-1`` has a ridge of ``1e-12`` of
    its largest diagonal entry (16 eps in float32): unobservable directions get a huge
    variance. ``n_eff``: the number of poses the fit uses (default all; ``S``'s degrees of
    freedom). ``loo`` (``leave_one_out``, else ``None``): the first-order leave-one-out residuals
    ``(I - J_i H^-1 J_i^T)^-1 r_i``, divided by the square root of the pose weight (0 for a
    pose of weight 0); ``leave_one_out`` may be a traced flag (``lax.cond``: zeros where it is
    false).

    ``estimated_scales`` (log residuals whose translation rows ``0:3`` and rotation rows
    ``3:6`` were whitened by scales estimated from these residuals): each group ``g`` of
    rows gets ``nu_g = 3 sum_i w_i - sum_i tr(P_g J_i H^-1 J_i^T P_g)`` degrees of freedom
    (residual dimensions less the group's share of the hat matrix's trace, 12 in all), and
    ``Cov`` is the inverse of the information whitened by the scales ``RSS_g / (nu_g - 2)``
    instead: the covariance of the Student-t error that an estimated scale gives. A group of
    ``nu_g <= 2`` (e.g. the translations of 3 poses, which the fit reproduces exactly) adds
    no information to it, so what only that group determines gets a huge variance. ``H``
    stays the whitening's. ``ratios``: ``(2,)``, the unbiased variances ``RSS_g / nu_g``
    (``nu_g`` at least 1) over the whitening's (translation, rotation); ones without
    ``estimated_scales``.
    """
    dtype = A.dtype
    args = (A, B, X, Z, W, jnp.sqrt(w))
    y0 = jnp.zeros(12, dtype)
    if W.ndim == 1:  # the paper's entries: closed form (jacfwd costs 20x the residual)
        resid = residuals(y0, args)  # (n, k)
        J = paper_jacobian(A, B, X, Z) * W[None, :, None] * jnp.sqrt(w)[:, None, None]
    else:
        resid, J = log_residuals_and_jacobian_at_start(args)  # (n, k), (n, k, 12)
    # Sums over poses of per-pose products.
    k = resid.shape[-1]
    Jt = jnp.swapaxes(J, -1, -2)
    H = pairwise_sum(matmul(Jt, J), 0)
    if model_is_exact:
        M = H
    else:
        n_used = resid.shape[0] if n_eff is None else n_eff
        S = pairwise_sum(resid[:, :, None] * resid[:, None, :], 0) / jnp.maximum(
            n_used - 12.0 / k, 1.0
        )
        M = pairwise_sum(matmul(Jt, matmul(S, J)), 0)
    H_inv = ridged_inverse(H)
    cov = matmul(matmul(H_inv, M), H_inv)
    ratios = jnp.ones(2, dtype)
    if estimated_scales:
        groups = (slice(0, 3), slice(3, 6))
        lev_diag = jnp.sum(matmul(J, H_inv) * J, axis=-1)  # (n, 6): diag(J_i H^-1 J_i^T)
        dims = 3.0 * pairwise_sum(w)
        nu = jnp.stack([dims - pairwise_sum(pairwise_sum(lev_diag[:, g], 0)) for g in groups])
        chi = jnp.stack([pairwise_sum(pairwise_sum(resid[:, g] ** 2, 0)) for g in groups])
        chi = jnp.maximum(chi, jnp.finfo(dtype).tiny)
        # A scale of nu_g <= 2 degrees of freedom has no finite Student-t variance: its rows
        # then carry no information into the covariance.
        factors = jnp.where(nu > 2.0, nu - 2.0, 0.0) / chi
        H_t = sum(
            f * pairwise_sum(matmul(Jt[:, :, g], J[:, g, :]), 0)
            for f, g in zip(factors, groups, strict=True)
        )
        cov = ridged_inverse(H_t)
        ratios = chi / jnp.maximum(nu, 1.0)

    def held_out():
        # (I - J_i H^-1 J_i^T) is positive semi-definite (leverages in [0, 1]): Cholesky
        # in array operations, pivots floored at eps (a pose of leverage 1 gets a huge,
        # finite error).
        lev = matmul(matmul(J, H_inv), Jt)
        eps = jnp.finfo(dtype).eps
        R = jax.vmap(partial(upper_cholesky, floor=eps))(jnp.eye(k, dtype=dtype)[None] - lev)
        loo = jax.vmap(cholesky_solve)(R, resid)
        sw = jnp.sqrt(w)[:, None]
        return jnp.where(sw > 0, loo / jnp.where(sw > 0, sw, 1.0), 0.0)

    loo = None
    if leave_one_out is True:
        loo = held_out()
    elif leave_one_out is not False:
        loo = jax.lax.cond(leave_one_out, held_out, lambda: jnp.zeros_like(resid))
    return H, 0.5 * (cov + cov.T), pairwise_sum(resid**2, None), loo, ratios
