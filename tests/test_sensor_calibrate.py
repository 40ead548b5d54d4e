"""``calibrate(weighting="sensor")``: exact recovery, one code path, three poses. One batch
shape (8 problems, the 8-pose bucket) for every batched call: one compiled program."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import nasty_cases, sensor_problems, solution_errors, stack_problems

BATCH = 8


def _sensor(A, B, **kw):
    return jaxcal.calibrate(A, B, weighting="sensor", warn=False, **kw)


def test_noise_free_recovery_at_special_rotations():
    """Noise-free poses (identities, 180-degree rotations): X and Z to near machine precision,
    a finite covariance, the status successful."""
    cases = nasty_cases()
    names = ["X=I", "X=Z=I", "X_180_x", "Z_180_xy", "XZ_180_123", "A_180", "A_0=I"]
    names.append("relative_180")
    p = stack_problems([cases[k][0] for k in names])
    assert p.A.shape[0] == BATCH
    cal = _sensor(p.A, p.B)
    err = solution_errors(cal.X, cal.Z, p.X, p.Z, scale=1.0)
    for k, v in err.items():
        assert np.max(v) < 1e-9, (k, v)
    assert np.all(np.isfinite(np.asarray(cal.covariance)))
    assert np.all(np.isfinite(np.asarray(cal.sensor_std)))
    assert np.all(np.asarray(cal.noise_frame) == -2)
    assert np.all(np.asarray(cal.status == jaxcal.RESULTS.successful))


def test_plain_jit_vmap_and_batch_agree():
    """One code path: a batch, a caller's vmap under jit and single calls give the same fit."""
    p = sensor_problems(trials=BATCH, n=5)
    batched = _sensor(p.A, p.B)
    fn = jax.jit(jax.vmap(lambda A, B: jaxcal.calibrate(A, B, weighting="sensor", check=False)))
    mapped = fn(jnp.asarray(p.A), jnp.asarray(p.B))
    for i in range(3):
        one = _sensor(p.A[i], p.B[i])
        for field in ("X", "Z", "covariance", "sensor_std"):
            a, b, c = (np.asarray(getattr(x, field)) for x in (one, batched, mapped))
            tol = 1e-7 * np.abs(a).max()  # measured <= 3.2e-9 (covariance), 1e-14 (others)
            np.testing.assert_allclose(b[i], a, rtol=0, atol=tol, err_msg=field)
            np.testing.assert_allclose(c[i], a, rtol=0, atol=tol, err_msg=field)


def test_three_poses_give_a_finite_cautious_covariance():
    """With 3 poses the fit reproduces the translations and their variances collapse to
    round-off; the propagated uncertainty of the scales then keeps the covariance finite
    and large (before it was NaN in 1-4 of 200 problems), and calibrate says the set is
    poorly determined."""
    p = jaxcal.simulate_batch(jax.random.key(7), BATCH, 3)
    cal = _sensor(p.A, p.B)
    assert np.all(np.isfinite(np.asarray(cal.covariance)))
    assert np.all(np.isfinite(np.asarray(cal.X)))
    poorly = np.asarray(cal.status == jaxcal.RESULTS.poorly_determined)
    assert poorly.mean() >= 0.85, poorly.mean()


@pytest.mark.parametrize(
    "setup, message",
    [
        ("eye_in_hand", "setup must be one of"),
        (("X.source", "Z.source"), "frames of different poses"),
        (("X.source", "flange"), "setup must be one of"),
        (("X.source",), "setup must be one of"),
    ],
)
def test_bad_setup_is_a_value_error(setup, message):
    """A wrong set-up names the problem, in calibrate and in refine (before any compile)."""
    p = sensor_problems(trials=1, n=5)
    with pytest.raises(ValueError, match=message):
        _sensor(p.A[0], p.B[0], setup=setup)
    with pytest.raises(ValueError, match=message):
        jaxcal.refine(p.A[0], p.B[0], p.X[0], p.Z[0], weighting="sensor", setup=setup)
