"""The fast paths of the paper-weighted refinement: the 25-residual form of E (Cholesky of
the pose-summed normal matrix; QR in float32), the closed-form Jacobian of the loop errors,
``exp(xi) - I`` without cancellation, the LM's dense linearisation, the trust region that
lets round-off steps pass (so that the LM stops at the optimum), and a vmapped calibrate
that once deadlocked XLA:CPU."""

import subprocess
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxcal
from jaxcal.geometry._se3 import se3_exp_minus_identity
from jaxcal.linear._solution import translation_scale
from jaxcal.refinement import _lm, _loop, _paper, _solve, _statistics

# The whitened log residuals with their closed-form linearisation, as optimistix's own LM
# needs them (the library's LM works on _log_gauss_newton instead).
_DENSE_LOG_RESIDUALS = _lm.dense_jacobian(_loop.residuals, _loop.log_residuals_and_jacobian)


def _problem(seed, n=7, noise=1e-2):
    p = jaxcal.simulate_problem(jax.random.key(seed), n)
    X, Z = jaxcal.kronecker(p.A, p.B)
    return p.A, p.B, X, Z, p


@pytest.mark.parametrize(
    "omega",
    [
        [0.0, 0.0, 0.0],
        [1e-9, -2e-9, 3e-9],
        [3e-3, 1e-3, -2e-3],
        [0.3, -1.0, 0.2],
        [np.pi, 0.0, 0.0],
        [0.0, -np.pi / np.sqrt(2), np.pi / np.sqrt(2)],
    ],
)
def test_exp_minus_identity(omega):
    """``se3_exp_minus_identity(xi) = exp(xi) - I``, and for tiny ``xi`` its entries keep
    their relative precision (``exp(xi) - I`` formed from ``exp(xi)`` does not)."""
    xi = jnp.concatenate([jnp.asarray([0.4, -1.5, 2.0]), jnp.asarray(omega)])
    D = se3_exp_minus_identity(xi)
    np.testing.assert_allclose(D + jnp.eye(4), jaxcal.se3_exp(xi), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(D[3], 0.0)
    tiny = 1e-12 * xi
    D = se3_exp_minus_identity(tiny)
    # First order: [[hat(omega), rho], [0, 0]].
    first = jnp.zeros((4, 4)).at[:3, :3].set(jaxcal.hat(tiny[3:])).at[:3, 3].set(tiny[:3])
    np.testing.assert_allclose(D, first, rtol=1e-10, atol=1e-22)  # 2nd order: 1e-24
    g = jax.grad(lambda x: jnp.sum(se3_exp_minus_identity(x) ** 2))(xi)
    assert np.all(np.isfinite(g))


@pytest.mark.slow
@given(seed=st.integers(0, 2**31 - 1), robust=st.booleans())
@settings(max_examples=20, deadline=None)
def test_paper_system_reproduces_E(seed, robust):
    """``||R [x; z; 1]||^2`` equals the weighted sum of squares of ``A_i X - Z B_i`` for any
    ``X, Z`` (not only near the solution)."""
    A, B, _, _, _ = _problem(seed % 1000)
    kx, kz, kw = jax.random.split(jax.random.key(seed), 3)
    X = jaxcal.random_pose(kx, (), 100.0)
    Z = jaxcal.random_pose(kz, (), 1000.0)
    w = jax.random.uniform(kw, (A.shape[0],)) if robust else jnp.ones(A.shape[0])
    entry_w = jnp.where(jnp.arange(12) % 4 == 3, 3.0, 1.0)
    R = _paper.paper_system(A, B, entry_w, jnp.sqrt(w))
    v = jnp.concatenate([X[:3].reshape(12), Z[:3].reshape(12), jnp.ones(1)])
    D = (A @ X - Z @ B)[:, :3, :] * entry_w.reshape(1, 3, 4)
    expected = jnp.sum(w * jnp.sum(D**2, axis=(-2, -1)))
    # The documented ridge of the float64 Cholesky form: 1e-13 tr(M^T M) |v|^2.
    M = _paper.paper_matrix(A, B, entry_w, jnp.sqrt(w))
    expected += 1e-13 * jnp.sum(M**2) * jnp.sum(v**2)
    np.testing.assert_allclose(jnp.sum((R @ v) ** 2), expected, rtol=1e-11)
    np.testing.assert_array_equal(jnp.tril(R, -1), 0.0)
    # The Gram matrix summed pose by pose is M^T M.
    G = _paper.paper_gram(A, B, entry_w, jnp.sqrt(w))
    np.testing.assert_allclose(G, M.T @ M, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(G))))


