"""The sensor noise model (``weighting="sensor"``): robot noise in the flange frame, camera noise
in the camera frame, scales by restricted maximum likelihood. The fits share one batch shape
(:func:`helpers.sensor_problems`, 64 problems of 12 poses): one compiled refinement."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import (
    SENSOR_SIGMA_R,
    SENSOR_SIGMA_T,
    perturb,
    random_problem,
    rotation_error,
    se3_inverse_np,
    sensor_problems,
    solution_errors,
)
from jaxcal.refinement._sensor import (
    ROTATION_SCALE,
    SENSOR_SCALES,
    sensor_components,
    sensor_frames,
    sensor_variances,
)

SIGMA_R, SIGMA_T = SENSOR_SIGMA_R, SENSOR_SIGMA_T
N = 12


def _nees(r, p):
    d = jnp.concatenate(
        [
            jaxcal.se3_log(jaxcal.se3_inverse(r.X) @ p.X),
            jaxcal.se3_log(jaxcal.se3_inverse(r.Z) @ p.Z),
        ],
        axis=-1,
    )
    return np.asarray(jnp.einsum("bi,bij,bj->b", d, jnp.linalg.inv(r.covariance), d))


def test_one_component_reml_is_the_unbiased_variance():
    """With only the camera rotation in the model and the fit held at the truth, one update
    gives sum_i r_i^T M^-1 r_i / (6 n - 12) exactly (the restricted likelihood's fixed
    point for a single scale), in whatever units the start had."""
    p = random_problem(3, n=N)
    B = jnp.asarray(perturb(4, p.B, SIGMA_R, SIGMA_T))
    A = jnp.asarray(p.A)
    X, Z = jnp.asarray(p.X), jnp.asarray(p.Z)
    M = sensor_components(A, B, X, Z, sensor_frames("eye-in-hand"))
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
    p = sensor_problems(setup=setup)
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
        return jnp.einsum("k,nkab->nab", th, sensor_components(A, B, X, Z, sensor_frames(setup)))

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


@pytest.mark.slow
def test_gradient_is_finite():
    """The gradient of t_X with respect to the poses through the sensor model's rounds (the
    REML scales by the chain rule, each LM solve by the implicit function theorem) is
    finite. (Its agreement with finite differences is not asserted: the first round's
    Kronecker start carries no derivative, and the LM's stopping test makes small
    differences noisy; see docs/design-refinement.md.)"""
    p = sensor_problems(trials=1, n=5)
    A0, B0 = jnp.asarray(p.A[0]), jnp.asarray(p.B[0])

    def f(A):
        return jnp.sum(jaxcal.calibrate(A, B0, weighting="sensor", check=False).X[:3, 3])

    g = jax.grad(f)(A0)
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.max(jnp.abs(g))) > 0.0


def test_one_optimum_from_every_start():
    """The 64 problems reach the same X, Z from the four linear starts and from the truth:
    the first round's scales come from the Kronecker solution, its solve from the start
    (before, from some start 17-96% of paper-protocol problems ended more than 0.01 sigma
    from the fit from the truth, benchmarks/results/start_agreement.md)."""
    p = sensor_problems()
    truth = jaxcal.refine(p.A, p.B, p.X, p.Z, weighting="sensor")
    for name in ("dual_quaternion", "kronecker", "zhuang", "shah"):
        r = jaxcal.refine(p.A, p.B, *jaxcal.LINEAR_METHODS[name](p.A, p.B), weighting="sensor")
        err = solution_errors(r.X, r.Z, truth.X, truth.Z, scale=1.0)
        worst = {k: float(np.max(v)) for k, v in err.items()}
        print(name, worst)
        assert max(worst.values()) < 1e-7, (name, worst)


@pytest.mark.slow
def test_opencv_convention_is_the_named_setup():
    """OpenCV's pairs (A'_i = T_cam<-board = B_i^-1, B'_i = T_flange<-base = A_i^-1, so
    X' = Z^-1, Z' = X^-1) with setup ("Z.target", "Z.source") are the eye-in-hand model of
    the same sensors: the fit is the inverse of the eye-in-hand fit, the six scales the same.
    To first order in the loop errors: the covariances are linearised at the iterate, where
    the two parametrisations' frames G_i agree only up to E_i != I, and the first rounds start
    at different Kronecker solutions (measured: median 0.007 sigma, largest 0.24 sigma in
    t_X; scales within 0.3%, the board's 1.1%; 300 variance updates per round or 12 rounds
    did not shrink it). A wrong set-up for these pairs (eye-in-hand) is 0.19 sigma off in the
    median, its scales 12-330%."""
    p = sensor_problems()
    X0, Z0 = jaxcal.kronecker(p.A, p.B)
    named = jaxcal.refine(p.A, p.B, X0, Z0, weighting="sensor")
    A2, B2 = se3_inverse_np(p.B), se3_inverse_np(p.A)
    X2, Z2 = jaxcal.kronecker(A2, B2)
    opencv = jaxcal.refine(A2, B2, X2, Z2, weighting="sensor", setup=("Z.target", "Z.source"))
    assert sensor_frames(("Z.target", "Z.source")) == (2, 3, 1)
    X_back, Z_back = se3_inverse_np(np.asarray(opencv.Z)), se3_inverse_np(np.asarray(opencv.X))
    sigma = np.sqrt(np.diagonal(np.asarray(named.covariance), axis1=-2, axis2=-1))
    # in the fit's own 1-sigma (tangent order rho_X, omega_X, rho_Z, omega_Z)
    for T, T_ref, block in ((X_back, named.X, 0), (Z_back, named.Z, 6)):
        T_ref = np.asarray(T_ref)
        dt = np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=-1)
        dr = rotation_error(T, T_ref)
        ratio_t = dt / np.linalg.norm(sigma[:, block : block + 3], axis=-1)
        ratio_r = dr / np.linalg.norm(sigma[:, block + 3 : block + 6], axis=-1)
        med_t, med_r = np.median(ratio_t), np.median(ratio_r)
        print(f"block {block}: median {med_t:.2e} sigma (t), {med_r:.2e} (R)")
        assert med_t < 0.02 and med_r < 0.02
    rel = np.abs(np.asarray(opencv.sensor_std) / np.asarray(named.sensor_std) - 1)
    print("scales", np.median(rel, axis=0))
    assert np.all(np.median(rel, axis=0) < 0.03)
