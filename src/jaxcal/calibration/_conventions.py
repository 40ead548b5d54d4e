"""Named set-ups (eye-in-hand, eye-to-hand), pose directions, and a check of both.

Frames and names (``T_a<-b`` maps coordinates in frame ``b`` to frame ``a``):

* ``base``: the robot's base frame; ``flange``: its flange (or tool, TCP) frame;
* ``cam``: the camera frame (OpenCV: ``z`` along the optical axis);
* ``board``: the calibration target (chessboard, ChArUco, AprilTag grid).

Inputs are the robot poses (from the controller, usually ``T_base<-flange``) and the camera
poses (from PnP / ``solvePnP`` / ``calibrateCamera``, usually ``T_cam<-board``), one pair per
station, in the same order.

**Eye-in-hand** (camera on the flange, board fixed in the world)::

    T_base<-flange_i . T_flange<-cam = T_base<-board . T_board<-cam_i
          A_i               X               Z              B_i

so ``A_i = T_base<-flange_i``, ``B_i = inv(T_cam<-board_i)``, ``X = T_flange<-cam`` (the
hand-eye transform) and ``Z = T_base<-board`` (where the board is).

**Eye-to-hand** (camera fixed in the world, board on the flange)::

    T_flange<-base_i . T_base<-cam = T_flange<-board . T_board<-cam_i
          A_i              X               Z              B_i

so ``A_i = inv(T_base<-flange_i)``, ``B_i = inv(T_cam<-board_i)``, ``X = T_base<-cam``
(where the camera is) and ``Z = T_flange<-board`` (where the board sits on the flange).

Which combinations can the data tell apart? Inverting *both* lists turns
``A_i X = Z B_i`` into ``A_i^-1 Z = X B_i^-1``: the loop closes just as well, with ``X`` and
``Z`` swapped. Loop closure therefore only tells whether the two directions are *consistent*;
:func:`convention_check` breaks the remaining tie by two cues: a camera pose
``T_cam<-board`` has the board in front of the camera (``t_z > 0``, cheirality), which
decides the camera direction whenever the camera poses come from PnP; failing that, the
hand-eye offset (the flange-to-camera, or flange-to-board, transform) is normally the
shorter of the two unknown translations.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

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

#: Named set-ups.
SETUPS = ("eye-in-hand", "eye-to-hand")
#: Directions of the robot poses: the usual controller output ``T_base<-flange``, or its
#: inverse.
ROBOT_DIRECTIONS = ("base<-flange", "flange<-base")
#: Directions of the camera poses: PnP's ``T_cam<-board``, or its inverse.
CAMERA_DIRECTIONS = ("cam<-board", "board<-cam")

#: Frame names of ``A_i``, ``B_i``, ``X`` and ``Z`` per set-up, and a description of X, Z.
FRAMES = {
    "eye-in-hand": {
        "A": "T_base<-flange",
        "B": "T_board<-cam",
        "X": "T_flange<-cam",
        "Z": "T_base<-board",
        "X_meaning": "hand-eye: the camera's pose in the flange frame",
        "Z_meaning": "robot-world: the board's pose in the robot base frame",
    },
    "eye-to-hand": {
        "A": "T_flange<-base",
        "B": "T_board<-cam",
        "X": "T_base<-cam",
        "Z": "T_flange<-board",
        "X_meaning": "the fixed camera's pose in the robot base frame",
        "Z_meaning": "the board's pose in the flange frame (how it is mounted)",
    },
}

#: Scale factors tried on the camera translations for the units hint.
_UNIT_FACTORS = (1.0, 1000.0, 0.001)

#: A combination "closes the loop clearly" when the other direction class's score is at
#: least this many times worse.
CLEAR_MARGIN = 5.0
#: The units hint is given when rescaling the camera translations improves the
#: translation residual by at least this factor.
UNITS_MARGIN = 5.0


def _check_setup(setup: str) -> str:
    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {list(SETUPS)}, got {setup!r}")
    return setup


def _check_direction(value: str, allowed: Sequence[str], what: str) -> str:
    if value not in allowed:
        raise ValueError(f"{what} must be one of {list(allowed)}, got {value!r}")
    return value


def _flip(value: str, allowed: Sequence[str]) -> str:
    return allowed[1] if value == allowed[0] else allowed[0]


def _as_poses(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (n, 4, 4), got {T.shape}")
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    """Rigid inverse ``[R^T, -R^T t]`` of ``(..., 4, 4)`` poses (NumPy, exact for rigid T)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def pose_pairs(
    robot_poses,
    camera_poses,
    setup: str = "eye-in-hand",
    robot_direction: str = "base<-flange",
    camera_direction: str = "cam<-board",
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``A_i X = Z B_i`` for a named set-up (NumPy ``float64``, ``(n, 4, 4)``).

    ``robot_poses``: the robot's poses, ``T_base<-flange`` (``robot_direction=
    "base<-flange"``, what controllers report) or ``T_flange<-base``. ``camera_poses``: the
    board's pose seen by the camera, ``T_cam<-board`` (``camera_direction="cam<-board"``,
    what ``solvePnP`` returns) or ``T_board<-cam``. Pose ``i`` of both lists must be taken at
    the same station. ``setup``:

    * ``"eye-in-hand"``: ``A_i = T_base<-flange_i``, ``B_i = T_board<-cam_i``; then
      ``X = T_flange<-cam`` and ``Z = T_base<-board``.
    * ``"eye-to-hand"``: ``A_i = T_flange<-base_i``, ``B_i = T_board<-cam_i``; then
      ``X = T_base<-cam`` and ``Z = T_flange<-board``.

    See :data:`FRAMES`. Units are not touched: both lists must use the same length unit.
    """
    _check_setup(setup)
    _check_direction(robot_direction, ROBOT_DIRECTIONS, "robot_direction")
    _check_direction(camera_direction, CAMERA_DIRECTIONS, "camera_direction")
    R = _as_poses(robot_poses, "robot_poses")
    C = _as_poses(camera_poses, "camera_poses")
    if R.shape[0] != C.shape[0]:
        raise ValueError(
            f"robot_poses and camera_poses must pair one to one, got {R.shape[0]} robot poses "
            f"and {C.shape[0]} camera poses"
        )
    base_flange = R if robot_direction == "base<-flange" else _inv(R)
    board_cam = _inv(C) if camera_direction == "cam<-board" else C
    A = base_flange if setup == "eye-in-hand" else _inv(base_flange)
    return np.ascontiguousarray(A), np.ascontiguousarray(board_cam)


# ---------------------------------------------------------------------------------------
# Convention check


@dataclasses.dataclass(frozen=True)
class ConventionRow:
    """One interpretation of the two pose lists, fitted with a linear method.

    ``rotation_deg`` / ``translation``: median per-pose loop residuals (degrees; the robot
    poses' length unit). ``translation_relative``: ``translation`` over the RMS robot
    translation. ``score``: ``rotation (rad) + translation_relative`` (lower is better).
    ``board_in_front``: fraction of stations whose ``T_cam<-board`` (under this
    interpretation) has the board in front of the camera (``t_z > 0``). ``t_X``, ``t_Z``:
    lengths of the fitted translations. ``unit_factor``: the best factor on the camera
    translations (1 unless the units look mismatched) and ``unit_translation`` the median
    translation residual with it.
    """

    robot_direction: str
    camera_direction: str
    rotation_deg: float
    translation: float
    translation_relative: float
    score: float
    board_in_front: float
    t_X: float
    t_Z: float
    unit_factor: float = 1.0
    unit_translation: float = float("nan")


@dataclasses.dataclass(frozen=True)
class ConventionReport:
    """Result of :func:`convention_check`.

    ``rows``: the four direction combinations (the given one first). ``best``: index of the
    one that closes the loop (after the tie-break between the two equivalent ones).
    ``ok``: the given combination is the best. ``clear``: the best direction class beats the
    other by :data:`CLEAR_MARGIN` (``margin`` is the ratio of scores). ``tie_break``: how
    the choice between the two equivalent combinations was made. ``units_hint``: a sentence
    when the camera translations look like a different unit than the robot's, else
    ``None``. ``message``: what to do (empty when all is well).
    """

    setup: str
    method: str
    robot_direction: str
    camera_direction: str
    rows: tuple[ConventionRow, ...]
    best: int
    ok: bool
    clear: bool
    margin: float
    tie_break: str
    units_hint: str | None
    message: str
    units: str | None = None

    @property
    def best_row(self) -> ConventionRow:
        return self.rows[self.best]

    @property
    def recommended(self) -> tuple[str, str]:
        """``(robot_direction, camera_direction)`` that close the loop."""
        r = self.best_row
        return r.robot_direction, r.camera_direction

    def format(self) -> str:
        """The table and the verdict as text."""
        u = self.units or "units"
        lines = [
            f"Convention check ({self.setup}, {self.method} fit of every interpretation):",
            f"  {'robot poses':<14}{'camera poses':<14}{'rot (deg)':>10}{'trans (' + u + ')':>14}"
            f"{'board in front':>16}  verdict",
        ]
        for i, r in enumerate(self.rows):
            tags = []
            if i == 0:
                tags.append("given")
            if i == self.best:
                tags.append("closes the loop" if self.clear else "best (not clear)")
            elif _same_class(r, self.best_row):
                tags.append("equivalent (X, Z swapped)")
            elif self.clear:
                tags.append("does not close")
            lines.append(
                f"  {r.robot_direction:<14}{r.camera_direction:<14}{r.rotation_deg:>10.3g}"
                f"{r.translation:>14.4g}{100 * r.board_in_front:>15.0f}%  {', '.join(tags)}"
            )
        if np.isfinite(self.margin):
            lines.append(f"  tie-break: {self.tie_break}")
        if self.units_hint and self.units_hint.lower() not in self.message.lower():
            lines.append(f"  units: {self.units_hint}")
        ok = "OK: the given directions close the loop."
        lines.append("  " + (self.message or ok))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rows"] = [dataclasses.asdict(r) for r in self.rows]
        d["recommended"] = list(self.recommended)
        return d


def _same_class(a: ConventionRow, b: ConventionRow) -> bool:
    """Same direction class: both flipped or both kept relative to each other."""
    return (a.robot_direction == b.robot_direction) == (a.camera_direction == b.camera_direction)


@functools.cache
def _fit_fn(method: str):
    """Jitted ``(A, B) -> (X, Z, rotation_deg, translation)`` for stacked interpretations."""
    import jax

    from ..linear import LINEAR_METHODS
    from ..refinement._residuals import pose_residuals

    solver = LINEAR_METHODS[method]

    @jax.jit
    def fit(A, B):
        X, Z = solver(A, B, check=False)
        res = pose_residuals(A, B, X, Z)
        return X, Z, res.rotation_deg, res.translation

    return fit


def _fit_all(A, B, method: str):
    import jax.numpy as jnp

    from ..io._poses import _float64

    with _float64():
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
) -> ConventionReport:
    """Which directions of the two pose lists close the loop ``A_i X = Z B_i``?

    Fits all four combinations of inverting (or not) the robot and the camera poses with
    the linear ``method``, in one batched call, and compares the median rotation and
    translation residuals (see the module docstring for why two of the four are equivalent
    and how the tie between them is broken). Also tries the camera translations scaled by
    1000 and 1/1000 and says so when that fits far better (mixed m / mm). ``units`` only
    labels the table; ``robot_units`` / ``camera_units`` (what the user declared) only
    appear in the units hint.

    Returns a :class:`ConventionReport`; ``report.ok`` is ``False`` when the given
    directions are not the ones that close the loop, and ``report.message`` says what to
    pass instead.
    """
    from ..linear import LINEAR_METHODS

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
        cam_board.append(_inv(B))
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
    ok = best == 0 and clear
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
