"""The paper's error ``E`` and per-pose loop residuals of ``A_i X = Z B_i``."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..geometry._so3 import rotation_angle, safe_norm


def _broadcast_pose(X, A):
    return jnp.broadcast_to(X[..., None, :, :], A.shape)


def loop_difference(
    A: Float[ArrayLike, "*batch n 4 4"],
    B: Float[ArrayLike, "*batch n 4 4"],
    X: Float[ArrayLike, "*batch 4 4"],
    Z: Float[ArrayLike, "*batch 4 4"],
) -> Float[Array, "*batch n 4 4"]:
    """``A_i X - Z B_i`` for every pose (bottom row is zero)."""
    return A @ _broadcast_pose(X, A) - _broadcast_pose(Z, B) @ B


def total_error(
    A: Float[ArrayLike, "*batch n 4 4"],
    B: Float[ArrayLike, "*batch n 4 4"],
    X: Float[ArrayLike, "*batch 4 4"],
    Z: Float[ArrayLike, "*batch 4 4"],
) -> Float[Array, "*batch"]:
    """The paper's ``E = sum_i ||A_i X - Z B_i||_F^2``.

    Equal to ``sum_i ||R_A R_X - R_Z R_B||_F^2 + |R_A t_X + t_A - R_Z t_B - t_Z|^2``: the
    first part is unitless, the second in squared length units.
    """
    D = loop_difference(A, B, X, Z)
    return jnp.sum(D * D, axis=(-3, -2, -1))


class PoseResiduals(eqx.Module):
    """Per-pose loop residuals of ``A_i X = Z B_i``.

    ``rotation_deg[i]``: geodesic angle of ``(R_A_i R_X)^T R_Z R_B_i`` in degrees.
    ``translation[i]``: ``|R_A_i t_X + t_A_i - R_Z t_B_i - t_Z|`` in the input's length unit.
    """

    rotation_deg: Float[Array, "*batch n"]
    translation: Float[Array, "*batch n"]


def pose_residuals(
    A: Float[ArrayLike, "*batch n 4 4"],
    B: Float[ArrayLike, "*batch n 4 4"],
    X: Float[ArrayLike, "*batch 4 4"],
    Z: Float[ArrayLike, "*batch 4 4"],
) -> PoseResiduals:
    """Rotation (degrees) and translation residual of each pose; see :class:`PoseResiduals`."""
    AX = A @ _broadcast_pose(X, A)
    ZB = _broadcast_pose(Z, B) @ B
    dR = jnp.swapaxes(AX[..., :3, :3], -1, -2) @ ZB[..., :3, :3]
    angle = jnp.degrees(rotation_angle(dR))
    return PoseResiduals(angle, safe_norm(AX[..., :3, 3] - ZB[..., :3, 3]))
