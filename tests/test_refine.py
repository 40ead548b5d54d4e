"""Levenberg-Marquardt refinement and ``calibrate``: accuracy, covariance honesty (NEES),
robust losses, degeneracy detection, jit/vmap and implicit-function-theorem gradients."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import helpers
import jaxcal


def _perturb(key, T, rotation_sigma, translation_sigma):
    """``T exp(xi)``, ``xi = (rho, omega)`` Gaussian (noise in T's source frame)."""
    kr, kt = jax.random.split(key)
    shape = T.shape[:-2]
    xi = jnp.concatenate(
        [
            translation_sigma * jax.random.normal(kt, (*shape, 3), dtype=T.dtype),
            rotation_sigma * jax.random.normal(kr, (*shape, 3), dtype=T.dtype),
        ],
        axis=-1,
    )
    return T @ jaxcal.se3_exp(xi)


def _problems(key, batch, n, rot_sigma, trans_sigma, side="B"):
    """Problems with mm-scale translations and Gaussian tangent noise on ``side``."""
    kx, kz, ka, kna, knb = jax.random.split(key, 5)
    X = jaxcal.random_pose(kx, (batch,), 100.0, jnp.float64)
    Z = jaxcal.random_pose(kz, (batch,), 1000.0, jnp.float64)
    A = jaxcal.random_pose(ka, (batch, n), 300.0, jnp.float64)
    B = jaxcal.se3_inverse(Z)[:, None] @ A @ X[:, None]
    An = _perturb(kna, A, rot_sigma, trans_sigma) if "A" in side else A
    Bn = _perturb(knb, B, rot_sigma, trans_sigma) if "B" in side else B
    return An, Bn, X, Z


def _tangent_errors(T_est, T_true):
    return jaxcal.se3_log(jaxcal.se3_inverse(T_est) @ T_true)


def _errors(T_est, T_true):
    """(rotation error in degrees, translation error), numpy.

    The angle uses ``||R1 - R2||_F = 2 sqrt(2) sin(theta / 2)``, accurate for tiny angles
    (``arccos`` of the trace is not: it loses half the digits near 0).
    """
    T_est, T_true = np.asarray(T_est), np.asarray(T_true)
    dR = np.linalg.norm(T_est[..., :3, :3] - T_true[..., :3, :3], axis=(-2, -1))
    angle = 2 * np.arcsin(np.clip(dR / (2 * np.sqrt(2)), 0, 1))
    return np.degrees(angle), np.linalg.norm(T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1)


@pytest.fixture(scope="module")
def noisy_batch():
    return _problems(jax.random.key(7), 64, 15, 0.005, 0.5, side="AB")


@pytest.mark.parametrize("weighting", ["paper", "auto"])
def test_noise_free_refinement_is_exact_and_finite(weighting):
    A, B, X, Z = _problems(jax.random.key(1), helpers.CATALOGUE_BATCH, 6, 0.0, 0.0)
    X0, Z0 = jaxcal.kronecker(A, B)
    r = jaxcal.refine(A, B, X0, Z0, weighting=weighting)
    er, et = _errors(r.X, X)
    assert (
        np.radians(er).max() < 1e-9
        and (et / np.linalg.norm(np.asarray(X)[:, :3, 3], axis=-1)).max() < 1e-7
    )
    er, et = _errors(r.Z, Z)
    assert (
        np.radians(er).max() < 1e-9
        and (et / np.linalg.norm(np.asarray(Z)[:, :3, 3], axis=-1)).max() < 1e-7
    )
    for leaf in jax.tree_util.tree_leaves(r):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert jnp.all(jnp.isfinite(leaf))


def test_default_refinement_reaches_one_optimum_from_every_start():
    """calibrate's default refinement (trimmed loss, scales estimated, frame chosen) of 24
    paper-protocol problems of 5 poses reaches the same noise frame and the same X, Z from
    the four linear starts and from the truth: the frame is chosen from fits that start at
    the Kronecker solution, and the chosen frame's second round takes its whitening from
    there (before, from some start every one of the
    24 ended more than 1e-8 deg or 1e-7 mm from the fit from the truth; ``calibrate`` from
    another start: :func:`test_calibrate_from_another_start_reaches_the_same_optimum`)."""
    p = jaxcal.simulate_batch(jax.random.key(21), 24, 5)
    fn = jax.jit(lambda A, B, X0, Z0: jaxcal.refine(A, B, X0, Z0, loss="trimmed", check=False))
    starts = [jaxcal.LINEAR_METHODS[m](p.A, p.B) for m in helpers.METHOD_NAMES]
    truth = fn(p.A, p.B, p.X, p.Z)
    for (X0, Z0), name in zip(starts, helpers.METHOD_NAMES, strict=True):
        r = fn(p.A, p.B, X0, Z0)
        np.testing.assert_array_equal(r.noise_frame, truth.noise_frame, err_msg=name)
        for T, T_truth in ((r.X, truth.X), (r.Z, truth.Z)):
            rot_deg, trans = _errors(T, T_truth)
            print(f"{name}: largest difference {rot_deg.max():.1e} deg, {trans.max():.1e} mm")
            assert rot_deg.max() < 1e-8 and trans.max() < 1e-7, name
    with pytest.raises(ValueError, match="frame_start must be a pair"):
        jaxcal.refine(p.A, p.B, p.X, p.Z, frame_start=(p.X,))


@pytest.mark.slow
def test_calibrate_from_another_start_reaches_the_same_optimum():
    """calibrate hands refine the frame choice's start (for ``"zhuang"``, a Kronecker solve
    of its own) instead of refine solving it again: the same fit as from the truth."""
    p = jaxcal.simulate_batch(jax.random.key(21), 24, 5)
    truth = jax.jit(lambda A, B, X0, Z0: jaxcal.refine(A, B, X0, Z0, loss="trimmed", check=False))(
        p.A, p.B, p.X, p.Z
    )
    cal = jaxcal.calibrate(p.A, p.B, method="zhuang")
    np.testing.assert_array_equal(cal.noise_frame, truth.noise_frame)
    for T, T_truth in ((cal.X, truth.X), (cal.Z, truth.Z)):
        rot_deg, trans = _errors(T, T_truth)
        assert rot_deg.max() < 1e-8 and trans.max() < 1e-7


@pytest.mark.slow
def test_same_minimum_from_linear_and_from_truth(noisy_batch):
    """The paper's E reaches the same minimum from every linear start and from the truth."""
    A, B, X, Z = noisy_batch
    ref_truth = jaxcal.refine(A, B, X, Z, weighting="paper")
    for method in ("dual_quaternion", "kronecker", "zhuang", "shah"):
        X0, Z0 = jaxcal.LINEAR_METHODS[method](A, B)
        r = jaxcal.refine(A, B, X0, Z0, weighting="paper")
        rel = np.abs(np.asarray(r.E) / np.asarray(ref_truth.E) - 1)
        assert np.mean(rel < 1e-9) >= 0.99, (method, np.sort(rel)[-3:])
        assert jnp.all(r.E <= jaxcal.total_error(A, B, X0, Z0) * (1 + 1e-12))


@pytest.mark.slow
def test_refined_is_more_accurate_than_linear(noisy_batch):
    """Refined (the default) vs linear (medians), Gaussian noise on both A and B.

    Measured on this batch: t_Z 1.04 mm (Kronecker 2.63, the best linear) and R_X 0.178 deg
    (Kronecker 0.181). With the frame chosen by the in-sample rotation misfit (before the
    leave-one-out criterion) t_Z was 3.06 mm, so the default was not asserted then.
    """
    A, B, X, Z = noisy_batch
    cal = jaxcal.calibrate(A, B)
    assert np.all(np.asarray(cal.status._value) == 0)
    t_ref = np.median(_errors(cal.Z, Z)[1])
    r_ref = np.median(_errors(cal.X, X)[0])
    for method in ("dual_quaternion", "kronecker", "zhuang", "shah"):
        X0, Z0 = jaxcal.LINEAR_METHODS[method](A, B)
        assert t_ref < np.median(_errors(Z0, Z)[1]), method
        assert r_ref <= 1.05 * np.median(_errors(X0, X)[0]), method


@pytest.mark.slow
@pytest.mark.parametrize(
    ("weighting", "loss"),
    [
        ("paper", "squared"),
        ("given", "squared"),
        ("auto", "squared"),
        ("auto", "cauchy"),
        ("auto", "huber"),
    ],
)
def test_gradient_matches_finite_differences(weighting, loss):
    """d(f(refined X, Z))/dA by optimistix's implicit adjoint vs central differences.

    ``paper`` and ``given`` fix the weights: the implicit-function derivative. ``auto`` and the
    robust losses differentiate through the reweighting rounds and the frame choice, whose
    first rounds stop after ``FRAME_CHOICE_STEPS`` LM steps (the implicit derivative there is
    the optimum's, which is all the next round's whitening sees). Measured on this problem,
    largest relative difference over the four entries: 4e-8 (``auto``) to 7e-7 (Cauchy) at
    ``eps = 1e-5``. Larger steps measure the finite difference's own truncation error, which
    the robust weights make large: at ``eps = 1e-3`` 4e-4 (``auto``), 2e-3 (Huber), 1e-2
    (Cauchy); an earlier version of this test took that for a 0.4% error of the derivative.
    """
    A, B, _, _ = _problems(jax.random.key(3), 1, 8, 0.003, 0.3, side="AB")
    A, B = A[0], B[0]
    X0, Z0 = jaxcal.kronecker(A, B)
    w1 = jax.random.normal(jax.random.key(4), (4, 4), jnp.float64)
    w2 = jax.random.normal(jax.random.key(5), (4, 4), jnp.float64)

    def f(xi):
        Ap = A @ jaxcal.se3_exp(xi)
        r = jaxcal.refine(
            Ap,
            B,
            X0,
            Z0,
            weighting=weighting,
            loss=loss,
            rotation_sigma=0.003,
            translation_sigma=0.3,
            check=False,
        )
        return jnp.sum(r.X * w1) + 1e-3 * jnp.sum(r.Z * w2)

    xi0 = jnp.zeros((8, 6), jnp.float64)
    value_and_grad = jax.jit(jax.value_and_grad(f))  # one compile for the values too
    g = value_and_grad(xi0)[1]
    assert jnp.all(jnp.isfinite(g))
    # The LM converges far below its step tolerance here (quadratically), so a small step
    # resolves the derivative; its round-off is ~1e-15 |f| / eps. But the two sides of a
    # difference can stop a few LM steps apart, at points ~1e-8 |f| apart (robust weights),
    # which at eps = 1e-5 is an error of ~1e-3 |f|: each entry is checked against the closer
    # of the differences at eps = 1e-5 and 1e-6 (step counts of a side depend on how XLA
    # rounds, so which one is clean varies with the compile options).
    for i, j in [(0, 0), (3, 4), (7, 2), (5, 5)]:
        fds = []
        for eps in (1e-5, 1e-6):
            e = xi0.at[i, j].set(eps)
            fds.append((value_and_grad(e)[0] - value_and_grad(-e)[0]) / (2 * eps))
        fd = min(fds, key=lambda d: abs(float(d - g[i, j])))
        np.testing.assert_allclose(g[i, j], fd, rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_gradient_finite_at_zero_noise():
    A, B, _, _ = _problems(jax.random.key(8), 1, 6, 0.0, 0.0)
    A, B = A[0], B[0]

    def f(A):
        c = jaxcal.calibrate(A, B, check=False, warn=False)
        return jnp.sum(c.X) + jnp.sum(c.Z) + jnp.sum(c.X_rotation_std_deg)

    g = jax.jit(jax.grad(f))(A)
    assert jnp.all(jnp.isfinite(g))


@pytest.mark.slow
@pytest.mark.parametrize("weighting", ["auto", "paper"])
def test_special_rotations_recovered_with_finite_gradients(weighting):
    """``calibrate`` at the special points of SO(3), noise-free, 5 poses: ``X``, ``Z`` or both
    the identity or 180-degree rotations, ``A_i`` rotations by 180 degrees, relative rotations
    of 180 degrees between poses (``helpers.nasty_cases``, the linear solvers' cases).

    Exact recovery, every field finite, a clean status, and a finite gradient of a function
    of ``(X, Z)`` with respect to tangent perturbations of the ``A_i``. For the paper's
    weighting it matches central differences; with ``"auto"`` the noise scales estimated
    from zero residuals are at their floor, and the weighting a perturbation induces depends
    on its direction, so the derivative there is finite but not a linear map to compare.
    """
    cases = helpers.nasty_cases()
    names = list(cases)
    batch = helpers.stack_problems([p for p, _ in cases.values()])
    A, B = jnp.asarray(batch.A), jnp.asarray(batch.B)
    n = A.shape[1]
    w1 = jax.random.normal(jax.random.key(31), (4, 4), jnp.float64)
    w2 = jax.random.normal(jax.random.key(32), (4, 4), jnp.float64)

    def f(xi, A, B):
        cal = jaxcal.calibrate(A @ jaxcal.se3_exp(xi), B, weighting=weighting, check=False)
        return jnp.sum(cal.X * w1) + jnp.sum(cal.Z * w2), cal

    xi0 = jnp.zeros((len(names), n, 6), jnp.float64)
    value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(f, has_aux=True)))
    (_, cal), g = value_and_grad(xi0, A, B)
    er_x, et_x = _errors(cal.X, batch.X)
    er_z, et_z = _errors(cal.Z, batch.Z)
    # translation tolerance relative to each problem's data scale (its largest translation)
    t_all = np.concatenate([batch.A[..., :3, 3], batch.B[..., :3, 3]], axis=1)
    scale = np.maximum(np.linalg.norm(t_all, axis=-1).max(axis=1), 1.0)
    for i, name in enumerate(names):
        assert max(er_x[i], er_z[i]) < np.degrees(1e-9), (name, er_x[i], er_z[i])
        assert max(et_x[i], et_z[i]) < 1e-7 * scale[i], (name, et_x[i], et_z[i])
    for leaf in jax.tree_util.tree_leaves(cal):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.isfinite(np.asarray(leaf)).all()
    worst_t = float(max((et_x / scale).max(), (et_z / scale).max()))
    print(
        f"\n{weighting}: worst rotation {np.radians(max(er_x.max(), er_z.max())):.1e} rad, "
        f"translation {worst_t:.1e} of the data scale"
    )
    status = np.asarray(cal.status._value)
    assert np.all(status == 0), [(name, int(c)) for name, c in zip(names, status, strict=True)]
    g = np.asarray(g)
    bad = [name for name, gi in zip(names, g, strict=True) if not np.isfinite(gi).all()]
    assert not bad, f"non-finite gradient: {bad}"
    assert (np.abs(g).reshape(len(names), -1).max(axis=1) > 0).all()
    if weighting == "paper":
        d = jax.random.normal(jax.random.key(33), xi0.shape, jnp.float64)
        h = 1e-4
        # values at +-h d from the same compiled program (its gradients unused)
        values = [np.asarray(value_and_grad(s * h * d, A, B)[0][0]) for s in (1.0, -1.0)]
        fd = (values[0] - values[1]) / (2 * h)
        directional = np.einsum("bij,bij->b", g, np.asarray(d))
        rel = np.abs(directional - fd) / np.maximum(np.abs(fd), 1e-6)
        print(f"paper: gradient vs central differences, worst relative error {rel.max():.1e}")
        np.testing.assert_allclose(directional, fd, rtol=1e-4, atol=1e-6)


