"""Relative motions ``A_k X = X B_k`` from the absolute pose pairs of ``A_i X = Z B_i``."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..geometry._linalg import matmul
from ..geometry._se3 import se3_inverse
from ..geometry._so3 import rotation_angle
from ..geometry._validate import as_pose_array, check_pose_pairs

#: The pairings of :func:`relative_motions`.
PAIRINGS = ("consecutive", "all", "keyframes")

#: The keyframe filter's default smallest robot rotation between keyframes, degrees.
KEYFRAME_ROTATION_DEG = 10.0


class Motions(eqx.Module):
    """Relative motions with ``A_k X = X B_k``; leading batch axes lead every field.

    ``A`` ``(..., m, 4, 4)``: ``T_flange_j<-flange_i``, the robot's motion from station ``i``
    to station ``j``. ``B`` ``(..., m, 4, 4)``: ``T_cam_j<-cam_i``, the camera's.
    ``weights`` ``(..., m)``: 1 for a motion to use, 0 for an empty slot (the keyframe
    filter's). ``first``, ``second`` ``(..., m)``: the stations ``i``, ``j`` of each motion
    (indices into the absolute poses).
    """

    A: Float[Array, "*batch m 4 4"]
    B: Float[Array, "*batch m 4 4"]
    weights: Float[Array, "*batch m"]
    first: Int[Array, "*batch m"]
    second: Int[Array, "*batch m"]


def _pair_indices(n: int, pairing: str) -> np.ndarray:
    if pairing == "consecutive":
        i = np.arange(n - 1)
        return np.stack([i, i + 1], axis=1)
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1)


def _motion(P_i, P_j, Q_i, Q_j):
    """``(P_j^-1 P_i, Q_j^-1 Q_i)``: from ``P_i X = Z Q_i``, ``P_j^-1 P_i X = X Q_j^-1 Q_i``."""
    return matmul(se3_inverse(P_j), P_i), matmul(se3_inverse(Q_j), Q_i)


def _keyframe_motions(A, B, min_rotation):
    """Per pose ``j >= 1``: the motion from the latest keyframe before ``j`` and whether ``j``
    becomes a keyframe (its robot rotation from that keyframe is at least ``min_rotation``).
    Pose 0 is the first keyframe."""

    def step(key, j):
        Aj, Bj = A[j], B[j]
        mA, mB = _motion(A[key], Aj, B[key], Bj)
        keep = rotation_angle(mA[:3, :3]) >= min_rotation
        return jnp.where(keep, j, key), (mA, mB, keep, key)

    _, (mA, mB, keep, first) = jax.lax.scan(step, jnp.asarray(0), jnp.arange(1, A.shape[0]))
    return mA, mB, keep.astype(A.dtype), first


def relative_motions(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    pairing: str = "consecutive",
    *,
    min_rotation_deg: float = KEYFRAME_ROTATION_DEG,
    check: bool = True,
) -> Motions:
    """The relative motions of the pose pairs of ``A_i X = Z B_i``, which satisfy
    ``A_k X = X B_k``.

    From ``A_i X = Z B_i`` and ``A_j X = Z B_j``: ``A_j^-1 A_i X = A_j^-1 Z B_i
    = X B_j^-1 B_i``, so the motion from station ``i`` to station ``j`` is
    ``A_ij = A_j^-1 A_i`` (``T_flange_j<-flange_i`` eye-in-hand) and ``B_ij = B_j^-1 B_i``
    (``T_cam_j<-cam_i``); ``Z`` drops out. This is OpenCV's ``calibrateHandEye`` pairing
    (``Hg_j^-1 Hg_i`` and ``Hc_j Hc_i^-1`` with ``Hc = B^-1``).

    **Arguments:**

    - ``A``, ``B``: absolute pose pairs ``(..., n, 4, 4)``, ``n >= 3``, in the convention of
      :func:`jaxcal.calibrate` (eye-in-hand ``A_i = T_base<-flange_i``,
      ``B_i = T_board<-cam_i``; see :func:`jaxcal.pose_pairs`).
    - ``pairing``: ``"consecutive"`` (``(i, i + 1)``, ``n - 1`` motions, independent noise
      apart from the shared stations), ``"all"`` (every ``i < j``, ``n (n - 1) / 2`` motions,
      as OpenCV does; strongly correlated), or ``"keyframes"`` (``n - 1`` slots: pose ``j``
      is paired with the latest keyframe and becomes one when the robot turned by at least
      ``min_rotation_deg`` since it; other slots get weight 0). Pose 0 is the first keyframe.
    - ``min_rotation_deg``: the keyframe filter's threshold, degrees.
    - ``check``: validate concrete poses (:func:`jaxcal.check_pose_pairs`).

    **Returns:** :class:`Motions`. Jittable and vmappable for every pairing (the keyframe
    filter is a ``lax.scan``; its empty slots have weight 0).
    """
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {PAIRINGS}, got {pairing!r}")
    A, B = as_pose_array(A, "A"), as_pose_array(B, "B")
    if check:
        check_pose_pairs(A, B)
    dtype = jnp.promote_types(A.dtype, B.dtype)
    A, B = A.astype(dtype), B.astype(dtype)
    n = A.shape[-3]
    if pairing == "keyframes":
        threshold = jnp.deg2rad(jnp.asarray(min_rotation_deg, dtype))
        fn = jnp.vectorize(
            lambda a, b: _keyframe_motions(a, b, threshold),
            signature="(n,4,4),(n,4,4)->(m,4,4),(m,4,4),(m),(m)",
        )
        mA, mB, w, first = fn(A, B)
        second = jnp.broadcast_to(jnp.arange(1, n), first.shape)
        return Motions(mA, mB, w, first.astype(second.dtype), second)
    idx = _pair_indices(n, pairing)
    i, j = idx[:, 0], idx[:, 1]
    mA, mB = _motion(A[..., i, :, :], A[..., j, :, :], B[..., i, :, :], B[..., j, :, :])
    shape = mA.shape[:-2]
    first = jnp.broadcast_to(jnp.asarray(i), shape)
    return Motions(mA, mB, jnp.ones(shape, dtype), first, jnp.broadcast_to(jnp.asarray(j), shape))
