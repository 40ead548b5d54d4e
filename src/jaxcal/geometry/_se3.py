"""SE(3) as 4 x 4 homogeneous matrices ``T = [[R, t], [0, 1]]``, ``x_a = R x_b + t``.

Tangent vectors are ordered ``xi = (rho, omega)``, translation part first (jaxlie's order):
``T = expm([[hat(omega), rho], [0, 0]])``. Composition is matrix product:
``T_a<-c = T_a<-b T_b<-c``.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._linalg import matmul, matvec, pairwise_sum
from ._shapes import trailing
from ._so3 import _theta_from_squared, hat, random_rotation, so3_exp, so3_log


def make_pose(R: Float[ArrayLike, "..."], t: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4 4"]:
    """The homogeneous matrix ``T = [[R, t], [0, 1]]``, so that ``x_a = R x_b + t``.

    **Arguments:** ``R``, rotations ``(..., 3, 3)``; ``t``, translations ``(..., 3)`` (same
    batch shape).

    **Returns:** poses ``(..., 4, 4)``: ``T_a<-b`` for ``R = R_a<-b`` and ``t`` the origin of
    ``b`` in ``a``.
    """
    R = trailing(R, (3, 3), "make_pose", "R")
    t = trailing(t, (3,), "make_pose", "t")
    R, t = jnp.asarray(R), jnp.asarray(t)
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.zeros((*top.shape[:-2], 1, 4), dtype=top.dtype)
    bottom = bottom.at[..., 0, 3].set(1.0)
    return jnp.concatenate([top, bottom], axis=-2)


def rotation(T: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation block ``R`` of ``T``."""
    return T[..., :3, :3]