def _in_chunks(fn, A, B, size=100):
    """``fn`` over the batch in chunks of ``size`` (one compilation; bounded memory)."""
    parts = [fn(A[i : i + size], B[i : i + size]) for i in range(0, A.shape[0], size)]
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *parts)


def _mean_nees(cal, X, Z):
    """Mean over the batch of ``d^T Cov^-1 d`` for the 12-D tangent error ``d`` of (X, Z)."""
    d = jnp.concatenate([_tangent_errors(cal.X, X), _tangent_errors(cal.Z, Z)], axis=-1)
    return float(jnp.mean(jnp.einsum("bi,bij,bj->b", d, jnp.linalg.inv(cal.covariance), d)))


@pytest.mark.slow
def test_nees_given_noise_scales():
    """Covariance honesty: mean NEES over 500 trials within 20% of 12 (given sigmas)."""
    sr, st = 0.004, 0.4
    A, B, X, Z = _problems(jax.random.key(11), 500, 20, sr, st, side="B")
    fn = jax.jit(
        lambda A, B: jaxcal.calibrate(
            A, B, weighting="given", rotation_sigma=sr, translation_sigma=st, check=False
        )
    )
    mean = _mean_nees(_in_chunks(fn, A, B), X, Z)
    print(f"NEES mean (given sigmas, 500 trials): {mean:.2f} (expected 12)")
    assert abs(mean - 12.0) < 0.2 * 12.0


