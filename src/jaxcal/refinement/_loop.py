"""Loop errors ``E_i = (Z B_i)^-1 A_i X`` of ``A_i X = Z B_i``, the adjoint, the noise
frames' poses and the whitened log residuals with their closed-form linearisation.

Iterates are ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` (right-multiplied tangent increments
``(rho, omega)``); ``y = (dx, dz)`` is a 12-vector.
"""

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..geometry._linalg import matmul, matvec, pairwise_sum
from ..geometry._se3 import (
    _blocks,
    se3_exp,
    se3_inverse,
    se3_inverse_right_jacobian,
    se3_log,
    se3_right_jacobian,
)
from ..geometry._so3 import hat

#: Entries of the top 3 x 4 of ``E_i - I``, row-major: the translation column is 3, 7, 11.
TRANSLATION_ENTRY = np.arange(12) % 4 == 3  # NumPy: importing jaxcal starts no backend


def broadcast_pose(T, like):
    return jnp.broadcast_to(T[..., None, :, :], like.shape)


def loop_errors(A, B, X, Z):
    """``E_i = (Z B_i)^-1 A_i X`` for every pose."""
    return matmul(matmul(se3_inverse(matmul(broadcast_pose(Z, B), B)), A), broadcast_pose(X, A))


def entries(E):
    """The 12 entries of the top 3 x 4 of ``E - I``, row-major."""
    eye = jnp.broadcast_to(jnp.eye(4, dtype=E.dtype)[:3], E[..., :3, :].shape)
    return (E[..., :3, :] - eye).reshape(*E.shape[:-2], 12)


def block_squares(e):
    """Per-pose squared norms ``(rotation block, translation column)`` of entries ``e`` (n, 12)."""
    e2 = e**2
    is_t = TRANSLATION_ENTRY[None, :]
    return jnp.sum(jnp.where(is_t, 0.0, e2), axis=-1), jnp.sum(jnp.where(is_t, e2, 0.0), axis=-1)


