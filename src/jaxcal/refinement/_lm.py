"""optimistix's Levenberg--Marquardt with a trust region that lets round-off pass.

The classical trust region accepts a step when the actual reduction of the loss is at least
a fraction of the reduction its Gauss--Newton model predicts. At the optimum both are at the
level of the loss's round-off, their ratio is noise, and steps are rejected one after the
other (each shrinking the step size by 4) until the step is so small that an accepted one
meets the step-size termination: measured on the paper's setting (n = 20), E converged to
1e-14 relative within 4 steps, then 26 more steps were rejected. Under ``vmap`` every
problem runs until the slowest stops, so a few such problems set the cost of the batch.

:class:`RoundoffTrustRegion` additionally accepts a step (keeping the step size) when the
model predicts a reduction below :data:`ROUNDOFF` (in units of the dtype's epsilon) of the
loss and either the loss did not grow by more than that or the step is below the solver's
own termination tolerance on ``y`` (``|dy| < atol + rtol |y|``, RMS): the iterate is then
stationary to working precision, and the accepted step meets optimistix's Cauchy
termination at once (or one step later). The second case is for whitened residuals: their
loss is evaluated to about ``eps / sigma`` relative (``sigma`` the noise scale in the
problem's normalised units), not ``eps``. Measured (``weighting="given"``, n = 10, noise
1 mm / 0.3 deg): restarted at its own optimum, the LM rejected up to 21 steps in a row, each
raising the loss by ~1e-12 (~100 eps of it) and shrinking the step by 4, until the step was
1e-19; with the step-size case every restart stops after 2 steps, and from the linear start
the slowest of 200 problems took 10 steps instead of 28.

:class:`NormalEquationsLevenbergMarquardt` is the same Levenberg--Marquardt on residuals whose
Gauss--Newton normal equations have a closed form (the refinement's whitened ``log(E_i)``):
optimistix's LM linearises the residual at every step and lineax forms ``J^T J`` from it:
one LM step of one problem at n = 30 took 43.3 us that way, 20.1 us in closed form.
"""

from collections.abc import Callable
from functools import partial

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jax.scipy.linalg import cho_factor

from ..geometry._linalg import cholesky_solve, matvec, ridged_cholesky, upper_cholesky

#: Loss changes below this many epsilons of the loss count as round-off.
ROUNDOFF = 64.0


def roundoff_tolerance(f):
    """:data:`ROUNDOFF` epsilons of the loss ``f``: changes below it are round-off."""
    return ROUNDOFF * jnp.finfo(f.dtype).eps * jnp.abs(f)


def _dtype(y):
    return jnp.result_type(*jax.tree_util.tree_leaves(y))


class RoundoffTrustRegion(optx.ClassicalTrustRegion):
    """:class:`optimistix.ClassicalTrustRegion` that accepts steps that are round-off.

    Its step size also keeps the dtype of ``y``: optimistix's starts as ``jnp.array(1.0)``
    and is multiplied by array constants, float64 when x64 is enabled, which made the damped
    system of a float32 problem mixed-precision (lineax refused it). ``rtol``, ``atol``: the
    solver's termination tolerances on ``y`` (steps below them count as round-off when the
    model predicts no reduction; 0 turns that case off).
    """

    rtol: float = 0.0
    atol: float = 0.0

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda s: s.step_size, state, state.step_size.astype(_dtype(y)))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, new_state = super().step(
            first_step, y, y_eval, f_info, f_eval_info, state
        )
        step_size = step_size.astype(_dtype(y))
        f_min = f_info.as_min()
        tol = roundoff_tolerance(f_min)
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = self.predict_reduction(y_diff, f_info)
        noise = f_eval_info.as_min() - f_min <= tol
        if self.atol > 0 or self.rtol > 0:  # optimistix's Cauchy test on y
            scale = jax.tree_util.tree_map(lambda a: self.atol + self.rtol * jnp.abs(a), y_eval)
            relative = jax.tree_util.tree_map(lambda d, c: d / c, y_diff, scale)
            noise = noise | (optx.rms_norm(relative) < 1)
        stalled = noise & (predicted >= -tol) & ~accept
        step_size = jnp.where(stalled, state.step_size, step_size)
        new_state = eqx.tree_at(lambda s: s.step_size, new_state, step_size)
        return step_size, accept | stalled, result, new_state


