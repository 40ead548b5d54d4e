"""The four linear solvers: exact recovery, special rotations, transformations, gradients.

Every solver is called through ``jax.jit`` (compiled once per shape) except where the
eager, validating path is the point of the test.
"""

from functools import cache, partial

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings

import jaxcal
from helpers import (
    JIT,
    METHOD_NAMES,
    SOLVERS,
    Problem,
    loop_difference,
    nasty_cases,
    perturb,
    pose_residuals,
    random_problem,
    rotation_angle_np,
    solution_errors,
    stack_problems,
    total_error,
)

# Inside differentiated functions the inputs are perturbed off the exact data (and traced).
UNCHECKED = {name: partial(f, check=False) for name, f in SOLVERS.items()}

#: Zhuang fixes w(q_Z) = 1, which excludes R_Z by 180 degrees (documented); noise-free
#: sweeps drop problems whose R_Z is within this margin (radians) of 180 degrees.
ZHUANG_MARGIN = 1e-3

SWEEP_BATCH = 2000
N_GRAD = 5  # poses per problem of the nasty cases and the gradient tests
ROT_TOL = 1e-9  # rad
TRANS_TOL = 1e-7  # relative


def scale_translations(T, s):
    T = np.array(T)
    T[..., :3, 3] *= s
    return T


def zhuang_ok(Z) -> np.ndarray:
    return rotation_angle_np(np.asarray(Z)[..., :3, :3]) < np.pi - ZHUANG_MARGIN


def assert_recovered(name, sol, prob, mask=None, rot_tol=ROT_TOL, trans_tol=TRANS_TOL, scale=1.0):
    X, Z = np.asarray(sol.X), np.asarray(sol.Z)
    if mask is not None:
        X, Z, prob = X[mask], Z[mask], Problem(*(np.asarray(v)[mask] for v in prob))
    assert np.isfinite(X).all() and np.isfinite(Z).all(), f"{name}: non-finite output"
    errs = solution_errors(X, Z, prob.X, prob.Z, scale)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    assert worst["rot_X"] < rot_tol and worst["rot_Z"] < rot_tol, f"{name}: {worst}"
    assert worst["trans_X"] < trans_tol and worst["trans_Z"] < trans_tol, f"{name}: {worst}"
    return worst


NASTY = nasty_cases()
NASTY_NAMES = list(NASTY)
NASTY_BATCH = stack_problems([p for p, _ in NASTY.values()])
NASTY_Z180 = np.array([z180 for _, z180 in NASTY.values()])
N_NASTY = len(NASTY_NAMES)


@cache
def sweep_problem(n: int) -> Problem:
    """``SWEEP_BATCH`` noise-free problems; for ``n = 5`` the first ones are the nasty cases.

    (Sharing one array shape keeps the number of XLA compilations, which dominate the
    suite's run time, down.)
    """
    prob = random_problem(1000 + n, (SWEEP_BATCH,), n)
    if n == N_GRAD:
        prob = Problem(
            *(np.concatenate([a, b[N_NASTY:]]) for a, b in zip(NASTY_BATCH, prob, strict=True))
        )
    return prob


@cache
def sweep_solution(name: str, n: int):
    prob = sweep_problem(n)
    return JIT[name](prob.A, prob.B)


# ------------------------------------------------------------------------- noise-free recovery


