"""Levenberg--Marquardt for the refinement: a trust region that lets round-off pass, a
Cholesky solver with a ridge ladder below float64, the LM on normal equations in closed
form, a traced step limit and a residual with a dense Jacobian.

See ``docs/design-refinement.md`` for why each exists.
"""

from collections.abc import Callable
from functools import partial

import equinox as eqx
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array

from ..geometry._linalg import cholesky_solve, pairwise_sum, ridged_cholesky, upper_cholesky

#: Loss changes below this many epsilons of the loss count as round-off.
ROUNDOFF = 64.0


def roundoff_tolerance(f):
    """:data:`ROUNDOFF` epsilons of the loss ``f``: changes below it are round-off."""
    return ROUNDOFF * jnp.finfo(f.dtype).eps * jnp.abs(f)


def _dtype(y):
    return jnp.result_type(*jax.tree_util.tree_leaves(y))


class _TrustRegionState(eqx.Module):
    step_size: Array


class RoundoffTrustRegion(optx.AbstractSearch):
    """The classical trust region (optimistix's :class:`optimistix.ClassicalTrustRegion`
    rule) that also accepts steps that are round-off.

    A step ``d`` from ``y`` with predicted reduction ``p = g . d + d^T H d / 2`` (or
    ``(|J d + r|^2 - |r|^2) / 2`` for residuals) and actual change ``f(y + d) - f(y)`` is
    accepted when the change is at most ``low_cutoff p`` (and always on the first step);
    the step size is multiplied by ``high_constant`` on a good step (change below
    ``high_cutoff p``, ``p < 0``), kept on an accepted one, multiplied by ``low_constant``
    on a rejected one. A step whose predicted reduction is round-off (``p >= -tol``,
    ``tol`` = :data:`ROUNDOFF` epsilons of the loss) is accepted, keeping the step size,
    when the loss grew by at most ``tol`` or the step is below the solver's tolerance on
    ``y`` (``rms(d / (atol + rtol |y + d|)) < 1``), whichever the classical rule decided.
    The step size keeps the dtype of ``y``.

    **Arguments:**

    - `rtol`, `atol`: the solver's termination tolerances on ``y`` (0 and 0 turn the
      step-size case off).
    - `high_cutoff`, `low_cutoff`, `high_constant`, `low_constant`: the classical rule's
      constants (optimistix's defaults).
    """

    rtol: float = 0.0
    atol: float = 0.0
    high_cutoff: float = 0.99
    low_cutoff: float = 0.01
    high_constant: float = 3.5
    low_constant: float = 0.25

    def init(self, y, f_info_struct):
        del f_info_struct
        return _TrustRegionState(step_size=jnp.array(1.0, _dtype(y)))

    def predict_reduction(self, y_diff, f_info):
        """The Gauss--Newton model's change of the loss for the step ``y_diff``."""
        if isinstance(f_info, optx.FunctionInfo.EvalGradHessian):
            grad = jfu.ravel_pytree(f_info.grad)[0]
            hd = jfu.ravel_pytree(f_info.hessian.mv(y_diff))[0]
            d = jfu.ravel_pytree(y_diff)[0]
            return jnp.sum(d * (grad + 0.5 * hd))
        if isinstance(f_info, optx.FunctionInfo.ResidualJac):
            r = jfu.ravel_pytree(f_info.residual)[0]
            jd = jfu.ravel_pytree(f_info.jac.mv(y_diff))[0]
            return 0.5 * (jnp.sum((jd + r) ** 2) - jnp.sum(r**2))
        raise ValueError("RoundoffTrustRegion needs a Hessian or a Jacobian of residuals")

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = self.predict_reduction(y_diff, f_info)
        f_min = f_info.as_min()
        change = f_eval_info.as_min() - f_min
        accept = change <= self.low_cutoff * predicted
        good = (change < self.high_cutoff * predicted) & (predicted < 0) & ~first_step
        accept = accept | first_step
        mul = jnp.where(good, self.high_constant, 1)
        mul = jnp.where(accept, mul, self.low_constant)
        step_size = (mul * state.step_size).astype(_dtype(y))
        tol = roundoff_tolerance(f_min)
        noise = change <= tol
        if self.atol > 0 or self.rtol > 0:  # optimistix's Cauchy test on y
            scale = jax.tree_util.tree_map(lambda a: self.atol + self.rtol * jnp.abs(a), y_eval)
            relative = jax.tree_util.tree_map(lambda d, c: d / c, y_diff, scale)
            noise = noise | (optx.rms_norm(relative) < 1)
        # Round-off: accepted with the step size kept, whatever the sign of the noise in
        # the loss change (the classical rule's decision there is a coin flip).
        roundoff = noise & (predicted >= -tol) & ~first_step
        step_size = jnp.where(roundoff, state.step_size, step_size)
        accept = accept | roundoff
        return step_size, accept, optx.RESULTS.successful, _TrustRegionState(step_size)