class LadderCholesky(lx.Cholesky):
    """:class:`lineax.Cholesky` that, outside float64, factors with the smallest ridge of
    :func:`jaxcal._small_linalg.ridged_cholesky`'s ladder that succeeds.

    The damped normal matrix ``J^T J + lambda I`` of a degenerate problem (rotations about
    one axis) is singular up to ``lambda``, and once the trust region has grown ``lambda``
    falls below float32's round-off of ``J^T J``: the factorisation was NaN and the status
    read as a failed linear solve (on some CPUs; float32's rounding depends on the
    vectorisation). float64 keeps the plain factorisation, which leaves every well-posed
    step as it was: its LM meets the same NaN on that problem and stops with finite values,
    and ``calibrate`` reports the problem as degenerate (a flag reliable in float64 only).
    """

    def init(self, operator, options):
        if not lx.is_positive_semidefinite(operator):
            raise ValueError("LadderCholesky needs a positive semi-definite operator")
        return self.factor(operator.as_matrix())

    def factor(self, N):
        """The state of :meth:`init` for the matrix ``N``."""
        factor, lower = cho_factor(N) if N.dtype == jnp.float64 else ridged_cholesky(N)
        assert lower is False
        return factor, eqxi.Static(False)


class FusedCholesky(LadderCholesky):
    """:class:`LadderCholesky` whose float64 factorisation and solves are array operations
    (:func:`jaxcal._small_linalg.upper_cholesky`, :func:`~jaxcal._small_linalg.cholesky_solve`)
    instead of LAPACK custom calls (see :class:`FusedNormalCholesky`)."""

    def factor(self, N):
        if N.dtype == jnp.float64:
            return upper_cholesky(N), eqxi.Static(False)
        return super().factor(N)

    def compute(self, state, vector, options):
        factor, _ = state
        if factor.dtype != jnp.float64:
            return super().compute(state, vector, options)
        flat, unflatten = jfu.ravel_pytree(vector)
        return unflatten(cholesky_solve(factor, flat)), lx.RESULTS.successful, {}


class FusedNormalCholesky(lx.Normal):
    """``lineax.Normal(FusedCholesky())`` whose normal matrix ``M^T M`` (``M`` the damped
    ``[J; sqrt(lambda) I]``) is a multiply and a sum instead of a ``dot``.

    XLA:CPU compiles a while loop as one kernel (no per-operation dispatch) when it holds
    no custom call and no matrix product large enough for Eigen (measured with jax 0.10.2:
    ``(6, 6) x (6, 6)`` and batched ``(n, 6, 6) x (n, 6, 6)`` products qualify, ``(8, 8) x
    (8, 8)`` and ``(6n, 6) x (6, 6)`` do not) and its buffers are below the byte threshold
    :mod:`jaxcal._xla_workaround` sets. The LM's loop of one problem then qualifies, with
    :func:`dense_jacobian`'s ``fused`` form of ``J dy``. Under ``vmap`` these forms are
    slower than LAPACK and dots: vmapped programs keep :class:`LadderCholesky`.
    """

    inner_solver: lx.AbstractLinearSolver = FusedCholesky()

    def init(self, operator, options):
        if operator.out_size() < operator.in_size():
            raise ValueError("FusedNormalCholesky needs a tall operator (least squares)")
        lin_op = lx.materialise(operator)
        M = lin_op.as_matrix()
        inner_state = self.inner_solver.factor(jnp.sum(M[:, :, None] * M[:, None, :], axis=0))
        return inner_state, eqxi.Static(True), lx.conj(lin_op.transpose()), options


