"""The sensor noise model (``weighting="sensor"``): robot noise in the flange frame, camera noise
in the camera frame, scales by restricted maximum likelihood."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import nasty_cases, perturb, random_problem, solution_errors, stack_problems
from jaxcal.refinement._sensor import (
    ROTATION_SCALE,
    SENSOR_SCALES,
    sensor_components,
    sensor_variances,
)

SIGMA_R, SIGMA_T = 0.005, 0.01  # radians, units of the unit-scale translations
N, TRIALS = 12, 64


def _problems(side="AB", n=N, trials=TRIALS, seed=0, setup="eye-in-hand"):
    """Noise on the flange (A right-multiplied for eye-in-hand, left for eye-to-hand: A is
    then T_flange<-base) and on the camera (B right-multiplied)."""
    probs = []
    for k in range(trials):
        p = random_problem(seed + k, n=n)
        A, B = p.A, p.B
        if "A" in side:
            if setup == "eye-in-hand":
                A = perturb(10_000 + seed + k, A, SIGMA_R, SIGMA_T)
            else:
                inv = np.linalg.inv
                A = inv(perturb(10_000 + seed + k, inv(A), SIGMA_R, SIGMA_T))
        if "B" in side:
            B = perturb(20_000 + seed + k, B, SIGMA_R, SIGMA_T)
        probs.append(p._replace(A=A, B=B))
    return stack_problems(probs)


def _nees(r, p):
    d = jnp.concatenate(
        [
            jaxcal.se3_log(jaxcal.se3_inverse(r.X) @ p.X),
            jaxcal.se3_log(jaxcal.se3_inverse(r.Z) @ p.Z),
        ],
        axis=-1,
    )
    return np.asarray(jnp.einsum("bi,bij,bj->b", d, jnp.linalg.inv(r.covariance), d))


def test_noise_free_recovery_at_special_rotations():
    """Noise-free poses (identities, 180-degree rotations): X and Z to near machine precision,
    a finite covariance, the status successful."""
    cases = nasty_cases()
    names = ["X=Z=I", "X_180_x", "XZ_180_123", "A_180", "relative_180"]
    p = stack_problems([cases[k][0] for k in names])
    cal = jaxcal.calibrate(p.A, p.B, weighting="sensor", warn=False)
    err = solution_errors(cal.X, cal.Z, p.X, p.Z, scale=1.0)
    for k, v in err.items():
        assert np.max(v) < 1e-9, (k, v)
    assert np.all(np.isfinite(np.asarray(cal.covariance)))
    assert np.all(np.isfinite(np.asarray(cal.sensor_std)))
    assert int(cal.noise_frame[0]) == -2


def test_one_component_reml_is_the_unbiased_variance():
    """With only the camera rotation in the model and the fit held at the truth, one update
    gives sum_i r_i^T M^-1 r_i / (6 n - 12) exactly (the restricted likelihood's fixed
    point for a single scale), in whatever units the start had."""
    p = random_problem(3, n=N)
    B = jnp.asarray(perturb(4, p.B, SIGMA_R, SIGMA_T))
    A = jnp.asarray(p.A)
    X, Z = jnp.asarray(p.X), jnp.asarray(p.Z)
    M = sensor_components(A, B, X, Z, "eye-in-hand")
    only = jnp.zeros((N, 6, 6, 6)).at[:, 2].set(jnp.eye(6))  # theta_2 scales I
    w = jnp.ones(N)
    for start in (1e-3, 10.0):
        theta = jnp.zeros(6).at[2].set(start)
        got = sensor_variances(A, B, X, Z, only, w, theta, 0.0, iterations=1)
        r = jaxcal.se3_log(jaxcal.se3_inverse(Z @ B) @ A @ X)
        np.testing.assert_allclose(got[2], jnp.sum(r**2) / (6 * N - 12), rtol=1e-10)
    assert M.shape == (N, len(SENSOR_SCALES), 6, 6)


@pytest.mark.parametrize(
    "setup", ["eye-in-hand", pytest.param("eye-to-hand", marks=pytest.mark.slow)]
)
def test_scales_nees_and_accuracy(setup):
    """Gaussian noise on the flange and on the camera (the model's own), 64 problems of 12
    poses: the estimated loop-error covariances are unbiased, the camera's rotation scale is
    near the truth, the mean NEES is near its chi^2_12 mean 12 (within 25%), and the fit is
    as accurate as the one-frame model chosen among the four frames, within 5% (on the
    paper's geometry it is 10-48% more accurate: benchmarks/results/nees.md)."""
    p = _problems(setup=setup)
    X0, Z0 = jaxcal.kronecker(p.A, p.B)
    r = jaxcal.refine(p.A, p.B, X0, Z0, weighting="sensor", setup=setup)
    sigma = np.where(np.asarray(ROTATION_SCALE), SIGMA_R, SIGMA_T)
    theta_true = jnp.asarray(sigma**2 * np.array([1, 1, 1, 1, 1, 0]))
    theta = jnp.asarray(r.sensor_std) ** 2  # unit-scale translations: as normalised
    ratios = np.mean(np.asarray(theta), axis=0) / sigma**2
    print(
        f"\n{setup}: "
        + ", ".join(f"{k} {v:.3g}" for k, v in zip(SENSOR_SCALES, ratios, strict=True))
    )

    # The split between sensors is weakly determined (in eye-in-hand the flange's and the
    # camera's translation noise are the same in the loop); the loop-error covariance that
    # whitens the fit is what must be right: tr(Sigma_hat_i^-1 Sigma_i) / 6 near 1.
    def sigmas(A, B, X, Z, th):
        return jnp.einsum("k,nkab->nab", th, sensor_components(A, B, X, Z, setup))

    true = jax.vmap(lambda *a: sigmas(*a, theta_true))(p.A, p.B, p.X, p.Z)
    est = jax.vmap(sigmas)(p.A, p.B, p.X, p.Z, theta)
    ratio = np.mean(np.trace(np.linalg.solve(true, est), axis1=-2, axis2=-1)) / 6
    print(f"tr(Sigma^-1 Sigma_hat) / 6 = {ratio:.3f}")
    assert 0.9 < ratio < 1.1
    assert 0.7 < ratios[2] < 1.3  # camera rotation: no lever arm shares it
    v = _nees(r, p)
    print(f"mean NEES {v.mean():.2f}")
    assert 10.5 < v.mean() < 15.0  # measured 14.09 (eye-in-hand), 12.35 (eye-to-hand)
    auto = jaxcal.refine(p.A, p.B, X0, Z0, setup=setup)
    e_sensor = solution_errors(r.X, r.Z, p.X, p.Z)
    e_auto = solution_errors(auto.X, auto.Z, p.X, p.Z)
    for k in e_sensor:
        print(f"{k}: sensor {np.mean(e_sensor[k]):.3g}, four frames {np.mean(e_auto[k]):.3g}")
        assert np.mean(e_sensor[k]) < 1.05 * np.mean(e_auto[k]), k


def test_jit_vmap_and_bad_setup():
    """One code path: a batch, a caller's vmap under jit and a loop of single calls give the
    same fit; a wrong setup is a ValueError naming it."""
    p = _problems(trials=5, n=5)  # the noise-free test's shapes: one compile fewer
    batched = jaxcal.calibrate(p.A, p.B, weighting="sensor", warn=False)
    fn = jax.jit(jax.vmap(lambda A, B: jaxcal.calibrate(A, B, weighting="sensor", check=False)))
    mapped = fn(jnp.asarray(p.A), jnp.asarray(p.B))
    for i in range(5):
        one = jaxcal.calibrate(p.A[i], p.B[i], weighting="sensor", warn=False)
        for field in ("X", "Z", "covariance", "sensor_std"):
            a, b, c = (np.asarray(getattr(x, field)) for x in (one, batched, mapped))
            tol = 1e-7 * np.abs(a).max()  # measured <= 3.2e-9 (covariance), 1e-14 (others)
            np.testing.assert_allclose(b[i], a, rtol=0, atol=tol, err_msg=field)
            np.testing.assert_allclose(c[i], a, rtol=0, atol=tol, err_msg=field)
    with pytest.raises(ValueError, match="setup must be one of"):
        jaxcal.calibrate(p.A, p.B, weighting="sensor", setup="eye_in_hand")


@pytest.mark.slow
def test_gradient_is_finite():
    """The gradient of t_X with respect to the poses through the sensor model's rounds (the
    REML scales by the chain rule, each LM solve by the implicit function theorem) is
    finite. (Its agreement with finite differences is not asserted: the first round's
    Kronecker start carries no derivative, and the LM's stopping test makes small
    differences noisy; see docs/design-refinement.md.)"""
    p = _problems(trials=1, n=5)
    A0, B0 = jnp.asarray(p.A[0]), jnp.asarray(p.B[0])

    def f(A):
        return jnp.sum(jaxcal.calibrate(A, B0, weighting="sensor", check=False).X[:3, 3])

    g = jax.grad(f)(A0)
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.max(jnp.abs(g))) > 0.0


def test_three_poses_give_a_finite_cautious_covariance():
    """With 3 poses the fit reproduces the translations and their variances collapse to
    round-off; the propagated uncertainty of the scales then keeps the covariance finite
    and large (before it was NaN in 1-4 of 200 problems), and calibrate says the set is
    poorly determined."""
    p = jaxcal.simulate_batch(jax.random.key(7), 32, 3)
    cal = jaxcal.calibrate(p.A, p.B, weighting="sensor", warn=False)
    assert np.all(np.isfinite(np.asarray(cal.covariance)))
    assert np.all(np.isfinite(np.asarray(cal.X)))
    poorly = np.asarray(cal.status == jaxcal.RESULTS.poorly_determined)
    assert poorly.mean() >= 0.9, poorly.mean()


def test_one_optimum_from_every_start():
    """24 paper-protocol problems of 5 poses reach the same X, Z from the four linear
    starts and from the truth: the first round's scales come from the Kronecker solution,
    its solve from the start (before, from some start 96% of the problems at n = 4 ended
    more than 0.01 sigma from the fit from the truth)."""
    p = jaxcal.simulate_batch(jax.random.key(21), 24, 5)
    fn = jax.jit(
        lambda A, B, X0, Z0: jaxcal.refine(
            A, B, X0, Z0, weighting="sensor", loss="trimmed", check=False
        )
    )
    truth = fn(p.A, p.B, p.X, p.Z)
    for name in ("dual_quaternion", "kronecker", "zhuang", "shah"):
        r = fn(p.A, p.B, *jaxcal.LINEAR_METHODS[name](p.A, p.B))
        err = solution_errors(r.X, r.Z, truth.X, truth.Z, scale=1.0)
        worst = {k: float(np.max(v)) for k, v in err.items()}
        print(name, worst)
        assert max(worst.values()) < 1e-7, (name, worst)  # measured <= 1.6e-9