@pytest.mark.parametrize("n", [3, 5, 10])
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_noise_free_sweep(name, n):
    """Thousands of Haar-random problems, one batched call: exact recovery in float64.

    Measured (float64), max over 2000 problems, rotation rad / relative translation:
    n=3 up to 6e-11 / 5e-10 (zhuang; the others 1e-12..6e-12 / 4e-11..1.3e-10), n=5 and
    n=10 below 1e-12 for all (zhuang ~8e-13, the others 1e-14 or better).
    """
    prob = sweep_problem(n)
    first = N_NASTY if n == N_GRAD else 0  # skip the nasty cases (tested below) in the stats
    angles = rotation_angle_np(np.concatenate([prob.X[first:, :3, :3], prob.Z[first:, :3, :3]]))
    assert angles.max() > np.pi - 0.02 and angles.min() < 0.3  # all of SO(3) is visited
    mask = np.ones(SWEEP_BATCH, bool)
    if name == "zhuang":
        mask = zhuang_ok(prob.Z)
        assert (~mask[first:]).mean() < 0.005  # removes a tiny fraction (expected 2 margin/pi)
    sol = sweep_solution(name, n)
    worst = assert_recovered(name, sol, prob, mask)
    print(f"\n{name} n={n}: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


@pytest.mark.parametrize("name", METHOD_NAMES)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-3.0, 3.0))
@settings(max_examples=10)
def test_noise_free_property(name, seed, log_scale):
    """Random single problems (5 poses) with translations from 1e-3 to 1e3 units."""
    prob = random_problem(seed, (), 5)
    s = 10.0**log_scale
    prob = Problem(*(scale_translations(T, s) for T in prob))  # still A X = Z B
    if name == "zhuang":
        assume(bool(zhuang_ok(prob.Z)))
    assert_recovered(name, JIT[name](prob.A, prob.B), prob, scale=s)


# ------------------------------------------------------------------------- special rotations


def test_nasty_cases_are_special():
    """The cases are what they claim: exact identities and exact 180-degree rotations."""
    for name, (p, z180) in NASTY.items():
        aX = rotation_angle_np(p.X[:3, :3])
        aZ = rotation_angle_np(p.Z[:3, :3])
        if "X_180" in name or "XZ_180" in name:
            assert aX == pytest.approx(np.pi, abs=1e-15), name
        if z180:
            assert aZ == pytest.approx(np.pi, abs=1e-15), name
        if name.startswith("X=I") or name.startswith("X=Z=I"):
            assert aX == 0.0
        if name == "A_180":
            np.testing.assert_allclose(rotation_angle_np(p.A[:, :3, :3]), np.pi, atol=1e-15)
        if name.startswith("relative_180"):
            RA = np.asarray(p.A[:, :3, :3])
            for i, j in [(0, 1), (1, 2), (0, 3), (3, 4)]:
                assert rotation_angle_np(RA[i].T @ RA[j]) == pytest.approx(np.pi, abs=1e-12)
        np.testing.assert_allclose(p.A @ p.X, p.Z @ p.B, atol=1e-14)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_nasty_cases(name):
    """Identities and exact 180-degree rotations (of X, Z, A_i, and between poses)."""
    sol = sweep_solution(name, N_GRAD)  # its first problems are the nasty cases
    keep = ~NASTY_Z180 if name == "zhuang" else np.ones(N_NASTY, bool)
    X, Z = np.asarray(sol.X)[:N_NASTY][keep], np.asarray(sol.Z)[:N_NASTY][keep]
    assert np.isfinite(X).all() and np.isfinite(Z).all()
    errs = solution_errors(X, Z, NASTY_BATCH.X[keep], NASTY_BATCH.Z[keep], 1.0)
    names = np.array(NASTY_NAMES)[keep]
    for k, tol in [
        ("rot_X", ROT_TOL),
        ("rot_Z", ROT_TOL),
        ("trans_X", TRANS_TOL),
        ("trans_Z", TRANS_TOL),
    ]:
        bad = names[errs[k] > tol]
        assert not len(bad), f"{name}: {k} above {tol} for {list(bad)}: {errs[k][errs[k] > tol]}"


