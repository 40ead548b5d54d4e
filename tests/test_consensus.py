"""The consensus start: exact recovery with and without outliers, flags, jit/vmap, bad input.

Two shapes only (one problem of ``N`` poses, a batch of ``BATCH`` such problems), so the
module compiles the consensus a handful of times.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import ROT180, perturb, pose, poses_from, random_problem, solution_errors

N = 12
BATCH = 4
N_OUT = 4  # 33% wrong pairings
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # the board turned 180 degrees about its x axis

consensus = jax.jit(jaxcal.consensus)


def wrong_pairings(B, chosen):
    """``B`` with the stations ``chosen`` given each other's poses (cyclically)."""
    B = np.array(B)
    B[..., chosen, :, :] = np.asarray(B)[..., np.roll(chosen, 1), :, :]
    return B


def assert_finite(res):
    for name, value in vars(res).items():
        assert np.isfinite(np.asarray(value, np.float64)).all(), name


def assert_exact(res, prob, tol=1e-9):
    errs = solution_errors(np.asarray(res.X), np.asarray(res.Z), prob.X, prob.Z)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    assert max(worst.values()) < tol, worst


@pytest.fixture(scope="module")
def noisy_batch():
    """``BATCH`` noisy problems (0.003 rad, 0.003 on unit translations) and their truth."""
    prob = random_problem(7, batch=(BATCH,), n=N)
    A = perturb(1, prob.A, 0.003, 0.003)
    B = perturb(2, prob.B, 0.003, 0.003)
    return A, B, prob


def test_noise_free_recovery_without_outliers():
    prob = random_problem(11, n=N)
    res = jaxcal.consensus(prob.A, prob.B)
    assert_finite(res)
    assert_exact(res, prob)
    assert np.asarray(res.inliers).all()
    X, Z = res  # unpacks like a LinearSolution
    np.testing.assert_array_equal(X, res.X)


def test_noise_free_recovery_with_wrong_pairings():
    prob = random_problem(12, n=N)
    chosen = np.array([1, 4, 6, 9])
    res = jaxcal.consensus(prob.A, wrong_pairings(prob.B, chosen))
    assert_finite(res)
    assert_exact(res, prob)
    expected = np.ones(N, bool)
    expected[chosen] = False
    np.testing.assert_array_equal(res.inliers, expected)
    assert float(np.max(np.asarray(res.rotation_residuals)[expected])) < 1e-9


def test_special_rotations_are_finite():
    """X by 180 degrees, Z the identity, one A the identity: finite and exact."""
    prob = random_problem(13, n=N)
    X = pose(ROT180["123"], [0.3, -0.2, 0.5])
    A = np.array(prob.A)
    A[0, :3, :3] = np.eye(3)
    prob = poses_from(A, X, pose(np.eye(3), [1.0, 2.0, 0.5]))
    res = jaxcal.consensus(prob.A, wrong_pairings(prob.B, np.array([2, 5, 8])))
    assert_finite(res)
    assert_exact(res, prob)


def test_weight_zero_poses_are_never_used():
    """Weight-0 poses holding nan: never inliers, no nan anywhere, the others recovered."""
    prob = random_problem(14, n=N)
    A, B = np.array(prob.A), wrong_pairings(prob.B, np.array([0, 3, 5]))
    A[[10, 11]] = np.nan
    w = np.ones(N)
    w[[10, 11]] = 0.0
    res = jaxcal.consensus(A, B, weights=w)
    assert_finite(res)
    assert_exact(res, prob)
    np.testing.assert_array_equal(np.flatnonzero(~np.asarray(res.inliers)), [0, 3, 5, 10, 11])


