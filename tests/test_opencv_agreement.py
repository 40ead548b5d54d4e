"""Agreement with OpenCV's calibrateRobotWorldHandEye (SHAH and LI).

OpenCV solves ``cTw_i wTb = cTg gTb_i``: ``A = world2cam``, ``B = base2gripper``,
``X = base2world``, ``Z = gripper2cam``; :func:`jaxcal.from_opencv` / :func:`jaxcal.to_opencv`
translate.
"""

from functools import cache

import numpy as np
import pytest

import jaxcal
from helpers import JIT, Problem, perturb, random_problem, rotation_error, solution_errors
from jaxcal.io._opencv import opencv_solve as _opencv_solve

cv2 = pytest.importorskip("cv2")
if not hasattr(cv2, "calibrateRobotWorldHandEye"):
    pytest.skip("this OpenCV has no calibrateRobotWorldHandEye", allow_module_level=True)

# jaxcal solves all problems in one batched call, of the shape the solver tests compile
# anyway (2000 problems of 10 poses); OpenCV is called once per problem.
BATCH, N = 2000, 10
SCALE_MM = 300.0  # translations of hundreds of millimetres


def opencv_inputs(A, B):
    A, B = np.asarray(A), np.asarray(B)
    return (list(A[:, :3, :3]), list(A[:, :3, 3:4]), list(B[:, :3, :3]), list(B[:, :3, 3:4]))


def opencv_solve(A, B, method):
    name = "shah" if method == cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH else "li"
    return _opencv_solve(A, B, name)


def opencv_batch(A, B, method, count=BATCH):
    out = [opencv_solve(A[i], B[i], method) for i in range(count)]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def to_jaxcal(A, B):
    """Round trip through OpenCV's argument convention (what a user would write)."""
    A, B = np.asarray(A), np.asarray(B)
    R_w2c, t_w2c = A[..., :3, :3], A[..., :3, 3:4]
    R_b2g, t_b2g = B[..., :3, :3], B[..., :3, 3:4]
    return jaxcal.from_opencv(R_w2c, t_w2c, R_b2g, t_b2g)


def max_difference(T1, T2):
    """(max rotation difference in rad, max relative translation difference)."""
    T1, T2 = np.asarray(T1), np.asarray(T2)
    rot = rotation_error(T1, T2).max()
    tr = (
        np.linalg.norm(T1[..., :3, 3] - T2[..., :3, 3], axis=-1)
        / np.linalg.norm(T2[..., :3, 3], axis=-1)
    ).max()
    return float(rot), float(tr)


@cache
def clean_problem() -> Problem:
    return random_problem(31, (BATCH,), N, SCALE_MM)


@cache
def noisy_problem():
    """0.5 degree / 1 mm noise, each in the frame where the sensor makes it.

    The camera pose ``A = T_cam<-board`` is perturbed about the board (``A exp(xi)``); the
    robot pose ``P = T_base<-gripper = inv(B)`` at the flange (``P exp(xi)``, i.e.
    ``B <- exp(-xi) B``).
    """
    p = clean_problem()
    A = perturb(32, p.A, np.radians(0.5), 1.0, side="right")
    B = perturb(33, p.B, np.radians(0.5), 1.0, side="left")
    return p._replace(A=A, B=B)