def test_paper_system_float32_uses_qr():
    """float32 takes the QR factor of M (the Gram form would square its condition number):
    ``R^T R = M^T M`` to float32 precision."""
    A, B, X, Z, p = _problem(3)
    A32, B32 = A.astype(jnp.float32), B.astype(jnp.float32)
    entry_w = jnp.ones(12, jnp.float32)
    R = _paper.paper_system(A32, B32, entry_w, jnp.ones(A.shape[0], jnp.float32))
    assert R.dtype == jnp.float32
    M = _paper.paper_matrix(A, B, jnp.ones(12), jnp.ones(A.shape[0]))
    G = M.T @ M
    R64 = R.astype(jnp.float64)
    np.testing.assert_allclose(R64.T @ R64, G, atol=1e-5 * float(jnp.max(G)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_jacobian_matches_autodiff(seed):
    """The closed-form Jacobian of the entries of ``E_i - I`` equals ``jax.jacfwd``, at the
    linear solution and at a pose rotated by 180 degrees."""
    A, B, X, Z, _ = _problem(seed)
    flip = jaxcal.make_pose(jnp.diag(jnp.array([1.0, -1.0, -1.0])), jnp.zeros(3))
    for XX, ZZ in ((X, Z), (X @ flip, flip @ Z)):
        args = (A, B, XX, ZZ, jnp.ones(12), jnp.ones(A.shape[0]))
        J_auto = jax.jacfwd(lambda y, a=args: _loop.residuals(y, a))(jnp.zeros(12))
        J = _paper.paper_jacobian(A, B, XX, ZZ)
        np.testing.assert_allclose(J, J_auto, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(J))))


@pytest.mark.slow
@pytest.mark.parametrize("weighting", ["paper", "given"])
def test_roundoff_trust_region_stops_at_the_optimum(weighting):
    """At the optimum the LM terminates within a few steps instead of shrinking its trust
    region through dozens of round-off rejections, and reaches the minimum refined from the
    truth. ``"given"``: whitened residuals, whose loss is evaluated to ~eps / sigma relative
    (not eps), need the second case: steps below the solver's tolerance on ``y`` whose
    predicted reduction is round-off are accepted."""
    if weighting == "paper":
        p = jaxcal.simulate_batch(jax.random.key(99), 200, 20)
        kw = dict(weighting="paper")
        # Measured on a batch of 1000 such problems: 5-6 steps each (before: median 14, up
        # to 58).
        most_steps = 10
    else:
        p = jaxcal.simulate_batch(jax.random.key(0), 200, 10, condition="AB")
        kw = dict(weighting="given", rotation_sigma=0.005, translation_sigma=0.5)
        # One of these 200 problems takes 21 steps from the linear start in this vmapped
        # batch (6 alone): the bound covers it; the restart below is the round-off property.
        most_steps = 24
    X0, Z0 = jaxcal.kronecker(p.A, p.B)
    fn = jax.jit(jax.vmap(lambda *a: jaxcal.refine(*a, **kw, check=False)))
    r = fn(p.A, p.B, X0, Z0)
    r_truth = fn(p.A, p.B, p.X, p.Z)
    assert int(jnp.max(r.num_steps)) <= most_steps
    # The minimised quantity: the paper's E itself, or the whitened objective.
    field = "E" if weighting == "paper" else "objective"
    np.testing.assert_allclose(getattr(r, field), getattr(r_truth, field), rtol=1e-10)
    # Restarting at the optimum: one accepted round-off step, then the Cauchy termination
    # ("given" before the step-size case: up to 23 steps, a quarter of the problems > 3).
    again = fn(p.A, p.B, r.X, r.Z)
    assert int(jnp.max(again.num_steps)) <= 3
    np.testing.assert_allclose(getattr(again, field), getattr(r, field), rtol=1e-12)
    scale = float(jnp.max(jnp.abs(r.X[..., :3, 3])))
    np.testing.assert_allclose(again.X, r.X, rtol=0, atol=1e-9 * scale)