def translation(T: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 3"]:
    """Translation ``t`` of ``T``."""
    return T[..., :3, 3]


def se3_inverse(T: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4 4"]:
    """Rigid inverse ``T^-1 = [[R^T, -R^T t], [0, 1]]`` (exact, no general matrix inverse).

    **Arguments:** ``T``, rigid poses ``(..., 4, 4)``, ``T_a<-b``.

    **Returns:** ``T_b<-a``, ``(..., 4, 4)``.
    """
    T = trailing(T, (4, 4), "se3_inverse", "T")
    Rt = jnp.swapaxes(rotation(T), -1, -2)
    return make_pose(Rt, -matvec(Rt, translation(T)))


def _left_jacobian_coefficients(theta2):
    small, theta = _theta_from_squared(theta2)
    b = jnp.where(
        small,
        0.5 - theta2 / 24 + theta2**2 / 720,
        2.0 * (jnp.sin(theta / 2) / theta) ** 2,
    )
    c = jnp.where(
        small,
        1.0 / 6 - theta2 / 120 + theta2**2 / 5040,
        (theta - jnp.sin(theta)) / theta**3,
    )
    return b, c


def _inverse_left_jacobian_coefficient(theta2):
    # D = (1 - (theta/2) cot(theta/2)) / theta^2 ; finite at theta = pi (D = 1/pi^2).
    small, theta = _theta_from_squared(theta2)
    half = theta / 2
    d_big = (1.0 - half * jnp.cos(half) / jnp.sin(half)) / jnp.where(small, 1.0, theta2)
    return jnp.where(small, 1.0 / 12 + theta2 / 720 + theta2**2 / 30240, d_big)


def _left_jacobian_times(K, b, c, rho):
    """``V(omega) rho = rho + b K rho + c K^2 rho`` with ``K = hat(omega)``."""
    Kr = matvec(K, rho)
    KKr = matvec(K, Kr)
    return rho + b[..., None] * Kr + c[..., None] * KKr


def se3_exp(xi: Float[ArrayLike, "..."]) -> Float[Array, "*batch 4 4"]:
    """``T = exp(xi) = expm([[hat(omega), rho], [0, 0]])`` for ``xi = (rho, omega)``.

    ``R = exp(hat(omega))`` and ``t = V(omega) rho`` with SO(3)'s left Jacobian
    ``V = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2`` (``K = hat(omega)``, ``t = |omega|``),
    Taylor series at small angles: finite values and gradients at ``xi = 0``.

    **Arguments:** ``xi``, tangent vectors ``(..., 6)``, translation part first.

    **Returns:** poses ``(..., 4, 4)``. ``T exp(xi)`` perturbs ``T = T_a<-b`` in frame ``b``,
    ``exp(xi) T`` in frame ``a``.
    """
    xi = trailing(xi, (6,), "se3_exp", "xi")
    rho, omega = xi[..., :3], xi[..., 3:]
    b, c = _left_jacobian_coefficients(jnp.sum(omega * omega, axis=-1))
    return make_pose(so3_exp(omega), _left_jacobian_times(hat(omega), b, c, rho))


def se3_exp_minus_identity(xi: Float[Array, "*batch 6"]) -> Float[Array, "*batch 4 4"]:
    """``exp(xi) - I`` without the cancellation of forming ``exp(xi)`` first.

    ``[[a K + b K^2, V(omega) rho], [0, 0]]`` with ``K = hat(omega)``,
    ``a = sin(theta) / theta``, ``b = (1 - cos(theta)) / theta^2``: every entry keeps its
    relative precision for small ``xi`` (an increment of 1e-6 is not rounded to 1e-16 of 1).
    """
    rho, omega = xi[..., :3], xi[..., 3:]
    theta2 = jnp.sum(omega * omega, axis=-1)
    b, c = _left_jacobian_coefficients(theta2)
    small, theta = _theta_from_squared(theta2)
    a = jnp.where(small, 1.0 - theta2 / 6 + theta2**2 / 120, jnp.sin(theta) / theta)
    K = hat(omega)
    t = _left_jacobian_times(K, b, c, rho)
    top = jnp.concatenate(
        [a[..., None, None] * K + b[..., None, None] * matmul(K, K), t[..., None]], -1
    )
    return jnp.concatenate([top, jnp.zeros_like(top[..., :1, :])], axis=-2)


def se3_log(T: Float[ArrayLike, "..."]) -> Float[Array, "*batch 6"]:
    """``xi = log(T) = (rho, omega)`` with ``exp(xi) = T`` and ``|omega|`` in ``[0, pi]``.

    ``omega = so3_log(R)`` and ``rho = V(omega)^-1 t`` with
    ``V^-1 = I - K/2 + (1 - (t/2) cot(t/2))/t^2 K^2`` (``K = hat(omega)``, finite up to
    ``t = pi``).

    **Arguments:** ``T``, rigid poses ``(..., 4, 4)``.

    **Returns:** tangent vectors ``(..., 6)``, translation part first.
    """
    T = trailing(T, (4, 4), "se3_log", "T")
    omega = so3_log(rotation(T))
    t = translation(T)
    d = _inverse_left_jacobian_coefficient(pairwise_sum(omega * omega, axis=-1))
    K = hat(omega)
    Kt = matvec(K, t)
    KKt = matvec(K, Kt)
    rho = t - 0.5 * Kt + d[..., None] * KKt
    return jnp.concatenate([rho, omega], axis=-1)


def _q_coefficients(theta2):
    """Coefficients of Barfoot's ``Q(rho, omega)``: ``(theta - sin)/theta^3``,
    ``(theta^2 + 2 cos - 2)/(2 theta^4)``, ``(2 theta - 3 sin + theta cos)/(2 theta^5)``.

    Series below ``theta = 0.1``: there the closed forms lose ``eps / theta^k`` to
    cancellation, which their ``theta^k``-sized matrix factors make ``eps |rho| / theta``
    at worst; the series (to ``theta^6``) are exact to round-off there.
    """
    small = theta2 < 1e-2
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    s, c = jnp.sin(theta), jnp.cos(theta)
    c1 = jnp.where(
        small,
        1.0 / 6 - theta2 / 120 + theta2**2 / 5040 - theta2**3 / 362880,
        (theta - s) / (theta * t2),
    )
    c2 = jnp.where(
        small,
        1.0 / 24 - theta2 / 720 + theta2**2 / 40320 - theta2**3 / 3628800,
        (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2),
    )
    c3 = jnp.where(
        small,
        1.0 / 120 - theta2 / 2520 + theta2**2 / 120960 - theta2**3 / 9979200,
        (2.0 * theta - 3.0 * s + theta * c) / (2.0 * t2 * t2 * theta),
    )
    return c1, c2, c3


def _q_matrix(rho, omega):
    """Barfoot's ``Q(rho, omega)``, the translation-rotation block of SE(3)'s left Jacobian."""
    P, Rh = hat(omega), hat(rho)
    c1, c2, c3 = (c[..., None, None] for c in _q_coefficients(pairwise_sum(omega * omega)))
    PR, RP = matmul(P, Rh), matmul(Rh, P)
    PRP = matmul(PR, P)
    return (
        0.5 * Rh
        + c1 * (PR + RP + PRP)
        + c2 * (matmul(P, PR) + matmul(RP, P) - 3.0 * PRP)
        + c3 * (matmul(PRP, P) + matmul(P, PRP))
    )


def _blocks(diag, corner):
    """``[[diag, corner], [0, diag]]`` (6 x 6 from 3 x 3 blocks)."""
    top = jnp.concatenate([diag, corner], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([jnp.zeros_like(diag), diag], axis=-1)], -2)


def se3_right_jacobian(xi: Float[ArrayLike, "..."]) -> Float[Array, "*batch 6 6"]:
    """SE(3)'s right Jacobian: ``exp(xi + d) = exp(xi) exp(J_r(xi) d + O(d^2))``.

    ``J_r(xi) = J_l(-xi) = [[J(-omega), Q(-rho, -omega)], [0, J(-omega)]]`` in the
    ``(rho, omega)`` order, with SO(3)'s left Jacobian ``J`` and Barfoot's ``Q``; series at
    small angles keep it exact to round-off and differentiable at ``xi = 0``.

    **Arguments:** ``xi``, tangent vectors ``(..., 6)``, translation part first.

    **Returns:** ``J_r(xi)``, ``(..., 6, 6)``.
    """
    xi = trailing(xi, (6,), "se3_right_jacobian", "xi")
    rho, omega = -xi[..., :3], -xi[..., 3:]
    b, c = _left_jacobian_coefficients(jnp.sum(omega * omega, axis=-1))
    K = hat(omega)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=xi.dtype), K.shape)
    J = eye + b[..., None, None] * K + c[..., None, None] * matmul(K, K)
    return _blocks(J, _q_matrix(rho, omega))