def test_nees_estimated_scales_in_the_noise_frame():
    """Estimated noise scales, their frame given, n = 8 (catalogue bucket): the mean NEES over
    256 problems is within 10% of 12. The covariance is the Student-t one of scales with
    ``nu_g`` degrees of freedom (``docs/design-refinement.md``, "Covariance"): 11.26; with
    the plain ``H^-1`` of the scales ``RSS_g / (3 (n - 2))`` it was 14.19."""
    A, B, X, Z = _problems(jax.random.key(13), 256, 8, 0.004, 0.4, side="B")
    fn = jax.jit(
        lambda A, B: jaxcal.calibrate(
            A, B, loss="squared", noise_frame="X.source", check=False, warn=False
        )
    )
    mean = _mean_nees(fn(A, B), X, Z)
    print(f"NEES mean (estimated scales, frame given, n = 8, 256 trials): {mean:.2f}")
    assert abs(mean - 12.0) < 0.1 * 12.0


@pytest.mark.slow
def test_nees_auto_noise_scales():
    """Covariance honesty of the default (noise scales estimated, frame chosen; noise on A and B).

    Measured with the plug-in scales, before the Student-t covariance: mean NEES 13.51
    (median 12.2); with the frame stated (``"X.source"``) 12.87; with the frame chosen by the
    in-sample rotation misfit (before the leave-one-out criterion) 16.1.
    """
    A, B, X, Z = _problems(jax.random.key(12), 500, 20, 0.004, 0.4, side="AB")
    fn = jax.jit(lambda A, B: jaxcal.calibrate(A, B, check=False, warn=False))
    mean = _mean_nees(_in_chunks(fn, A, B), X, Z)
    print(f"NEES mean (auto weighting, noise on A and B, 500 trials): {mean:.2f} (expected 12)")
    assert abs(mean - 12.0) < 0.2 * 12.0


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_gross_outliers(loss):
    """15% of the pose pairs replaced by wrong pairings (B from another pose), medians over
    128 problems (32 gave Cauchy 1.32x before the frame choice used trimmed means and 1.60x
    after, where 3 x 128 problems gave 1.43-1.61x before and 1.14-1.27x after: a sample of
    32 decides nothing)."""
    n, batch = 20, 128
    A, B, X, Z = _problems(jax.random.key(21), batch, n, 0.003, 0.3, side="AB")
    n_out = 3
    Bo = B.at[:, :n_out].set(jnp.roll(B, 7, axis=1)[:, :n_out])  # mismatched pairings
    clean = jaxcal.calibrate(A, B, loss="squared")
    robust = jaxcal.calibrate(A, Bo, loss=loss, rounds=6)
    plain = jaxcal.calibrate(A, Bo, loss="squared")
    e_clean = np.median(_errors(clean.Z, Z)[1])
    e_rob = np.median(_errors(robust.Z, Z)[1])
    e_plain = np.median(_errors(plain.Z, Z)[1])
    r_clean, r_rob = np.median(_errors(clean.X, X)[0]), np.median(_errors(robust.X, X)[0])
    print(f"{loss}: median |dt_Z| clean {e_clean:.3f}, robust {e_rob:.3f}, squared {e_plain:.3f}")
    if loss == "cauchy":  # redescending: gross outliers lose all influence
        assert e_rob <= 1.5 * e_clean and r_rob <= 1.5 * r_clean
    else:
        # Huber's influence is bounded but does not vanish: each gross outlier still pulls
        # with the threshold's force, a bias of about 2x the clean error here (2.0-2.5x on
        # three seeds), against ~400x for the squared loss. Cauchy is the loss for wrong
        # pairings (README).
        assert e_rob <= 3.0 * e_clean and r_rob <= 1.5 * r_clean
        assert e_rob <= 0.05 * e_plain
    assert e_plain > 1.5 * e_clean
    # The outliers are the poses that were down-weighted.
    w = np.asarray(robust.weights)
    assert np.all(w[:, :n_out].max(axis=1) < 0.5)
    # Inliers keep their weight: Huber's is 1 below its threshold; Cauchy's is below 1 for
    # every residual (about 0.62 at the typical whitened norm 2.35 with c = 3).
    assert np.median(w[:, n_out:]) > (0.9 if loss == "huber" else 0.55)


