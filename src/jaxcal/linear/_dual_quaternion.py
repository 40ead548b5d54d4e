"""Li, Wang & Wu (2010), dual-quaternion method: an 8n x 16 homogeneous system."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..geometry._dual_quaternion import dual_quaternion_from_se3, dual_quaternion_to_se3
from ..geometry._eigh import eigh_extreme
from ..geometry._linalg import matmul, matvec, pairwise_sum
from ..geometry._quaternion import quaternion_left_matrix, quaternion_right_matrix
from ._signs import consistent_signs
from ._solution import LinearSolution, solve_batched, translation_scale


def _positive_sqrt(x):
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _system_from_dual_quaternions(qA, qB):
    """``T_i`` of :func:`dual_quaternion_system` from the 8-vectors ``q_A_i``, ``q_B_i``."""
    LrA, LdA = quaternion_left_matrix(qA[..., :4]), quaternion_left_matrix(qA[..., 4:])
    RrB, RdB = quaternion_right_matrix(qB[..., :4]), quaternion_right_matrix(qB[..., 4:])
    zero = jnp.zeros_like(LrA)
    real = jnp.concatenate([LrA, zero, -RrB, zero], axis=-1)
    dual = jnp.concatenate([LdA, LrA, -RdB, -RrB], axis=-1)
    return jnp.concatenate([real, dual], axis=-2)


def _sign_aligned_dual_quaternions(A, B, w) -> Float[Array, "n 16"]:
    """``(q_A_i, s_i q_B_i)`` per pose, ``s_i`` from :func:`consistent_signs`."""
    _, _, s = consistent_signs(A, B, w)
    qB = dual_quaternion_from_se3(B) * s[:, None]
    return jnp.concatenate([dual_quaternion_from_se3(A), qB], axis=-1)


def dual_quaternion_system(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> Float[Array, "n 8 16"]:
    """Per-pose 8 x 16 blocks ``T_i`` of ``T_i (r_X, d_X, r_Z, d_Z) = 0``.

    ``q_A q_X = q_Z q_B`` in dual quaternions, real and dual parts:
    ``L(r_A) r_X - R(r_B) r_Z = 0`` and
    ``L(d_A) r_X + L(r_A) d_X - R(d_B) r_Z - R(r_B) d_Z = 0``,
    with ``L``/``R`` the left/right quaternion multiplication matrices and each ``q_B_i``
    sign-aligned to its ``q_A_i`` (:mod:`jaxcal.linear._signs`, with the pose weights ``w``).
    """
    Q = _sign_aligned_dual_quaternions(A, B, w)
    return _system_from_dual_quaternions(Q[:, :8], Q[:, 8:])


@functools.cache
def _gram_map() -> np.ndarray:
    """``K`` (256 x 256) with ``vec(sum_i w_i T_i^T T_i) = vec(sum_i w_i Q_i Q_i^T) K``.

    ``T_i`` is linear in the 16 coefficients ``Q_i = (q_A_i, s_i q_B_i)``:
    ``T_i = sum_p Q_ip M_p`` with ``M_p = T(e_p)``, so the Gram matrix is
    ``sum_pq S_pq M_p^T M_q`` with ``S = sum_i w_i Q_i Q_i^T``. (Evaluated once, eagerly:
    its entries are small integers.)
    """
    with jax.ensure_compile_time_eval():
        basis = jnp.eye(16, dtype=jnp.float32)
        M = np.asarray(_system_from_dual_quaternions(basis[:, :8], basis[:, 8:]), np.float64)
    return np.einsum("pja,qjb->pqab", M, M).reshape(256, 256)


def dual_quaternion_gram(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> Float[Array, "16 16"]:
    """``G = sum_i w_i T_i^T T_i`` of :func:`dual_quaternion_system`, without forming ``T_i``.

    ``G`` is a fixed linear function of the 16 x 16 second moment ``sum_i w_i Q_i Q_i^T`` of
    the sign-aligned dual quaternions (:func:`_gram_map`), which is cheaper than forming
    the stacked ``T_i`` and their product (docs/design-linear.md).
    """
    Q = _sign_aligned_dual_quaternions(A, B, w)
    S = matmul((Q * w[:, None]).T, Q)
    return (S.reshape(256) @ jnp.asarray(_gram_map(), Q.dtype)).reshape(16, 16)


def unit_dual_quaternion_in_span(V: Float[Array, "16 2"]) -> Float[Array, " 16"]:
    """The ``v = V g`` whose ``X`` and ``Z`` parts are unit dual quaternions (least squares).

    With ``v = (r_X, d_X, r_Z, d_Z)`` the unit conditions are ``|r| = 1`` and ``r . d = 0``
    for each of X and Z. Summing the two transforms' conditions gives two quadratic forms
    in ``g``: ``g^T P g = 0`` (``P = sym(a^T b + c^T e)``) and ``g^T N g = 2``
    (``N = a^T a + c^T c``), where ``a, b, c, e`` are the ``r_X, d_X, r_Z, d_Z`` rows of
    ``V``. On exact data ``P`` is indefinite with null directions ``sqrt(-beta) e_alpha +-
    sqrt(alpha) e_beta`` (its eigenpairs ``alpha >= 0 >= beta``); one is the solution, the
    other the pure-dual direction ``(0, r_X, 0, r_Z)``, which has ``g^T N g = 0``: the one with
    the larger ``g^T N g`` is taken and scaled to ``g^T N g = 2``. (The paper states the
    constraints for X only and its printed quadratic has a misprinted cross term; using both
    transforms is symmetric in X and Z and identical on exact data.)
    """
    a, b, c, e = V[0:4], V[4:8], V[8:12], V[12:16]
    P = matmul(a.T, b) + matmul(c.T, e)
    P = 0.5 * (P + P.T)
    N = matmul(a.T, a) + matmul(c.T, c)
    p, q, r = P[0, 0], P[0, 1], P[1, 1]
    mean = 0.5 * (p + r)
    half_gap = _positive_sqrt((0.5 * (p - r)) ** 2 + q * q)
    alpha, beta = mean + half_gap, mean - half_gap
    # Eigenvector of alpha: the better conditioned of (q, alpha - p) and (alpha - r, q).
    v1 = jnp.stack([q, alpha - p])
    v2 = jnp.stack([alpha - r, q])
    n1, n2 = pairwise_sum(v1 * v1), pairwise_sum(v2 * v2)
    ea = jnp.where(n1 >= n2, v1, v2)
    ea_n2 = jnp.maximum(n1, n2)
    ea = jnp.where(
        ea_n2 > 0, ea / jnp.sqrt(jnp.where(ea_n2 > 0, ea_n2, 1.0)), jnp.asarray([1.0, 0.0], V.dtype)
    )
    eb = jnp.stack([-ea[1], ea[0]])
    u, w = _positive_sqrt(-beta), _positive_sqrt(alpha)
    g_plus, g_minus = u * ea + w * eb, u * ea - w * eb
    n_plus, n_minus = (pairwise_sum(g * matvec(N, g)) for g in (g_plus, g_minus))
    g = jnp.where(n_plus >= n_minus, g_plus, g_minus)
    ng = jnp.maximum(n_plus, n_minus)
    g = g * jnp.sqrt(2.0 / jnp.where(ng > 0, ng, 1.0))
    return matvec(V, g)


def _dual_quaternion_single(A, B, w):
    s = translation_scale(A, B, w)
    An = A.at[:, :3, 3].divide(s)
    Bn = B.at[:, :3, 3].divide(s)
    _, V = eigh_extreme(dual_quaternion_gram(An, Bn, w), 2, False)
    v = unit_dual_quaternion_in_span(V)
    X = dual_quaternion_to_se3(v[:8])
    Z = dual_quaternion_to_se3(v[8:])
    return X.at[:3, 3].multiply(s), Z.at[:3, 3].multiply(s)


def dual_quaternion(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    *,
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
) -> LinearSolution:
    """Li, Wang & Wu's dual-quaternion solution of ``A_i X = Z B_i``.

    In unit dual quaternions the equation is ``q_A_i q_X - q_Z q_B_i = 0``: real part
    ``L(r_A) r_X - R(r_B) r_Z = 0``, dual part
    ``L(d_A) r_X + L(r_A) d_X - R(d_B) r_Z - R(r_B) d_Z = 0`` (``L``, ``R``: the left and right
    quaternion product matrices), 8 rows per pose, linear and homogeneous in the 16 unknowns
    ``(r_X, d_X, r_Z, d_Z)`` (:func:`dual_quaternion_system`). The solution lies in the 2-D
    null space of the 8n x 16 system: the two smallest eigenvectors of its Gram matrix
    ``sum_i w_i T_i^T T_i`` (formed without stacking the rows, :func:`dual_quaternion_gram`),
    combined so that both transforms are unit dual quaternions
    (:func:`unit_dual_quaternion_in_span`). Each ``q_B_i`` is first sign-aligned to its
    ``q_A_i`` (:mod:`jaxcal.linear._signs`). Translations are divided by their RMS length
    first and multiplied back after, so the result does not depend on the length unit.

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
    return solve_batched(_dual_quaternion_single, A, B, check, weights)
