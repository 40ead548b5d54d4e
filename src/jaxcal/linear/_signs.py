"""Sign-consistent quaternions for the quaternion-based solvers.

A quaternion method stacks ``q_A_i q_X - q_Z q_B_i = 0`` over poses, but each pose's
quaternions are only defined up to sign: the true ``(q_X, q_Z)`` satisfies
``q_A_i q_X = s_i q_Z q_B_i`` with ``s_i = +-1`` depending on the arbitrary signs of
``q_A_i`` and ``q_B_i``. The stacked system has the expected null space only once every
``q_B_i`` is multiplied by ``s_i``. The signs are read from a sign-free first estimate of
``R_X, R_Z`` (Shah's Kronecker sum, which uses matrices, not quaternions):
``s_i = sign <q_A_i q_X0, q_Z0 q_B_i>``. For the true rotations this inner product is
``+-1``; any estimate within 90 degrees (in the product) of the truth gives the same signs,
so the choice is exact on noise-free data for any rotations and robust under noise.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry._linalg import pairwise_sum
from ..geometry._quaternion import quaternion_from_matrix, quaternion_multiply
from ._shah import shah_rotations


def consistent_signs(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> tuple[Float[Array, "n 4"], Float[Array, "n 4"], Float[Array, " n"]]:
    """``(q_A, q_B, s)``: rotation quaternions of the poses and the sign ``s_i`` for ``q_B_i``
    (the first estimate weighted by the pose weights ``w``)."""
    R_X0, R_Z0 = shah_rotations(A, B, w)
    qA = quaternion_from_matrix(A[:, :3, :3])
    qB = quaternion_from_matrix(B[:, :3, :3])
    qX0 = jnp.broadcast_to(quaternion_from_matrix(R_X0), qA.shape)
    qZ0 = jnp.broadcast_to(quaternion_from_matrix(R_Z0), qB.shape)
    dot = pairwise_sum(quaternion_multiply(qA, qX0) * quaternion_multiply(qZ0, qB))
    s = jnp.where(dot < 0, -1.0, 1.0).astype(A.dtype)
    return qA, qB, s