# ------------------------------------------------------------------------- jit, vmap, dtype


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_jit_vmap_and_batch_dims(name):
    prob = random_problem(7, (2, 3), 5)
    flat = Problem(*(T.reshape(6, *T.shape[2:]) for T in prob))
    batched = JIT[name](prob.A, prob.B)  # (2, 3, n, 4, 4) -> (2, 3, 4, 4)
    assert batched.X.shape == (2, 3, 4, 4) and batched.Z.shape == (2, 3, 4, 4)
    vmapped = jax.jit(jax.vmap(SOLVERS[name]))(flat.A, flat.B)
    singles = [JIT[name](flat.A[i], flat.B[i]) for i in range(6)]
    # the solution unpacks as X, Z
    X, Z = singles[0]
    assert X is singles[0].X and Z is singles[0].Z
    results = {
        "batched": (np.asarray(batched.X).reshape(6, 4, 4), np.asarray(batched.Z).reshape(6, 4, 4)),
        "vmapped": (np.asarray(vmapped.X), np.asarray(vmapped.Z)),
        "singles": (np.stack([s.X for s in singles]), np.stack([s.Z for s in singles])),
    }
    for label, (X, Z) in results.items():
        np.testing.assert_allclose(X, flat.X, atol=1e-12, err_msg=label)
        np.testing.assert_allclose(Z, flat.Z, atol=1e-12, err_msg=label)
        np.testing.assert_allclose(X, results["singles"][0], atol=1e-13, err_msg=label)
        np.testing.assert_allclose(Z, results["singles"][1], atol=1e-13, err_msg=label)


def test_map_in_chunks_pads_to_equal_chunks():
    """15 problems in chunks of at most 4: 4 chunks of 4 (one padded copy), reshaped back."""
    from jaxcal.linear._batching import map_in_chunks

    x = jnp.arange(3 * 5 * 2, dtype=jnp.float64).reshape(3, 5, 2)
    seen = []

    def fn(v, u):
        seen.append(v.shape)
        return {"sum": jnp.sum(v, axis=-1), "twice": 2.0 * u}

    out = map_in_chunks(fn, (3, 5), x, x[..., 0], chunk=4)
    assert seen == [(4, 2)]  # traced once, on one chunk
    np.testing.assert_array_equal(out["sum"], np.sum(np.asarray(x), axis=-1))
    np.testing.assert_array_equal(out["twice"], 2.0 * np.asarray(x[..., 0]))
    whole = map_in_chunks(fn, (3, 5), x, x[..., 0], chunk=15)  # one chunk: fn on the batch
    assert seen[-1] == (3, 5, 2) and whole["sum"].shape == (3, 5)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_large_batches_in_chunks(name):
    """A batch of 2 x 700 noisy problems (n = 5: chunks of 512 on CPU, so 3 chunks of 467
    with one padded copy) equals the solver vmapped over single problems (never chunked)."""
    from jaxcal.linear._batching import chunk_size

    prob = random_problem(11, (2, 700), 5)
    A = perturb(12, prob.A, 0.01, 0.01)
    assert chunk_size(5) < 1400
    chunked = JIT[name](A, prob.B)
    single = jax.jit(jax.vmap(jax.vmap(UNCHECKED[name])))(A, prob.B)
    for T, ref in ((chunked.X, single.X), (chunked.Z, single.Z)):
        assert T.shape == (2, 700, 4, 4)
        np.testing.assert_allclose(T, ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_float32(name):
    """float32 in, float32 out, accurate to float32 round-off amplified by conditioning.

    Measured on 1000 random 5-pose problems (max rotation rad / max relative translation,
    over X and Z): dual_quaternion 7.5e-6 / 2.9e-5, kronecker 7e-7 / 3.6e-6,
    shah 4.2e-6 / 1.5e-5, zhuang 2.6e-4 / 4.3e-4 (R_Z near, but beyond the 1e-3 rad margin
    of, 180 degrees: its conditioning degrades there).
    """
    prob = sweep_problem(5)
    prob = Problem(*(T[:1000] for T in prob))
    sol = JIT[name](prob.A.astype(np.float32), prob.B.astype(np.float32))
    assert sol.X.dtype == jnp.float32 and sol.Z.dtype == jnp.float32
    mask = zhuang_ok(prob.Z) if name == "zhuang" else None
    worst = assert_recovered(name, sol, prob, mask, rot_tol=1e-3, trans_tol=1e-3)
    print(f"\n{name} float32: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


@pytest.mark.parametrize("n", [3, 4])
def test_kronecker_float32_few_poses(n):
    """float32 Kronecker with 3 and 4 poses of the paper's distribution, noise-free.

    Normal equations square the condition numbers (eq. (19)'s rows: up to 7e4 at n = 3;
    the translations' rows: 8e2), which in float32 lost every digit on ~1% of such problems:
    rotation errors up to 1 rad, ``t_X`` off by 38% (with the Kronecker rounding ridge always
    on, n = 4 reached 0.5 rad); float32 solves both by QR. Measured on these 1000 problems
    (max over X and Z, rotation rad / translation relative to max(|t|, 100 mm)):
    n = 3 1.0e-5 / 1.8e-3, n = 4 1.3e-6 / 3.7e-5.
    """
    prob = jaxcal.simulate_batch(jax.random.key(5), 1000, n, noise=jaxcal.NO_NOISE)
    sol = JIT["kronecker"](prob.A.astype(jnp.float32), prob.B.astype(jnp.float32))
    assert sol.X.dtype == jnp.float32
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z, scale=100.0)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-4, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-2, worst


@pytest.mark.parametrize("n", [3, 4])
def test_zhuang_float64_few_poses(n):
    """Zhuang in float64 with 3 and 4 poses of the paper's distribution, noise-free, ``R_Z``
    away from 180 degrees: its normal equations' first ridge of 1e-10 left rotation errors up
    to 7.1e-5 rad (n = 3) and 4.2e-5 (n = 4); the ridge ladder tries 16 eps first. Measured on
    these 1000 problems: 2.4e-10 and 1.7e-10."""
    prob = jaxcal.simulate_batch(jax.random.key(5), 1000, n, noise=jaxcal.NO_NOISE)
    sol = JIT["zhuang"](prob.A, prob.B)
    mask = zhuang_ok(prob.Z)
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z, scale=100.0)
    worst = {k: float(np.max(v[mask])) for k, v in errs.items()}
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-8, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-7, worst