def se3_inverse_right_jacobian(xi: Float[ArrayLike, "..."]) -> Float[Array, "*batch 6 6"]:
    """The inverse right Jacobian: ``log(exp(xi) exp(eta)) = xi + J_r(xi)^-1 eta + O(eta^2)``.

    ``J_l(-xi)^-1 = [[J^-1, -J^-1 Q J^-1], [0, J^-1]]`` at ``(-rho, -omega)``, with
    ``J^-1 = I - K/2 + D K^2`` (``K = hat(-omega)``, ``D`` finite up to ``theta = pi``).

    **Arguments:** ``xi``, tangent vectors ``(..., 6)``, translation part first.

    **Returns:** ``J_r(xi)^-1``, ``(..., 6, 6)``.
    """
    xi = trailing(xi, (6,), "se3_inverse_right_jacobian", "xi")
    rho, omega = -xi[..., :3], -xi[..., 3:]
    d = _inverse_left_jacobian_coefficient(pairwise_sum(omega * omega, axis=-1))
    K = hat(omega)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=xi.dtype), K.shape)
    J_inv = eye - 0.5 * K + d[..., None, None] * matmul(K, K)
    return _blocks(J_inv, -matmul(matmul(J_inv, _q_matrix(rho, omega)), J_inv))


def random_pose(
    key: PRNGKeyArray,
    shape: tuple[int, ...] = (),
    translation_scale: float = 1.0,
    dtype=None,
) -> Array:
    """Random poses: Haar-uniform rotations and ``N(0, translation_scale^2 I)`` translations.

    **Arguments:**

    - ``key``: a JAX random key.
    - ``shape``: batch shape (default ``()``: one pose).
    - ``translation_scale``: standard deviation of each translation coordinate.
    - ``dtype``: floating dtype (default: JAX's default float).

    **Returns:** poses of shape ``(*shape, 4, 4)``.
    """
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    kr, kt = jax.random.split(key)
    R = random_rotation(kr, shape, dtype)
    t = translation_scale * jax.random.normal(kt, (*shape, 3), dtype=dtype)
    return make_pose(R, t)
