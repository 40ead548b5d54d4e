"""Named set-ups (eye-in-hand, eye-to-hand), pose directions, and the pairs ``(A_i, B_i)``.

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

Which of these directions a pair of lists holds is checked by
:func:`jaxcal.convention_check`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry._host import rigid_inverse

__all__ = ["CAMERA_DIRECTIONS", "FRAMES", "ROBOT_DIRECTIONS", "SETUPS", "pose_pairs"]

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

    **Arguments:**

    - ``robot_poses``, ``camera_poses``: ``(n, 4, 4)`` rigid poses, one pair per station.
    - ``setup``: one of :data:`SETUPS`.
    - ``robot_direction``: one of :data:`ROBOT_DIRECTIONS`.
    - ``camera_direction``: one of :data:`CAMERA_DIRECTIONS`.

    **Returns:** ``(A, B)``, NumPy float64 arrays ``(n, 4, 4)``; a ``ValueError`` names a bad
    setup, direction or shape.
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
    base_flange = R if robot_direction == "base<-flange" else rigid_inverse(R)
    board_cam = rigid_inverse(C) if camera_direction == "cam<-board" else C
    A = base_flange if setup == "eye-in-hand" else rigid_inverse(base_flange)
    return np.ascontiguousarray(A), np.ascontiguousarray(board_cam)