def adjoint(T: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 6 6"]:
    """``Ad(T) = [[R, [t]x R], [0, R]]`` on ``(rho, omega)``: ``log(T e T^-1) = Ad(T) log(e)``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    return _blocks(R, matmul(hat(t), R))


def frame_pose(A, B, X, Z, index: int) -> Float[Array, "n 4 4"]:
    """``G_i`` of ``NOISE_FRAMES[index]`` (a static index): ``I``, ``X``, ``Z B_i`` or
    ``B_i``; noise ``xi`` in that frame's coordinates gives ``log(E_i) = Ad(G_i^-1) xi``
    to first order."""
    if index == 0:
        return jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), A.shape)
    if index == 1:
        return broadcast_pose(X, A)
    if index == 2:
        return matmul(broadcast_pose(Z, B), B)
    return B


def noise_frame_poses(A, B, X, Z, frame: Float[Array, "4"]) -> Float[Array, "n 4 4"]:
    """``G_i`` of the :data:`NOISE_FRAMES` entry selected by the one-hot ``frame``.

    Noise ``xi`` in that frame gives ``log(E_i) = Ad(G_i^-1) xi`` to first order. The
    selection is an exact one-hot combination (the others are multiplied by 0), so that it
    can be traced and vmapped.
    """
    terms = [frame[k] * frame_pose(A, B, X, Z, k) for k in range(4)]
    return terms[0] + terms[1] + terms[2] + terms[3]


def residuals(y, args):
    """Whitened, weighted residuals at ``X = Xc exp(y[:6])``, ``Z = Zc exp(y[6:])``.

    ``W`` is either a (12,) weight vector for the entries of ``E_i - I`` (``"paper"``) or
    the (n, 6, 6) per-pose whitening of ``log(E_i)`` (``"given"``, ``"auto"``).
    """
    A, B, Xc, Zc, W, sqrt_w = args
    E = loop_errors(A, B, matmul(Xc, se3_exp(y[:6])), matmul(Zc, se3_exp(y[6:])))
    if W.ndim == 1:
        r = entries(E) * W[None, :]
    else:
        r = matvec(W, se3_log(E))
    return r * sqrt_w[:, None]


def orthonormal_rotations(T: Float[Array, "*batch 4 4"], iterations: int = 3):
    """``T`` with its rotation block replaced by the nearest rotation (polar factor).

    Newton--Schulz ``R <- R (3 I - R^T R) / 2``: quadratic convergence, so 3 iterations take
    a block ``1e-4`` off orthonormal (the validation's limit) to round-off; a rotation is
    left unchanged to round-off. Pose files round rotations to a few decimals (tabb_ds1:
    ``1e-6`` off); the SO(3) log of such a loop error is not the function whose Jacobian
    :func:`log_residuals_and_jacobian` gives (``1.7e-6`` relative on tabb_ds1, which
    moved the LM's end point by ``2e-7`` of the translations and cost it 2x the steps).
    Array operations only (no LAPACK: see :func:`linearised_statistics`).
    """
    R = T[..., :3, :3]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=T.dtype), R.shape)
    for _ in range(iterations):
        R = 0.5 * matmul(R, 3.0 * eye - matmul(jnp.swapaxes(R, -1, -2), R))
    return T.at[..., :3, :3].set(R)


def log_linearisation(y, args):
    """``(r, P, Ad, Jx, Jz)`` of :func:`residuals` for a per-pose whitening ``W`` (n, 6, 6):
    ``r = residuals(y, args)`` and ``dr_i/dy = P_i [Jx, -Ad_i Jz]``.

    With ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` and ``xi_i = log(E_i)``: a change ``d`` of
    ``dx`` moves ``X`` by the right increment ``J_r(dx) d`` and ``E_i`` by the same, one of
    ``dz`` moves ``Z`` by ``J_r(dz) d`` and ``E_i`` by the right increment
    ``-Ad((B_i E_i)^-1) J_r(dz) d`` (``E_i = B_i^-1 Z^-1 A_i X``). So
    ``dxi_i/dy = L_i [J_r(dx), -Ad((B_i E_i)^-1) J_r(dz)]`` with ``L_i = J_r(xi_i)^-1``, all
    in closed form (:func:`se3_right_jacobian`, :func:`se3_inverse_right_jacobian`;
    cheaper than ``jax.jacfwd`` through the loop): ``P_i = sqrt(w_i) W_i L_i``,
    ``Ad_i = Ad((B_i E_i)^-1)``, ``Jx, Jz = J_r(dx), J_r(dz)``. Exact for every ``y`` when
    the data's rotations are (see :func:`orthonormal_rotations`).
    """
    A, B, Xc, Zc, W, sqrt_w = args
    E = loop_errors(A, B, matmul(Xc, se3_exp(y[:6])), matmul(Zc, se3_exp(y[6:])))
    Jx, Jz = se3_right_jacobian(y.reshape(2, 6))
    return (*_loop_linearisation(E, B, W, sqrt_w), Jx, Jz)


def _loop_linearisation(E, B, W, sqrt_w):
    """``(r, P, Ad)`` of :func:`log_linearisation` at the loop errors ``E``."""
    xi = se3_log(E)
    P = matmul(W, se3_inverse_right_jacobian(xi)) * sqrt_w[:, None, None]
    Ad = adjoint(se3_inverse(matmul(B, E)))
    r = matvec(W, xi) * sqrt_w[:, None]
    return r, P, Ad


def log_residuals_and_jacobian(y, args):
    """``(r, dr/dy)`` of :func:`residuals` for a per-pose whitening ``W`` (n, 6, 6): the
    (n, 6, 12) Jacobian of :func:`log_linearisation`, formed (the reference that
    :func:`log_gauss_newton`'s sums over poses are tested against)."""
    r, P, Ad, Jx, Jz = log_linearisation(y, args)
    return r, jnp.concatenate([matmul(P, Jx), -matmul(matmul(P, Ad), Jz)], axis=-1)


def log_residuals_and_jacobian_at_start(args):
    """:func:`log_residuals_and_jacobian` at ``y = 0``: ``J_r(0) = I``, so
    ``J_i = P_i [I, -Ad_i]``, and the loop errors are those at ``(X_c, Z_c)`` themselves (the
    expression the whitening evaluates too, which XLA then computes once)."""
    A, B, Xc, Zc, W, sqrt_w = args
    r, P, Ad = _loop_linearisation(loop_errors(A, B, Xc, Zc), B, W, sqrt_w)
    return r, jnp.concatenate([P, -matmul(P, Ad)], axis=-1)


def log_gauss_newton(y, args):
    """``(r, J^T J, J^T r)`` of :func:`residuals` for a per-pose whitening ``W`` (n, 6, 6),
    from sums over poses.

    With :func:`log_residuals_and_jacobian`'s ``J_i = P_i [Jx, -Ad_i Jz]`` (``P_i =
    sqrt(w_i) W_i L_i``) and ``Q_i = P_i^T P_i``: ``J^T J = [[Jx^T S_0 Jx, -Jx^T S_1 Jz],
    [., Jz^T S_2 Jz]]`` with ``S_0 = sum_i Q_i``, ``S_1 = sum_i Q_i Ad_i``, ``S_2 = sum_i
    Ad_i^T Q_i Ad_i``, and ``J^T r = [Jx^T sum_i P_i^T r_i, -Jz^T sum_i Ad_i^T P_i^T r_i]``:
    four products of (n, 6, 6) stacks instead of forming the (6n, 12) ``J`` and its Gram
    matrix (the LM's normal equations, see :class:`._lm.NormalEquationsLevenbergMarquardt`).
    """
    r, P, Ad, Jx, Jz = log_linearisation(y, args)
    Pt, Adt = jnp.swapaxes(P, -1, -2), jnp.swapaxes(Ad, -1, -2)
    Q = matmul(Pt, P)
    QA = matmul(Q, Ad)
    S0, S1, S2 = pairwise_sum(Q, 0), pairwise_sum(QA, 0), pairwise_sum(matmul(Adt, QA), 0)
    Pr = matvec(Pt, r)
    gx, gz = pairwise_sum(Pr, 0), pairwise_sum(matvec(Adt, Pr), 0)
    xz = -matmul(matmul(Jx.T, S1), Jz)
    N = jnp.block([[matmul(matmul(Jx.T, S0), Jx), xz], [xz.T, matmul(matmul(Jz.T, S2), Jz)]])
    return r, N, jnp.concatenate([matvec(Jx.T, gx), -matvec(Jz.T, gz)])