class LadderCholesky(lx.AbstractLinearSolver):
    """Cholesky solve of a positive semi-definite ``N x = b`` that, outside float64, factors
    with the smallest ridge of :func:`jaxcal.geometry._linalg.ridged_cholesky`'s ladder that
    succeeds (float64: the plain factorisation, as :class:`lineax.Cholesky`).

    Its state is the upper-triangular factor ``R`` (``R^T R = N``, or ``N`` plus the ridge).
    The factorisation and the substitutions are array operations
    (:func:`jaxcal.geometry._linalg.upper_cholesky`, ``cholesky_solve``), not LAPACK
    kernels: the LM loop then holds no custom call (see ``docs/design-refinement.md``).
    """

    def init(self, operator, options):
        del options
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("LadderCholesky needs a positive semi-definite operator")
        N = operator.as_matrix()
        if N.shape[0] != N.shape[1]:
            raise ValueError("LadderCholesky needs a square operator")
        return self.factor(N)

    def factor(self, N):
        """The state of :meth:`init` for the matrix ``N``."""
        if N.dtype == jnp.float64:
            return upper_cholesky(N)
        return ridged_cholesky(N, factor=upper_cholesky)

    def compute(self, state, vector, options):
        del options
        flat, unflatten = jfu.ravel_pytree(vector)
        return unflatten(cholesky_solve(state, flat)), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        return state, options  # N is symmetric

    def conj(self, state, options):
        return state.conj(), options

    def assume_full_rank(self):
        return True


def _quiet(**kwargs):
    del kwargs


class RoundoffLevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg--Marquardt (damped Newton descent on the Gauss--Newton normal
    equations, solved by :class:`LadderCholesky`) with :class:`RoundoffTrustRegion` as its
    search, RMS norm.

    **Arguments:**

    - `rtol`, `atol`: termination tolerances (optimistix's Cauchy test).
    """

    rtol: float
    atol: float
    norm: Callable
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable

    def __init__(self, rtol: float, atol: float):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.rms_norm
        self.descent = optx.DampedNewtonDescent(lx.Normal(LadderCholesky()))
        self.search = RoundoffTrustRegion(rtol=rtol, atol=atol)
        self.verbose = _quiet


def levenberg_marquardt(
    rtol: float,
    atol: float,
    gauss_newton: Callable | None = None,
    residual_rows: Callable | None = None,
) -> optx.AbstractLeastSquaresSolver:
    """The refinement's Levenberg--Marquardt: :class:`RoundoffLevenbergMarquardt`, or with
    ``gauss_newton`` the same on normal equations in closed form
    (:class:`NormalEquationsLevenbergMarquardt`).

    **Arguments:**

    - `rtol`, `atol`: termination tolerances.
    - `gauss_newton`: ``(y, args) -> (r, J^T J, J^T r)``, or ``None``.
    - `residual_rows`: with `gauss_newton`, ``args -> (n,)`` bools: the rows of ``r`` that
      count in the termination test (``None``: all).

    **Returns:**

    An ``optimistix`` least-squares solver.
    """
    if gauss_newton is not None:
        search = RoundoffTrustRegion(rtol=rtol, atol=atol)
        descent = optx.DampedNewtonDescent(LadderCholesky())
        return NormalEquationsLevenbergMarquardt(
            rtol, atol, gauss_newton, search, descent, residual_rows=residual_rows
        )
    return RoundoffLevenbergMarquardt(rtol, atol)


class _NormalEquationsState(eqx.Module):
    first_step: jax.Array
    y_eval: jax.Array
    search_state: eqx.Module
    f_info: optx.FunctionInfo.EvalGradHessian  # at the last accepted point
    residual: jax.Array  # the residual vector there (for the termination test)
    descent_state: eqx.Module
    terminate: jax.Array
    result: optx.RESULTS


class NormalEquationsLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg--Marquardt with the Gauss--Newton normal equations given in closed form.

    ``gauss_newton(y, args) -> (r, N, g)``: the residual ``r = fn(y, args)`` (rows: poses),
    ``N = J^T J``
    and ``g = J^T r`` (``J = dr/dy``). Each step evaluates it once at the trial point; the
    trust region (``search``, e.g. :class:`RoundoffTrustRegion`) predicts the reduction
    from the last accepted point's ``g . d + d^T N d / 2`` (the Gauss--Newton model, what
    optimistix's least-squares form ``(|J d + r|^2 - |r|^2) / 2`` computes), and the step is
    optimistix's damped Newton descent ``-(N + I / step_size)^-1 g``. Accepting, stopping
    (optimistix's Cauchy test on ``y`` and on the residual vector) and the step size follow
    ``optimistix.LevenbergMarquardt`` step for step; what changes is how ``J^T J`` is formed
    (and, below float64, a stationary point to working precision also stops it, see
    :meth:`step`).
    The steps never evaluate ``fn`` (``optimistix.least_squares``'s implicit-function
    gradients would differentiate it; the refinement gives its own,
    ``jaxcal.refinement._solve.at_optimum``).
    The descent is queried at every step with the last accepted point's information (for
    ``optimistix.DampedNewtonDescent``, which only stores it, the same as querying it on
    acceptance).
    """

    rtol: float
    atol: float
    gauss_newton: Callable = eqx.field(static=True)
    search: optx.AbstractSearch
    descent: optx.AbstractDescent
    norm: Callable = optx.rms_norm
    residual_rows: Callable | None = eqx.field(static=True, default=None)

    def _residual_norm(self, x, args):
        """RMS of ``x`` over the rows ``residual_rows(args)`` marks (all rows by default):
        rows of weight 0 (padding) change neither it nor the termination."""
        if self.residual_rows is None:
            return self.norm(x)
        rows = self.residual_rows(args).astype(x.dtype)
        count = jnp.maximum(pairwise_sum(rows) * (x.size // x.shape[0]), 1.0)
        squares = rows[:, None] * x.reshape(x.shape[0], -1) ** 2
        return jnp.sqrt(pairwise_sum(squares, None) / count)

    def _f_info(self, y, args):
        r, N, g = self.gauss_newton(y, args)
        hessian = lx.MatrixLinearOperator(N, lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessian(0.5 * pairwise_sum(r * r, None), g, hessian), r

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if aux_struct is not None:
            raise ValueError("NormalEquationsLevenbergMarquardt takes no auxiliary output")
        f_info_struct, r_struct = eqx.filter_eval_shape(self._f_info, y, args)
        f_info = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), f_info_struct)
        return _NormalEquationsState(
            first_step=jnp.array(True),
            y_eval=y,
            search_state=self.search.init(y, f_info_struct),
            f_info=f_info,
            residual=jnp.zeros(r_struct.shape, r_struct.dtype),
            descent_state=self.descent.init(y, f_info_struct),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state, tags):
        f_eval_info, r_eval = self._f_info(state.y_eval, args)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, f_eval_info, state.search_state
        )
        # optimistix's Cauchy termination, on an accepted step.
        y_diff, r_diff = state.y_eval - y, r_eval - state.residual
        y_scale = self.atol + self.rtol * jnp.abs(state.y_eval)
        r_scale = self.atol + self.rtol * jnp.abs(r_eval)
        y_converged = self.norm(jnp.abs(y_diff) / y_scale) < 1
        converged = y_converged & (self._residual_norm(jnp.abs(r_diff) / r_scale, args) < 1)
        if y.dtype != jnp.float64:
            # Below float64 the test on r cannot pass near the optimum (whitened residuals
            # carry a round-off of ~eps / sigma): a step below the tolerance on y whose
            # predicted reduction is round-off ends the solve (docs/design-refinement.md).
            prev = state.f_info
            predicted = prev.grad @ y_diff + 0.5 * y_diff @ prev.hessian.mv(y_diff)
            tol = roundoff_tolerance(prev.f)
            stationary = ~state.first_step & y_converged & (predicted >= -tol)
            converged = converged | stationary
        keep = partial(jax.tree_util.tree_map, partial(jnp.where, accept))
        y = jnp.where(accept, state.y_eval, y)
        f_info = keep(f_eval_info, state.f_info)
        residual = jnp.where(accept, r_eval, state.residual)
        descent_state = self.descent.query(y, f_info, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(
            search_result == optx.RESULTS.successful, descent_result, search_result
        )
        new_state = _NormalEquationsState(
            first_step=jnp.array(False),
            y_eval=y + y_descent,
            search_state=search_state,
            f_info=f_info,
            residual=residual,
            descent_state=descent_state,
            terminate=accept & converged,
            result=result,
        )
        return y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


class StepLimit(optx.AbstractLeastSquaresSolver):
    """``solver`` that also stops after ``limit`` steps, ``limit`` a traced integer.

    ``optimistix.least_squares``'s ``max_steps`` is static: two step limits in one program
    meant two compiled loops. With this wrapper one loop (static ``max_steps``, the larger
    limit) serves both. Stopping at the limit before ``solver`` terminates reports
    ``nonlinear_max_steps_reached``, as ``max_steps`` does; iterates and step counts are
    those of a solve with ``max_steps=limit``.
    """

    solver: optx.AbstractLeastSquaresSolver
    limit: jax.Array

    @property
    def rtol(self):
        return self.solver.rtol

    @property
    def atol(self):
        return self.solver.atol

    @property
    def norm(self):
        return self.solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        state = self.solver.init(fn, y, args, options, f_struct, aux_struct, tags)
        return state, jnp.zeros((), jnp.int32)

    def step(self, fn, y, args, options, state, tags):
        inner, count = state
        y, inner, aux = self.solver.step(fn, y, args, options, inner, tags)
        return y, (inner, count + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        inner, count = state
        done, result = self.solver.terminate(fn, y, args, options, inner, tags)
        cut = ~done & (count >= self.limit) & (result == optx.RESULTS.successful)
        result = optx.RESULTS.where(cut, optx.RESULTS.nonlinear_max_steps_reached, result)
        return done | cut, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state[0], tags, result)


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def dense_jacobian(fn, jacobian=None):
    """``fn(y, args)`` whose JVP in ``y`` is a product with its Jacobian, formed once.

    optimistix linearises the residual at every step and lineax's ``Normal(Cholesky())``
    then materialises ``J^T J`` by pushing each of the 12 basis vectors through the
    linearised residual and its transpose. With this wrapper the linearisation computes
    ``J = jacfwd(fn)(y, args)`` once and the linearised map is ``J dy``: the same numbers
    (a JVP is linear), one small matmul per basis vector. Tangents of ``args`` (the
    implicit-function gradients with respect to the data) go through ``fn``'s own JVP;
    higher derivatives differentiate ``jacfwd(fn)``, so they stay exact. ``jacobian(y, args)
    -> (fn(y, args), J)`` replaces ``jacfwd`` by a cheaper exact form (higher derivatives
    then differentiate it, so it must be ``fn``'s Jacobian for every ``y`` and ``args``).
    """

    @jax.custom_jvp
    def wrapped(y, args):
        return fn(y, args)

    def with_primal(y, args):
        out = fn(y, args)
        return out, out

    def jvp(primals, tangents):
        y, args = primals
        dy, dargs = tangents
        if _is_zero(dy):
            out = fn(y, args)
            tangent = jnp.zeros_like(out)
        else:
            if jacobian is None:  # the primal rides along as jacfwd's aux: fn is traced once
                J, out = jax.jacfwd(with_primal, has_aux=True)(y, args)
            else:
                out, J = jacobian(y, args)
            tangent = J @ dy
        leaves = jax.tree_util.tree_leaves(dargs, is_leaf=_is_zero)
        if not all(_is_zero(t) for t in leaves):
            dargs = jax.tree_util.tree_map(
                lambda t, a: jnp.zeros_like(a) if _is_zero(t) else t, dargs, args, is_leaf=_is_zero
            )
            tangent = tangent + jax.jvp(lambda a: fn(y, a), (args,), (dargs,))[1]
        return out, tangent

    wrapped.defjvp(jvp, symbolic_zeros=True)
    return wrapped
