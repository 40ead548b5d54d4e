"""Conversions to and from the argument conventions of OpenCV's ``calibrateRobotWorldHandEye``.

OpenCV solves ``cTw_i wTb = cTg gTb_i``: ``A_i = T_cam<-world`` (``R_world2cam``,
``t_world2cam``, what solvePnP returns for a board defining the world), ``B_i =
T_gripper<-base`` (``R_base2gripper``, ``t_base2gripper``, the INVERSE of the usual robot
pose), ``X = T_world<-base`` (``R_base2world``) and ``Z = T_cam<-gripper``
(``R_gripper2cam``).
"""

import jax.numpy as jnp
import numpy as np

from ._se3 import make_pose
from ._so3 import so3_exp


def _rotations(R, name: str):
    R = np.asarray(R, dtype=np.float64)
    if R.ndim >= 2 and R.shape[-2:] == (3, 3):
        return jnp.asarray(R)
    if R.shape[-1:] == (1,) and R.shape[-2:-1] == (3,):
        R = R[..., 0]
    if R.shape[-1:] == (3,):
        return so3_exp(jnp.asarray(R))
    raise ValueError(
        f"{name} must hold 3x3 rotation matrices or rotation vectors (3 or 3x1); "
        f"got an array of shape {R.shape}"
    )


def _translations(t, name: str):
    t = np.asarray(t, dtype=np.float64)
    if t.shape[-2:] == (3, 1):
        t = t[..., 0]
    if t.shape[-1:] != (3,):
        raise ValueError(f"{name} must hold 3-vectors (3 or 3x1); got an array of shape {t.shape}")
    return jnp.asarray(t)


def from_opencv(R_world2cam, t_world2cam, R_base2gripper, t_base2gripper):
    """``(A, B)`` for ``A_i X = Z B_i`` from ``calibrateRobotWorldHandEye``'s inputs.

    Each argument is a sequence (or stacked array) over poses; rotations may be 3x3 matrices
    or rotation vectors. The solution then has ``X = T_world<-base`` and
    ``Z = T_cam<-gripper``; :func:`to_opencv` returns them in OpenCV's four outputs.
    """
    A = make_pose(_rotations(R_world2cam, "R_world2cam"), _translations(t_world2cam, "t_world2cam"))
    B = make_pose(
        _rotations(R_base2gripper, "R_base2gripper"),
        _translations(t_base2gripper, "t_base2gripper"),
    )
    if A.shape != B.shape:
        raise ValueError(
            f"world2cam and base2gripper lists must have the same length, got {A.shape[0]} "
            f"and {B.shape[0]}"
        )
    return A, B


def to_opencv(X, Z):
    """``(R_base2world, t_base2world, R_gripper2cam, t_gripper2cam)`` as NumPy, t as 3x1."""
    X, Z = np.asarray(X), np.asarray(Z)
    return X[..., :3, :3], X[..., :3, 3:4], Z[..., :3, :3], Z[..., :3, 3:4]
