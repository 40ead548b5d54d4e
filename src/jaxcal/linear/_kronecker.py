"""Li, Wang & Wu (2010), Kronecker-product method: one linear system for R_X, R_Z, t_X, t_Z."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve
from jaxtyping import ArrayLike, Float

from ..geometry._linalg import (
    lstsq_by_qr,
    matmul,
    matvec,
    pairwise_sum,
    ridged_cholesky,
    translation_pair_inverse,
    translation_pair_matrix,
)
from ..geometry._se3 import make_pose
from ..geometry._so3 import project_to_so3
from ..geometry._validate import is_traced
from ._solution import LinearSolution, prepare_pose_pairs, solve_batched, translation_scale
from ._translation import pose_product, translation_moments, translations_given_rotation


def _unvec(v):
    """Inverse of the column-major ``vec``: ``M[i, j] = v[3 j + i]``."""
    return jnp.swapaxes(v.reshape(3, 3), -1, -2)


def _normal_equation_blocks(A, B, w, scale):
    """The blocks of the normal equations ``N u = b`` of the paper's eq. (19), all
    translations divided by ``scale``, and the poses' :class:`TranslationMoments` (input
    units; the translations given ``R_Z`` are solved from them).

    With column-major ``vec`` and unknowns ``u = (x, z, t) = (vec R_X, vec R_Z, (t_X, t_Z))``,
    pose ``i`` contributes the rows ``[I (x) R_A, -(R_B^T (x) I), 0, 0] u = 0`` (rotation,
    9 rows) and ``[0, -(t_B^T (x) I), R_A, -I] u = -t_A`` (translation, 3 rows), weighted by
    ``w_i``. Then ``N = [[W I, -S1, 0], [-S1^T, N_zz, N_zt], [0, N_zt^T, N_tt]]`` with
    ``W = sum w``, ``S1 = sum w R_B^T (x) R_A^T`` and ``b = (0, b_z, b_t)``. Every block is a
    sum over poses of small products: ``S1``, ``sum w t_B (x) R_A`` and ``sum w t_B (x) t_A``
    are read from one contraction of the poses as stored, :func:`pose_product` (gathering
    them into feature matrices first cost more than the product), and so are the moments
    but one; the rest is ``sum w t_B t_B^T``. Returns
    ``((W, S1, N_zz, N_zt, S_A, b_z, b_t), moments)`` with ``S_A = sum w R_A``, which gives
    ``N_tt = [[W I, -S_A^T], [-S_A, W I]]``.
    """
    dt = A.dtype
    inv = 1.0 / scale
    P = pose_product(A, B, w)
    m = translation_moments(A, B, w, P)
    tB = B[:, :3, 3]
    # S1[3a + c, 3b + d] = sum w R_B[b, a] R_A[d, c] = P[b, a, d, c]
    S1 = jnp.transpose(P[:3, :3, :3, :3], (1, 3, 0, 2)).reshape(9, 9)
    S3 = m.tB_RA.reshape(9, 3) * inv  # S3[3a + c, e] = sum w t_B[a] R_A[c, e]
    S2 = matmul((w[:, None] * tB).T, tB) * inv**2  # sum w t_B t_B^T
    eye3 = jnp.eye(3, dtype=dt)
    S4 = (m.sum_tB[:, None, None] * eye3[None]).reshape(9, 3) * inv  # (sum w t_B) (x) I
    N_zz = m.W * jnp.eye(9, dtype=dt) + jnp.kron(S2, eye3)
    N_zt = jnp.concatenate([-S3, S4], axis=1)
    b_z = P[:3, 3, :3, 3].reshape(9) * inv**2  # sum w t_B (x) t_A
    b_t = jnp.concatenate([-m.RAt_tA, m.sum_tA]) * inv
    return (m.W, S1, N_zz, N_zt, m.S_A, b_z, b_t), m


def _solve_normal_equations(W, S1, N_zz, N_zt, SA, b_z, b_t):
    """``(x, z, t)`` solving the block system of :func:`_normal_equation_blocks`.

    ``x`` is eliminated exactly (its block is ``W I``: ``x = (r_x + S1 z) / W``), then ``t``
    through the 6 x 6 ``N_tt = [[W I, -S_A^T], [-S_A, W I]]`` (inverted in closed form with a
    ridge of ``16 eps W``, :func:`translation_pair_inverse`), leaving the 9 x 9 Schur complement
    ``N_zz - S1^T S1 / W - N_zt N_tt^-1 N_zt^T`` for ``z`` (LAPACK Cholesky with a relative
    ridge, :func:`ridged_cholesky`; both finite for degenerate poses); the solution gets two
    steps of iterative refinement against the full ``N``, which remove the ridges' bias
    below round-off for a well-conditioned ``N``. The factorisations (one, repeated with
    larger ridges where it fails) are the solve's only LAPACK kernels (the nearest rotations
    and the translations after it use none), each depending on the one before
    (docs/design-linear.md, "LAPACK kernels").
    """
    W_inv = 1.0 / jnp.where(W > 0, W, 1.0)
    S1T = S1.T
    N_tt = translation_pair_matrix(W, SA.T)
    N_tt_inv = translation_pair_inverse(W, SA.T)
    G = matmul(N_tt_inv, N_zt.T)  # N_tt^-1 N_zt^T (6, 9)
    q = matvec(N_tt_inv, b_t)
    schur = N_zz - matmul(S1T, S1) * W_inv - matmul(N_zt, G)
    # The rounding error of N_zt G is of order eps cond(N_tt) ||N_zt|| ||G||: where N_tt is
    # near singular (rotations sharing an axis, pure translations) it can make the Schur
    # complement indefinite and the factorisation NaN. The bound is pessimistic, so it is the
    # ridge of a last factorisation, only where the plain ridges fail (ridged_cholesky).
    # (A ridge size, not differentiated: the square roots are 0 for zero translations.)
    sizes = jax.lax.stop_gradient((N_tt, N_tt_inv, N_zt, G))
    norms = [jnp.sqrt(pairwise_sum(M**2, None)) for M in sizes]
    roundoff = 2.0 * jnp.finfo(W.dtype).eps * norms[0] * norms[1] * norms[2] * norms[3]
    factor_z = ridged_cholesky(0.5 * (schur + schur.T), roundoff)

    def solve(r_x, r_z, q):  # q = N_tt^-1 r_t
        z = cho_solve(factor_z, r_z + matvec(S1T, r_x) * W_inv - matvec(N_zt, q))
        return (r_x + matvec(S1, z)) * W_inv, z, q - matvec(G, z)

    x, z, t = solve(jnp.zeros_like(b_z), b_z, q)
    for _ in range(2):
        r_x = -(W * x - matvec(S1, z))
        r_z = b_z - (-matvec(S1T, x) + matvec(N_zz, z) + matvec(N_zt, t))
        r_t = b_t - (matvec(N_zt.T, z) + matvec(N_tt, t))
        dx, dz, dt = solve(r_x, r_z, matvec(N_tt_inv, r_t))
        x, z, t = x + dx, z + dz, t + dt
    return x, z, t


def _system_rows(A, B, w, scale):
    """``(M, r)`` of eq. (19), ``M u = r``, rows weighted by ``sqrt(w_i)``: ``(12 n, 24)`` and
    ``(12 n,)``, pose ``i`` giving the 9 rotation and 3 translation rows of
    :func:`_normal_equation_blocks`."""
    n, dt = A.shape[0], A.dtype
    RA, tA, RB, tB = A[:, :3, :3], A[:, :3, 3] / scale, B[:, :3, :3], B[:, :3, 3] / scale
    eye = jnp.eye(3, dtype=dt)
    # (I (x) R_A)[3a + i, 3b + j] = I[a, b] R_A[i, j]
    kA = (eye[None, :, None, :, None] * RA[:, None, :, None, :]).reshape(n, 9, 9)
    # (R_B^T (x) I)[3a + i, 3b + j] = R_B[b, a] I[i, j]
    RBt = jnp.swapaxes(RB, -1, -2)
    kB = (RBt[:, :, None, :, None] * eye[None, None, :, None, :]).reshape(n, 9, 9)
    # (t_B^T (x) I)[i, 3b + j] = t_B[b] I[i, j]
    ktB = (tB[:, None, :, None] * eye[None, :, None, :]).reshape(n, 3, 9)
    rotation = jnp.concatenate([kA, -kB, jnp.zeros((n, 9, 6), dt)], axis=2)
    minus_eye = jnp.broadcast_to(-eye, (n, 3, 3))
    translation = jnp.concatenate([jnp.zeros((n, 3, 9), dt), -ktB, RA, minus_eye], axis=2)
    sqrt_w = jnp.sqrt(w)
    M = jnp.concatenate([rotation, translation], axis=1) * sqrt_w[:, None, None]
    r = jnp.concatenate([jnp.zeros((n, 9), dt), -tA], axis=1) * sqrt_w[:, None]
    return M.reshape(12 * n, 24), r.reshape(12 * n)


def _solve_by_qr(A, B, w, scale):
    """``(x, z, t)``: the least-squares solution of eq. (19) by QR of its rows
    (:func:`lstsq_by_qr`; used in float32).

    The normal equations square the system's condition number, which for few poses reaches
    1e4-1e5 (n = 3): too much for float32's 7 digits. QR costs several times the normal
    equations, so float64 keeps those (docs/design-linear.md).
    """
    u = lstsq_by_qr(*_system_rows(A, B, w, scale))
    return u[:9], u[9:18], u[18:]


def _unprojected_solution(A, B, w):
    """The least-squares ``(vec R_X, vec R_Z, t_X, t_Z)`` of eq. (19) before projection, in
    the input's length unit (translations normalised for the solve, see below), and the
    poses' :class:`TranslationMoments` (float64; ``None`` in float32). float64: normal
    equations; float32: QR of the rows (:func:`_solve_by_qr`)."""
    s = translation_scale(A, B, w)
    if A.dtype == jnp.float64:
        blocks, moments = _normal_equation_blocks(A, B, w, s)
        x, z, t = _solve_normal_equations(*blocks)
    else:
        (x, z, t), moments = _solve_by_qr(A, B, w, s), None
    return x, z, t * s, moments


def kronecker_single(A, B, w):
    """:func:`kronecker` of one problem ``(n, 4, 4), (n, 4, 4), (n,)`` (poses of weight 0
    finite), unvalidated: ``(X, Z)``."""
    x, z, _, moments = _unprojected_solution(A, B, w)
    R_X, R_Z = project_to_so3(jnp.stack([_unvec(x), _unvec(z)]))  # array operations only
    t_X, t_Z = translations_given_rotation(A, B, R_Z, w, moments)
    return make_pose(R_X, t_X), make_pose(R_Z, t_Z)


def kronecker(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    *,
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
) -> LinearSolution:
    """Li, Wang & Wu's Kronecker-product solution of ``A_i X = Z B_i``.

    One joint linear system, the paper's eq. (19), in ``u = (vec R_X, vec R_Z, t_X, t_Z)``
    (column-major ``vec``): per pose the 9 rotation rows
    ``(I (x) R_A_i) vec R_X - (R_B_i^T (x) I) vec R_Z = 0`` and the 3 translation rows
    ``-(t_B_i^T (x) I) vec R_Z + R_A_i t_X - t_Z = -t_A_i``, 12n x 24, solved in the least
    squares sense (float64: its normal equations, assembled as sums over the poses and
    solved by block elimination and Cholesky; float32: QR of the rows). Each 3 x 3 block is
    then replaced by the nearest rotation after fixing its determinant sign
    (:func:`jaxcal.project_to_so3`), and ``t_X, t_Z`` are re-solved by linear least squares
    with the projected ``R_Z`` fixed: the joint solution's translations belong to the
    unconstrained blocks, not to the rotations returned (on noise-free data both are exact).

    Unit equivariance: the rotation rows are unitless and the translation rows metric, so
    the plain system (OpenCV's ``CALIB_ROBOT_WORLD_HAND_EYE_LI``) weighs them differently in
    metres and in millimetres. Here all translations are first divided by their RMS length
    (:func:`translation_scale`) and ``t_X, t_Z`` multiplied back: scaling the input
    translations by ``s`` leaves the rotations unchanged and scales ``t_X, t_Z`` by ``s``.

    Only the translations of ``A`` fix the size of the rotation blocks (the rotation rows are
    homogeneous), so with ``check`` rotation-only data (``t_A`` all zero, or nearly) is refused
    with a ``ValueError`` (:func:`check_robot_translations`); the other solvers accept it.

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
    if check:
        A, B, w = prepare_pose_pairs(A, B, True, weights)
        check_robot_translations(A, B, w)
    return solve_batched(kronecker_single, A, B, False, weights)


#: :func:`kronecker` refuses poses whose ``A`` translations have an RMS length below this
#: fraction of :func:`translation_scale` (see :func:`check_robot_translations`).
MIN_ROBOT_TRANSLATION = 1e-4


def check_robot_translations(A, B, weights=None) -> None:
    """Raise ``ValueError`` if the translations of ``A`` are too small to fix the scale of
    eq. (19).

    Its right-hand side is ``-t_A``: the rotation rows are homogeneous, and only the
    translation rows ``-(t_B^T (x) I) vec R_Z + R_A t_X - t_Z = -t_A`` give ``vec R_X,
    vec R_Z`` their size. With every ``t_A = 0`` (rotation-only data) the least-squares
    solution is 0 and the rotations arbitrary; with ``t_A`` small against the other
    translations (RMS below :data:`MIN_ROBOT_TRANSLATION` of :func:`translation_scale`) the
    ridges shrink the rotation blocks and bias them. The other solvers do not depend on
    ``t_A``. A check of concrete values only: it does nothing for traced values (inside
    ``jit``), and never changes what the solver computes.

    **Arguments:** ``A``, ``B``, the pose pairs ``(..., n, 4, 4)``; ``weights``, optional
    per-pose weights ``(..., n)`` (poses of weight 0 do not count).

    **Returns:** ``None``; raises ``ValueError`` naming the problem of a batch.
    """
    if is_traced(A, B, weights):
        return
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    w = np.ones(A.shape[:-2]) if weights is None else np.broadcast_to(weights, A.shape[:-2])
    used = w > 0  # poses of weight 0 may hold anything (nan for a missing detection)
    sq_A = np.where(used, np.sum(A[..., :3, 3] ** 2, axis=-1), 0.0)
    sq_B = np.where(used, np.sum(B[..., :3, 3] ** 2, axis=-1), 0.0)
    total = np.maximum(np.sum(w, axis=-1), np.finfo(np.float64).tiny)
    ms_A = np.sum(w * sq_A, axis=-1) / total
    ms = 0.5 * (ms_A + np.sum(w * sq_B, axis=-1) / total)
    ratio = np.sqrt(ms_A / np.where(ms > 0, ms, 1.0))
    bad = np.argwhere(np.atleast_1d(ratio < MIN_ROBOT_TRANSLATION))
    if bad.size:
        where = f" (problem {tuple(int(i) for i in bad[0])})" if A.ndim > 3 else ""
        value = float(np.atleast_1d(ratio)[tuple(bad[0])])
        raise ValueError(
            f"kronecker: the translations of A{where} are (nearly) all zero: their RMS length is "
            f"{value:.1e} of the problem's translation scale (below {MIN_ROBOT_TRANSLATION:g}). "
            "The Kronecker system (eq. 19) takes the size of its rotation blocks from t_A "
            "alone, so its rotations would be arbitrary or biased; use dual_quaternion, shah, "
            "zhuang or calibrate, which do not depend on t_A."
        )