def test_kronecker_float64_few_poses():
    """Kronecker in float64 with 3 poses of the paper's distribution, noise-free. These 1000
    problems hold one whose rotations nearly share an axis (lambda_min of the translations'
    normal matrix 3e-7 W): the 6 x 6 inverse's ridge of 1e-10 W, always on, biased the
    9 x 9 Schur complement there, leaving the rotations 1.1e-3 rad off and t_X 2.7 times its
    length; with 16 eps W where that matrix is not singular, measured 6.7e-9 rad and 1.6e-5
    relative (the normal equations' squared condition number, 3e11)."""
    prob = jaxcal.simulate_batch(jax.random.key(3), 1000, 3, noise=jaxcal.NO_NOISE)
    sol = JIT["kronecker"](prob.A, prob.B)
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    print(worst)
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-7, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-3, worst


def _degenerate_batch(per_case=4, n=8):
    """Noise-free problems whose poses do not determine ``X, Z``: rotations about one axis,
    one rotation with pure translations, and ``n`` identical poses (``per_case`` each)."""
    k = jax.random.split(jax.random.key(11), 6)
    T = 3 * per_case
    axis = jax.random.normal(k[0], (per_case, 1, 3))
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    angles = jax.random.uniform(k[1], (per_case, n, 1), minval=-1.5, maxval=1.5)
    R0 = jaxcal.random_rotation(k[2], (per_case, 1))
    t = 300.0 * jax.random.normal(k[3], (per_case, n, 3))
    one_rotation = jnp.broadcast_to(R0, (per_case, n, 3, 3))
    R = jnp.concatenate([R0 @ jaxcal.so3_exp(angles * axis), one_rotation, one_rotation])
    t = jnp.concatenate([t, t, jnp.broadcast_to(t[:, :1], t.shape)])
    A = jaxcal.make_pose(R, t)
    X = jaxcal.random_pose(k[4], (T,), 100.0, jnp.float64)
    Z = jaxcal.random_pose(k[5], (T,), 1000.0, jnp.float64)
    return A, jaxcal.se3_inverse(Z)[:, None] @ A @ X[:, None]


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_degenerate_poses_give_finite_values_and_gradients(name, dtype):
    """Degenerate poses (which ``calibrate`` reports) give finite estimates and gradients.

    In float32 the normal equations' ridge of 1e-10 was lost to round-off: the Kronecker,
    Shah and Zhuang solves returned NaN for most such problems (one axis: 148-212 of 300,
    pure translations: up to 294 of 300), and the Kronecker solve also in float64 for
    identical poses (265 of 300), where the rounding of its Schur complement exceeded the
    ridge.
    """
    A, B = (T.astype(dtype) for T in _degenerate_batch())
    sol = JIT[name](A, B)
    for T in (sol.X, sol.Z):
        assert T.dtype == dtype and np.all(np.isfinite(np.asarray(T)))
        R = np.asarray(T[..., :3, :3], np.float64)
        np.testing.assert_allclose(
            R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5
        )

    def f(A, B):
        X, Z = UNCHECKED[name](A, B)
        return jnp.sum(X) + jnp.sum(Z)

    grads = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))(A, B)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_array_cholesky_against_numpy():
    """``upper_cholesky`` and ``cholesky_solve`` (the LAPACK-free factorisation of the fused
    LM loop) against numpy on a 12 x 12 SPD matrix of condition ~1e6; NaN, as LAPACK's,
    for an indefinite one."""
    from jaxcal.geometry._linalg import cholesky_solve, upper_cholesky

    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    N = (Q * np.logspace(0, 6, 12)) @ Q.T
    b = rng.normal(size=12)
    R = np.asarray(jax.jit(upper_cholesky)(jnp.asarray(N)))
    np.testing.assert_allclose(R, np.linalg.cholesky(N).T, rtol=0, atol=1e-12 * np.abs(R).max())
    x = np.asarray(jax.jit(cholesky_solve)(jnp.asarray(R), jnp.asarray(b)))
    expected = np.linalg.solve(N, b)
    assert np.abs(x - expected).max() < 1e-9 * np.abs(expected).max()
    assert np.isnan(np.asarray(upper_cholesky(jnp.asarray(N - 2.0 * np.eye(12))))).any()