def _single_axis_problem(key, n=12):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    X = jaxcal.random_pose(k1, (), 100.0, jnp.float64)
    Z = jaxcal.random_pose(k2, (), 1000.0, jnp.float64)
    ang = jax.random.uniform(k3, (n, 1), jnp.float64, -2.0, 2.0)
    axis = jnp.asarray([[0.0, 0.0, 1.0]])
    A = jaxcal.make_pose(
        jaxcal.so3_exp(ang * axis), 300.0 * jax.random.normal(k4, (n, 3), jnp.float64)
    )
    B = jaxcal.se3_inverse(Z) @ A @ X
    return A, B


def _assert_all_finite(cal):
    fields = ("X", "Z", "E", "covariance", "information_eigenvalues", "noise_std", "frame_held_out")
    for field in fields:
        assert np.all(np.isfinite(np.asarray(getattr(cal, field)))), field


@pytest.mark.parametrize("dtype", [jnp.float64, pytest.param(jnp.float32, marks=pytest.mark.slow)])
def test_degenerate_single_rotation_axis_is_reported(dtype):
    """Reported as degenerate, with finite values. float32: finite values (the covariance's
    ridge of 1e-12 was lost to round-off and the Kronecker start was NaN, and the status read
    as lineax's non-finite input); the flag itself is not reliable there (the null
    information eigenvalues lie at float32's round-off of the largest, see below)."""
    n = helpers.CATALOGUE_N  # the catalogue's shape: its compiled programs are shared
    A, B = (T.astype(dtype) for T in _single_axis_problem(jax.random.key(31), n))
    if dtype == jnp.float32:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", jaxcal.DegenerateCalibrationWarning)
            cal = jaxcal.calibrate(A, B)
        assert cal.status in (jaxcal.RESULTS.degenerate, jaxcal.RESULTS.successful)
        _assert_all_finite(cal)
        return
    with pytest.warns(jaxcal.DegenerateCalibrationWarning, match="unobservable"):
        cal = jaxcal.calibrate(A, B)
    assert cal.status == jaxcal.RESULTS.degenerate
    names = cal.unobservable_names()
    assert "t_X.z" in names or "t_Z.z" in names, names
    _assert_all_finite(cal)
    # Under jit: no warning, but the status says it.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jcal = helpers.jit_calibrate(A, B)
    assert jcal.status == jaxcal.RESULTS.degenerate


