"""SO(3): hat/vee, exp/log, the nearest rotation, geodesic angles and random rotations.

Rotation vectors ``omega`` (axis times angle, radians) are the tangent coordinates:
``R = exp(hat(omega))``. All functions broadcast over leading batch dimensions and are
finite, with finite gradients, at the identity and at 180 degrees.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from ._eigh import eigh_extreme
from ._quaternion import (
    quaternion_canonical,
    quaternion_from_matrix,
    quaternion_to_matrix,
)

# Below this squared angle the trigonometric ratios are replaced by Taylor series whose
# truncation error is below float64 round-off (theta^6 / 5040 < 2e-16 for theta^2 < 1e-4).
_SMALL_ANGLE2 = 1e-4


def hat(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Skew-symmetric matrix with ``hat(a) b = a x b``."""
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([o, -z, y], axis=-1),
            jnp.stack([z, o, -x], axis=-1),
            jnp.stack([-y, x, o], axis=-1),
        ],
        axis=-2,
    )


def vee(K: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Inverse of :func:`hat` (of the skew part of ``K``)."""
    return 0.5 * jnp.stack(
        [K[..., 2, 1] - K[..., 1, 2], K[..., 0, 2] - K[..., 2, 0], K[..., 1, 0] - K[..., 0, 1]],
        axis=-1,
    )


def safe_norm(v: Float[Array, "*batch d"], axis: int = -1) -> Float[Array, "*batch"]:
    """Euclidean norm whose gradient at ``v = 0`` is ``0`` instead of ``nan`` (and nan for
    a nan input: the zero branch is ``0 * |v|^2``)."""
    n2 = jnp.sum(v * v, axis=axis)
    positive = n2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, n2, 1.0)), 0.0 * n2)


def _theta_from_squared(theta2):
    small = theta2 < _SMALL_ANGLE2
    return small, jnp.sqrt(jnp.where(small, 1.0, theta2))


def quaternion_exp(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Unit quaternion ``(cos(theta/2), sin(theta/2) omega/theta)`` of a rotation vector."""
    theta2 = jnp.sum(omega * omega, axis=-1)
    small, theta = _theta_from_squared(theta2)
    c = jnp.where(small, 1 - theta2 / 8 + theta2**2 / 384, jnp.cos(theta / 2))
    s = jnp.where(small, 0.5 - theta2 / 48 + theta2**2 / 3840, jnp.sin(theta / 2) / theta)
    return jnp.concatenate([c[..., None], s[..., None] * omega], axis=-1)


def quaternion_log(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Rotation vector of a unit quaternion, angle in ``[0, pi]``.

    ``theta = 2 atan2(|v|, w)`` after choosing ``w >= 0``: well conditioned for every angle,
    unlike ``arccos`` near 0 and ``arcsin`` near pi.
    """
    q = quaternion_canonical(q)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < 1e-6
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    # atan(n/w)/n = (1/w)(1 - n^2/(3w^2) + n^4/(5w^4) - ...), w ~ 1 in this branch.
    r2 = n2 / jnp.where(small, w_safe * w_safe, 1.0)
    factor_small = (2.0 / jnp.where(small, w_safe, 1.0)) * (1 - r2 / 3 + r2 * r2 / 5)
    factor = jnp.where(small, factor_small, 2.0 * jnp.arctan2(n, w) / n)
    return factor[..., None] * v


def so3_exp(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """``R = exp(hat(omega))`` (Rodrigues), stable at ``omega = 0``."""
    return quaternion_to_matrix(quaternion_exp(omega))


def so3_log(R: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Rotation vector of ``R`` with angle in ``[0, pi]``, via Shepperd's quaternion."""
    return quaternion_log(quaternion_from_matrix(R))


def rotation_angle(R: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """Geodesic angle of ``R`` in radians, ``[0, pi]`` (atan2 form; no arccos)."""
    q = quaternion_from_matrix(R)
    return 2.0 * jnp.arctan2(safe_norm(q[..., 1:]), jnp.abs(q[..., 0]))


def _horn_matrix(M):
    m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    m10, m11, m12 = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    m20, m21, m22 = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    rows = [
        [m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, m00 - m11 - m22, m01 + m10, m02 + m20],
        [m02 - m20, m01 + m10, -m00 + m11 - m22, m12 + m21],
        [m10 - m01, m02 + m20, m12 + m21, -m00 - m11 + m22],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def nearest_rotation(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """The rotation ``R`` in SO(3) closest to ``M`` in Frobenius norm (max ``tr(R^T M)``).

    Equals ``U diag(1, 1, det(U V^T)) V^T`` from the SVD ``M = U S V^T``, but is computed as
    the top eigenvector of Horn's symmetric 4 x 4 matrix ``K(M)`` with ``q^T K q = tr(R(q)^T M)``.
    Its eigenvalue gap is ``2 (s_1 + s_2)``-like and never zero for a matrix of rank >= 2,
    whereas the SVD's derivative divides by ``s_i^2 - s_j^2``, which is exactly zero for a
    scaled rotation (the noise-free case). Sign of ``M`` is respected: use
    :func:`project_to_so3` for the "fix the determinant sign first" convention.
    """
    _, q = eigh_extreme(_horn_matrix(M), 1, True)
    return quaternion_to_matrix(q[..., 0])


def det3(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """Determinant of 3 x 3 matrices by cofactors (no LAPACK LU kernel under ``vmap``)."""
    return jnp.sum(M[..., 0, :] * jnp.cross(M[..., 1, :], M[..., 2, :]), axis=-1)


def project_to_so3(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """Nearest rotation to ``sign(det M) M``.

    This is what a linear solver whose rotation unknowns have an arbitrary sign (a singular
    vector) or a slightly negative scale needs; it matches OpenCV's ``normalizeRotation``
    (scale by ``sign(det)/|det|^(1/3)``, then ``U V^T``).
    """
    sign = jnp.where(det3(M) < 0, -1.0, 1.0).astype(M.dtype)
    return nearest_rotation(M * sign[..., None, None])


def random_rotation(key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> Array:
    """Rotations drawn uniformly (Haar measure) from SO(3), shape ``(*shape, 3, 3)``."""
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    q = jax.random.normal(key, (*shape, 4), dtype=dtype)
    return quaternion_to_matrix(q)


def is_rotation_error(R: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """``max(|R^T R - I|, |det R - 1|)``: how far ``R`` is from SO(3) (0 for a rotation)."""
    RtR = jnp.swapaxes(R, -1, -2) @ R
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), RtR.shape)
    ortho = jnp.max(jnp.abs(RtR - eye), axis=(-2, -1))
    return jnp.maximum(ortho, jnp.abs(det3(R) - 1.0))
