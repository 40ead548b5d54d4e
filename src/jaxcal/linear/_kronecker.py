"""Li, Wang & Wu (2010), Kronecker-product method: one linear system for R_X, R_Z, t_X, t_Z."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve
from jaxtyping import Array, Float

from ..geometry._linalg import (
    lstsq_by_qr,
    matmul,
    matvec,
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
    S2 = jnp.einsum("n,na,nb->ab", w, tB, tB) * inv**2  # sum w t_B t_B^T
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
    larger ridges where it fails) are the solve's only batched LAPACK kernels (the nearest
    rotations and the translations after it use none), each depending on the one before
    (two at once can deadlock XLA:CPU, see _xla_workaround.py).
    """
    W_inv = 1.0 / jnp.where(W > 0, W, 1.0)
    S1T = S1.T
    N_tt = translation_pair_matrix(W, SA.T)
    N_tt_inv = translation_pair_inverse(W, SA.T)
    G = matmul(N_tt_inv, N_zt.T)  # N_tt^-1 N_zt^T (6, 9)
    q = matvec(N_tt_inv, b_t)
    schur = N_zz - matmul(S1T, S1) * W_inv - matmul(N_zt, G)
    # The rounding error of N_zt G is of order eps cond(N_tt) ||N_zt|| ||G||: where N_tt is
    # near singular (rotations sharing an axis, pure translations) it made the Schur
    # complement indefinite and the factorisation NaN (8 identical poses, float64: errors of
    # 2e-5 in entries of order 10). The bound is pessimistic, so it is the ridge of a last
    # factorisation, only where the plain ridges fail (ridged_cholesky).
    # (A ridge size, not differentiated: the square roots are 0 for zero translations.)
    sizes = jax.lax.stop_gradient((N_tt, N_tt_inv, N_zt, G))
    norms = [jnp.sqrt(jnp.sum(M**2)) for M in sizes]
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
    1e4-1e5 (n = 3): in float32 that lost every digit on about 1% of noise-free problems
    (rotation errors up to 1 rad; 1e-5 rad by QR). Costs about 3.5x the normal equations on
    CPU (float32, n = 20; 5x in float64), so float64 keeps those.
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


def _kronecker_single(A, B, w):
    x, z, _, moments = _unprojected_solution(A, B, w)
    R_X, R_Z = project_to_so3(jnp.stack([_unvec(x), _unvec(z)]))  # array operations only
    t_X, t_Z = translations_given_rotation(A, B, R_Z, w, moments)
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
    poses and solved by block elimination and Cholesky), then replaces each 3 x 3 block by
    the nearest rotation after fixing its determinant sign. The translations are then
    re-solved by linear least squares with the projected ``R_Z`` fixed: the joint solution's
    ``t_X, t_Z`` belong to the unconstrained 3 x 3 blocks, not to the rotations returned (on
    Tabb's DS1 keeping them leaves ``t_X`` 64 mm from the published solution, re-solving
    45 mm; on noise-free data both are exact).

    Unit equivariance: the rotation rows are unitless and the translation rows metric, so
    the plain system (OpenCV's ``CALIB_ROBOT_WORLD_HAND_EYE_LI``) weighs them differently
    in metres and in millimetres. Here all translations are first divided by their RMS
    length (:func:`translation_scale`), and ``t_X, t_Z`` multiplied back, so scaling the
    input translations by ``s`` leaves the rotations unchanged and scales ``t_X, t_Z`` by
    ``s``.

    ``A``, ``B``: ``(..., n, 4, 4)`` with ``n >= 3``; leading axes are a batch. ``weights``
    (``(..., n)``, default all 1): relative per-pose weights of the rows (a pose of weight 0
    is left out; the study pads problems to one ``n`` this way). With ``check`` (default)
    the poses and weights are validated outside ``jit`` (``ValueError``), and so is the
    size of the ``A`` translations, which alone fix the scale of the rotation blocks
    (:func:`check_robot_translations`: rotation-only data, ``t_A = 0``, is refused); inside
    ``jit`` nothing is checked and non-finite input gives non-finite output.

    float64 solves the normal equations (fast; rotation errors on noise-free data of the
    paper's distribution up to 6e-9 at n = 3 in 5000 problems, 99.9% below 4e-10, 3e-13 at
    n >= 4: they square condition numbers of up to 6e5), float32 the QR factorisation of the
    rows (see :func:`_solve_by_qr`).
    """
    if check:
        A, B, w = prepare_pose_pairs(A, B, True, weights)
        check_robot_translations(A, B, w)
    return solve_batched(_kronecker_single, A, B, False, weights)


#: :func:`kronecker` refuses poses whose ``A`` translations have an RMS length below this
#: fraction of :func:`translation_scale` (see :func:`check_robot_translations`).
MIN_ROBOT_TRANSLATION = 1e-4


def check_robot_translations(A, B, weights=None) -> None:
    """Raise ``ValueError`` if the translations of ``A`` are too small to fix the scale of
    eq. (19).

    Its right-hand side is ``-t_A``: the rotation rows are homogeneous, and only the
    translation rows ``-(t_B^T (x) I) vec R_Z + R_A t_X - t_Z = -t_A`` give ``vec R_X,
    vec R_Z`` their size. With every ``t_A = 0`` (rotation-only data) the least-squares
    solution is 0 and the rotations arbitrary (``X`` entries off by 1.2); with ``t_A`` small
    against the other translations the ridges shrink the rotation blocks and bias them
    (noise-free, n = 3-50, RMS ``|t_A|`` at 1e-4 of :func:`translation_scale`: rotation errors
    up to 8e-7 rad in float64; at 1e-5, 3e-5). The other solvers do not depend on ``t_A``.
    Does nothing for traced values (inside ``jit``).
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
