"""What is wrong with a pair of pose lists before their directions can be judged.

:func:`jaxcal.convention_check` judges which directions of the robot and camera poses close
the loop ``A_i X = Z B_i``. Some inputs make that judgement meaningless, and each gets a
:class:`Finding` here instead, with the fix:

* **no motion** (``"no_motion"``, ``"no_rotation"``): every pose of one list is (nearly)
  the same, so nothing is observed; or none rotates, so the rotations of ``X`` and ``Z``
  are not separable;
* **the same file twice** (``"same_poses"``): the two lists are equal, or equal up to
  inversion (and a length unit), so the loop closes trivially with ``X = Z = I``;
* **the files swapped** (``"swapped"``, or ``"order_unknown"`` when no cue decides): the loop
  closes just as well with the two lists exchanged (``A X = Z B`` is ``B X^-1 = Z^-1 A``),
  so only a physical cue tells them apart: a camera sees the board in front of it, near its
  optical axis, while a robot's flange is seen from its base far off its ``z`` axis;
* **too few stations** (``"too_few_stations"``): with 3 stations every reading of the lists
  closes the loop exactly; from 4 on the check can judge, and it is reliable from 8 on.

The thresholds are measured in ``benchmarks/bench_diagnosis.py``
(``benchmarks/results/diagnosis.md``). Everything here is NumPy, outside ``jit``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry._host import rigid_inverse

__all__ = [
    "MIN_CHECK_STATIONS",
    "RELIABLE_CHECK_STATIONS",
    "Finding",
    "input_findings",
    "motion_spread",
    "order_finding",
    "stations_finding",
    "in_view",
]

#: A list has "no motion" when its rotations spread less than this (degrees) ...
MOTION_ROTATION_DEG = 1.0
#: ... and its translations less than this fraction of their RMS length.
MOTION_TRANSLATION = 0.01
#: Two lists are "the same" when rotations and scaled translations agree to this.
SAME_TOLERANCE = 1e-4
#: A pose ``T_cam<-board`` has the board "in view" when its origin is seen within this
#: angle (degrees) of the optical axis ``z``.
IN_VIEW_DEG = 30.0
#: A list looks like camera poses when at least this fraction of its poses has the board in
#: view (:func:`in_view`) ...
CAMERA_IN_VIEW = 0.9
#: ... and not like camera poses when at most this fraction has.
ROBOT_IN_VIEW = 0.5
#: Fewest stations for which the direction check can judge at all, and from which it is
#: reliable (clear on every measured subset).
MIN_CHECK_STATIONS = 4
RELIABLE_CHECK_STATIONS = 8

_SKIP = "or pass --skip-convention-check to calibrate with the directions as given"


@dataclasses.dataclass(frozen=True)
class Finding:
    """One problem found in the pose lists.

    ``kind``: ``"no_motion"``, ``"no_rotation"``, ``"same_poses"``, ``"swapped"``,
    ``"order_unknown"`` or ``"too_few_stations"``. ``severity``: ``"error"`` (the directions
    cannot be judged, or the calibration would be meaningless) or ``"warning"``.
    ``message``: one sentence naming the problem and the fix.
    """

    kind: str
    severity: str
    message: str


def motion_spread(T) -> tuple[float, float]:
    """How much a list of poses moves.

    Rotation spread ``max_i angle(R_0^T R_i)`` (degrees) and translation spread
    ``max_i |t_i - t_0| / sqrt(mean_i |t_i|^2)`` (0 when every ``t_i`` is 0).

    **Arguments:** ``T``, ``(n, 4, 4)`` poses.

    **Returns:** ``(rotation_deg, translation_relative)``.
    """
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    rel = np.einsum("ji,njk->nik", R[0], R)
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = float(np.degrees(np.max(np.arccos(cos))))
    scale = float(np.sqrt(np.mean(np.sum(t**2, axis=1))))
    move = float(np.max(np.linalg.norm(t - t[0], axis=1)))
    return rot, (move / scale if scale > 0 else 0.0)


def in_view(T) -> float:
    """Fraction of poses whose ``t_i`` lies within :data:`IN_VIEW_DEG` of the ``z`` axis,
    in the better direction.

    For camera poses ``T_cam<-board`` this is the fraction of stations at which the board's
    origin is seen near the optical axis (all of them: a camera looks at the board); for
    their inverses it is 0. The larger of the fractions of ``T`` and of its inverse is
    returned, so the direction a list is given in does not matter.

    **Arguments:** ``T``, ``(n, 4, 4)`` poses.

    **Returns:** the fraction, in ``[0, 1]`` (poses with ``t_i = 0`` count as not in view).
    """
    out = []
    for P in (np.asarray(T, dtype=np.float64), rigid_inverse(T)):
        t = P[:, :3, 3]
        d = np.linalg.norm(t, axis=1)
        cos = np.divide(t[:, 2], d, out=np.full_like(d, -1.0), where=d > 0)
        out.append(np.mean(cos >= np.cos(np.radians(IN_VIEW_DEG))))
    return float(max(out))


def _same(P, Q) -> bool:
    """Rotations equal and translations equal up to one positive factor (``SAME_TOLERANCE``)."""
    if np.max(np.abs(P[:, :3, :3] - Q[:, :3, :3])) > SAME_TOLERANCE:
        return False
    p, q = P[:, :3, 3].ravel(), Q[:, :3, 3].ravel()
    qq = float(q @ q)
    if qq == 0.0:
        return bool(np.max(np.abs(p)) <= SAME_TOLERANCE)
    s = float(p @ q) / qq
    scale = max(float(np.max(np.abs(p))), 1e-300)
    return s > 0 and float(np.max(np.abs(p - s * q))) <= SAME_TOLERANCE * scale


def input_findings(
    robot_poses, camera_poses, robot_name="the robot poses", camera_name="the camera poses"
) -> tuple[Finding, ...]:
    """Errors that make any calibration of the two lists meaningless.

    No motion: a list whose rotations spread less than :data:`MOTION_ROTATION_DEG` and whose
    translations less than :data:`MOTION_TRANSLATION` of their RMS length
    (:func:`motion_spread`); no rotation: the rotations alone spread less. The same poses:
    ``camera_i = robot_i`` or ``camera_i = robot_i^-1`` for every ``i`` (rotations to
    :data:`SAME_TOLERANCE`, translations up to one factor, a length unit).

    **Arguments:** the two ``(n, 4, 4)`` lists; ``robot_name``, ``camera_name``: how the
    messages name them (the command line gives the file names).

    **Returns:** a tuple of error :class:`Finding` (empty when none applies).
    """
    robot = np.asarray(robot_poses, dtype=np.float64)
    camera = np.asarray(camera_poses, dtype=np.float64)
    found = []
    for name, T in ((robot_name, robot), (camera_name, camera)):
        rot, move = motion_spread(T)
        if rot < MOTION_ROTATION_DEG and move < MOTION_TRANSLATION:
            found.append(
                Finding(
                    "no_motion",
                    "error",
                    f"{name}: all {T.shape[0]} poses are the same (rotations within "
                    f"{rot:.2g} deg, translations within {100 * move:.2g}% of their length): "
                    "nothing moved between stations, or one pose was written for all of them; "
                    "record a new pose at every station",
                )
            )
        elif rot < MOTION_ROTATION_DEG:
            found.append(
                Finding(
                    "no_rotation",
                    "error",
                    f"{name}: the poses only translate (rotations within {rot:.2g} deg): the "
                    "rotations of X and Z cannot be told apart; tilt the flange about at "
                    "least two axes between stations",
                )
            )
    if robot.shape == camera.shape and robot.shape[0] > 0:
        how = None
        if _same(robot, camera):
            how = "equal"
        elif _same(robot, rigid_inverse(camera)):
            how = "each other's inverses"
        if how:
            found.append(
                Finding(
                    "same_poses",
                    "error",
                    f"{robot_name} and {camera_name} hold the same poses ({how}): the same file "
                    "was passed twice; pass the robot's poses first and the camera's (the "
                    "board seen by the camera) second",
                )
            )
    return tuple(found)


def order_finding(
    robot_poses,
    camera_poses,
    robot_name="the robot poses",
    camera_name="the camera poses",
    lengths: tuple[float, float] | None = None,
    setup: str = "eye-in-hand",
) -> Finding | None:
    """Are the robot and camera lists passed in the right order?

    The cue is :func:`in_view`: camera poses see the board within :data:`IN_VIEW_DEG` of
    the optical axis at (nearly) every station, at least :data:`CAMERA_IN_VIEW` of them;
    robot poses (the flange seen from the base, or the base from the flange) lie that close
    to the ``z`` axis at few, at most :data:`ROBOT_IN_VIEW`. Decisive when exactly one list
    looks like camera poses. Otherwise the order is unknown; ``lengths`` (``|t_X|, |t_Z|``
    of the reading the direction check chose) then adds a weak cue: the flange-mounted
    transform (``X`` eye-in-hand, ``Z`` eye-to-hand) is normally the shorter one.

    **Arguments:** the two ``(n, 4, 4)`` lists and their names as in
    :func:`input_findings`; ``lengths`` and ``setup`` for the weak cue.

    **Returns:** ``None`` when the order is right, an error :class:`Finding` (``"swapped"``)
    when the lists look swapped, a warning (``"order_unknown"``) when no cue decides.
    """
    rob, cam = in_view(robot_poses), in_view(camera_poses)
    rob_in, cam_in = rob >= CAMERA_IN_VIEW, cam >= CAMERA_IN_VIEW
    rob_out, cam_out = rob <= ROBOT_IN_VIEW, cam <= ROBOT_IN_VIEW
    angles = (
        f"the board is within {IN_VIEW_DEG:.0f} deg of the z axis in {100 * rob:.0f}% of "
        f"{robot_name} and {100 * cam:.0f}% of {camera_name}; a camera sees it there at "
        "nearly every station"
    )
    if cam_in and rob_out:
        return None
    if rob_in and cam_out:
        return Finding(
            "swapped",
            "error",
            f"{robot_name} and {camera_name} look swapped: the first holds camera poses and the "
            f"second robot poses ({angles}); swap the two files (the robot's poses first, the "
            f"camera's second), {_SKIP}",
        )
    which = "both lists look" if rob_in and cam_in else "neither list clearly looks"
    extra = ""
    if lengths is not None and np.all(np.isfinite(lengths)):
        t_X, t_Z = lengths
        short, long_ = ("X", "Z") if setup == "eye-in-hand" else ("Z", "X")
        t_short, t_long = (t_X, t_Z) if short == "X" else (t_Z, t_X)
        if t_short > t_long:
            extra = (
                f"; the flange-mounted {short} is the longer translation ({t_short:.4g} vs "
                f"{t_long:.4g} for {long_}), as when the files are swapped"
            )
    return Finding(
        "order_unknown",
        "warning",
        f"cannot tell which file is the robot's: {which} like camera poses ({angles}){extra}; "
        f"make sure {robot_name} holds the robot's poses",
    )


def stations_finding(n: int, clear: bool, given_best: bool) -> Finding | None:
    """Are there enough stations for the direction check?

    With 3 stations every reading closes the loop exactly when there is no noise (the only
    data that do not depend on ``X`` and ``Z`` are the rotation angles and pitches of the 3
    relative motions ``A_i^-1 A_j``, and inverting a list keeps them), so the check needs
    :data:`MIN_CHECK_STATIONS`. Below
    :data:`RELIABLE_CHECK_STATIONS` an unclear verdict is put down to the number of stations.

    **Arguments:** ``n``, the number of stations; ``clear``: the check's verdict is clear;
    ``given_best``: the given directions fit best.

    **Returns:** an error :class:`Finding` (``"too_few_stations"``) below the minimum, or
    when the verdict is unclear with few stations and the given directions do not fit best;
    a warning when they do; else ``None``.
    """
    if n < MIN_CHECK_STATIONS:
        return Finding(
            "too_few_stations",
            "error",
            f"{n} stations are too few for the convention check: with 3 or fewer, any "
            "direction of either file closes the loop, so the directions cannot be judged; "
            "record at least "
            f"{MIN_CHECK_STATIONS} ({RELIABLE_CHECK_STATIONS} or more for a clear verdict), "
            f"{_SKIP}",
        )
    if n < RELIABLE_CHECK_STATIONS and not clear:
        return Finding(
            "too_few_stations",
            "warning" if given_best else "error",
            f"{n} stations are too few for a clear verdict of the convention check (it is "
            f"reliable from {RELIABLE_CHECK_STATIONS} on)"
            + ("; the given directions fit best" if given_best else "")
            + f"; record more stations, {_SKIP}",
        )
    return None