def _log_residual_cases(seed, smallest_weight):
    """``(y, args)`` of the whitened log residuals: a random whitening, pose weights from
    ``smallest_weight`` to 1, at the linear solution and with loop errors near 180 degrees,
    each at ``y`` = 0, of 1e-2 and of ~2 rad."""
    A, B, X, Z, _ = _problem(seed)
    n = A.shape[0]
    flip = jaxcal.make_pose(jnp.diag(jnp.array([1.0, -1.0, -1.0])), jnp.zeros(3))
    W = jax.random.normal(jax.random.key(seed), (n, 6, 6))
    sqrt_w = jnp.linspace(smallest_weight, 1.0, n)
    ys = [jnp.zeros(12), 1e-2 * jax.random.normal(jax.random.key(7), (12,))]
    ys.append(jnp.concatenate([jnp.ones(3), 1.2 * _unit(3), -jnp.ones(3), 1.9 * _unit(4)]))
    return [(y, (A, B, XX, Z, W, sqrt_w)) for XX in (X, X @ flip) for y in ys]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_log_jacobian_matches_autodiff(seed):
    """The closed-form Jacobian of the whitened ``log(E_i)`` residuals equals ``jax.jacfwd``
    at the linear solution, at loop errors near 180 degrees, at the truth (tiny errors)
    and away from the centre (``y`` of 1e-2 and of ~2 rad); at ``y = 0`` so does the form the
    statistics use (``_log_residuals_and_jacobian_at_start``)."""
    for y, args in _log_residual_cases(seed, smallest_weight=0.5):
        J_auto = jax.jacfwd(lambda y, a=args: _loop.residuals(y, a))(y)
        r, J = _loop.log_residuals_and_jacobian(y, args)
        np.testing.assert_array_equal(r, _loop.residuals(y, args))
        scale = float(jnp.max(jnp.abs(J_auto)))
        np.testing.assert_allclose(J, J_auto, rtol=0, atol=1e-13 * scale)
        if not jnp.any(y):
            r0, J0 = _loop.log_residuals_and_jacobian_at_start(args)
            np.testing.assert_allclose(r0, r, rtol=0, atol=1e-15 * float(jnp.max(jnp.abs(r))))
            np.testing.assert_allclose(J0, J_auto, rtol=0, atol=1e-13 * scale)


@pytest.mark.slow
def test_leave_one_out_under_a_traced_flag():
    """``linearised_statistics`` with a traced ``leave_one_out`` (``lax.cond``; a select
    under ``vmap``): the static flag's leave-one-out residuals where it is true, zeros where
    it is false, and the other statistics unchanged."""
    A, B, X, Z, _ = _problem(3, n=9)
    n = A.shape[0]
    W = jax.random.normal(jax.random.key(4), (n, 6, 6)) + 3.0 * jnp.eye(6)[None]
    w = jnp.linspace(0.0, 1.0, n)  # one pose of weight 0

    def stats(flag):
        return _statistics.linearised_statistics(A, B, X, Z, W, w, True, leave_one_out=flag)

    static = jax.jit(lambda: stats(True))()
    assert float(jnp.max(jnp.abs(static[3]))) > 0
    plain = jax.jit(stats)
    mapped = jax.jit(jax.vmap(stats))(jnp.asarray([True, False]))
    cases = [(plain(jnp.asarray(wanted)), wanted) for wanted in (True, False)]
    cases += [(jax.tree_util.tree_map(lambda x, i=i: x[i], mapped), i == 0) for i in (0, 1)]
    for out, wanted in cases:
        expected = (*static[:3], static[3] if wanted else jnp.zeros_like(static[3]), static[4])
        for got, ref in zip(out, expected, strict=True):
            scale = float(jnp.max(jnp.abs(ref))) if jnp.any(ref) else 1.0
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * scale)


