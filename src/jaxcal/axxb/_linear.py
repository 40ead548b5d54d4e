"""Closed-form solvers of the hand-eye equation ``A_k X = X B_k``: Tsai--Lenz, Park--Martin
and Daniilidis."""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..geometry._dual_quaternion import dual_quaternion_from_se3, dual_quaternion_to_se3
from ..geometry._eigh import eigh_extreme
from ..geometry._linalg import lstsq_by_qr, matmul, matvec
from ..geometry._quaternion import quaternion_from_matrix, quaternion_to_matrix
from ..geometry._se3 import make_pose
from ..geometry._so3 import hat, nearest_rotation, so3_log
from ..geometry._validate import drop_unused_poses
from ..linear._dual_quaternion import unit_dual_quaternion_in_span
from ..linear._solution import prepare_pose_pairs, translation_scale

#: Fewest motions (with positive weight) a hand-eye problem needs: two with non-parallel
#: rotation axes determine ``X``.
MIN_MOTIONS = 2


def hand_eye_translation(A, B, R_X, w) -> Float[Array, " 3"]:
    """``t_X`` minimising ``sum_k w_k |(R_A_k - I) t_X - (R_X t_B_k - t_A_k)|^2``: the
    translation rows of ``A_k X = X B_k`` with ``R_X`` fixed (by QR, :func:`lstsq_by_qr`)."""
    m = A.shape[0]
    sw = jnp.sqrt(w)[:, None, None]
    M = (A[:, :3, :3] - jnp.eye(3, dtype=A.dtype)[None]) * sw
    r = (matvec(R_X, B[:, :3, 3]) - A[:, :3, 3]) * sw[..., 0]
    return lstsq_by_qr(M.reshape(3 * m, 3), r.reshape(3 * m))


def tsai_lenz_rotation(A, B, w) -> Float[Array, "3 3"]:
    """Tsai & Lenz (1989): ``skew(P_A + P_B) P' = P_B - P_A`` by least squares, with
    ``P = 2 sin(theta / 2) axis`` (twice the quaternion's vector part, ``w >= 0``) and
    ``P' = tan(theta_X / 2) axis_X``; then ``q_X = (1, P') / |(1, P')|``.

    From ``q_A q_X = q_X q_B`` with equal scalar parts: ``c (a - b) + (a + b) x v = 0`` for
    ``q_X = (c, v)``, divided by ``c``. Singular for a 180-degree ``R_X`` (``c = 0``)."""
    PA = 2.0 * quaternion_from_matrix(A[:, :3, :3])[:, 1:]
    PB = 2.0 * quaternion_from_matrix(B[:, :3, :3])[:, 1:]
    sw = jnp.sqrt(w)
    M = hat(PA + PB) * sw[:, None, None]
    r = (PB - PA) * sw[:, None]
    m = A.shape[0]
    p = lstsq_by_qr(M.reshape(3 * m, 3), r.reshape(3 * m))
    return quaternion_to_matrix(jnp.concatenate([jnp.ones_like(p[:1]), p]))


def park_martin_rotation(A, B, w) -> Float[Array, "3 3"]:
    """Park & Martin (1994): ``alpha_k = R_X beta_k`` for the rotation vectors
    ``alpha = log R_A``, ``beta = log R_B``, so ``R_X`` is the nearest rotation to
    ``M = sum_k w_k alpha_k beta_k^T`` (``argmax tr(R^T M)``; Park & Martin's
    ``(M'^T M')^(-1/2) M'^T`` with ``M' = M^T`` where ``det M > 0``)."""
    alpha = so3_log(A[:, :3, :3])
    beta = so3_log(B[:, :3, :3])
    return nearest_rotation(matmul((alpha * w[:, None]).T, beta))


def _quaternion_rows(p, q):
    """``[p - q, hat(p + q)]`` (3 x 4): the vector part of ``P u - u Q`` for pure quaternion
    parts ``p``, ``q`` of ``P``, ``Q`` with equal scalar parts, as rows acting on ``u``."""
    return jnp.concatenate([(p - q)[..., None], hat(p + q)], axis=-1)


def daniilidis_system(A, B) -> Float[Array, "m 6 8"]:
    """Daniilidis (1999): per motion the 6 x 8 block ``[[S(a, b), 0], [S(a', b'), S(a, b)]]``
    with ``S`` from :func:`_quaternion_rows`, acting on ``(r_X, d_X)``: the vector parts of
    the real and dual parts of ``q_A q_X - q_X q_B`` (``(a, a')``, ``(b, b')`` the vector
    parts of the unit dual quaternions of ``A_k``, ``B_k``, real scalar parts ``>= 0``)."""
    qA, qB = dual_quaternion_from_se3(A), dual_quaternion_from_se3(B)
    real = _quaternion_rows(qA[:, 1:4], qB[:, 1:4])
    dual = _quaternion_rows(qA[:, 5:8], qB[:, 5:8])
    top = jnp.concatenate([real, jnp.zeros_like(real)], axis=-1)
    return jnp.concatenate([top, jnp.concatenate([dual, real], axis=-1)], axis=-2)