def levenberg_marquardt(
    rtol: float, atol: float, fused: bool = False, gauss_newton: Callable | None = None
) -> optx.AbstractLeastSquaresSolver:
    """``optimistix.LevenbergMarquardt`` (RMS norm, Cholesky of the normal equations:
    :class:`LadderCholesky`, or with ``fused`` :class:`FusedNormalCholesky`) with
    :class:`RoundoffTrustRegion` as its search; with ``gauss_newton`` the same on normal
    equations in closed form (:class:`NormalEquationsLevenbergMarquardt`; ``fused``: its
    factorisation in array operations, :class:`FusedCholesky`)."""
    search = RoundoffTrustRegion(rtol=rtol, atol=atol)
    if gauss_newton is not None:
        cholesky = FusedCholesky() if fused else LadderCholesky()
        descent = optx.DampedNewtonDescent(cholesky)
        return NormalEquationsLevenbergMarquardt(rtol, atol, gauss_newton, search, descent)
    linear_solver = FusedNormalCholesky() if fused else lx.Normal(LadderCholesky())
    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=linear_solver
    )
    return eqx.tree_at(lambda s: s.search, solver, search)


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

    ``gauss_newton(y, args) -> (r, N, g)``: the residual ``r = fn(y, args)``, ``N = J^T J``
    and ``g = J^T r`` (``J = dr/dy``). Each step evaluates it once at the trial point; the
    trust region (``search``, e.g. :class:`RoundoffTrustRegion`) predicts the reduction
    from the last accepted point's ``g . d + d^T N d / 2`` (the Gauss--Newton model, what
    optimistix's least-squares form ``(|J d + r|^2 - |r|^2) / 2`` computes), and the step is
    optimistix's damped Newton descent ``-(N + I / step_size)^-1 g``. Accepting, stopping
    (optimistix's Cauchy test on ``y`` and on the residual vector) and the step size follow
    ``optimistix.LevenbergMarquardt`` step for step; what changes is how ``J^T J`` is formed
    (and, below float64, a stationary point to working precision also stops it, see
    :meth:`step`).
    ``optimistix.LevenbergMarquardt`` linearises ``fn`` at every step and lineax
    materialises ``J`` by pushing the basis vectors through it before forming its Gram
    matrix; for the refinement's whitened log residuals, whose normal equations are sums of
    6 x 6 products over poses (``jaxcal._refine._log_gauss_newton``), one step at n = 30
    took 43.3 us that way and takes 20.1 us this way (one problem at a time, 500 problems).
    The steps never evaluate ``fn`` (``optimistix.least_squares``'s implicit-function
    gradients would differentiate it; the refinement gives its own,
    ``jaxcal._refine._at_optimum``).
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

    def _f_info(self, y, args):
        r, N, g = self.gauss_newton(y, args)
        hessian = lx.MatrixLinearOperator(N, lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessian(0.5 * jnp.sum(r * r), g, hessian), r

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
        converged = y_converged & (self.norm(jnp.abs(r_diff) / r_scale) < 1)
        if y.dtype != jnp.float64:
            # Below float64 the test on r cannot pass near the optimum: whitened residuals
            # carry a round-off of ~eps / sigma (sigma the noise scale in normalised units),
            # above rtol = 1e-4 for sigma < 1e-3 (float32, n = 20: 21 of 64 problems ran
            # to max_steps, 184 LM steps median against 24 in float64). There a step below
            # the tolerance on y whose predicted reduction is round-off (as in
            # RoundoffTrustRegion) ends the solve: the point is stationary to working
            # precision. float64 keeps optimistix's test (its r test sits far above
            # round-off).
            # The Gauss-Newton model's reduction, as the trust region predicts it.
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


def dense_jacobian(fn, jacobian=None, fused: bool = False):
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
    ``fused``: ``J dy`` as a multiply and a sum (lineax materialises the linearisation by
    pushing basis vectors through it, which makes ``J dy`` a product XLA:CPU gives to Eigen;
    see :class:`FusedNormalCholesky`).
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
            tangent = matvec(J, dy) if fused else J @ dy
        leaves = jax.tree_util.tree_leaves(dargs, is_leaf=_is_zero)
        if not all(_is_zero(t) for t in leaves):
            dargs = jax.tree_util.tree_map(
                lambda t, a: jnp.zeros_like(a) if _is_zero(t) else t, dargs, args, is_leaf=_is_zero
            )
            tangent = tangent + jax.jvp(lambda a: fn(y, a), (args,), (dargs,))[1]
        return out, tangent

    wrapped.defjvp(jvp, symbolic_zeros=True)
    return wrapped