def test_translation_pair_inverse():
    """The closed-form inverse of ``[[W I, -M], [-M^T, W I]] + delta I`` (the translations'
    normal matrix) against numpy: well posed and nearly singular with the ridge
    ``16 eps W``, singular (a single rotation) with ``RIDGE W``."""
    from jaxcal.geometry._linalg import RIDGE, translation_pair_inverse

    R = jaxcal.random_rotation(jax.random.key(5), (6,))
    w = jnp.linspace(0.5, 2.0, 6)
    W = jnp.sum(w)
    eps16 = 16.0 * np.finfo(np.float64).eps
    # Nearly singular: rotations about axes 1e-4 apart, lambda_min(N) = 1e-8 W.
    angles = jnp.linspace(0.3, 2.5, 6)[:, None]
    tilt = 1e-4 * jax.random.normal(jax.random.key(6), (6, 3))
    R_near = jaxcal.so3_exp(angles * (jnp.asarray([[0.0, 0.0, 1.0]]) + tilt))
    # Singular N: the ridged matrix has condition ~1 / RIDGE, so both inverses are exact only
    # to ~1e10 eps (measured 6e-7 of the largest entry apart). Nearly singular: condition
    # 1e8, numpy's inverse exact to ~2e-8 (measured 1.5e-9 apart; with the singular case's
    # ridge they would differ by 1e-2). Well posed: round-off.
    cases = (
        (jnp.sum(w[:, None, None] * R, axis=0), eps16, 1e-12),
        (jnp.sum(w[:, None, None] * R_near, axis=0), eps16, 1e-8),
        (W * R[0], RIDGE, 1e-4),
    )
    for M, ridge, tol in cases:
        N = np.block([[W * np.eye(3), -np.asarray(M)], [-np.asarray(M).T, W * np.eye(3)]])
        print(f"lambda_min(N) / W = {np.linalg.eigvalsh(N)[0] / float(W):.1e}")
        expected = np.linalg.inv(N + ridge * float(W) * np.eye(6))
        got = np.asarray(translation_pair_inverse(W, M))
        assert np.all(np.isfinite(got))
        err = np.abs(got - expected).max() / np.abs(expected).max()
        print(f"ridge {ridge:.1e}: {err:.1e} of the largest entry from numpy")
        assert err < tol


