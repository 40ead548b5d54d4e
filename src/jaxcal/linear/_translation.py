"""Translations of ``A_i X = Z B_i`` by linear least squares once ``R_Z`` is known."""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry._linalg import (
    lstsq_by_qr,
    matmul,
    matvec,
    pairwise_sum,
    refined_solve,
    translation_pair_inverse,
    translation_pair_matrix,
)


class TranslationMoments(NamedTuple):
    """The weighted sums over the poses that the translation rows need (input length units).

    ``W = sum w``, ``S_A = sum w R_A``, ``sum_tA = sum w t_A``, ``sum_tB = sum w t_B``,
    ``tB_RA[a, c, e] = sum w t_B[a] R_A[c, e]`` and ``RAt_tA = sum w R_A^T t_A``.
    """

    W: Float[Array, ""]
    S_A: Float[Array, "3 3"]
    sum_tA: Float[Array, "3"]
    sum_tB: Float[Array, "3"]
    tB_RA: Float[Array, "3 3 3"]
    RAt_tA: Float[Array, "3"]


def pose_product(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> Float[Array, "4 4 4 4"]:
    """``P[i, j, k, l] = sum_n w_n B_n[i, j] A_n[k, l]``, one contraction of the poses as
    stored. Their bottom rows ``(0, 0, 0, 1)`` make it hold the plain sums as well:
    ``P[3, 3] = sum w A``, ``P[:, :, 3, 3] = sum w B``. (The full contraction, not one per
    block: slicing copies, docs/design-linear.md.)"""
    n = A.shape[0]
    return matmul((B * w[:, None, None]).reshape(n, 16).T, A.reshape(n, 16)).reshape(4, 4, 4, 4)


def translation_moments(
    A: Float[Array, "n 4 4"],
    B: Float[Array, "n 4 4"],
    w: Float[Array, " n"],
    P: Float[Array, "4 4 4 4"] | None = None,
) -> TranslationMoments:
    """:class:`TranslationMoments` of the poses, each sum one contraction over the poses,
    or read from their :func:`pose_product` ``P`` where the caller has it (all but
    ``RAt_tA``, a product of ``A`` with itself). Without ``P`` the direct sums are used,
    which are cheaper than computing ``P`` for the moments alone."""
    RA, tA, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    # Multiplies and sums rather than einsums (see geometry/_linalg.py).
    wRA = w[:, None, None] * RA
    RAt_tA = pairwise_sum(wRA * tA[:, :, None], (0, 1))
    if P is not None:
        return TranslationMoments(
            W=P[3, 3, 3, 3],
            S_A=P[3, 3, :3, :3],
            sum_tA=P[3, 3, :3, 3],
            sum_tB=P[:3, 3, 3, 3],
            tB_RA=P[:3, 3, :3, :3],
            RAt_tA=RAt_tA,
        )
    return TranslationMoments(
        W=pairwise_sum(w),
        S_A=pairwise_sum(wRA, 0),
        sum_tA=pairwise_sum(w[:, None] * tA, 0),
        sum_tB=pairwise_sum(w[:, None] * tB, 0),
        tB_RA=pairwise_sum(tB[:, :, None, None] * wRA[:, None], 0),
        RAt_tA=RAt_tA,
    )


def translations_from_moments(
    m: TranslationMoments, R_Z: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(t_X, t_Z)`` of :func:`translations_given_rotation` from the poses' moments.

    With ``c_i = R_Z t_B_i - t_A_i`` the normal equations in ``(t_X, u = R_Z^T t_Z)`` are
    ``[[W I, -S^T], [-S, W I]] (t_X, u) = (sum w R_A^T c, -R_Z^T sum w c)`` with
    ``S = R_Z^T S_A``, and both right-hand sides are contractions of the moments with
    ``R_Z``: ``sum w R_A^T R_Z t_B = sum_{a,c} R_Z[c, a] tB_RA[a, c, :]``.
    """
    SR = matmul(m.S_A.T, R_Z)
    rhs_x = pairwise_sum(R_Z.T[:, :, None] * m.tB_RA, (0, 1)) - m.RAt_tA
    rhs_u = matvec(R_Z.T, m.sum_tA) - m.sum_tB
    N = translation_pair_matrix(m.W, SR)
    N_inv = translation_pair_inverse(m.W, SR)
    t = refined_solve(lambda r: matvec(N_inv, r), N, jnp.concatenate([rhs_x, rhs_u]))
    return t[:3], matvec(R_Z, t[3:])


def translations_given_rotation(
    A: Float[Array, "n 4 4"],
    B: Float[Array, "n 4 4"],
    R_Z: Float[Array, "3 3"],
    w: Float[Array, " n"],
    moments: TranslationMoments | None = None,
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(t_X, t_Z)`` minimising ``sum_i w_i |R_A_i t_X - t_Z - (R_Z t_B_i - t_A_i)|^2``.

    The translation rows of ``A_i X = Z B_i`` are ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z``;
    ``R_X`` does not appear in them. Solved in the unknowns ``(t_X, u = R_Z^T t_Z)`` (an
    orthogonal change of variables: the same solution and conditioning) through the 6 x 6
    normal equations ``[[W I, -S^T R_Z], [-R_Z^T S, W I]]`` (``W = sum_i w_i``,
    ``S = sum_i w_i R_A_i``), formed from sums over the poses that do not involve ``R_Z``
    (:func:`translation_moments`, :func:`translations_from_moments`) and inverted in closed
    form (:func:`translation_pair_inverse`, with a ridge), then two steps of iterative
    refinement against the exact matrix; in float64 no LAPACK kernel
    (docs/design-linear.md, "LAPACK kernels"). float32 solves the rows by QR instead
    (:func:`_translations_by_qr`), a LAPACK kernel that depends on the caller's ``R_Z``, so
    it runs after the caller's. ``moments``: the poses' :func:`translation_moments` if the
    caller has them (float64 only).
    """
    if A.dtype != jnp.float64:
        return _translations_by_qr(A[:, :3, :3], A[:, :3, 3], B[:, :3, 3], R_Z, w)
    if moments is None:
        moments = translation_moments(A, B, w)
    return translations_from_moments(moments, R_Z)


def _translations_by_qr(RA, tA, tB, R_Z, w):
    """float32: the rows ``sqrt(w_i) [R_A_i, -I] (t_X, t_Z) = sqrt(w_i) (R_Z t_B_i - t_A_i)``
    solved by QR (:func:`lstsq_by_qr`). Their normal matrix squares the rows' condition
    number (up to ~1e3 at n = 3 with rotations near a common axis), too much for float32
    (docs/design-linear.md)."""
    n = RA.shape[0]
    sqrt_w = jnp.sqrt(w)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=RA.dtype), RA.shape)
    M = jnp.concatenate([RA, -eye], axis=2) * sqrt_w[:, None, None]
    c = (matvec(R_Z[None], tB) - tA) * sqrt_w[:, None]
    t = lstsq_by_qr(M.reshape(3 * n, 6), c.reshape(3 * n))
    return t[:3], t[3:]