@pytest.mark.slow
def test_log_residual_lm_on_rounded_rotations():
    """Pose files round rotations (tabb_ds1: 1e-6 off orthonormal). ``orthonormal_rotations``
    returns their polar factors (and leaves rotations alone); on the result the closed-form
    Jacobian is ``jax.jacfwd``'s, and the LM ends where the true gradient vanishes."""
    A, B, X, Z, _ = _problem(1, n=12)
    Ar, Br = jnp.round(A, 6), jnp.round(B, 6)
    Rr = np.asarray(Ar[:, :3, :3])
    assert np.abs(np.swapaxes(Rr, -1, -2) @ Rr - np.eye(3)).max() > 1e-7
    An, Bn = _loop.orthonormal_rotations(Ar), _loop.orthonormal_rotations(Br)
    U, _, Vt = np.linalg.svd(Rr)
    np.testing.assert_allclose(An[:, :3, :3], U @ Vt, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(An[:, :3, 3], Ar[:, :3, 3])
    np.testing.assert_allclose(_loop.orthonormal_rotations(A), A, rtol=0, atol=1e-15)
    n = A.shape[0]
    W = jax.random.normal(jax.random.key(2), (n, 6, 6)) + 3.0 * jnp.eye(6)[None]
    ones = jnp.ones(n)

    @jax.jit
    def jacobians(X, Z):
        args = (An, Bn, X, Z, W, ones)
        J = jax.jacfwd(lambda y: _loop.residuals(y, args))(jnp.zeros(12))
        return J, *_loop.log_residuals_and_jacobian(jnp.zeros(12), args)

    def gradient(X, Z):  # of the whitened sum of squares, by jacfwd (not the closed form)
        J, r, J_closed = jacobians(X, Z)
        np.testing.assert_allclose(J_closed, J, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(J))))
        return jnp.einsum("nik,ni->k", J, r)

    g0 = gradient(X, Z)
    Xr, Zr, _, result = jax.jit(partial(_solve.solve_round, max_steps=100))(An, Bn, X, Z, W, ones)
    assert result == optx.RESULTS.successful
    # The LM stops on its step and loss tolerances (1e-8), not on the gradient: measured
    # 4.9e-10 and 1.2e-8 of the start's gradient from two Kronecker starts 1e-13 apart (25
    # and 50 steps), 2.8e-10 from the truth; with the unprojected rotations (the Jacobian
    # then wrong by ~1e-6) it ends at 2.8e-5 from either start.
    assert float(jnp.max(jnp.abs(gradient(Xr, Zr)))) < 1e-7 * float(jnp.max(jnp.abs(g0)))


def _unit(seed):
    v = jax.random.normal(jax.random.key(seed), (3,))
    return v / jnp.linalg.norm(v)