def test_translation_moments_from_pose_product():
    """The moments read from the poses' product ``sum w B (x) A`` (the Kronecker solver's
    path) equal the direct sums (Shah's and Zhuang's), weights included."""
    from jaxcal.linear._translation import pose_product, translation_moments

    prob = random_problem(21, (), 7)
    A, B = jnp.asarray(prob.A), jnp.asarray(prob.B)
    w = jnp.linspace(0.0, 2.0, 7)
    direct = translation_moments(A, B, w)
    via_product = translation_moments(A, B, w, pose_product(A, B, w))
    for name, a, b in zip(direct._fields, direct, via_product, strict=True):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=1e-13, atol=1e-11, err_msg=name
        )
    RA, tA, tB = np.asarray(A)[:, :3, :3], np.asarray(A)[:, :3, 3], np.asarray(B)[:, :3, 3]
    wn = np.asarray(w)
    np.testing.assert_allclose(np.asarray(direct.S_A), np.einsum("n,nij->ij", wn, RA), rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(direct.tB_RA), np.einsum("n,na,nce->ace", wn, tB, RA), rtol=1e-13, atol=1e-11
    )
    np.testing.assert_allclose(
        np.asarray(direct.RAt_tA), np.einsum("n,nce,nc->e", wn, RA, tA), rtol=1e-13, atol=1e-11
    )


# ------------------------------------------------------------------------- gradients


def _objective(name):
    """``f(eps, A, B, W1, W2) = sum(X W1) + sum(Z W2)`` for the solution of the perturbed
    problem ``A_i exp(eps_i)``, ``B_i exp(eps_(n+i))``."""

    def f(eps, A, B, W1, W2):
        Ap = A @ jaxcal.se3_exp(eps[:N_GRAD])
        Bp = B @ jaxcal.se3_exp(eps[N_GRAD:])
        X, Z = UNCHECKED[name](Ap, Bp)
        return jnp.sum(X * W1) + jnp.sum(Z * W2)

    return f


FD_STEP = 1e-6
N_DIRECTIONS = 3


@cache
def _value_and_grad(name):
    """Jitted, vmapped ``value_and_grad`` of the objective: one compilation per solver gives
    both the gradients (at eps = 0) and the finite differences (values at eps = +-h d)."""
    f = _objective(name)
    return jax.jit(jax.vmap(jax.value_and_grad(f), in_axes=(0, 0, 0, None, None)))


@cache
def gradient_problems():
    """Noise-free random problems, the nasty cases, and noisy problems, all with 5 poses."""
    clean = random_problem(11, (4,), N_GRAD)
    noisy = random_problem(12, (4,), N_GRAD)
    noisy = noisy._replace(A=perturb(13, noisy.A, 0.01, 0.01), B=perturb(14, noisy.B, 0.01, 0.01))
    A = np.concatenate([clean.A, NASTY_BATCH.A, noisy.A])
    B = np.concatenate([clean.B, NASTY_BATCH.B, noisy.B])
    labels = [f"clean{i}" for i in range(4)] + NASTY_NAMES + [f"noisy{i}" for i in range(4)]
    z180 = np.concatenate([np.zeros(4, bool), NASTY_Z180, np.zeros(4, bool)])
    return A, B, labels, z180


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_gradients_match_finite_differences(name):
    """d(sum X W1 + Z W2)/d(tangent perturbations of A_i, B_i) is finite and matches FD.

    On noise-free data (exactly zero singular values / eigenvalue gaps among unused
    eigenvectors), on every nasty case (identities, 180 degrees) and on noisy data.
    """
    A, B, labels, z180 = gradient_problems()
    rng = np.random.default_rng(15)
    W1, W2 = rng.normal(size=(2, 4, 4))
    D = rng.normal(size=(A.shape[0], N_DIRECTIONS, 2 * N_GRAD, 6))
    nb, k = A.shape[0], N_DIRECTIONS
    # per problem: eps = 0, then +h d_j and -h d_j for each direction
    eps = np.concatenate([np.zeros_like(D[:, :1]), FD_STEP * D, -FD_STEP * D], axis=1)
    rep = lambda T: np.repeat(T, 2 * k + 1, axis=0)
    values, grads = _value_and_grad(name)(eps.reshape(-1, 2 * N_GRAD, 6), rep(A), rep(B), W1, W2)
    values = np.asarray(values).reshape(nb, 2 * k + 1)
    g = np.asarray(grads).reshape(nb, 2 * k + 1, 2 * N_GRAD, 6)[:, 0]
    fd = (values[:, 1 : k + 1] - values[:, k + 1 :]) / (2 * FD_STEP)
    keep = ~z180 if name == "zhuang" else np.ones(len(labels), bool)
    finite = np.isfinite(g).all(axis=(1, 2))
    assert finite[keep].all(), f"{name}: non-finite gradient for {np.array(labels)[keep & ~finite]}"
    directional = np.einsum("bij,bkij->bk", g, np.asarray(D))
    scale = np.linalg.norm(g.reshape(len(labels), -1), axis=-1)[:, None]
    assert (scale[keep] > 0).all()  # a zero gradient would make the comparison vacuous
    err = np.abs(directional - fd) / np.maximum(np.abs(fd), 0.1 * scale)
    worst = err.max(axis=1)
    bad = [
        (lab, float(e))
        for lab, e, kept in zip(labels, worst, keep, strict=True)
        if kept and e > 1e-5
    ]
    assert not bad, f"{name}: gradient vs finite differences: {bad}"
    print(
        f"\n{name}: gradient vs central differences, worst relative error {worst[keep].max():.1e}"
    )


