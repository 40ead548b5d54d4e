"""Which directions of the robot and camera pose lists close the loop ``A_i X = Z B_i``.

Inverting *both* lists turns ``A_i X = Z B_i`` into ``A_i^-1 Z = X B_i^-1``: the loop
closes just as well, with ``X`` and ``Z`` swapped. Loop closure therefore only tells whether
the two directions are *consistent*; :func:`convention_check` breaks the remaining tie by two
cues: a camera pose ``T_cam<-board`` has the board in front of the camera (``t_z > 0``,
cheirality), which decides the camera direction whenever the camera poses come from PnP;
failing that, the hand-eye offset (the flange-to-camera, or flange-to-board, transform) is
normally the shorter of the two unknown translations. Frames and set-ups:
:mod:`jaxcal.calibration._setups`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry._host import float64, rigid_inverse
from ..linear import LINEAR_METHODS
from ..refinement._residuals import pose_residuals
from ._convention_report import ConventionReport, ConventionRow
from ._diagnosis import input_findings, order_finding, stations_finding
from ._setups import (
    CAMERA_DIRECTIONS,
    FRAMES,
    ROBOT_DIRECTIONS,
    SETUPS,
    _as_poses,
    _check_direction,
    _check_setup,
    _flip,
    pose_pairs,
)

__all__ = [
    "CAMERA_DIRECTIONS",
    "FRAMES",
    "ROBOT_DIRECTIONS",
    "SETUPS",
    "ConventionReport",
    "ConventionRow",
    "convention_check",
    "pose_pairs",
]


#: Scale factors tried on the camera translations for the units hint.
_UNIT_FACTORS = (1.0, 1000.0, 0.001)

#: A combination "closes the loop clearly" when the other direction class's score is at
#: least this many times worse.
CLEAR_MARGIN = 5.0
#: The units hint is given when rescaling the camera translations improves the
#: translation residual by at least this factor.
UNITS_MARGIN = 5.0


@functools.cache
def _fit_fn(method: str):
    """Jitted ``(A, B) -> (X, Z, rotation_deg, translation)`` for stacked interpretations."""
    solver = LINEAR_METHODS[method]

    @jax.jit
    def fit(A, B):
        X, Z = solver(A, B, check=False)
        res = pose_residuals(A, B, X, Z)
        return X, Z, res.rotation_deg, res.translation

    return fit


def _fit_all(A, B, method: str):
    with float64():
        out = _fit_fn(method)(jnp.asarray(A, jnp.float64), jnp.asarray(B, jnp.float64))
        return tuple(np.asarray(v, dtype=np.float64) for v in out)


def _unit_phrase(
    factor: float, robot_units: str | None, camera_units: str | None, before, after, units
) -> str:
    if factor > 1:
        guess = "metres while the robot's are millimetres"
        fix = "--camera-units m --robot-units mm"
    else:
        guess = "millimetres while the robot's are metres"
        fix = "--camera-units mm --robot-units m"
    declared = ""
    if robot_units or camera_units:
        declared = (
            f" (declared: robot {robot_units or '?'}, camera {camera_units or '?'}; "
            "one of them is wrong)"
        )
    how = "larger" if factor > 1 else "smaller"
    size = max(factor, 1.0 / factor)
    return (
        f"the loop closes far better with the camera translations {size:g}x {how} "
        f"(median translation residual {before:.3g} -> {after:.3g} {units or 'units'}): they "
        f"look like {guess}{declared}; pass {fix}"
    )


def convention_check(
    robot_poses,
    camera_poses,
    setup: str = "eye-in-hand",
    robot_direction: str = "base<-flange",
    camera_direction: str = "cam<-board",
    method: str = "shah",
    *,
    units: str | None = None,
    robot_units: str | None = None,
    camera_units: str | None = None,
    robot_name: str = "the robot poses",
    camera_name: str = "the camera poses",
) -> ConventionReport:
    """Which directions of the two pose lists close the loop ``A_i X = Z B_i``?

    Fits all four combinations of inverting (or not) the robot and the camera poses with
    the linear ``method``, in one batched call, and compares the median rotation and
    translation residuals (see the module docstring for why two of the four are equivalent
    and how the tie between them is broken). Also tries the camera translations scaled by
    1000 and 1/1000 and says so when that fits far better (mixed m / mm). ``units`` only
    labels the table; ``robot_units`` / ``camera_units`` (what the user declared) only
    appear in the units hint.

    Before the judgement, :mod:`jaxcal.calibration._diagnosis` looks for inputs that make it
    meaningless (no motion, the same list twice, the lists swapped, too few stations); what
    it finds is in ``report.findings``, and an error among them is ``report.message``.

    **Arguments:** as :func:`pose_pairs` (the directions the user claims), and ``method``,
    one of the linear solvers' names (:data:`jaxcal.LINEAR_METHODS`); ``robot_name``,
    ``camera_name``: how the findings' messages name the two lists.

    **Returns:** a :class:`ConventionReport`; ``report.ok`` is ``False`` when the given
    directions are not the ones that close the loop, and ``report.message`` says what to
    pass instead.
    """
    _check_setup(setup)
    _check_direction(robot_direction, ROBOT_DIRECTIONS, "robot_direction")
    _check_direction(camera_direction, CAMERA_DIRECTIONS, "camera_direction")
    if method not in LINEAR_METHODS:
        raise ValueError(f"method must be one of {sorted(LINEAR_METHODS)}, got {method!r}")
    robot = _as_poses(robot_poses, "robot_poses")
    camera = _as_poses(camera_poses, "camera_poses")
    if robot.shape[0] != camera.shape[0]:
        raise ValueError(
            f"robot and camera poses must pair one to one, got {robot.shape[0]} and "
            f"{camera.shape[0]}"
        )

    combos = [
        (rd, cd)
        for rd in (robot_direction, _flip(robot_direction, ROBOT_DIRECTIONS))
        for cd in (camera_direction, _flip(camera_direction, CAMERA_DIRECTIONS))
    ]
    # Stack 4 combinations x 3 camera unit factors as one batch of 12 problems.
    As, Bs, cam_board = [], [], []
    for rd, cd in combos:
        A, B = pose_pairs(robot, camera, setup, rd, cd)
        cam_board.append(rigid_inverse(B))
        for f in _UNIT_FACTORS:
            Bf = B.copy()
            Bf[:, :3, 3] *= f
            As.append(A)
            Bs.append(Bf)
    X, Z, rot, trans = _fit_all(np.stack(As), np.stack(Bs), method)
    k = len(_UNIT_FACTORS)
    rot = rot.reshape(4, k, -1)
    trans = trans.reshape(4, k, -1)
    X = X.reshape(4, k, 4, 4)
    Z = Z.reshape(4, k, 4, 4)

    scale = float(np.sqrt(np.mean(np.sum(robot[:, :3, 3] ** 2, axis=-1))))
    scale = scale if scale > 0 else 1.0
    med_rot = np.median(rot, axis=-1)  # (4, k)
    med_trans = np.median(trans, axis=-1)
    med_rot = np.where(np.isfinite(med_rot), med_rot, np.inf)
    med_trans = np.where(np.isfinite(med_trans), med_trans, np.inf)
    scores = np.radians(med_rot) + med_trans / scale

    rows = []
    for c, (rd, cd) in enumerate(combos):
        best_f = int(np.argmin(scores[c]))
        # Only call it a units problem if the improvement is large.
        if not med_trans[c, best_f] * UNITS_MARGIN < med_trans[c, 0]:
            best_f = 0
        rows.append(
            ConventionRow(
                robot_direction=rd,
                camera_direction=cd,
                rotation_deg=float(med_rot[c, 0]),
                translation=float(med_trans[c, 0]),
                translation_relative=float(med_trans[c, 0] / scale),
                score=float(scores[c, best_f]),
                board_in_front=float(np.mean(cam_board[c][:, 2, 3] > 0)),
                t_X=float(np.linalg.norm(X[c, 0, :3, 3])),
                t_Z=float(np.linalg.norm(Z[c, 0, :3, 3])),
                unit_factor=float(_UNIT_FACTORS[best_f]),
                unit_translation=float(med_trans[c, best_f]),
            )
        )

    # Direction classes: {given, both flipped} (rows 0, 3) and {one flipped} (rows 1, 2).
    class_scores = [min(rows[0].score, rows[3].score), min(rows[1].score, rows[2].score)]
    win = int(np.argmin(class_scores))
    lose_score, win_score = class_scores[1 - win], class_scores[win]
    failed = not np.isfinite(win_score)
    if failed:
        margin = float("nan")
    elif win_score > 0:
        margin = float(lose_score / win_score)
    else:
        margin = float("inf")
    clear = bool(not failed and margin >= CLEAR_MARGIN)
    pair = (0, 3) if win == 0 else (1, 2)
    best, tie_break = _tie_break(rows, pair, setup)

    best_row = rows[best]
    units_hint = None
    if best_row.unit_factor != 1.0:
        units_hint = _unit_phrase(
            best_row.unit_factor,
            robot_units,
            camera_units,
            best_row.translation,
            best_row.unit_translation,
            units,
        )
    findings = list(input_findings(robot, camera, robot_name, camera_name))
    if not findings:
        swap = order_finding(
            robot, camera, robot_name, camera_name, (best_row.t_X, best_row.t_Z), setup
        )
        few = stations_finding(robot.shape[0], clear, best == 0)
        findings += [f for f in (swap, few) if f is not None]
    errors = [f for f in findings if f.severity == "error"]
    ok = best == 0 and clear and not errors
    message = ""
    if failed:
        message = (
            f"The {method} fit failed (non-finite result) for every interpretation: the "
            "poses are degenerate (e.g. all rotations about one axis, or all equal) or not "
            "paired; the directions cannot be checked."
        )
    elif not clear:
        message = (
            "No interpretation closes the loop clearly "
            f"(best {best_row.rotation_deg:.3g} deg / {best_row.translation:.4g} "
            f"{units or 'units'}, margin {margin:.2g}x): check that pose i of both files was "
            "taken at the same station, the set-up (eye-in-hand or eye-to-hand), the units, "
            "and that the rotations vary about at least two axes."
        )
    elif best != 0:
        message = _fix_message(robot_direction, camera_direction, best_row, setup)
    if units_hint and clear:
        hint = units_hint[0].upper() + units_hint[1:] + "."
        message = f"{message} Also: {hint}" if message else hint
    few = [f for f in findings if f.kind == "too_few_stations"]
    if errors:
        message = errors[0].message[0].upper() + errors[0].message[1:] + "."
    elif few:
        message = few[0].message[0].upper() + few[0].message[1:] + "."
    return ConventionReport(
        setup=setup,
        method=method,
        robot_direction=robot_direction,
        camera_direction=camera_direction,
        rows=tuple(rows),
        best=best,
        ok=ok and units_hint is None,
        clear=clear,
        margin=margin,
        tie_break=tie_break,
        units_hint=units_hint,
        message=message,
        units=units,
        findings=tuple(findings),
    )


def _tie_break(rows, pair, setup: str) -> tuple[int, str]:
    """Choose between the two loop-equivalent combinations ``pair`` (X and Z swapped)."""
    i, j = pair
    fi, fj = rows[i].board_in_front, rows[j].board_in_front
    if max(fi, fj) >= 0.9 and min(fi, fj) <= 0.1:
        k = i if fi > fj else j
        return k, (
            f"the board is in front of the camera (t_z > 0 in T_cam<-board) at "
            f"{100 * rows[k].board_in_front:.0f}% of the stations only with the camera poses "
            f"read as {rows[k].camera_direction}"
        )

    # Weak prior: the hand-mounted offset is the shorter translation.
    # eye-in-hand: |t_X| (flange->camera) < |t_Z| (base->board);
    # eye-to-hand: |t_Z| (flange->board) < |t_X| (base->camera).
    def plausible(r):
        return r.t_X < r.t_Z if setup == "eye-in-hand" else r.t_Z < r.t_X

    pi, pj = plausible(rows[i]), plausible(rows[j])
    if pi != pj:
        k = i if pi else j
        short = "X" if setup == "eye-in-hand" else "Z"
        return k, (
            "weak evidence only (the board-in-front test is inconclusive): the "
            f"flange-mounted transform {short} is the shorter translation with the poses read "
            f"this way; the alternative, {rows[j if k == i else i].robot_direction} / "
            f"{rows[j if k == i else i].camera_direction}, closes the loop equally well with X "
            "and Z swapped"
        )
    return i, (
        "inconclusive (board-in-front and translation-length tests both undecided): kept the "
        f"given camera direction; {rows[j].robot_direction} / {rows[j].camera_direction} "
        "closes the loop equally well with X and Z swapped"
    )


def _fix_message(robot_direction, camera_direction, best: ConventionRow, setup: str) -> str:
    parts, flags = [], []
    if best.robot_direction != robot_direction:
        parts.append(f"your robot poses look like {best.robot_direction}")
        flags.append(f"--robot-direction {best.robot_direction}")
    if best.camera_direction != camera_direction:
        parts.append(f"your camera poses look like {best.camera_direction}")
        flags.append(f"--camera-direction {best.camera_direction}")
    msg = (
        f"The given directions do not close the loop: {' and '.join(parts)}. Pass "
        f"{' '.join(flags)}, or invert those poses."
    )
    if best.robot_direction != robot_direction and best.camera_direction == camera_direction:
        other = "eye-to-hand" if setup == "eye-in-hand" else "eye-in-hand"
        msg += (
            f" (If the robot poses really are {robot_direction}, the set-up is {other}: "
            f"pass --setup {other}.)"
        )
    return msg
