"""Real data (../shared/datasets): held-out loop closure against OpenCV, and the convention check.

K-fold cross-validation: fit on all poses but one fold, measure the loop residuals
``A_i X = Z B_i`` of the held-out fold, pool them over the folds. jaxcal's default
``calibrate`` (Kronecker + Levenberg--Marquardt, ``weighting="auto"``) must close held-out
loops at least as well as OpenCV's ``calibrateRobotWorldHandEye`` with SHAH (translation;
rotation within 5%). The numbers of K are chosen so that every training set has the same
size (one compilation per data set): tabb_ds1 88 = 8 x 11, ali2019_kuka_1 30 = 5 x 6.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal.calibration import status_name
from jaxcal.calibration._conventions import convention_check
from jaxcal.cli._solve import calibrate_with_settings
from jaxcal.geometry._host import rigid_inverse as _inv
from jaxcal.io._opencv import opencv_solve

DATA = jaxcal.find_datasets_dir()

pytestmark = pytest.mark.skipif(
    DATA is None,
    reason="real data sets not available: no shared/datasets folder next to the repository "
    "(they are kept outside it; set $JAXCAL_DATASETS to point at them)",
)

FOLDS = {"tabb_ds1": 8, "ali2019_kuka_1": 5}


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def datasets():
    return {
        "tabb_ds1": jaxcal.load_tabb_ds1(DATA),
        "ali2019_kuka_1": jaxcal.load_ali2019_kuka(DATA),
    }


def residuals(A, B, X, Z):
    """Per-pose rotation (deg) and translation residual of A_i X = Z B_i.

    ``jaxcal.pose_residuals`` (rotation angle by atan2), the same metric for every method:
    ``arccos((tr dR - 1) / 2)`` reads the data's rounding (rotation blocks ~1e-6 off
    orthonormal) as ~0.01 deg at residuals of ~0.3 deg, as much as the methods differ.
    """
    res = jaxcal.pose_residuals(*(jnp.asarray(x) for x in (A, B, X, Z)))
    return np.asarray(res.rotation_deg), np.asarray(res.translation)


def opencv_shah(name, A, B):
    """OpenCV SHAH in its own convention, returned as (X, Z) of the data set's form.

    OpenCV solves cTw wTb = cTg gTb with cTw = T_cam<-board (world = board) and
    gTb = T_gripper<-base. tabb_ds1 is in exactly that form. ali2019_kuka_1 has
    A = T_base<-tcp, B = T_board<-cam, so OpenCV gets inv(B), inv(A) (``invert``).
    """
    return opencv_solve(A, B, "shah", invert=name == "ali2019_kuka_1")


def jaxcal_default(A, B):
    """jaxcal.calibrate with its defaults (jitted: the same computation, compiled once). The
    solve must converge; the verdict may call a fold poorly determined (tabb_ds1's narrow
    rotations leave t_X at about 1% of the translation scale, the default bound)."""
    cal = calibrate_with_settings("kronecker", True, "squared")(jnp.asarray(A), jnp.asarray(B))
    assert status_name(cal.status) in ("successful", "poorly_determined")
    return np.asarray(cal.X), np.asarray(cal.Z)


def cross_validate(name, ds):
    A, B = np.asarray(ds.A), np.asarray(ds.B)
    n, k = len(ds), FOLDS[name]
    assert n % k == 0
    order = np.random.default_rng(0).permutation(n)
    folds = np.array_split(order, k)
    methods = {"jaxcal.calibrate (default)": jaxcal_default, "OpenCV SHAH": None}
    pooled = {m: ([], []) for m in methods}
    for test in folds:
        train = np.setdiff1d(order, test)
        for m, fn in methods.items():
            if fn is None:
                X, Z = opencv_shah(name, A[train], B[train])
            else:
                X, Z = fn(A[train], B[train])
            rot, tr = residuals(A[test], B[test], X, Z)
            pooled[m][0].append(rot)
            pooled[m][1].append(tr)
    return {
        m: (np.median(np.concatenate(r)), np.median(np.concatenate(t)))
        for m, (r, t) in pooled.items()
    }


@pytest.mark.parametrize(
    "name",
    [
        "tabb_ds1",
        "ali2019_kuka_1",
    ],
)
@pytest.mark.slow
def test_cross_validation_against_opencv(name, datasets):
    pytest.importorskip("cv2")
    ds = datasets[name]
    table = cross_validate(name, ds)
    print(f"\n{name}: {FOLDS[name]}-fold cross-validation, median held-out loop residuals")
    print(f"  {'method':<30}{'rot (deg)':>12}{'trans (' + ds.units + ')':>14}")
    for m, (r, t) in table.items():
        print(f"  {m:<30}{r:>12.5f}{t:>14.6g}")
    rot_j, tr_j = table["jaxcal.calibrate (default)"]
    rot_cv, tr_cv = table["OpenCV SHAH"]
    assert tr_j <= tr_cv, f"{name}: held-out translation {tr_j:.6g} > OpenCV SHAH {tr_cv:.6g}"
    assert rot_j <= 1.05 * rot_cv, (
        f"{name}: held-out rotation {rot_j:.6g} deg > 1.05 x OpenCV SHAH {rot_cv:.6g} deg"
    )


def test_convention_check_on_real_data(datasets):
    """The files as given: tabb's robot poses are T_hand<-base, ali's T_base<-tcp; both
    camera lists are PnP's T_cam<-board. The check must find exactly that, clearly."""
    tabb, ali = datasets["tabb_ds1"], datasets["ali2019_kuka_1"]
    cases = {
        # name: (robot poses as in the file, camera poses as in the file, truth)
        "tabb_ds1": (tabb.B, tabb.A, ("flange<-base", "cam<-board")),
        "ali2019_kuka_1": (ali.A, _inv(ali.B), ("base<-flange", "cam<-board")),
    }
    for name, (robot, camera, truth) in cases.items():
        # Claiming the usual directions: tabb must be told to pass flange<-base.
        rep = convention_check(robot, camera, "eye-in-hand", units=datasets[name].units)
        print(f"\n{name}:\n{rep.format()}")
        assert rep.clear and rep.margin > 10, rep.format()
        assert rep.recommended == truth
        assert rep.ok == (truth == ("base<-flange", "cam<-board"))
        assert rep.units_hint is None
        if not rep.ok:
            assert "--robot-direction flange<-base" in rep.message
        # Claiming each of the four combinations, the same truth comes out.
        for rd in ("base<-flange", "flange<-base"):
            for cd in ("cam<-board", "board<-cam"):
                rep = convention_check(robot, camera, "eye-in-hand", rd, cd)
                assert rep.recommended == truth and rep.clear
                assert rep.ok == ((rd, cd) == truth)
        # Mixed units (camera poses in the other unit) are detected.
        cam = np.array(camera)
        cam[:, :3, 3] *= 1e-3 if datasets[name].units == "mm" else 1e3
        rep = convention_check(robot, cam, "eye-in-hand", *truth)
        assert rep.units_hint is not None and not rep.ok, rep.format()