def _daniilidis_single(A, B, w):
    s = translation_scale(A, B, w)
    T = daniilidis_system(A.at[:, :3, 3].divide(s), B.at[:, :3, 3].divide(s))
    m = A.shape[0]
    G = matmul((T * w[:, None, None]).reshape(6 * m, 8).T, T.reshape(6 * m, 8))
    _, V = eigh_extreme(0.5 * (G + G.T), 2, False)
    v = unit_dual_quaternion_in_span(jnp.concatenate([V, jnp.zeros_like(V)]))[:8]
    return dual_quaternion_to_se3(v).at[:3, 3].multiply(s)


def _two_step(rotation: Callable) -> Callable:
    def single(A, B, w):
        R_X = rotation(A, B, w)
        return make_pose(R_X, hand_eye_translation(A, B, R_X, w))

    return single


#: Single-problem solvers ``(A (m,4,4), B (m,4,4), w (m,)) -> X (4,4)`` by name.
SINGLE_SOLVERS: dict[str, Callable] = {
    "tsai_lenz": _two_step(tsai_lenz_rotation),
    "park_martin": _two_step(park_martin_rotation),
    "daniilidis": _daniilidis_single,
}


def prepare_motions(A, B, weights, check: bool) -> tuple[Array, Array, Array]:
    """``(A, B, w)`` as :func:`jaxcal.linear._solution.prepare_pose_pairs` gives them for
    motions (at least :data:`MIN_MOTIONS`, as many of positive weight), with the motions of
    weight 0 replaced by the identity."""
    A, B, w = prepare_pose_pairs(
        A,
        B,
        check,
        weights,
        MIN_MOTIONS,
        needed_for="to solve A X = X B, with non-parallel rotation axes",
        noun="motions",
    )
    return (*drop_unused_poses(A, B, w), w)


@eqx.filter_jit
def _solve_jitted(single: Callable, A, B, w):
    return jnp.vectorize(single, signature="(m,4,4),(m,4,4),(m)->(4,4)")(A, B, w)


def _solver(name: str, citation: str) -> Callable:
    def solve(
        A: Float[ArrayLike, "..."],
        B: Float[ArrayLike, "..."],
        *,
        weights: Float[ArrayLike, "..."] | None = None,
        check: bool = True,
    ) -> Float[Array, "*batch 4 4"]:
        A, B, w = prepare_motions(A, B, weights, check)
        return _solve_jitted(SINGLE_SOLVERS[name], A, B, w)

    solve.__name__ = solve.__qualname__ = name
    solve.__doc__ = f"""{citation}

    **Arguments:**

    - ``A``, ``B``: relative motions ``(..., m, 4, 4)`` with ``A_k X = X B_k``, ``m >= 2``
      (:func:`jaxcal.relative_motions` builds them from absolute pose pairs); leading axes
      are a batch of independent problems.
    - ``weights``: optional per-motion weights ``(..., m)``; weight 0 leaves a motion out.
    - ``check``: validate concrete motions and weights, raising ``ValueError`` naming the
      bad one. Inside ``jit`` nothing is checked.

    **Returns:** ``X`` ``(..., 4, 4)`` (eye-in-hand ``T_flange<-cam``), of the input's dtype.
    Jittable, vmappable and differentiable.
    """
    return solve


tsai_lenz = _solver(
    "tsai_lenz",
    "Tsai & Lenz's solution of ``A_k X = X B_k``: the rotation from\n    "
    "``skew(P_A + P_B) P' = P_B - P_A`` (:func:`tsai_lenz_rotation`; singular for a\n    "
    "180-degree ``R_X``), then ``t_X`` from ``(R_A - I) t_X = R_X t_B - t_A`` by least squares.",
)
park_martin = _solver(
    "park_martin",
    "Park & Martin's solution of ``A_k X = X B_k``: ``R_X`` the nearest rotation to\n    "
    "``sum_k log(R_A_k) log(R_B_k)^T`` (:func:`park_martin_rotation`), then ``t_X`` from\n    "
    "``(R_A - I) t_X = R_X t_B - t_A`` by least squares.",
)
daniilidis = _solver(
    "daniilidis",
    "Daniilidis' dual-quaternion solution of ``A_k X = X B_k``: ``(r_X, d_X)`` in the 2-D\n    "
    "null space of the stacked 6 x 8 blocks (:func:`daniilidis_system`; the two smallest\n    "
    "eigenvectors of their Gram matrix), combined into a unit dual quaternion. Translations\n    "
    "are divided by their RMS length first, so the result does not depend on the unit.",
)

#: The hand-eye solvers by name.
HAND_EYE_METHODS = {"tsai_lenz": tsai_lenz, "park_martin": park_martin, "daniilidis": daniilidis}