def test_from_opencv_to_opencv_round_trip():
    p = clean_problem()
    A, B = to_jaxcal(p.A[0], p.B[0])
    np.testing.assert_allclose(A, p.A[0], atol=0)
    np.testing.assert_allclose(B, p.B[0], atol=0)
    # rotation vectors (as cv2.Rodrigues gives them) are accepted too
    rvecs = [cv2.Rodrigues(np.asarray(R))[0] for R in np.asarray(p.A[0, :, :3, :3])]
    A2, _ = jaxcal.from_opencv(
        rvecs,
        list(np.asarray(p.A[0, :, :3, 3:4])),
        list(np.asarray(p.B[0, :, :3, :3])),
        list(np.asarray(p.B[0, :, :3, 3:4])),
    )
    np.testing.assert_allclose(A2, p.A[0], atol=1e-12)
    R_b2w, t_b2w, R_g2c, t_g2c = jaxcal.to_opencv(p.X[0], p.Z[0])
    assert t_b2w.shape == (3, 1) and t_g2c.shape == (3, 1)
    np.testing.assert_array_equal(R_b2w, p.X[0, :3, :3])
    np.testing.assert_array_equal(t_g2c[:, 0], p.Z[0, :3, 3])
    # OpenCV agrees that X = base2world and Z = gripper2cam
    X_cv, Z_cv = opencv_solve(p.A[0], p.B[0], cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    np.testing.assert_allclose(X_cv, p.X[0], atol=1e-8 * SCALE_MM)
    np.testing.assert_allclose(Z_cv, p.Z[0], atol=1e-8 * SCALE_MM)


@pytest.mark.parametrize(
    "name, method",
    [("shah", "CALIB_ROBOT_WORLD_HAND_EYE_SHAH"), ("kronecker", "CALIB_ROBOT_WORLD_HAND_EYE_LI")],
)
def test_noise_free_agreement(name, method):
    p = clean_problem()
    A, B = to_jaxcal(p.A, p.B)
    X, Z = JIT[name](A, B)
    k = 50  # OpenCV trials (each a Python call)
    X, Z = np.asarray(X), np.asarray(Z)
    X_cv, Z_cv = opencv_batch(p.A, p.B, getattr(cv2, method), k)
    for ours, theirs, truth in ((X[:k], X_cv, p.X[:k]), (Z[:k], Z_cv, p.Z[:k])):
        rot, tr = max_difference(ours, theirs)
        assert rot < 1e-8 and tr < 1e-8, (name, rot, tr)
        rot, tr = max_difference(theirs, truth)
        assert rot < 1e-8 and tr < 1e-8, (method, rot, tr)


def test_noisy_shah_matches_opencv_shah():
    """Same algorithm, same answer on noisy data (to 1e-6; in practice round-off)."""
    p = noisy_problem()
    X, Z = (np.asarray(T)[:200] for T in JIT["shah"](p.A, p.B))
    X_cv, Z_cv = opencv_batch(p.A, p.B, cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, 200)
    for ours, theirs in ((X, X_cv), (Z, Z_cv)):
        rot, tr = max_difference(ours, theirs)
        print(
            f"\nshah vs OpenCV SHAH (noisy): rotation {rot:.1e} rad, translation {tr:.1e} relative"
        )
        assert rot < 1e-6 and tr < 1e-6


@pytest.mark.slow
def test_kronecker_at_least_as_accurate_as_opencv_li():
    """Median error vs truth over 2000 noisy trials: jaxcal.kronecker <= OpenCV LI.

    Both solve the same linear system, but jaxcal divides all translations by their RMS
    length first (unit equivariance) while OpenCV uses them as given, here in millimetres,
    which weighs the translation rows ~300x more than the rotation rows; and jaxcal
    re-solves the translations with the projected R_Z. Which weighting gives the better
    rotations depends on the noise model; for this one (board-frame camera noise,
    flange-frame robot noise) R_X is close to a tie, hence the 2000 trials (OpenCV is called
    once per trial, so this test is in the slow tier). The figures are in
    docs/design-linear.md.
    """
    p = noisy_problem()
    X, Z = JIT["kronecker"](p.A, p.B)
    X_cv, Z_cv = opencv_batch(p.A, p.B, cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)
    ours = {k: float(np.median(v)) for k, v in solution_errors(X, Z, p.X, p.Z).items()}
    theirs = {k: float(np.median(v)) for k, v in solution_errors(X_cv, Z_cv, p.X, p.Z).items()}
    shah = {
        k: float(np.median(v)) for k, v in solution_errors(*JIT["shah"](p.A, p.B), p.X, p.Z).items()
    }

    def fmt(d):
        return (
            f"X {np.degrees(d['rot_X']):.3f} deg / {d['trans_X']:.4f}, "
            f"Z {np.degrees(d['rot_Z']):.3f} deg / {d['trans_Z']:.4f}"
        )

    print(
        f"\nmedian errors, kronecker: {fmt(ours)}\n  OpenCV LI: {fmt(theirs)}"
        f"\n  shah:      {fmt(shah)}"
    )
    for k in ours:
        assert ours[k] <= theirs[k], (k, ours[k], theirs[k])
