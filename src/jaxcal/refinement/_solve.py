"""One Levenberg--Marquardt solve of the refinement at fixed whitening, and the implicit
derivative of its optimum."""

from functools import partial

import jax
import jax.numpy as jnp
import optimistix as optx

from ..geometry._linalg import matmul, ridged_inverse
from ..geometry._se3 import se3_exp
from ._lm import StepLimit, levenberg_marquardt
from ._loop import log_gauss_newton, residuals
from ._paper import dense_paper_residuals, paper_system


def tolerances(dtype):
    # Tighter than this only adds LM steps rejected for round-off (y is already exact to
    # ~1e-8 rad and 1e-8 of the data scale, which leaves E exact to far below 1e-9 relative).
    return (1e-8, 1e-8) if dtype == jnp.float64 else (1e-4, 1e-5)


def _used_poses(args):
    return args[5] > 0  # sqrt_w


def solve_round(A, B, Xc, Zc, W, sqrt_w, max_steps: int, limit=None):
    """One LM solve around ``(Xc, Zc)`` at fixed whitening ``W`` and pose weights.

    The paper's weighting (``W`` a (12,) entry-weight vector) minimises the 25 residuals of
    :func:`jaxcal.refinement._paper.paper_system` with
    :class:`jaxcal.refinement._lm.RoundoffLevenbergMarquardt`; the whitened ``log(E_i)``
    (``W`` (n, 6, 6)) are solved on their normal equations in closed form
    (:func:`jaxcal.refinement._loop.log_gauss_newton`,
    :class:`jaxcal.refinement._lm.NormalEquationsLevenbergMarquardt`).

    **Arguments:**

    - `A`, `B`: ``(n, 4, 4)`` poses (normalised translations).
    - `Xc`, `Zc`: the centre of the tangent parametrisation, the start.
    - `W`: the whitening; `sqrt_w`: ``(n,)`` square roots of the pose weights.
    - `max_steps`: the loop's static step limit; `limit`: a traced one, at most
      ``max_steps`` (:class:`jaxcal.refinement._lm.StepLimit`), or ``None``.

    **Returns:**

    ``(X, Z, num_steps, result)``: the solution ``X_c exp(dx)``, ``Z_c exp(dz)``, the LM's
    step count and its optimistix status.
    """
    rtol, atol = tolerances(A.dtype)
    whitened = W.ndim != 1
    if whitened:
        fn, args = residuals, (A, B, Xc, Zc, W, sqrt_w)
        solver = levenberg_marquardt(rtol, atol, log_gauss_newton, _used_poses)
    else:
        R = paper_system(A, B, W, sqrt_w)
        v_c = jnp.concatenate([Xc[:3].reshape(12), Zc[:3].reshape(12), jnp.ones(1, A.dtype)])
        fn, args = dense_paper_residuals, (R, R @ v_c, Xc, Zc)
        solver = levenberg_marquardt(rtol, atol)
    if limit is not None:
        solver = StepLimit(solver, limit)
    sol = optx.least_squares(
        fn,
        solver,
        jnp.zeros(12, A.dtype),
        # whitened: no tangents into the solve; at_optimum gives y's derivative
        args=jax.lax.stop_gradient(args) if whitened else args,
        max_steps=max_steps,
        throw=False,
    )
    y = at_optimum(sol.value, args) if whitened else sol.value
    return (
        matmul(Xc, se3_exp(y[:6])),
        matmul(Zc, se3_exp(y[6:])),
        sol.stats["num_steps"],
        sol.result,
    )


@jax.custom_jvp
def at_optimum(y, args):
    """``y``, the LM's solution of the whitened problem ``args``, with the tangent of the
    implicit function theorem: ``dy = -H^-1 dg`` for the gradient ``g(y, args) = J^T r`` in
    closed form (:func:`log_gauss_newton`), ``H = dg/dy`` the exact Hessian (``jacfwd`` of
    ``g``) and ``dg`` the JVP of ``g`` in ``args``.

    The same derivative as optimistix's implicit adjoint, from a smaller program. The LM's
    solve itself gets no tangents (``stop_gradient`` on its arguments), so its loop is not
    differentiated.
    Forward mode works too (``jax.jacfwd`` equals ``jax.grad`` to 1e-13).
    """
    return y


@at_optimum.defjvp
def _at_optimum_jvp(primals, tangents):
    y, args = primals
    _, dargs = tangents

    def gradient(y_, a):
        return log_gauss_newton(y_, a)[2]

    H = jax.jacfwd(gradient)(y, args)
    dg = jax.jvp(lambda a: gradient(y, a), (args,), (dargs,))[1]
    # Positive definite at a minimum; the ridge (as linearised_statistics') keeps a singular
    # H (unobservable directions) finite, the floor a slightly indefinite one.
    H_inv = ridged_inverse(H, floor=jnp.finfo(y.dtype).tiny)
    return y, -(H_inv @ dg)


def select(condition, a, b):
    """``a`` where ``condition``, else ``b`` (pytrees of one structure)."""
    return jax.tree_util.tree_map(partial(jnp.where, condition), a, b)


def no_solve():
    ok = optx.RESULTS.successful
    return optx.RESULTS.where(jnp.asarray(True), ok, ok)
