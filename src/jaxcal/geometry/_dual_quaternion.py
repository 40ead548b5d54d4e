"""Unit dual quaternions ``q = r + eps d`` for rigid transforms, scalar-first parts.

For ``T = [[R, t], [0, 1]]``: ``r`` is the unit quaternion of ``R`` and ``d = (1/2) (0, t) r``.
Then ``T_1 T_2`` corresponds to the product ``q_1 q_2`` with ``r = r_1 r_2`` and
``d = r_1 d_2 + d_1 r_2``. A dual quaternion is stored as an 8-vector ``(r, d)``.
Unit constraints: ``|r| = 1`` and ``r . d = 0``. ``q`` and ``-q`` are the same transform.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._quaternion import (
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_multiply,
    quaternion_to_matrix,
)
from ._se3 import make_pose
from ._shapes import trailing


def _pure(v):
    return jnp.concatenate([jnp.zeros_like(v[..., :1]), v], axis=-1)


def dual_quaternion_from_se3(T: Float[ArrayLike, "..."]) -> Float[Array, "*batch 8"]:
    """The unit dual quaternion ``(r, d)`` of ``T = [[R, t], [0, 1]]``: ``r = q(R)`` with
    ``w >= 0`` (:func:`quaternion_from_matrix`) and ``d = (1/2) (0, t) r``.

    **Arguments:** ``T``, rigid poses ``(..., 4, 4)``.

    **Returns:** dual quaternions ``(..., 8)``: ``r`` in ``[..., :4]``, ``d`` in ``[..., 4:]``,
    both scalar first.
    """
    T = trailing(T, (4, 4), "dual_quaternion_from_se3", "T")
    r = quaternion_from_matrix(T[..., :3, :3])
    d = 0.5 * quaternion_multiply(_pure(T[..., :3, 3]), r)
    return jnp.concatenate([r, d], axis=-1)


def dual_quaternion_to_se3(q: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4 4"]:
    """The pose ``[[R(r), t], [0, 1]]`` of a dual quaternion ``(r, d)``, with
    ``t = 2 vec(d r*) / |r|^2``.

    ``r`` need not be unit (:func:`quaternion_to_matrix` normalises it), and ``(r, d)`` and
    ``(-r, -d)`` give the same pose. The scalar part of ``d r*`` (``r . d``, zero for a unit
    dual quaternion) is discarded.

    **Arguments:** ``q``, dual quaternions ``(..., 8)``, ``(r, d)``.

    **Returns:** rigid poses ``(..., 4, 4)``.
    """
    q = trailing(q, (8,), "dual_quaternion_to_se3", "q")
    r, d = q[..., :4], q[..., 4:]
    n2 = jnp.sum(r * r, axis=-1)
    n2 = jnp.where(n2 > 0, n2, 1.0)
    t = 2.0 * quaternion_multiply(d, quaternion_conjugate(r))[..., 1:] / n2[..., None]
    return make_pose(quaternion_to_matrix(r), t)


def dual_quaternion_multiply(
    p: Float[ArrayLike, "..."], q: Float[ArrayLike, "..."]
) -> Float[Array, "*batch 8"]:
    """Dual quaternion product ``p q = p_r q_r + eps (p_r q_d + p_d q_r)``: the pose of
    ``p q`` is ``T(p) T(q)``.

    **Arguments:** ``p``, ``q``, dual quaternions ``(..., 8)`` (broadcast against each other).

    **Returns:** ``p q``, ``(..., 8)``.
    """
    p = trailing(p, (8,), "dual_quaternion_multiply", "p")
    q = trailing(q, (8,), "dual_quaternion_multiply", "q")
    pr, pd, qr, qd = p[..., :4], p[..., 4:], q[..., :4], q[..., 4:]
    return jnp.concatenate(
        [
            quaternion_multiply(pr, qr),
            quaternion_multiply(pr, qd) + quaternion_multiply(pd, qr),
        ],
        axis=-1,
    )
