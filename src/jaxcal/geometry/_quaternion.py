"""Unit quaternions, scalar first: ``q = (w, x, y, z)``.

This is the one quaternion order used everywhere in jaxcal. Use
:func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz` to talk to scalar-last code (ROS, SciPy, evo).
A rotation matrix ``R`` and a quaternion ``q`` are related by ``R v = q (0, v) q*``.
``q`` and ``-q`` are the same rotation; :func:`quaternion_from_matrix` returns the one with
``w >= 0``.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._linalg import pairwise_sum
from ._shapes import trailing


def wxyz_to_xyzw(q: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4"]:
    """Scalar-first ``(w, x, y, z)`` to scalar-last ``(x, y, z, w)`` (ROS, SciPy order).

    **Arguments:** ``q``, quaternions ``(..., 4)``, scalar first.

    **Returns:** the same quaternions ``(..., 4)``, scalar last.
    """
    q = trailing(q, (4,), "wxyz_to_xyzw", "q")
    return jnp.roll(q, -1, axis=-1)


def xyzw_to_wxyz(q: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4"]:
    """Scalar-last ``(x, y, z, w)`` to scalar-first ``(w, x, y, z)`` (jaxcal's order).

    **Arguments:** ``q``, quaternions ``(..., 4)``, scalar last.

    **Returns:** the same quaternions ``(..., 4)``, scalar first.
    """
    q = trailing(q, (4,), "xyzw_to_wxyz", "q")
    return jnp.roll(q, 1, axis=-1)


def quaternion_conjugate(q: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4"]:
    """Conjugate ``q* = (w, -x, -y, -z)``: the inverse of a unit quaternion,
    ``R(q*) = R(q)^T``.

    **Arguments:** ``q``, quaternions ``(..., 4)``, scalar first.

    **Returns:** ``q*``, ``(..., 4)``.
    """
    q = trailing(q, (4,), "quaternion_conjugate", "q")
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quaternion_left_matrix(p: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4 4"]:
    """``L(p)`` with ``p q = L(p) q`` (Hamilton product, scalar first)."""
    w, x, y, z = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    rows = [
        [w, -x, -y, -z],
        [x, w, -z, y],
        [y, z, w, -x],
        [z, -y, x, w],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_right_matrix(p: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4 4"]:
    """``R(p)`` with ``q p = R(p) q`` (Hamilton product, scalar first)."""
    w, x, y, z = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    rows = [
        [w, -x, -y, -z],
        [x, w, z, -y],
        [y, -z, w, x],
        [z, y, -x, w],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_multiply(
    p: Float[ArrayLike, "..."], q: Float[ArrayLike, "..."]
) -> Float[Array, "*batch 4"]:
    """Hamilton product ``p q = (p_w q_w - p_v . q_v, p_w q_v + q_w p_v + p_v x q_v)``.

    Composition of rotations: ``R(p q) = R(p) R(q)``, so for ``p = q_a<-b`` and
    ``q = q_b<-c`` the product is ``q_a<-c``.

    **Arguments:** ``p``, ``q``, quaternions ``(..., 4)``, scalar first (broadcast against
    each other).

    **Returns:** ``p q``, ``(..., 4)``.
    """
    p = trailing(p, (4,), "quaternion_multiply", "p")
    q = trailing(q, (4,), "quaternion_multiply", "q")
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quaternion_to_matrix(q: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix ``R(q)`` with ``R v = q (0, v) q*`` for a unit ``q``.

    ``R = I + 2 w hat(v) + 2 hat(v)^2`` (``q = (w, v)``), with ``2`` replaced by ``2 / |q|^2``:
    ``q`` need not be normalised, and ``R(s q) = R(q)`` for any ``s != 0``. ``q = 0`` gives
    the identity.

    **Arguments:** ``q``, quaternions ``(..., 4)``, scalar first.

    **Returns:** rotation matrices ``(..., 3, 3)``; for ``q = q_a<-b``, ``R = R_a<-b``.
    """
    q = trailing(q, (4,), "quaternion_to_matrix", "q")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    n2 = w * w + x * x + y * y + z * z
    s = 2.0 / jnp.where(n2 > 0, n2, 1.0)
    rows = [
        [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_from_matrix(R: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4"]:
    """Unit quaternion ``q = (w, x, y, z)`` with ``w >= 0`` and ``R(q) = R``.

    Shepperd's method: ``4 w^2 = 1 + tr R``, ``4 x^2 = 1 + R00 - R11 - R22`` (and so on), and
    the off-diagonal sums and differences give the products ``4 w x = R21 - R12``,
    ``4 x y = R10 + R01``, ...; the formula dividing by the largest of ``4w^2, 4x^2, 4y^2,
    4z^2`` is used, so the result is accurate for every angle, 180 degrees included. All four
    are evaluated with clamped square roots and the choice is a ``select``, so values and
    gradients are finite everywhere.

    **Arguments:** ``R``, rotation matrices ``(..., 3, 3)`` (``R_a<-b``).

    **Returns:** unit quaternions ``(..., 4)``, scalar first, ``w >= 0`` (``q_a<-b``).
    """
    R = trailing(R, (3, 3), "quaternion_from_matrix", "R")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t = jnp.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        axis=-1,
    )
    candidates = jnp.stack(
        [
            jnp.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], axis=-1),
            jnp.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4 components)
    scale = 0.5 / jnp.sqrt(jnp.maximum(t, 1e-6))
    candidates = candidates * scale[..., None]
    onehot = jax.nn.one_hot(jnp.argmax(t, axis=-1), 4, dtype=R.dtype)
    q = pairwise_sum(candidates * onehot[..., None], axis=-2)
    sign = jnp.where(q[..., :1] < 0, -1.0, 1.0).astype(R.dtype)
    return q * sign


def quaternion_canonical(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """The representative of ``{q, -q}`` with ``w >= 0``."""
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0).astype(q.dtype)
