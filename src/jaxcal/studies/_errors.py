"""Errors of an estimate ``(X, Z)`` of ``A_i X = Z B_i`` against the truth: the study's metrics."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..geometry import rotation_angle

#: The recorded error measures, in the order of the arrays of :class:`StudyResult`.
#: ``sigma_1 = ||X_est - X||_F``, ``sigma_2 = ||Z_est - Z||_F`` (4 x 4 Frobenius, as in the
#: paper), ``sigma_sum`` their sum; rotation errors are geodesic angles in degrees, the
#: translation errors ``|t_est - t|`` in the simulation's length unit (mm by default).
STUDY_METRICS = (
    "sigma_1",
    "sigma_2",
    "sigma_sum",
    "rotation_X_deg",
    "rotation_Z_deg",
    "translation_X",
    "translation_Z",
)
#: The columns :func:`pose_errors` computes (``sigma_sum`` is their sum, added later).
COMPUTED = (
    "sigma_1",
    "sigma_2",
    "rotation_X_deg",
    "rotation_Z_deg",
    "translation_X",
    "translation_Z",
)

_HIGHEST = jax.lax.Precision.HIGHEST


def _one(T: Array, T_true: Array) -> tuple[Array, Array, Array]:
    D = T - T_true
    sigma = jnp.sqrt(jnp.sum(D * D, axis=(-2, -1)))
    R_rel = jnp.einsum(
        "...ji,...jk->...ik", T_true[..., :3, :3], T[..., :3, :3], precision=_HIGHEST
    )
    rot = jnp.degrees(rotation_angle(R_rel))
    dt = D[..., :3, 3]
    trans = jnp.sqrt(jnp.sum(dt * dt, axis=-1))
    return sigma, rot, trans


def pose_errors(
    X: Float[ArrayLike, "*batch 4 4"],
    Z: Float[ArrayLike, "*batch 4 4"],
    X_true: Float[ArrayLike, "*batch 4 4"],
    Z_true: Float[ArrayLike, "*batch 4 4"],
) -> Float[Array, "*batch 6"]:
    """The errors of an estimate ``(X, Z)`` of ``A_i X = Z B_i`` against the truth.

    ``X`` is the hand-eye and ``Z`` the robot-world transform of ``A_i X = Z B_i`` (eye in
    hand: ``X = T_flange<-cam``, ``Z = T_base<-board``), 4 x 4 homogeneous matrices
    ``T_a<-b`` with ``x_a = R x_b + t``. For each of them:

    * ``sigma = ||T - T_true||_F`` over the whole 4 x 4 matrix (Li, Wang & Wu's error);
    * the rotation error ``angle(R_true^T R)`` (geodesic, degrees);
    * the translation error ``|t - t_true|`` (in the poses' length unit).

    **Arguments:**

    - `X`, `Z`: the estimates, ``(..., 4, 4)``.
    - `X_true`, `Z_true`: the truth, same shape.

    **Returns:**

    ``(..., 6)``: ``(sigma_1, sigma_2, rot_X_deg, rot_Z_deg, trans_X, trans_Z)`` on the last
    axis (:data:`COMPUTED`). Jit- and vmap-safe, batched over the leading axes.
    """
    s1, r1, t1 = _one(X, X_true)
    s2, r2, t2 = _one(Z, Z_true)
    return jnp.stack([s1, s2, r1, r2, t1, t2], axis=-1)
