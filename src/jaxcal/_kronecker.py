"""Li, Wang & Wu (2010), Kronecker-product method: one linear system for R_X, R_Z, t_X, t_Z."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._se3 import make_pose
from ._so3 import project_to_so3
from ._solution import LinearSolution, solve_batched, translation_scale
from ._translation import solve_normal_equations, translations_given_rotation


def _unvec(v):
    """Inverse of the column-major ``vec``: ``M[i, j] = v[3 j + i]``."""
    return jnp.swapaxes(v.reshape(3, 3), -1, -2)


def kronecker_normal_equations(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
):
    """Normal equations ``N x = b`` of the paper's eq. (19), formed without the tall matrix.

    With column-major ``vec`` and unknowns ``x = (vec R_X, vec R_Z, t_X, t_Z)``, pose ``i``
    contributes the rows ``[I (x) R_A, -(R_B^T (x) I), 0, 0] x = 0`` (rotation, 9 rows) and
    ``[0, -(t_B^T (x) I), R_A, -I] x = -t_A`` (translation, 3 rows), weighted by ``w_i``.
    Every block of ``C^T W C`` is a sum over poses of small products, e.g.
    ``-sum w R_B^T (x) R_A^T``.
    """
    RA, tA, RB, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    wRA, wtB = RA * w[:, None, None], tB * w[:, None]
    total = jnp.sum(w)
    dt = A.dtype
    eye3, eye9 = jnp.eye(3, dtype=dt), jnp.eye(9, dtype=dt)
    S1 = jnp.einsum("nba,ndc->acbd", RB, wRA).reshape(9, 9)  # sum w kron(R_B^T, R_A^T)
    S2 = jnp.einsum("na,nb->ab", wtB, tB)
    S3 = jnp.einsum("na,nce->ace", wtB, RA).reshape(9, 3)  # sum w (t_B (x) I) R_A
    S4 = jnp.einsum("a,cd->acd", jnp.sum(wtB, axis=0), eye3).reshape(9, 3)
    SA = jnp.sum(wRA, axis=0)
    zeros93 = jnp.zeros((9, 3), dt)
    N = jnp.block(
        [
            [total * eye9, -S1, zeros93, zeros93],
            [-S1.T, total * eye9 + jnp.kron(S2, eye3), -S3, S4],
            [zeros93.T, -S3.T, total * eye3, -SA.T],
            [zeros93.T, S4.T, -SA, total * eye3],
        ]
    )
    b = jnp.concatenate(
        [
            jnp.zeros(9, dt),
            jnp.einsum("na,nc->ac", wtB, tA).reshape(9),
            -jnp.einsum("nji,nj->i", wRA, tA),
            jnp.sum(tA * w[:, None], axis=0),
        ]
    )
    return N, b


def _kronecker_single(A, B, w):
    s = translation_scale(A, B, w)
    An = A.at[:, :3, 3].divide(s)
    Bn = B.at[:, :3, 3].divide(s)
    N, b = kronecker_normal_equations(An, Bn, w)
    x = solve_normal_equations(N, b)
    R_X = project_to_so3(_unvec(x[0:9]))
    R_Z = project_to_so3(_unvec(x[9:18]))
    t_X, t_Z = translations_given_rotation(A, B, R_Z, w)
    return make_pose(R_X, t_X), make_pose(R_Z, t_Z)


def kronecker(
    A: Float[Array, "*batch n 4 4"],
    B: Float[Array, "*batch n 4 4"],
    *,
    weights: Float[Array, "*batch n"] | None = None,
    check: bool = True,
) -> LinearSolution:
    """Li et al.'s Kronecker-product solution of ``A_i X = Z B_i``.

    Solves the joint 12n x 24 least-squares system of the paper's eq. (19) in
    ``(vec R_X, vec R_Z, t_X, t_Z)`` (as its 24 x 24 normal equations, assembled as sums over
    poses and solved by Cholesky), then replaces each 3 x 3 block by the nearest rotation
    after fixing its determinant sign. The translations are then re-solved by linear least
    squares with the projected ``R_Z`` fixed: the joint solution's ``t_X, t_Z`` belong to
    the unconstrained 3 x 3 blocks, not to the rotations returned (on Tabb's DS1 keeping
    them leaves ``t_X`` 64 mm from the published solution, re-solving 45 mm; on noise-free
    data both are exact).

    Unit equivariance: the rotation rows are unitless and the translation rows metric, so
    the plain system (OpenCV's ``CALIB_ROBOT_WORLD_HAND_EYE_LI``) weighs them differently
    in metres and in millimetres. Here all translations are first divided by their RMS
    length (:func:`translation_scale`), and ``t_X, t_Z`` multiplied back, so scaling the
    input translations by ``s`` leaves the rotations unchanged and scales ``t_X, t_Z`` by
    ``s``.

    ``A``, ``B``: ``(..., n, 4, 4)`` with ``n >= 3``; leading axes are a batch. ``weights``
    (``(..., n)``, default all 1): relative per-pose weights of the rows (a pose of weight 0
    is left out; the study pads problems to one ``n`` this way). With ``check`` (default)
    the poses and weights are validated outside ``jit`` (``ValueError``); inside ``jit``
    nothing is checked and non-finite input gives non-finite output.
    """
    return solve_batched(_kronecker_single, A, B, check, weights)