@pytest.mark.parametrize("dtype", [jnp.float64, pytest.param(jnp.float32, marks=pytest.mark.slow)])
@pytest.mark.parametrize("method", ["shah", pytest.param("kronecker", marks=pytest.mark.slow)])
def test_degenerate_pure_translations_is_reported(method, dtype):
    """float32: finite values (it gave NaN); the flag is not relied on there: the null
    information eigenvalues read 3e-9 to 9e-8 of the largest from the Kronecker start, above
    the threshold of 1e-9, and a well-posed problem with the paper's weighting has 3e-7, so
    float32 cannot tell them apart."""
    n = helpers.CATALOGUE_N
    k1, k2, k3 = jax.random.split(jax.random.key(32), 3)
    X = jaxcal.random_pose(k1, (), 100.0, jnp.float64)
    Z = jaxcal.random_pose(k2, (), 1000.0, jnp.float64)
    R0 = jaxcal.random_rotation(k3, (), jnp.float64)
    t = 300.0 * jax.random.normal(k3, (n, 3), jnp.float64)
    A = jaxcal.make_pose(jnp.broadcast_to(R0, (n, 3, 3)), t)
    B = jaxcal.se3_inverse(Z) @ A @ X
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", jaxcal.DegenerateCalibrationWarning)
        cal = jaxcal.calibrate(A.astype(dtype), B.astype(dtype), method=method, loss="squared")
    _assert_all_finite(cal)
    if dtype == jnp.float32:
        return
    assert cal.status == jaxcal.RESULTS.degenerate, method
    assert any(issubclass(w.category, jaxcal.DegenerateCalibrationWarning) for w in caught)
    if method == "shah":
        assert any(name.startswith("R_") for name in cal.unobservable_names())


