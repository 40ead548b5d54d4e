"""Zhuang, Roth & Sudhakar (1994): linear quaternion method, rotations then translations."""

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from ..geometry._linalg import matmul, matvec, pairwise_sum, solve_normal_equations
from ..geometry._quaternion import (
    quaternion_left_matrix,
    quaternion_right_matrix,
    quaternion_to_matrix,
)
from ..geometry._se3 import make_pose
from ._signs import consistent_signs
from ._solution import LinearSolution, solve_batched
from ._translation import translations_given_rotation


def _zhuang_single(A, B, w):
    qA, qB, s = consistent_signs(A, B, w)
    qB = qB * s[:, None]
    L = quaternion_left_matrix(qA)  # (n, 4, 4)
    Rb = quaternion_right_matrix(qB)
    # L(q_A) q_X - R(q_B) q_Z = 0 with q_Z = (1, z1, z2, z3): unknowns (q_X, z1, z2, z3).
    M = jnp.concatenate([L, -Rb[:, :, 1:]], axis=-1)  # (n, 4, 7)
    rhs = Rb[:, :, 0]
    wM = M * w[:, None, None]
    wM_t = jnp.swapaxes(wM, -1, -2)  # (n, 7, 4)
    N = pairwise_sum(matmul(wM_t, M), 0)
    b = pairwise_sum(matvec(wM_t, rhs), 0)
    u = solve_normal_equations(N, b)
    qX = u[:4]
    qZ = jnp.concatenate([jnp.ones((1,), A.dtype), u[4:]])
    R_X, R_Z = quaternion_to_matrix(qX), quaternion_to_matrix(qZ)
    t_X, t_Z = translations_given_rotation(A, B, R_Z, w)
    return make_pose(R_X, t_X), make_pose(R_Z, t_Z)


def zhuang(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    *,
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
) -> LinearSolution:
    """Zhuang, Roth & Sudhakar's linear quaternion solution of ``A_i X = Z B_i``.

    Rotations first: ``R_A_i R_X = R_Z R_B_i`` reads ``q_A_i q_X = q_Z q_B_i`` in quaternions
    (each ``q_B_i`` sign-aligned to its ``q_A_i``, :mod:`jaxcal.linear._signs`), i.e.
    ``L(q_A_i) q_X - R(q_B_i) q_Z = 0``, linear in ``(q_X, q_Z)``; fixing the scalar part of
    ``q_Z`` to 1 makes it a 4n x 7 weighted least-squares problem, solved by its normal
    equations. Then ``t_X, t_Z`` from the translation rows
    ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z`` by linear least squares with ``R_Z`` fixed, so
    rotation errors propagate into the translations.

    Degenerate angles: the normalisation ``w(q_Z) = 1`` excludes rotations ``R_Z`` by 180
    degrees (``w(q_Z) = 0``), and the problem is ill-conditioned near them. The other
    solvers have no such exclusion.

    **Arguments:**

    - ``A``, ``B``: the pose pairs ``(..., n, 4, 4)``, ``n >= 3``; leading axes are a batch
      of independent problems. ``A_i = T_a<-b_i`` and ``B_i = T_c<-d_i`` for the unknowns
      ``X = T_b<-d`` and ``Z = T_a<-c`` (eye-in-hand: ``A_i = T_base<-flange_i``,
      ``B_i = T_board<-cam_i``, ``X = T_flange<-cam``, ``Z = T_base<-board``; see
      :func:`jaxcal.pose_pairs`).
    - ``weights``: optional relative per-pose weights ``(..., n)`` (default all 1); a pose of
      weight 0 is left out (and may hold anything, nan included).
    - ``check``: validate the poses and weights of concrete inputs, raising ``ValueError``
      that names the bad pose (:func:`jaxcal.check_pose_pairs`). Inside ``jit`` nothing is
      checked: non-finite input gives non-finite output.

    **Returns:** a :class:`jaxcal.LinearSolution` (unpacks as ``X, Z``), rigid poses
    ``(..., 4, 4)`` of the input's dtype.
    """
    return solve_batched(_zhuang_single, A, B, check, weights)
