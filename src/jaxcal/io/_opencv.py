"""Conversions to and from the argument conventions of OpenCV's ``calibrateRobotWorldHandEye``.

OpenCV solves ``cTw_i wTb = cTg gTb_i``: ``A_i = T_cam<-world`` (``R_world2cam``,
``t_world2cam``, what solvePnP returns for a board defining the world), ``B_i =
T_gripper<-base`` (``R_base2gripper``, ``t_base2gripper``, the INVERSE of the usual robot
pose), ``X = T_world<-base`` (``R_base2world``) and ``Z = T_cam<-gripper``
(``R_gripper2cam``).
"""

import jax.numpy as jnp
import numpy as np

from ..geometry._host import rigid_inverse
from ..geometry._se3 import make_pose
from ..geometry._so3 import so3_exp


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

    The solution then has ``X = T_world<-base`` and ``Z = T_cam<-gripper``;
    :func:`to_opencv` returns them as OpenCV's four outputs.

    **Arguments:** each a sequence (or stacked array) over poses: ``R_world2cam``,
    ``R_base2gripper`` as 3x3 matrices or rotation vectors (3 or 3x1), ``t_world2cam``,
    ``t_base2gripper`` as 3-vectors (3 or 3x1).

    **Returns:** ``A = T_cam<-world`` and ``B = T_gripper<-base``, ``(n, 4, 4)`` JAX arrays.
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
    """OpenCV's outputs for a solution of :func:`from_opencv`'s problem.

    **Arguments:** ``X = T_world<-base``, ``Z = T_cam<-gripper`` (4 x 4, or batches).

    **Returns:** ``(R_base2world, t_base2world, R_gripper2cam, t_gripper2cam)`` as NumPy,
    rotations 3x3 and translations 3x1.
    """
    X, Z = np.asarray(X), np.asarray(Z)
    return X[..., :3, :3], X[..., :3, 3:4], Z[..., :3, :3], Z[..., :3, 3:4]


def opencv_solve(A, B, method: str = "shah", *, invert: bool = False):
    """``(X, Z)`` of ``A_i X = Z B_i`` (NumPy) from OpenCV's ``calibrateRobotWorldHandEye``.

    For tests and benchmarks (``cv2`` is not a jaxcal dependency: ``pip install
    opencv-python-headless``). ``method``: ``"shah"`` or ``"li"``. OpenCV gets ``A`` as
    ``cTw`` and ``B`` as ``gTb``; with ``invert`` it gets the inverted equation
    ``B_i^-1 Z^-1 = X^-1 A_i^-1`` instead (``A' = B^-1``, ``B' = A^-1``; for data whose ``A``
    are robot poses ``T_base<-flange``) and its ``(X', Z')`` are mapped back,
    ``X = Z'^-1``, ``Z = X'^-1``.
    """
    import cv2

    flags = {
        "shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
        "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
    }
    if method not in flags:
        raise ValueError(f"method must be 'shah' or 'li', got {method!r}")
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    if invert:
        A, B = rigid_inverse(B), rigid_inverse(A)
    R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        list(A[:, :3, :3]),
        list(A[:, :3, 3:4]),
        list(B[:, :3, :3]),
        list(B[:, :3, 3:4]),
        method=flags[method],
    )
    X, Z = np.eye(4), np.eye(4)
    X[:3, :3], X[:3, 3] = R_b2w, np.ravel(t_b2w)
    Z[:3, :3], Z[:3, 3] = R_g2c, np.ravel(t_g2c)
    return (rigid_inverse(Z), rigid_inverse(X)) if invert else (X, Z)