@pytest.mark.slow
def test_well_posed_is_not_degenerate():
    p = helpers.catalogue_problem()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = jaxcal.calibrate(p.A, p.B)
    assert cal.status == jaxcal.RESULTS.successful
    assert cal.unobservable_names() == []
    assert np.all(np.asarray(cal.X_rotation_std_deg) > 0)


def test_calibrate_validates_input_outside_jit():
    p = helpers.catalogue_problem()
    A, B = jnp.asarray(p.A), jnp.asarray(p.B)
    bad = A.at[2, 0, 0].set(jnp.nan)
    with pytest.raises(ValueError, match=r"A\[2\].*non-finite"):
        jaxcal.calibrate(bad, B)
    with pytest.raises(ValueError, match="method must be one of"):
        jaxcal.calibrate(A, B, method="tsai")
    with pytest.raises(ValueError, match="rotation_sigma"):
        jaxcal.calibrate(A, B, weighting="given")
    # Under jit the status reports it instead.
    cal = helpers.jit_calibrate(bad, B)
    assert cal.status == jaxcal.RESULTS.nonfinite_poses


@pytest.mark.slow
def test_calibrate_every_linear_method_and_no_refine():
    p = helpers.catalogue_batch()
    for method in ("dual_quaternion", "kronecker", "zhuang", "shah"):
        lin = jaxcal.calibrate(p.A, p.B, method=method, refine_solution=False)
        X0, _ = jaxcal.LINEAR_METHODS[method](p.A, p.B)
        np.testing.assert_allclose(lin.X, X0, atol=1e-12)
        assert np.all(np.asarray(lin.num_steps) == 0)
        assert np.all(np.isfinite(np.asarray(lin.covariance)))