# ------------------------------------------------------------------------- unit equivariance


@cache
def noisy_problem():
    prob = sweep_problem(10)
    # 0.5 degree / 1% of the translation scale
    return prob._replace(
        A=perturb(21, prob.A, np.radians(0.5), 0.01), B=perturb(22, prob.B, np.radians(0.5), 0.01)
    )


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_unit_equivariance(name):
    """Translations x1000 (metres -> millimetres): same rotations, translations x1000."""
    prob = noisy_problem()
    s = 1000.0
    sol = JIT[name](prob.A, prob.B)
    sol_s = JIT[name](scale_translations(prob.A, s), scale_translations(prob.B, s))
    for T, Ts in ((sol.X, sol_s.X), (sol.Z, sol_s.Z)):
        T, Ts = np.asarray(T), np.asarray(Ts)
        np.testing.assert_allclose(Ts[..., :3, :3], T[..., :3, :3], atol=1e-12, rtol=0)
        rel = np.linalg.norm(Ts[..., :3, 3] / s - T[..., :3, 3], axis=-1) / np.linalg.norm(
            T[..., :3, 3], axis=-1
        )
        assert rel.max() < 1e-12, rel.max()


@pytest.mark.parametrize("weighted", [False, True])
def test_kronecker_solves_the_papers_tall_system(weighted):
    """The block-eliminated normal equations give the least-squares solution of eq. (19):
    the explicit 12n x 24 system (translations divided by the solver's scale, rows weighted
    by sqrt(w_i)) solved by numpy's lstsq, before the projection onto SO(3)."""
    from jaxcal.linear._kronecker import _unprojected_solution
    from jaxcal.linear._solution import translation_scale

    prob = noisy_problem()
    A, B = prob.A[0], prob.B[0]
    n = A.shape[0]
    w = jnp.linspace(0.5, 2.0, n) if weighted else jnp.ones(n)
    x, z, t, _ = jax.jit(_unprojected_solution)(A, B, w)
    s = float(translation_scale(A, B, w))
    An, Bn, wn = np.asarray(A), np.asarray(B), np.asarray(w)
    eye3, rows, rhs = np.eye(3), [], []
    for i in range(n):
        RA, tA, RB, tB = An[i, :3, :3], An[i, :3, 3] / s, Bn[i, :3, :3], Bn[i, :3, 3] / s
        rot = np.hstack([np.kron(eye3, RA), -np.kron(RB.T, eye3), np.zeros((9, 6))])
        tra = np.hstack([np.zeros((3, 9)), -np.kron(tB[None, :], eye3), RA, -eye3])
        rows += [np.sqrt(wn[i]) * rot, np.sqrt(wn[i]) * tra]
        rhs += [np.zeros(9), -np.sqrt(wn[i]) * tA]
    u, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    np.testing.assert_allclose(np.asarray(x), u[:9], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(z), u[9:18], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(t) / s, u[18:], rtol=0, atol=1e-12)