@pytest.mark.slow
@pytest.mark.parametrize("residual", ["paper", "log", "log (jacfwd)"])
def test_dense_jacobian_matches_autodiff(residual):
    """``dense_jacobian`` changes how the LM's linearisation is computed, not its value:
    JVPs in ``y``, in the data and in both, the gradient and Hessian of the loss, and
    the Jacobian under ``vmap`` equal those of the plain residual."""
    A, B, X, Z, _ = _problem(4)
    n = A.shape[0]
    if residual == "paper":
        R = _paper.paper_system(A, B, jnp.ones(12), jnp.ones(n))
        v = jnp.concatenate([X[:3].reshape(12), Z[:3].reshape(12), jnp.ones(1)])
        fn, args = _paper.paper_residuals, (R, R @ v, X, Z)
        dense = _paper.dense_paper_residuals
    else:
        W = jnp.broadcast_to(jnp.eye(6), (n, 6, 6)) * 3.0
        fn, args = _loop.residuals, (A, B, X, Z, W, jnp.linspace(0.5, 1.0, n))
        # the LM's own (closed-form Jacobian), and jacfwd's
        dense = _DENSE_LOG_RESIDUALS if residual == "log" else _lm.dense_jacobian(fn)
    keys = iter(jax.random.split(jax.random.key(5), 20))
    y = 1e-2 * jax.random.normal(next(keys), (12,))
    dy = jax.random.normal(next(keys), (12,))
    dargs = jax.tree_util.tree_map(lambda a: jax.random.normal(next(keys), a.shape), args)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, args)
    for tangents in ((dy, zeros), (jnp.zeros(12), dargs), (dy, dargs)):
        out0, t0 = jax.jit(partial(jax.jvp, fn))((y, args), tangents)
        out1, t1 = jax.jit(partial(jax.jvp, dense))((y, args), tangents)
        np.testing.assert_allclose(out1, out0, rtol=0, atol=1e-14)
        np.testing.assert_allclose(t1, t0, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(t0))))

    def loss(f):
        return lambda y, a: 0.5 * jnp.sum(f(y, a) ** 2)

    g0 = jax.jit(jax.grad(loss(fn), (0, 1)))(y, args)
    g1 = jax.jit(jax.grad(loss(dense), (0, 1)))(y, args)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g0), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(b))))
    H0, H1 = jax.jit(jax.hessian(loss(fn)))(y, args), jax.jit(jax.hessian(loss(dense)))(y, args)
    np.testing.assert_allclose(H1, H0, rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(H0))))
    ys = y[None, :] + 1e-3 * jax.random.normal(next(keys), (3, 12))
    J0 = jax.jit(jax.vmap(jax.jacfwd(fn), (0, None)))(ys, args)
    J1 = jax.jit(jax.vmap(jax.jacfwd(dense), (0, None)))(ys, args)
    np.testing.assert_allclose(J1, J0, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(J0))))


_VMAPPED_CALIBRATE = """
import jax
jax.config.update("jax_enable_x64", True)
import jaxcal, numpy as np
p = jaxcal.simulate_batch(jax.random.key(0), 64, 5)
fn = jax.jit(lambda A, B: jaxcal.calibrate(A, B, weighting="paper", check=False, warn=False).E)
for _ in range(10):
    E = np.asarray(jax.block_until_ready(fn(p.A, p.B)))
print(bool(np.all(np.isfinite(E))))
"""


@pytest.mark.slow
def test_vmapped_paper_calibrate_does_not_hang():
    """SUBPROCESS with a hard timeout: a batched LAPACK Cholesky of the paper system, beside
    the initialiser's, deadlocked XLA:CPU on its first or second run of a vmapped
    ``calibrate(weighting="paper")``; the system's factor is now plain array operations."""
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _VMAPPED_CALIBRATE],
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("vmapped calibrate(weighting='paper') did not finish in 300 s (hang?)")
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.parametrize("limit", [1, 3, 100])
def test_traced_step_limit_equals_a_static_one(limit):
    """``_lm.StepLimit`` (a traced step limit inside a loop compiled for ``max_steps``): the
    same iterates and step count as ``max_steps=limit``, and ``nonlinear_max_steps_reached``
    when it cuts the solve short (``successful`` when the LM stopped first)."""
    A, B, X, Z, _ = _problem(4, n=9)
    n = A.shape[0]
    W = jnp.broadcast_to(jnp.eye(6), (n, 6, 6)) * 30.0
    ones = jnp.ones(n)
    static = jax.jit(partial(_solve.solve_round, max_steps=limit))(A, B, X, Z, W, ones)
    traced = jax.jit(partial(_solve.solve_round, max_steps=100))(
        A, B, X, Z, W, ones, limit=jnp.asarray(limit)
    )
    for a, b in zip(static[:2], traced[:2], strict=True):
        np.testing.assert_array_equal(a, b)
    assert int(static[2]) == int(traced[2]) and static[3] == traced[3]
    if limit < 100:
        assert int(traced[2]) == limit and traced[3] == optx.RESULTS.nonlinear_max_steps_reached
    else:
        assert int(traced[2]) < 100 and traced[3] == optx.RESULTS.successful