@pytest.mark.slow
def test_noise_frame_choice_is_reported_with_its_leave_one_out_errors():
    """``noise_frame`` / ``frame_held_out``: the chosen frame follows the documented rule
    (smallest held-out rotation error after the first round, ties within ``FRAME_TIE`` to
    the smallest held-out translation error), and the first-order leave-one-out errors that
    chose it agree with exact one-round refits without each pose (measured 0.3% here; on
    three other seeds up to 5.7% in translation: the exact refit also re-estimates the noise
    scales without the pose, which the first-order formula leaves out)."""
    from jaxcal.refinement._loop import loop_errors
    from jaxcal.refinement._refine import FRAME_TIE

    n = 15
    A, B, _, _ = (v[0] for v in _problems(jax.random.key(0), 1, n, 0.005, 0.5, side="B"))
    cal = jaxcal.calibrate(A, B)
    k = int(cal.noise_frame)
    held = np.asarray(cal.frame_held_out)
    assert held.shape == (4, 2) and np.all(np.isfinite(held)) and np.all(held > 0)
    assert cal.noise_frame_name() == jaxcal.NOISE_FRAMES[k]
    rot_sq, trans_sq = held[:, 0] ** 2, held[:, 1] ** 2
    tied = rot_sq <= (1.0 + FRAME_TIE) * rot_sq.min()
    assert k == int(np.argmin(np.where(tied, trans_sq, np.inf)))

    name = jaxcal.NOISE_FRAMES[k]
    X0, Z0 = jaxcal.kronecker(A, B)

    def held_out(j):
        w = jnp.ones(n).at[j].set(0.0)
        r = jaxcal.refine(A, B, X0, Z0, noise_frame=name, weights=w, rounds=1, check=False)
        return jaxcal.se3_log(loop_errors(A[j][None], B[j][None], r.X, r.Z))[0]

    xi = np.asarray(jax.jit(jax.vmap(held_out))(jnp.arange(n)))
    exact = [
        np.degrees(np.sqrt(np.mean(np.sum(xi[:, 3:] ** 2, axis=-1)))),
        np.sqrt(np.mean(np.sum(xi[:, :3] ** 2, axis=-1))),
    ]
    np.testing.assert_allclose(held[k], exact, rtol=0.02)

    # A stated frame is used as given; the paper's weighting has none. Nothing was chosen.
    fixed = jaxcal.refine(A, B, X0, Z0, noise_frame="Z.target")
    assert int(fixed.noise_frame) == 2 and not np.any(np.asarray(fixed.frame_held_out))
    paper = jaxcal.calibrate(A, B, weighting="paper")
    assert int(paper.noise_frame) == -1 and paper.noise_frame_name() is None
    # Batched: one frame per problem.
    batch = jaxcal.calibrate(jnp.stack([A, A]), jnp.stack([B, B]))
    assert batch.noise_frame.shape == (2,) and batch.frame_held_out.shape == (2, 4, 2)
    np.testing.assert_array_equal(batch.noise_frame, [k, k])
    with pytest.raises(ValueError, match="unbatched"):
        batch.noise_frame_name()


