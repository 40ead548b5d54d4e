"""Shah (2013): rotations from the 9 x 9 sum of Kronecker products, then translations."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..geometry._eigh import eigh_extreme
from ..geometry._linalg import matmul, matvec
from ..geometry._se3 import make_pose
from ..geometry._so3 import project_to_so3
from ._kronecker import _unvec
from ._solution import LinearSolution, solve_batched
from ._translation import translations_given_rotation


def shah_rotations(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> tuple[Float[Array, "3 3"], Float[Array, "3 3"]]:
    """``(R_X, R_Z)`` from ``K = sum_i w_i R_B_i (x) R_A_i``.

    ``R_A R_X = R_Z R_B`` gives ``vec R_Z = (R_B (x) R_A) vec R_X`` (column-major vec), so
    ``K vec R_X = (sum_i w_i) vec R_Z`` and ``vec R_X``, ``vec R_Z`` are the top right and
    left singular vectors of ``K``. The right one is the top eigenvector of ``K^T K``
    (differentiated through its gap only), the left one ``K v / |K v|``; each is projected
    onto SO(3) after fixing its determinant sign, as OpenCV does.
    """
    wRA = A[:, :3, :3] * w[:, None, None]
    n = A.shape[0]
    K = matmul(B[:, :3, :3].reshape(n, 9).T, wRA.reshape(n, 9))  # [(a, b), (c, d)]
    K = K.reshape(3, 3, 3, 3).transpose(0, 2, 1, 3).reshape(9, 9)
    _, v = eigh_extreme(matmul(K.T, K), 1, True)
    v = v[:, 0]
    u = matvec(K, v)
    # The projections use no LAPACK kernel, so the eigh above stays the only one until the
    # float32 translations' QR, which depends on R_Z (docs/design-linear.md, "LAPACK kernels").
    R_X, R_Z = project_to_so3(jnp.stack([_unvec(v), _unvec(u)]))
    return R_X, R_Z


def _shah_single(A, B, w):
    R_X, R_Z = shah_rotations(A, B, w)
    t_X, t_Z = translations_given_rotation(A, B, R_Z, w)
    return make_pose(R_X, t_X), make_pose(R_Z, t_Z)


def shah(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    *,
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
) -> LinearSolution:
    """Shah's Kronecker-product solution of ``A_i X = Z B_i`` (OpenCV's default method).

    ``R_A_i R_X = R_Z R_B_i`` gives ``vec R_Z = (R_B_i (x) R_A_i) vec R_X`` (column-major
    ``vec``), so ``K = sum_i w_i R_B_i (x) R_A_i`` satisfies ``K vec R_X = (sum_i w_i)
    vec R_Z``: ``vec R_X`` and ``vec R_Z`` are the top right and left singular vectors of the
    9 x 9 ``K``, each projected onto SO(3) after fixing its sign (:func:`shah_rotations`).
    Then ``t_X, t_Z`` from ``R_A_i t_X + t_A_i = R_Z t_B_i + t_Z`` by linear least squares
    with ``R_Z`` fixed.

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
    # Not chunked: its batched eigendecompositions gain nothing from it (docs/design-linear.md).
    return solve_batched(_shah_single, A, B, check, weights, chunked=False)
