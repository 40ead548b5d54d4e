"""Input validation: clear ValueErrors outside jit, no crash (non-finite output) inside it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import JIT, METHOD_NAMES, SOLVERS, random_problem
from jaxcal.geometry._validate import POSES_NONFINITE, POSES_NOT_RIGID, POSES_OK


@pytest.fixture(scope="module")
def good():
    p = random_problem(3, (), 5)
    return np.array(p.A), np.array(p.B)


def _modified(A, index, fn):
    A = A.copy()
    A[index] = fn(A[index])
    return A


def _reflect(T):
    T = T.copy()
    T[:3, :3] = T[:3, :3] @ np.diag([1.0, 1.0, -1.0])
    return T


def _scale_rotation(T):
    T = T.copy()
    T[:3, :3] *= 1.01
    return T


def _bad_last_row(T):
    T = T.copy()
    T[3, 2] = 1e-3
    return T


def _transposed(T):  # translation in the last row: a common layout mistake
    return T.T.copy()


def _set(value, where=(0, 1)):
    def f(T):
        T = T.copy()
        T[where] = value
        return T

    return f


# (which argument, pose index, modification, message regex)
BAD_VALUES = {
    "nan": ("A", 2, _set(np.nan), r"A\[2\] \(pose 2\) contains non-finite values \(nan or inf\)"),
    "inf": ("B", 4, _set(np.inf, (1, 3)), r"B\[4\] \(pose 4\) contains non-finite values"),
    "not_orthonormal": (
        "B",
        1,
        _scale_rotation,
        r"B\[1\] \(pose 1\): rotation block is not orthonormal",
    ),
    "reflection": (
        "A",
        3,
        _reflect,
        r"A\[3\] \(pose 3\): rotation block has determinant -1, expected \+1 \(a reflection",
    ),
    "bad_last_row": ("A", 0, _bad_last_row, r"A\[0\] \(pose 0\): last row must be \[0, 0, 0, 1\]"),
    "transposed": ("B", 2, _transposed, r"B\[2\] \(pose 2\): last row must be \[0, 0, 0, 1\]"),
}


@pytest.mark.parametrize("case", list(BAD_VALUES))
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_bad_values_raise(good, name, case):
    A, B = good
    which, index, fn, msg = BAD_VALUES[case]
    if which == "A":
        A = _modified(A, index, fn)
    else:
        B = _modified(B, index, fn)
    with pytest.raises(ValueError, match=msg):
        SOLVERS[name](A, B)
    with pytest.raises(ValueError, match=msg):
        jaxcal.check_pose_pairs(A, B)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_bad_shapes_raise(good, name):
    A, B = good
    f = SOLVERS[name]
    with pytest.raises(ValueError, match=r"at least 3 pose pairs are needed .* got 2"):
        f(A[:2], B[:2])
    with pytest.raises(ValueError, match=r"same number of poses: A has 5, B has 4"):
        f(A, B[:4])
    with pytest.raises(ValueError, match=r"A must be an array of 4x4 .* got shape \(5, 3, 4\)"):
        f(A[:, :3, :], B)
    with pytest.raises(ValueError, match=r"B must be an array of 4x4 .* got shape \(4, 4\)"):
        f(A, B[0])
    with pytest.raises(
        ValueError, match=r"same batch shape: got \(2, 5, 4, 4\) and \(3, 5, 4, 4\)"
    ):
        f(np.stack([A, A]), np.stack([B, B, B]))
    # shape errors are raised under jit too (shapes are static)
    with pytest.raises(ValueError, match=r"same number of poses"):
        JIT[name](A, B[:4])
    with pytest.raises(ValueError, match=r"at least 3 pose pairs"):
        JIT[name](A[:2], B[:2])


def test_batched_error_names_problem_and_pose(good):
    A, B = good
    A2 = np.stack([A, A])
    A2[1, 3, 0, 0] = np.nan
    with pytest.raises(
        ValueError, match=r"A\[1, 3\] \(pose 3 of problem \(1,\)\) contains non-finite"
    ):
        jaxcal.kronecker(A2, np.stack([B, B]))


def test_printed_precision_is_accepted(good):
    """Poses written with six decimals (orthonormal to ~1e-6) pass the default tolerance."""
    A, B = good
    jaxcal.check_pose_pairs(np.round(A, 6), np.round(B, 6))
    # and an integer array is accepted (converted to float)
    jaxcal.check_pose_pairs(
        np.tile(np.eye(4, dtype=np.int64), (3, 1, 1)), np.tile(np.eye(4, dtype=np.int64), (3, 1, 1))
    )


def test_eager_validating_path(good):
    """The default (plain, check=True) call on valid data solves the problem, and computes
    what the jitted call computes (one code path).

    All four solvers share this path (``solve_batched``); each compiles its own program, so
    it is run for one solver only here (all four in the slow tier's plain-call test).
    """
    A, B = good
    X, Z = jaxcal.shah(A, B)
    p = random_problem(3, (), 5)
    np.testing.assert_allclose(X, p.X, atol=1e-9)
    np.testing.assert_allclose(Z, p.Z, atol=1e-9)
    Xj, Zj = JIT["shah"](A, B)
    np.testing.assert_allclose(X, Xj, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Z, Zj, rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_plain_call_equals_jit(good, name):
    """Plain (validating) and jitted calls of every solver agree to 1e-12."""
    A, B = good
    X, Z = SOLVERS[name](A, B)
    Xj, Zj = JIT[name](A, B)
    np.testing.assert_allclose(X, Xj, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Z, Zj, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_nan_under_jit_gives_nonfinite_output(good, name):
    A, B = good
    A_nan = _modified(A, 2, _set(np.nan))
    B_inf = _modified(B, 0, _set(np.inf, (0, 3)))
    for AA, BB in ((A_nan, B), (A, B_inf)):
        X, Z = JIT[name](AA, BB)  # traced: values are not checked, nothing raises
        assert not (bool(jnp.all(jnp.isfinite(X))) and bool(jnp.all(jnp.isfinite(Z))))


def test_pose_pairs_status_under_jit(good):
    A, B = good
    problems = {
        "ok": (A, B, POSES_OK),
        "printed": (np.round(A, 6), np.round(B, 6), POSES_OK),
        "nan_A": (_modified(A, 2, _set(np.nan)), B, POSES_NONFINITE),
        "inf_B": (A, _modified(B, 1, _set(-np.inf)), POSES_NONFINITE),
        "scaled": (A, _modified(B, 1, _scale_rotation), POSES_NOT_RIGID),
        "reflection": (_modified(A, 3, _reflect), B, POSES_NOT_RIGID),
        "last_row": (_modified(A, 0, _bad_last_row), B, POSES_NOT_RIGID),
        "nan_and_reflection": (
            _modified(_modified(A, 3, _reflect), 1, _set(np.nan)),
            B,
            POSES_NONFINITE,
        ),
    }
    AA = jnp.asarray(np.stack([p[0] for p in problems.values()]))
    BB = jnp.asarray(np.stack([p[1] for p in problems.values()]))
    expected = np.array([p[2] for p in problems.values()])
    status = jax.jit(jaxcal.pose_pairs_status)(AA, BB)
    assert status.shape == (len(problems),)
    np.testing.assert_array_equal(status, expected)
    # batch dims are kept, and the eager call agrees
    status2 = jax.jit(jaxcal.pose_pairs_status)(
        AA.reshape(2, 4, 5, 4, 4), BB.reshape(2, 4, 5, 4, 4)
    )
    np.testing.assert_array_equal(status2, expected.reshape(2, 4))
    np.testing.assert_array_equal(jaxcal.pose_pairs_status(AA, BB), expected)
    # the tolerance is honoured
    loose = jax.jit(jaxcal.pose_pairs_status, static_argnames="atol")(AA, BB, atol=0.1)
    assert int(loose[list(problems).index("scaled")]) == POSES_OK


def test_from_opencv_errors():
    R = np.tile(np.eye(3), (4, 1, 1))
    t = np.zeros((4, 3, 1))
    with pytest.raises(ValueError, match="same length"):
        jaxcal.from_opencv(R, t, R[:3], t[:3])
    with pytest.raises(
        ValueError, match="R_world2cam must hold 3x3 rotation matrices or rotation vectors"
    ):
        jaxcal.from_opencv(np.zeros((4, 2, 2)), t, R, t)
    with pytest.raises(ValueError, match="t_base2gripper must hold 3-vectors"):
        jaxcal.from_opencv(R, t, R, np.zeros((4, 2)))


def _rotation_only(seed, batch=()):
    """Noise-free poses with every translation of ``A`` zero (``B = Z^-1 A X``)."""
    p = random_problem(seed, batch, 5)
    A = np.array(p.A)
    A[..., :3, 3] = 0.0
    B = np.linalg.inv(np.asarray(p.Z))[..., None, :, :] @ A @ np.asarray(p.X)[..., None, :, :]
    return A, B, p


def test_kronecker_refuses_zero_robot_translations():
    """Eq. (19)'s right-hand side is ``-t_A``: with every ``t_A = 0`` its solution is 0 and the
    projected rotations arbitrary, so ``kronecker`` raises (naming the problem); the other
    solvers recover the rotations exactly; a single nonzero ``t_A`` row passes."""
    A, B, p = _rotation_only(41)
    with pytest.raises(ValueError, match="translations of A are .* zero"):
        jaxcal.kronecker(A, B)
    for name in ("dual_quaternion", "shah", "zhuang"):
        X, Z = JIT[name](A, B)
        np.testing.assert_allclose(X[:3, :3], p.X[:3, :3], atol=1e-10, err_msg=name)
        np.testing.assert_allclose(Z[:3, :3], p.Z[:3, :3], atol=1e-10, err_msg=name)
    # What the check prevents: arbitrary rotations, silently (unchecked, as inside jit).
    X, _ = JIT["kronecker"](A, B)
    assert np.max(np.abs(np.asarray(X)[:3, :3] - np.asarray(p.X)[:3, :3])) > 0.1
    # Batched: the message names the problem.
    Ab, Bb, pb = _rotation_only(42, (3,))
    q = random_problem(43, (3,), 5)
    Ab[0], Bb[0] = np.asarray(q.A[0]), np.asarray(q.B[0])
    with pytest.raises(ValueError, match=r"problem \(1,\)"):
        jaxcal.kronecker(Ab, Bb)
    # A zero-weight pose may hold anything; the weighted poses here have real translations.
    A2, B2 = np.array(q.A[1]), np.array(q.B[1])
    A2[0] = np.nan
    X2, _ = jaxcal.kronecker(A2, B2, weights=np.array([0.0, 1, 1, 1, 1]))
    assert np.isfinite(np.asarray(X2)).all()