def test_dual_quaternion_gram_equals_the_stacked_systems_gram():
    """The Gram matrix from the dual quaternions' second moment equals ``sum_i w_i T_i^T T_i``
    of the stacked 8n x 16 system (numpy), on noisy data and at SO(3)'s special points."""
    from jaxcal.linear._dual_quaternion import dual_quaternion_gram, dual_quaternion_system

    prob = noisy_problem()
    cases = [(prob.A[0], prob.B[0])]
    cases += [(p.A, p.B) for p, _ in nasty_cases().values()]
    for A, B in cases:
        w = jnp.linspace(0.0, 2.0, A.shape[0])  # one pose of weight 0
        T = np.asarray(jax.jit(dual_quaternion_system)(A, B, w))
        expected = np.einsum("nji,n,njk->ik", T, np.asarray(w), T)
        G = np.asarray(jax.jit(dual_quaternion_gram)(A, B, w))
        scale = np.abs(expected).max()
        np.testing.assert_allclose(G, expected, rtol=0, atol=1e-14 * scale)


# ------------------------------------------------------------------------- residuals


def test_residuals_zero_on_exact_solutions(problem):
    A, B, X_true, Z_true = problem
    assert float(total_error(A, B, X_true, Z_true)) < 1e-26
    r = pose_residuals(A, B, X_true, Z_true)
    assert r.rotation_deg.shape == (5,) and r.translation.shape == (5,)
    assert float(np.max(r.rotation_deg)) < 1e-10 and float(np.max(r.translation)) < 1e-13
    D = np.asarray(loop_difference(A, B, X_true, Z_true))
    assert D.shape == (5, 4, 4) and np.abs(D).max() < 1e-14
    for name in METHOD_NAMES:
        X, Z = JIT[name](A, B)
        assert float(total_error(A, B, X, Z)) < 1e-24, name
        r = pose_residuals(A, B, X, Z)
        assert float(np.max(r.rotation_deg)) < 1e-9 and float(np.max(r.translation)) < 1e-12, name


def test_residuals_match_numpy():
    prob = noisy_problem()
    A, B = np.asarray(prob.A[:20]), np.asarray(prob.B[:20])
    X, Z = np.asarray(prob.X[:20]), np.asarray(prob.Z[:20])
    E = np.asarray(total_error(A, B, X, Z))
    res = pose_residuals(A, B, X, Z)
    res_rot, res_trans = np.asarray(res.rotation_deg), np.asarray(res.translation)
    assert res_rot.shape == (20, 10)
    for b in range(20):
        D = [A[b, i] @ X[b] - Z[b] @ B[b, i] for i in range(10)]
        np.testing.assert_allclose(E[b], sum(np.sum(d * d) for d in D), rtol=1e-12)
        for i in range(10):
            AX, ZB = A[b, i] @ X[b], Z[b] @ B[b, i]
            dR = AX[:3, :3].T @ ZB[:3, :3]
            ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            np.testing.assert_allclose(res_rot[b, i], ang, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(
                res_trans[b, i], np.linalg.norm(AX[:3, 3] - ZB[:3, 3]), rtol=1e-12
            )
    # and E splits into a rotation and a translation part
    RA, tA, RB, tB = A[..., :3, :3], A[..., :3, 3], B[..., :3, :3], B[..., :3, 3]
    RX, tX, RZ, tZ = X[:, None, :3, :3], X[:, None, :3, 3], Z[:, None, :3, :3], Z[:, None, :3, 3]
    rot = np.sum((RA @ RX - RZ @ RB) ** 2, axis=(-3, -2, -1))
    tr = np.sum(
        (
            np.einsum("bnij,bnj->bni", RA, np.broadcast_to(tX, tA.shape))
            + tA
            - np.einsum("bnij,bnj->bni", np.broadcast_to(RZ, RA.shape), tB)
            - tZ
        )
        ** 2,
        axis=(-2, -1),
    )
    np.testing.assert_allclose(E, rot + tr, rtol=1e-12)
