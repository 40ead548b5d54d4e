"""Robust losses of ``calibrate``: the consensus start and the trimmed loss with a third of
the board poses flipped by a constant 180-degree turn (which the flipped poses alone fit
exactly with ``X F``: at half of them the two solutions tie, so the tests take a third;
``benchmarks/bench_outliers.py`` sweeps 0-50% of pose-dependent flips and wrong pairings).

One shape (a batch of ``BATCH`` problems of ``N`` poses) and two losses (trimmed, squared)
compiled: fewer poses are given as poses of weight 0, which ``calibrate`` treats as absent.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import helpers
import jaxcal
from helpers import perturb, random_problem, solution_errors

N = 16
BATCH = helpers.CATALOGUE_BATCH
N_OUT = 5  # about a third of the board poses flipped
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # the board turned 180 degrees about its x axis


@pytest.fixture(scope="module")
def flipped():
    """``BATCH`` noisy problems (0.003 rad, 0.003 on unit translations), the first ``N_OUT``
    board poses of each flipped, and their truth."""
    prob = random_problem(7, batch=(BATCH,), n=N)
    A = perturb(1, prob.A, 0.003, 0.003)
    B = perturb(2, prob.B, 0.003, 0.003)
    Bo = np.array(B)
    Bo[:, :N_OUT] = Bo[:, :N_OUT] @ FLIP
    return jnp.asarray(A), jnp.asarray(B), jnp.asarray(Bo), prob


def test_trimmed_loss_drops_the_flipped_boards(flipped):
    """From the consensus start, the trimmed loss drops exactly the flipped poses and fits
    the others as the squared loss fits them alone (the clean poses' own fit)."""
    A, B, Bo, prob = flipped
    cal = jaxcal.calibrate(A, Bo, loss="trimmed", warn=False)
    w = np.asarray(cal.weights)
    assert np.all(w[:, :N_OUT] == 0.0)
    assert np.all(w[:, N_OUT:] == 1.0)
    clean = np.ones(N)
    clean[:N_OUT] = 0.0
    alone = jaxcal.calibrate(A, B, weights=jnp.asarray(clean), loss="squared", warn=False)
    for T, T0 in ((cal.X, alone.X), (cal.Z, alone.Z)):
        np.testing.assert_allclose(np.asarray(T), np.asarray(T0), atol=1e-7)
    err = solution_errors(np.asarray(cal.X), np.asarray(cal.Z), prob.X, prob.Z)
    assert max(float(np.max(v)) for v in err.values()) < 0.02  # noise 0.003


def test_trimmed_loss_without_outliers_keeps_every_pose(flipped):
    A, B, _, _ = flipped
    cal = jaxcal.calibrate(A, B, loss="trimmed", warn=False)
    plain = jaxcal.calibrate(A, B, loss="squared", warn=False)
    w = np.asarray(cal.weights)
    assert set(np.unique(w)) <= {0.0, 1.0} and w.mean() >= 0.95
    kept_all = w.min(axis=1) == 1.0  # there the trimmed loss is the squared loss
    assert kept_all.sum() >= BATCH - 1
    np.testing.assert_allclose(
        np.asarray(cal.X)[kept_all], np.asarray(plain.X)[kept_all], atol=1e-7
    )
    assert bool(jnp.all(cal.status == jaxcal.RESULTS.successful))


def test_refine_inliers_bad_shape(flipped):
    A, B, _, _ = flipped
    X0, Z0 = jaxcal.kronecker(A[0], B[0])
    with pytest.raises(ValueError, match="inliers must have shape"):
        jaxcal.refine(A[0], B[0], X0, Z0, loss="cauchy", inliers=np.ones(N - 1, bool))


def test_few_poses_keep_every_pose(flipped):
    """Below MIN_ROBUST_POSES poses of positive weight, the trimmed loss is the squared loss
    from the linear start, flipped boards included: too few poses to tell an outlier."""
    A, _, Bo, _ = flipped
    n = jaxcal.refinement.MIN_ROBUST_POSES - 1
    few = jnp.asarray(np.arange(N) < n, A.dtype)
    cal = jaxcal.calibrate(A, Bo, weights=few, loss="trimmed", warn=False)
    plain = jaxcal.calibrate(A, Bo, weights=few, loss="squared", warn=False)
    assert np.all(np.asarray(cal.weights)[:, :n] == 1.0)  # the flipped boards too
    np.testing.assert_allclose(np.asarray(cal.X), np.asarray(plain.X), atol=1e-9)
    np.testing.assert_allclose(np.asarray(cal.Z), np.asarray(plain.Z), atol=1e-7)
    np.testing.assert_array_equal(cal.noise_frame, plain.noise_frame)
    np.testing.assert_allclose(cal.frame_held_out, plain.frame_held_out, rtol=1e-9)


def test_loss_names_are_checked(flipped):
    A, B, _, _ = flipped
    with pytest.raises(ValueError, match="loss must be one of"):
        jaxcal.calibrate(A, B, loss="tukey")