def test_flags_recall_and_precision(noisy_batch):
    A, B, prob = noisy_batch
    corrupted = np.zeros((BATCH, N), bool)
    B = np.array(B)
    for i in range(BATCH):
        chosen = np.random.default_rng(i).choice(N, N_OUT, replace=False)
        corrupted[i, chosen] = True
        if i % 2:
            B[i] = wrong_pairings(B[i], chosen)
        else:
            B[i, chosen] = B[i, chosen] @ FLIP
    res = consensus(A, B)
    assert_finite(res)
    flagged = ~np.asarray(res.inliers)
    recall = np.sum(flagged & corrupted) / corrupted.sum()
    precision = np.sum(flagged & corrupted) / flagged.sum()
    assert recall == 1.0 and precision >= 0.9, (recall, precision)
    # The scales are those of the noise: 0.003 per component (rotation) and the translation
    # residual's, here within a factor 2 of it.
    assert np.all((0.0015 < res.rotation_scale) & (res.rotation_scale < 0.006))
    errs = solution_errors(np.asarray(res.X), np.asarray(res.Z), prob.X, prob.Z)
    assert np.max(errs["rot_X"]) < 0.01 and np.max(errs["rot_Z"]) < 0.01


def test_clean_data_gives_the_all_pose_fit(noisy_batch):
    A, B, _ = noisy_batch
    res = consensus(A, B)
    assert_finite(res)
    everything = np.asarray(res.inliers).all(axis=-1)
    assert everything.sum() >= BATCH - 1
    X, Z = jaxcal.kronecker(A, B)
    np.testing.assert_allclose(np.asarray(res.X)[everything], np.asarray(X)[everything], atol=1e-10)
    np.testing.assert_allclose(np.asarray(res.Z)[everything], np.asarray(Z)[everything], atol=1e-10)


def test_jit_vmap_and_batch_agree(noisy_batch):
    A, B, _ = noisy_batch
    B = wrong_pairings(B, np.array([0, 2, 7]))
    batched = consensus(A, B)
    mapped = jax.vmap(jaxcal.consensus)(jnp.asarray(A), jnp.asarray(B))
    plain = jaxcal.consensus(A[1], B[1])
    for name, value in vars(batched).items():
        np.testing.assert_allclose(getattr(mapped, name), value, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(getattr(plain, name), value[1], atol=1e-12, err_msg=name)


def test_key_chooses_the_subsets(noisy_batch):
    """Another key draws other subsets; on clean data both end at the all-pose fit."""
    A, B, _ = noisy_batch
    a = consensus(A, B)
    b = consensus(A, B, key=jax.random.key(5))
    assert float(a.score[0]) != float(b.score[0])
    same = np.asarray(a.inliers).all(-1) & np.asarray(b.inliers).all(-1)
    np.testing.assert_allclose(np.asarray(a.X)[same], np.asarray(b.X)[same], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(subset_size=2), "subset_size must be an integer >= 3"),
        (dict(subset_size=N + 1), "fewer than subset_size"),
        (dict(subsets=0), "subsets must be a positive integer"),
        (dict(quantile=0.0), r"quantile must be in \(0, 1\]"),
        (dict(method="ransac"), "method must be one of"),
        (dict(weights=np.r_[np.ones(4), np.zeros(N - 4)], subset_size=5), "only 4 poses have"),
    ],
)
def test_bad_options(kwargs, match):
    prob = random_problem(15, n=N)
    with pytest.raises(ValueError, match=match):
        jaxcal.consensus(prob.A, prob.B, **kwargs)


def test_bad_poses():
    prob = random_problem(16, n=N)
    B = np.array(prob.B)
    B[3, 0, 0] = 2.0
    with pytest.raises(ValueError, match=r"B\[3\] \(pose 3\)"):
        jaxcal.consensus(prob.A, B)
    A = np.array(prob.A)
    A[:, :3, 3] = 0.0
    with pytest.raises(ValueError, match="translations of A"):
        jaxcal.consensus(A, prob.B)
    with pytest.raises(ValueError, match="at least 3 pose pairs"):
        jaxcal.consensus(prob.A[:2], prob.B[:2])
