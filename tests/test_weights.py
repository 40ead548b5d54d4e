"""Per-pose weights (``weights=``) of the linear solvers, ``refine`` and ``calibrate``.

Weights multiply each pose's squared residuals. The properties that matter: a weight of 0
drops the pose exactly (the study pads problems to one ``n`` this way), an integer weight
``k`` is ``k`` copies of the pose, scaling all weights changes nothing, the solution is
differentiable in the weights, and bad weights get an error that names the pose.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxcal
from jaxcal import LINEAR_METHODS
from jaxcal.refinement._noise import trimmed_mean, weighted_median

N = 12


def _noisy(seed, n=N, batch=()):
    p = jaxcal.simulate_batch(jax.random.key(seed), int(np.prod(batch, dtype=int)) or 1, n)
    shape = (*batch, n, 4, 4)
    return p.A.reshape(shape), p.B.reshape(shape)


def _close(a, b, scale=1.0, tol=1e-9):
    """``|a - b| <= tol * max(scale, max|b|)`` entrywise: relative to the largest entry (a
    translation), which for 3 noisy poses can be far from the ~1000 mm truth."""
    b = np.asarray(b)
    bound = tol * max(scale, float(np.max(np.abs(b))))
    np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=bound)


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(LINEAR_METHODS))
@given(seed=st.integers(0, 2**16), keep=st.sampled_from([3, 7, N - 1]))
def test_zero_weight_drops_the_pose(method, seed, keep):
    """A pose of weight 0 is left out: the solve equals the solve of the poses kept (random
    subsets of the smallest, a middle and the largest size; each size compiles a solve)."""
    A, B = _noisy(seed)
    solve = LINEAR_METHODS[method]
    order = np.random.default_rng(seed).permutation(N)
    chosen = np.sort(order[:keep])
    w = np.zeros(N)
    w[chosen] = 1.0
    X1, Z1 = solve(A[chosen], B[chosen])
    X2, Z2 = solve(A, B, weights=jnp.asarray(w))
    # Relative to the largest translation: 1e-9, and 1e-7 for 3 poses, whose normal equations
    # can have a condition number of 1e9-1e10, so that two exact solves (of 3 poses, and of
    # 12 with 9 of weight 0) round apart by up to ~1e-7 (seed 612, keep 3: Kronecker's X
    # 3.3e-6 mm apart, 3.6e-8 relative; seed 1716, keep 3: Shah's Z 1.7e-11 relative).
    tol = 1e-7 if keep == 3 else 1e-9
    _close(X1, X2, 1e3, tol)
    _close(Z1, Z2, 1e3, tol)


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(LINEAR_METHODS))
def test_integer_weights_are_copies_and_scale_is_irrelevant(method):
    A, B = _noisy(3)
    solve = LINEAR_METHODS[method]
    w = jnp.ones(N).at[:4].set(2.0).at[7].set(3.0)
    Ad = jnp.concatenate([A, A[:4], A[7:8], A[7:8]])
    Bd = jnp.concatenate([B, B[:4], B[7:8], B[7:8]])
    X1, Z1 = solve(Ad, Bd)
    X2, Z2 = solve(A, B, weights=w)
    X3, Z3 = solve(A, B, weights=0.37 * w)
    for a, b in [(X1, X2), (Z1, Z2), (X2, X3), (Z2, Z3)]:
        _close(a, b, 1e3)
    # all-ones weights are the unweighted solver
    X4, Z4 = solve(A, B)
    X5, Z5 = solve(A, B, weights=jnp.ones(N))
    _close(X4, X5, 1e3, 1e-13)
    _close(Z4, Z5, 1e3, 1e-13)


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(LINEAR_METHODS))
def test_batched_weights_broadcast_and_vmap(method):
    A, B = _noisy(5, batch=(2, 3))
    solve = LINEAR_METHODS[method]
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.uniform(0.2, 2.0, (2, 3, N)) * (rng.uniform(size=(2, 3, N)) > 0.3))
    w = w.at[..., :3].set(1.0)
    X, Z = jax.jit(lambda A, B, w: solve(A, B, weights=w, check=False))(A, B, w)
    for i in range(2):
        for j in range(3):
            Xi, Zi = solve(A[i, j], B[i, j], weights=w[i, j])
            _close(X[i, j], Xi, 1e3, 1e-11)
            _close(Z[i, j], Zi, 1e3, 1e-11)
    # one (n,) weight vector broadcasts over the batch
    X1, _ = solve(A, B, weights=w[0, 0])
    _close(X1[1, 2], solve(A[1, 2], B[1, 2], weights=w[0, 0]).X, 1e3, 1e-11)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["kronecker", "dual_quaternion"])
def test_gradient_with_respect_to_weights(method):
    A, B = _noisy(9)
    solve = LINEAR_METHODS[method]
    probe = jnp.asarray(np.random.default_rng(1).normal(size=(2, 4, 4)))

    def f(w):
        X, Z = solve(A, B, weights=w, check=False)
        return jnp.sum(probe[0] * X) + jnp.sum(probe[1] * Z)

    w0 = jnp.linspace(0.5, 1.5, N)
    g = jax.grad(f)(w0)
    assert np.all(np.isfinite(g))
    # f ~ 1e3 (mm) carries ~1e-9 of solver round-off: a step of 1e-3 keeps both the
    # round-off and the truncation error of the central difference near 1e-8.
    h = 1e-3
    for i in (0, 5, N - 1):
        e = jnp.zeros(N).at[i].set(h)
        fd = (f(w0 + e) - f(w0 - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-6, atol=1e-7)


CALIBRATE_CASES = {
    "paper": dict(weighting="paper"),
    "auto, one frame": dict(noise_frame="X.source"),
    "auto, frame choice": dict(),
    "huber": dict(loss="huber", noise_frame="X.source"),
}


SLOW_CASES = ("huber", "auto, one frame", "paper")


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(case, marks=pytest.mark.slow) if case in SLOW_CASES else case
        for case in sorted(CALIBRATE_CASES)
    ],
)
def test_calibrate_with_zero_weights_is_calibrate_of_the_subset(case):
    kw = CALIBRATE_CASES[case]
    A, B = _noisy(17)
    n = 8  # the full and the kept problem both in the pose bucket of 8
    A, B = A[:n], B[:n]
    keep = np.array([0, 2, 3, 5, 6])
    w = np.zeros(n)
    w[keep] = 1.0
    sub = jaxcal.calibrate(A[keep], B[keep], **kw)
    full = jaxcal.calibrate(A, B, weights=jnp.asarray(2.5 * w), **kw)
    # The two paths round differently and the LM stops within ~1e-8 of the data scale (its
    # tolerance). The Huber case (reweighting rounds, whose last LM starts close and stops
    # early) differed by 2e-7 mm in X and 4e-9 relative in E, 1.0e-8 once jitted: E is not
    # the objective it minimises, so E moves to first order with X, to the LM's tolerance.
    # With one frame ("X.source") the LM stopped as early: 1.3e-6 mm in t_X (translations of
    # ~800 mm), 1.3e-8 relative in E.
    t = 3e-8 if case in ("huber", "auto, one frame") else 1e-9
    _close(sub.X, full.X, 1e3, t)
    _close(sub.Z, full.Z, 1e3, t)
    _close(full.E, 2.5 * sub.E, float(sub.E), t)  # E carries the weights as given
    cov_scale = float(jnp.max(jnp.abs(sub.covariance)))
    _close(sub.covariance, full.covariance, cov_scale, 10 * t)
    _close(sub.noise_std, full.noise_std, float(jnp.max(sub.noise_std)), t)
    _close(sub.X_translation_std, full.X_translation_std, 1.0, t)
    # rotations to 10 t rad (frame choice, jitted: measured 1.6e-8 deg = 3e-10 rad apart)
    _close(sub.rotation_residuals_deg, full.rotation_residuals_deg[keep], np.degrees(10.0), t)
    _close(sub.weights, full.weights[keep], 1.0, t)
    assert full.status == sub.status
    # the left-out poses still get their residuals
    out = np.setdiff1d(np.arange(n), keep)
    assert np.all(np.isfinite(full.translation_residuals[out]))


@pytest.mark.slow
def test_refine_weights_under_vmap_match_one_by_one():
    A, B = _noisy(21, batch=(3,))
    X0, Z0 = jaxcal.kronecker(A, B)
    w = jnp.ones((3, N)).at[0, :4].set(0.0).at[1, 5].set(4.0)
    ref = jax.jit(lambda *a: jaxcal.refine(*a[:4], weighting="paper", weights=a[4], check=False))(
        A, B, X0, Z0, w
    )
    for i in range(3):
        one = jaxcal.refine(A[i], B[i], X0[i], Z0[i], weighting="paper", weights=w[i])
        _close(ref.X[i], one.X, 1e3, 1e-9)
        _close(ref.E[i], one.E, float(one.E), 1e-9)


@given(
    x=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=15),
    data=st.data(),
)
@pytest.mark.slow
def test_weighted_median_with_zero_one_weights_is_the_median_of_the_selection(x, data):
    x = np.asarray(x)
    mask = np.asarray(data.draw(st.lists(st.booleans(), min_size=len(x), max_size=len(x))))
    if not mask.any():
        mask[0] = True
    got = weighted_median(jnp.asarray(x), jnp.asarray(mask, dtype=x.dtype))
    np.testing.assert_allclose(got, np.median(x[mask]), rtol=1e-12, atol=1e-12)


@pytest.mark.slow
@given(x=st.lists(st.floats(0.0, 10.0), min_size=3, max_size=15), data=st.data())
def test_trimmed_mean_leaves_out_gross_outliers_only(x, data):
    """The robust losses' frame score: the mean of the selected ``x_i`` up to 9x their
    median; a gross outlier changes nothing, a weight of 0 drops the entry."""
    x = np.asarray(x)
    mask = np.asarray(data.draw(st.lists(st.booleans(), min_size=len(x), max_size=len(x))))
    mask[0] = True
    sel = x[mask]
    expected = np.mean(sel[sel <= 9.0 * np.median(sel)])
    w = jnp.asarray(mask, dtype=x.dtype)
    got = trimmed_mean(jnp.asarray(x), w)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    if len(sel) >= 2 and np.median(sel) > 0:  # the outlier is no median of the augmented set
        xo, wo = jnp.append(jnp.asarray(x), 1e6), jnp.append(w, 1.0)
        aug = np.append(sel, 1e6)
        expected = np.mean(aug[aug <= 9.0 * np.median(aug)])
        assert expected <= sel.max()
        np.testing.assert_allclose(trimmed_mean(xo, wo), expected, rtol=1e-12)


def test_bad_weights_are_rejected_with_the_pose_named():
    A, B = _noisy(2)
    with pytest.raises(ValueError, match=r"weights\[4\] \(pose 4\).*finite and >= 0"):
        jaxcal.kronecker(A, B, weights=jnp.ones(N).at[4].set(-1.0))
    with pytest.raises(ValueError, match=r"weights\[7\] \(pose 7\)"):
        jaxcal.calibrate(A, B, weights=jnp.ones(N).at[7].set(jnp.nan))
    with pytest.raises(ValueError, match="only 2 poses have a positive weight"):
        jaxcal.shah(A, B, weights=jnp.zeros(N).at[:2].set(1.0))
    with pytest.raises(ValueError, match="one entry per pose"):
        jaxcal.zhuang(A, B, weights=jnp.ones(N - 1))
    Ab, Bb = _noisy(2, batch=(2,))
    with pytest.raises(ValueError, match=r"pose 3 of problem \(1,\)"):
        jaxcal.dual_quaternion(Ab, Bb, weights=jnp.ones((2, N)).at[1, 3].set(-2.0))
    with pytest.raises(ValueError, match=r"of problem \(0,\) have a positive weight"):
        jaxcal.refine(Ab, Bb, *jaxcal.kronecker(Ab, Bb), weights=jnp.zeros((2, N)))


@pytest.mark.slow
def test_poses_of_weight_zero_may_hold_nan():
    """A missing detection as a nan pose with weight 0: validated, solved and differentiated
    as if the pose were not there (inside jit too); its residual is nan, the status clean."""
    A, B = _noisy(31)
    keep = np.arange(N) != 4
    Bn = B.at[4].set(jnp.nan)
    An = A.at[4, 0, 0].set(jnp.inf)
    w = jnp.asarray(keep, dtype=A.dtype)
    with pytest.raises(ValueError, match=r"B\[4\] \(pose 4\) contains non-finite"):
        jaxcal.kronecker(A, Bn)
    for solve in LINEAR_METHODS.values():
        X1, Z1 = solve(A[keep], B[keep])
        X2, Z2 = solve(An, Bn, weights=w)
        X3, _ = jax.jit(lambda A, B, w, solve=solve: solve(A, B, weights=w, check=False))(An, Bn, w)
        _close(X1, X2, 1e3, 1e-10)
        _close(Z1, Z2, 1e3, 1e-10)
        _close(X1, X3, 1e3, 1e-10)
    sub = jaxcal.calibrate(A[keep], B[keep], weighting="paper")
    cal = jaxcal.calibrate(An, Bn, weights=w, weighting="paper")
    _close(sub.X, cal.X, 1e3, 1e-10)
    _close(sub.covariance, cal.covariance, float(jnp.max(jnp.abs(sub.covariance))), 1e-8)
    assert cal.status == jaxcal.RESULTS.successful
    assert np.isnan(cal.translation_residuals[4])
    assert np.all(np.isfinite(np.delete(np.asarray(cal.translation_residuals), 4)))
    assert int(jaxcal.pose_pairs_status(An, Bn)) != 0
    assert int(jaxcal.pose_pairs_status(An, Bn, weights=w)) == 0

    def f(A):
        X, Z = jaxcal.kronecker(A, Bn, weights=w, check=False)
        return jnp.sum(X[:3, 3]) + jnp.sum(Z[:3, :3])

    g = jax.grad(f)(An)
    assert np.all(np.isfinite(g)) and np.all(g[4] == 0)