@pytest.mark.parametrize("seed", [0, 1])
def test_log_gauss_newton_equals_the_jacobians_normal_equations(seed):
    """``_log_gauss_newton``'s ``(r, J^T J, J^T r)`` from sums over poses equal those of the
    formed Jacobian, at the linear solution, at loop errors near 180 degrees and away from
    the centre, with per-pose weights (some 0)."""
    for y, args in _log_residual_cases(seed, smallest_weight=0.0):
        r, J = _loop.log_residuals_and_jacobian(y, args)
        J = J.reshape(-1, 12)
        r2, N, g = jax.jit(_loop.log_gauss_newton)(y, args)
        np.testing.assert_allclose(r2, r, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(r))))
        N_ref, g_ref = J.T @ J, J.T @ r.reshape(-1)
        np.testing.assert_allclose(N, N_ref, rtol=0, atol=1e-13 * float(jnp.max(N_ref)))
        g_scale = float(jnp.max(jnp.abs(g_ref)))
        np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-13 * g_scale)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_normal_equations_lm_follows_optimistix_lm(dtype):
    """``NormalEquationsLevenbergMarquardt`` (closed-form normal equations) takes the steps
    of ``optimistix.LevenbergMarquardt`` on the whitened log residuals: the same number of
    steps, status and end point to round-off, from the linear start and from a poor one
    (the LM with :class:`RoundoffTrustRegion`, the library's). float32: the end points to
    its tolerance, and at most as many steps (below float64 it also stops at a point
    stationary to working precision, where optimistix's test on the residual change can sit
    below the residuals' round-off)."""
    A, B, X, Z, _ = _problem(3, n=10)
    # translations in units of their size, as refine() normalises them
    s = float(translation_scale(A, B, jnp.ones(A.shape[0])))
    A, B, X, Z = (jnp.asarray(a.at[..., :3, 3].divide(s), dtype) for a in (A, B, X, Z))
    n = A.shape[0]
    W = (jnp.broadcast_to(jnp.eye(6), (n, 6, 6)) * 30.0).astype(dtype)
    sqrt_w = jnp.linspace(0.5, 1.0, n).astype(dtype)
    poor = X @ jaxcal.se3_exp(jnp.asarray([0.1, -0.2, 0.1, 0.3, 0.2, -0.1], dtype))
    rtol, atol = _solve.tolerances(dtype)

    @partial(jax.jit, static_argnums=(1,))
    def solve(args, closed_form):
        gauss_newton = _loop.log_gauss_newton if closed_form else None
        solver = _lm.levenberg_marquardt(rtol, atol, gauss_newton)
        y0 = jnp.zeros(12, dtype)
        sol = optx.least_squares(
            _DENSE_LOG_RESIDUALS, solver, y0, args=args, max_steps=100, throw=False
        )
        return sol.value, sol.stats["num_steps"], sol.result

    for X0 in (X, poor):
        args = (A, B, X0, Z, W, sqrt_w)
        y_a, steps_a, result_a = solve(args, False)
        y_b, steps_b, result_b = solve(args, True)
        assert result_a == result_b == optx.RESULTS.successful
        if dtype == jnp.float64:
            assert int(steps_a) == int(steps_b)
        else:
            print(f"\nfloat32 steps: optimistix {int(steps_a)}, closed form {int(steps_b)}")
            assert int(steps_b) <= int(steps_a)
        tol = 1e-12 if dtype == jnp.float64 else 2e-5
        scale = 1 + float(jnp.max(jnp.abs(y_a)))
        np.testing.assert_allclose(y_b, y_a, rtol=0, atol=tol * scale)