@pytest.mark.slow
@pytest.mark.parametrize("weighting", ["auto", "paper"])
def test_float32_calibrate_matches_float64(weighting):
    """float32 in, float32 out, with x64 enabled and strict dtype promotion (conftest): the
    LM's step size used to be float64 there (optimistix starts it as ``jnp.array(1.0)``) and
    lineax refused the mixed-precision damped system. The float32 estimate agrees with the
    float64 one to float32 round-off amplified by the conditioning."""
    p = jaxcal.simulate_problem(jax.random.key(4), 20)
    A32, B32 = p.A.astype(jnp.float32), p.B.astype(jnp.float32)
    c32 = jaxcal.calibrate(A32, B32, weighting=weighting)
    c64 = jaxcal.calibrate(p.A, p.B, weighting=weighting)
    for field in ("X", "Z", "E", "covariance", "noise_std", "frame_held_out"):
        assert getattr(c32, field).dtype == jnp.float32, field
    assert c32.status == jaxcal.RESULTS.successful
    assert np.all(np.isfinite(np.asarray(c32.covariance)))
    assert int(c32.noise_frame) == int(c64.noise_frame)
    for T32, T64 in ((c32.X, c64.X), (c32.Z, c64.Z)):
        rot, trans = _errors(np.asarray(T32, np.float64), T64)
        print(f"\nfloat32 vs float64 ({weighting}): {rot:.1e} deg, {trans:.1e} mm")
        assert rot < 1e-4 and trans < 0.01  # measured <= 7.4e-6 deg, 2.4e-4 mm


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["squared", "cauchy"])
def test_float32_refinement_converges(loss):
    """float32 LM stops at the optimum instead of running to ``max_steps``: its test on the
    residual change (``rtol = 1e-4``) lies below the whitened residuals' round-off, so a step
    below the tolerance on ``y`` whose predicted reduction is round-off ends the solve
    (:class:`jaxcal.refinement._lm.NormalEquationsLevenbergMarquardt`)."""
    A, B, X, Z = _problems(jax.random.key(31), 32, 20, 0.003, 0.3, side="AB")
    kw = {} if loss == "squared" else dict(loss=loss)
    c64 = jaxcal.calibrate(A, B, **kw)
    c32 = jaxcal.calibrate(A.astype(jnp.float32), B.astype(jnp.float32), **kw)
    assert bool(jnp.all(c32.status == jaxcal.RESULTS.successful))
    assert bool(jnp.all(c64.status == jaxcal.RESULTS.successful))
    steps32, steps64 = np.asarray(c32.num_steps), np.asarray(c64.num_steps)
    print(
        f"\nLM steps ({loss}) float32 median {np.median(steps32)} max {steps32.max()}, "
        f"float64 median {np.median(steps64)} max {steps64.max()}"
    )
    assert steps32.max() <= steps64.max() + 10
    # The same estimate to float32 round-off (amplified by the conditioning): far below
    # the estimation error itself (~0.1 deg, ~0.5 mm). Cauchy starts from the consensus,
    # whose inlier bound a borderline pose can fall on either side of in float32: that moves
    # the noise scale and the optimum (measured: 1.5e-3 deg in 1 of 32 problems).
    tol_rot, tol_trans = (1e-3, 0.02) if loss == "squared" else (5e-3, 0.05)
    for T32, T64 in ((c32.X, c64.X), (c32.Z, c64.Z)):
        rot, trans = _errors(np.asarray(T32, np.float64), T64)
        print(f"float32 vs float64 ({loss}): max {np.max(rot):.1e} deg, {np.max(trans):.1e} mm")
        assert np.max(rot) < tol_rot and np.max(trans) < tol_trans


@pytest.mark.slow
def test_plain_calls_compile_once_per_shape():
    """Outside ``jit`` the solvers validate and then run their own cached jitted program: a
    second call on new data of the same shape compiles nothing, a new shape compiles again
    (for the linear solvers, which have no pose buckets)."""
    first, second = (helpers.catalogue_problem(seed=k) for k in (1, 2))
    calls = {
        "calibrate": lambda A, B: jaxcal.calibrate(A, B),
        "refine": lambda A, B: jaxcal.refine(A, B, first.X, first.Z, weighting="paper"),
        "kronecker": jaxcal.kronecker,
    }
    for f in calls.values():
        jax.block_until_ready(f(first.A, first.B))
    with helpers.compile_log() as messages:
        for name, f in calls.items():
            jax.block_until_ready(f(second.A, second.B))
            compiled = [m for m in messages if m.startswith("Compiling")]
            assert compiled == [], (name, compiled)
        jax.block_until_ready(jaxcal.kronecker(second.A[:4], second.B[:4]))
        assert any(m.startswith("Compiling") for m in messages)
