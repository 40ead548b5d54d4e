"""Levenberg--Marquardt refinement of ``A_i X = Z B_i`` on SE(3) with optimistix.

Frame convention: iterates are ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` (right-multiplied
tangent increments ``(rho, omega)`` around the current centre ``X_c, Z_c``), so every iterate
is exactly a rigid transform; optimistix optimises the 12-vector ``(dx, dz)``.

The residual of pose ``i`` is the loop error ``E_i = (Z B_i)^-1 A_i X`` (the identity for a
perfect fit). Because ``Z B_i`` is rigid, ``||A_i X - Z B_i||_F = ||E_i - I||_F`` exactly,
and so are the norms of its rotation block and of its translation column separately.

* ``weighting="paper"``: the 12 entries of the top of ``E_i - I``; minimises the paper's
  ``E = sum_i ||A_i X - Z B_i||_F^2`` itself. ``A_i X - Z B_i`` is linear in the entries of
  ``X`` and ``Z``, so the LM solves the equivalent 25-residual form of :func:`paper_system`
  (``E`` exactly, whatever ``n``); on the paper's simulated noise (uniform on Euler angles
  and positions) this is also the most accurate weighting (``benchmarks/bench_refine.py``).
* ``weighting="given"``: the 6-vector ``log(E_i)``, whitened for Gaussian noise of
  ``rotation_sigma`` (rad) and ``translation_sigma`` per coordinate in one of the four
  frames the loop passes through (:data:`NOISE_FRAMES`; default ``"X.source"``, noise
  right-multiplied on the ``B_i``): to first order ``log(E_i) = Ad(G_i^-1) xi`` for noise
  ``xi`` in frame ``G_i``, so the whitening is ``diag(sigma)^-1 Ad(G_i)``, exact for that
  noise model (maximum likelihood).
* ``weighting="auto"`` (default): the same whitening with the two noise scales (rotation,
  translation) estimated from the residuals, re-estimated for a few rounds, so that neither
  the unitless rotation part nor the metric translation part dominates. With
  ``noise_frame=None`` (default) the first round runs in all four frames (in turn) and the
  frame whose fit predicts held-out poses best is kept for the other rounds (robust losses:
  all rounds in every frame, then the choice): from the leave-one-out loop errors of each fit
  (to first order, ``r_i^(-i) = (I - J_i H^-1 J_i^T)^-1 r_i``, unwhitened to ``log(E_i)``,
  a quantity that does not depend on the frame), the smallest rotation part
  ``sum_i |omega_i|^2`` wins; fits within :data:`FRAME_TIE` of it count as tied and the
  smallest translation part ``sum_i |rho_i|^2`` wins. Robust losses use trimmed means over
  the poses instead of the sums (:func:`trimmed_mean`: the gross outliers left out, every
  other pose counted in full, so that a fit that down-weights more poses does not score
  better; the medians used before chose a frame nearly at random, see the README). (The
  in-sample rotation misfit, used before, favours whichever frame weights rotation most and
  picked the left frames on the paper's simulated noise, where they are 2-4x less accurate
  in translation.)
  In a frame far from where the noise originates (a PnP error seen from a camera a metre
  from the board) rotation noise is counted a second time as translation and pulls the
  rotations off. The maximum-likelihood choice of frame (smallest ``sigma_r sigma_t``; the
  adjoint has determinant 1) was measured to pick the frame that is worst on held-out poses
  of both real data sets, so it is not used.

The reported covariance is the Gauss--Newton ``H^-1`` of the whitened problem for
``"given"`` and ``"auto"`` (with the estimated scales). For ``"paper"``, whose unweighted
residuals have no noise model, it is the sandwich ``H^-1 M H^-1`` with the pooled
covariance of the residuals in ``M`` (see :func:`linearised_statistics`). A sandwich with a
full 6 x 6 residual covariance estimated from ~20 poses was measured over-confident for
``"auto"`` (mean NEES 16 instead of 12: the inverse of a sample covariance is biased), so
it is not used there.

Robust losses are iteratively reweighted: each round computes per-pose weights
``w_i = psi(u_i) / u_i`` from the whitened residual norm ``u_i`` (Huber or Cauchy).
"""

from functools import partial
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from ..geometry._linalg import cholesky_solve, matvec, relative_ridge, upper_cholesky
from ..geometry._se3 import (
    _blocks,
    se3_exp,
    se3_exp_minus_identity,
    se3_inverse,
    se3_inverse_right_jacobian,
    se3_log,
    se3_right_jacobian,
)
from ..geometry._so3 import hat
from ..geometry._validate import drop_unused_poses
from ..linear._batching import map_each
from ..linear._jit_options import compile_options, filter_jit_with, fused_loops
from ..linear._solution import prepare_pose_pairs, translation_scale
from ._lm import StepLimit, dense_jacobian, levenberg_marquardt

Weighting = Literal["auto", "given", "paper"]
Loss = Literal["squared", "huber", "cauchy"]

#: Default robust-loss thresholds on the whitened 6-D residual norm (``sqrt(chi^2_6)`` has
#: mean ~2.35; about 95% of inliers are below 3.5).
LOSS_SCALES = {"huber": 3.5, "cauchy": 3.0, "squared": 1.0}

#: Frames that given noise can live in: ``G_i = I, X, Z B_i, B_i`` for ``"X.source"`` (noise
#: right-multiplied on ``B``), ``"X.target"`` (right on ``A``), ``"Z.target"`` (left on ``A``),
#: ``"Z.source"`` (left on ``B``).
NOISE_FRAMES = ("X.source", "X.target", "Z.target", "Z.source")

#: Median of the chi-squared distribution with 3 degrees of freedom.
CHI2_3_MEDIAN = 2.365974

#: Held-out rotation errors within this fraction of the best tie in the frame choice.
FRAME_TIE = 0.01

#: LM steps (the first evaluation and two trial steps) of the default refinement's first
#: round in each noise frame before the frame is chosen, when more rounds follow. Measured on
#: the paper's simulated noise (15,000 problems, conditions A, B, AB, n = 5, 10, 20): the
#: same frames as after a converged first round on 100% (99.2-99.8% with 2), 25 LM steps
#: per problem on average instead of 35.
FRAME_CHOICE_STEPS = 3

#: Entries of the top 3 x 4 of ``E_i - I``, row-major: the translation column is 3, 7, 11.
_TRANSLATION_ENTRY = np.arange(12) % 4 == 3  # NumPy: importing jaxcal starts no backend


class Refinement(eqx.Module):
    """Result of :func:`refine` (batch dimensions lead every field).

    ``X``, ``Z``: refined transforms. ``E``: the paper's ``sum_i w_i ||A_i X - Z B_i||_F^2``
    at them (``w_i`` the pose weights given to :func:`refine`, default 1). ``objective``: the
    minimised weighted sum of squares. ``weights``: final robust weight of each pose (1 for
    the squared loss; computed for poses of pose weight 0 too, which the fit ignores).
    ``noise_std``: (translation, rotation) noise scales of the loop error per coordinate
    (input length units, radians): estimated (``"auto"``), given (``"given"``), or the RMS
    of the residuals (``"paper"``). ``information``: ``J^T J`` of the whitened problem,
    12 x 12 over ``(dx, dz)`` with translations in input units. ``num_steps``: LM steps over
    all rounds. ``result``: optimistix status of the last solve. ``noise_frame``: index into
    :data:`NOISE_FRAMES` of the frame whose whitening was used (``-1`` for ``"paper"``).
    ``frame_held_out``: ``(4, 2)``, per frame, the leave-one-out loop error that chose it
    (rotation in degrees, translation in input units; RMS over the poses after the first
    round for the squared loss, trimmed mean after all rounds for the robust ones); zeros unless
    the frame was chosen (``"auto"`` with ``noise_frame=None``).
    """

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]
    E: Float[Array, "*batch"]
    objective: Float[Array, "*batch"]
    weights: Float[Array, "*batch n"]
    noise_std: Float[Array, "*batch 2"]
    information: Float[Array, "*batch 12 12"]
    covariance: Float[Array, "*batch 12 12"]
    num_steps: Int[Array, "*batch"]
    result: optx.RESULTS
    noise_frame: Int[Array, "*batch"]
    frame_held_out: Float[Array, "*batch 4 2"]


def _bcast(T, like):
    return jnp.broadcast_to(T[..., None, :, :], like.shape)


def loop_errors(A, B, X, Z):
    """``E_i = (Z B_i)^-1 A_i X`` for every pose."""
    return se3_inverse(_bcast(Z, B) @ B) @ A @ _bcast(X, A)


def _entries(E):
    """The 12 entries of the top 3 x 4 of ``E - I``, row-major."""
    eye = jnp.broadcast_to(jnp.eye(4, dtype=E.dtype)[:3], E[..., :3, :].shape)
    return (E[..., :3, :] - eye).reshape(*E.shape[:-2], 12)


def _block_squares(e):
    """Per-pose squared norms ``(rotation block, translation column)`` of entries ``e`` (n, 12)."""
    e2 = e**2
    is_t = _TRANSLATION_ENTRY[None, :]
    return jnp.sum(jnp.where(is_t, 0.0, e2), axis=-1), jnp.sum(jnp.where(is_t, e2, 0.0), axis=-1)


def paper_jacobian(A, B, X, Z) -> Float[Array, "n 12 12"]:
    """Jacobian of the entries of ``E_i - I`` (:func:`_entries`) with respect to ``(dx, dz)``
    at ``dx = dz = 0``, in closed form.

    ``E_i(dx, dz) = B_i^-1 exp(-dz) Z^-1 A_i X exp(dx)``, so
    ``dE_i = E_i hat(dx) - B_i^-1 hat(dz) C_i`` with ``C_i = B_i E_i`` and, for the
    generators, ``hat(rho, omega) = [[hat(omega), rho], [0, 0]]``.
    """
    E = loop_errors(A, B, X, Z)
    C = B @ E
    RE, RB, RC, tC = E[:, :3, :3], B[:, :3, :3], C[:, :3, :3], C[:, :3, 3]
    hats = hat(jnp.eye(3, dtype=A.dtype))  # hats[k] = hat(e_k)
    zeros = jnp.zeros_like(RE)
    # Per tangent coordinate k: the 3 x 3 rotation block and the translation column of dE.
    rot = jnp.concatenate(
        [
            jnp.broadcast_to(zeros[:, None], (A.shape[0], 3, 3, 3)),  # rho_X
            jnp.einsum("nra,kac->nkrc", RE, hats),  # omega_X: R_E hat(e_k)
            jnp.broadcast_to(zeros[:, None], (A.shape[0], 3, 3, 3)),  # rho_Z
            -jnp.einsum("nar,kab,nbc->nkrc", RB, hats, RC),  # omega_Z: -R_B^T hat(e_k) R_C
        ],
        axis=1,
    )
    trans = jnp.concatenate(
        [
            jnp.swapaxes(RE, -1, -2),  # rho_X: R_E e_k
            jnp.zeros_like(RE),
            -RB,  # rho_Z: -R_B^T e_k
            -jnp.einsum("nar,kab,nb->nkr", RB, hats, tC),  # omega_Z: -R_B^T hat(e_k) t_C
        ],
        axis=1,
    )
    dE = jnp.concatenate([rot, trans[..., None]], axis=-1)  # (n, 12 tangents, 3, 4)
    return jnp.swapaxes(dE.reshape(A.shape[0], 12, 12), -1, -2)


def adjoint(T: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 6 6"]:
    """``Ad(T) = [[R, [t]x R], [0, R]]`` on ``(rho, omega)``: ``log(T e T^-1) = Ad(T) log(e)``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    return _blocks(R, hat(t) @ R)


def noise_frame_poses(A, B, X, Z, frame: Float[Array, "4"]) -> Float[Array, "n 4 4"]:
    """``G_i`` of the :data:`NOISE_FRAMES` entry selected by the one-hot ``frame``.

    Noise ``xi`` in that frame gives ``log(E_i) = Ad(G_i^-1) xi`` to first order. The
    selection is an exact one-hot combination (the others are multiplied by 0), so that it
    can be traced and vmapped.
    """
    eye = jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), A.shape)
    return frame[0] * eye + frame[1] * _bcast(X, A) + frame[2] * (_bcast(Z, B) @ B) + frame[3] * B


def _robust_weights(u, loss: Loss, c):
    if loss == "squared":
        return jnp.ones_like(u)
    if loss == "huber":
        return jnp.where(u > c, c / jnp.where(u > c, u, 1.0), 1.0)
    return 1.0 / (1.0 + (u / c) ** 2)


def weighted_median(x: Float[Array, " n"], p: Float[Array, " n"]) -> Float[Array, ""]:
    """Median of ``x`` with weights ``p >= 0``: the mean of the lower and upper weighted
    medians, so that 0/1 weights give ``jnp.median`` of the selected entries exactly."""
    order = jnp.argsort(x)
    xs, cs = x[order], jnp.cumsum(p[order])
    half = 0.5 * cs[-1]
    last = x.shape[0] - 1
    lo = jnp.minimum(jnp.searchsorted(cs, half, side="left"), last)
    hi = jnp.minimum(jnp.searchsorted(cs, half, side="right"), last)
    return 0.5 * (xs[lo] + xs[hi])


def trimmed_mean(
    x: Float[Array, " n"], p: Float[Array, " n"], factor: float = 9.0
) -> Float[Array, ""]:
    """Mean of the ``x_i <= factor * weighted_median(x, p)``, weighted by ``p >= 0``.

    For squared errors ``x_i ~ sigma^2 chi^2_3`` (median ``2.37 sigma^2``) the default
    ``factor`` drops an inlier with probability ~1e-4, a gross outlier always.
    """
    keep = (x <= factor * weighted_median(x, p)) & (p > 0)
    w = jnp.where(keep, p, 0.0)
    return jnp.sum(w * jnp.where(keep, x, 0.0)) / jnp.maximum(jnp.sum(w), 1e-30)


def _tolerances(dtype):
    # Tighter than this only adds LM steps rejected for round-off (y is already exact to
    # ~1e-8 rad and 1e-8 of the data scale, which leaves E exact to far below 1e-9 relative).
    return (1e-8, 1e-8) if dtype == jnp.float64 else (1e-4, 1e-5)


def _residuals(y, args):
    """Whitened, weighted residuals at ``X = Xc exp(y[:6])``, ``Z = Zc exp(y[6:])``.

    ``W`` is either a (12,) weight vector for the entries of ``E_i - I`` (``"paper"``) or
    the (n, 6, 6) per-pose whitening of ``log(E_i)`` (``"given"``, ``"auto"``).
    """
    A, B, Xc, Zc, W, sqrt_w = args
    E = loop_errors(A, B, Xc @ se3_exp(y[:6]), Zc @ se3_exp(y[6:]))
    if W.ndim == 1:
        r = _entries(E) * W[None, :]
    else:
        r = jnp.einsum("nij,nj->ni", W, se3_log(E))
    return r * sqrt_w[:, None]


def orthonormal_rotations(T: Float[Array, "*batch 4 4"], iterations: int = 3):
    """``T`` with its rotation block replaced by the nearest rotation (polar factor).

    Newton--Schulz ``R <- R (3 I - R^T R) / 2``: quadratic convergence, so 3 iterations take
    a block ``1e-4`` off orthonormal (the validation's limit) to round-off; a rotation is
    left unchanged to round-off. Pose files round rotations to a few decimals (tabb_ds1:
    ``1e-6`` off); the SO(3) log of such a loop error is not the function whose Jacobian
    :func:`_log_residuals_and_jacobian` gives (measured ``1.7e-6`` relative on tabb_ds1, which
    moved the LM's end point by ``2e-7`` of the translations and cost it 2x the steps).
    Array operations only (no LAPACK: see :func:`linearised_statistics`).
    """
    R = T[..., :3, :3]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=T.dtype), R.shape)
    for _ in range(iterations):
        R = 0.5 * R @ (3.0 * eye - jnp.swapaxes(R, -1, -2) @ R)
    return T.at[..., :3, :3].set(R)


def _log_linearisation(y, args):
    """``(r, P, Ad, Jx, Jz)`` of :func:`_residuals` for a per-pose whitening ``W`` (n, 6, 6):
    ``r = _residuals(y, args)`` and ``dr_i/dy = P_i [Jx, -Ad_i Jz]``.

    With ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` and ``xi_i = log(E_i)``: a change ``d`` of
    ``dx`` moves ``X`` by the right increment ``J_r(dx) d`` and ``E_i`` by the same, one of
    ``dz`` moves ``Z`` by ``J_r(dz) d`` and ``E_i`` by the right increment
    ``-Ad((B_i E_i)^-1) J_r(dz) d`` (``E_i = B_i^-1 Z^-1 A_i X``). So
    ``dxi_i/dy = L_i [J_r(dx), -Ad((B_i E_i)^-1) J_r(dz)]`` with ``L_i = J_r(xi_i)^-1``, all
    in closed form (:func:`se3_right_jacobian`, :func:`se3_inverse_right_jacobian`;
    ``jax.jacfwd`` through the loop took 7x longer to run, measured on 1000 problems x 20
    poses): ``P_i = sqrt(w_i) W_i L_i``, ``Ad_i = Ad((B_i E_i)^-1)``, ``Jx, Jz = J_r(dx),
    J_r(dz)``. Exact for every ``y`` when the data's rotations are (see
    :func:`orthonormal_rotations`).
    """
    A, B, Xc, Zc, W, sqrt_w = args
    E = loop_errors(A, B, Xc @ se3_exp(y[:6]), Zc @ se3_exp(y[6:]))
    Jx, Jz = se3_right_jacobian(y.reshape(2, 6))
    return (*_loop_linearisation(E, B, W, sqrt_w), Jx, Jz)


def _loop_linearisation(E, B, W, sqrt_w):
    """``(r, P, Ad)`` of :func:`_log_linearisation` at the loop errors ``E``."""
    xi = se3_log(E)
    P = (W @ se3_inverse_right_jacobian(xi)) * sqrt_w[:, None, None]
    Ad = adjoint(se3_inverse(B @ E))
    r = jnp.einsum("nij,nj->ni", W, xi) * sqrt_w[:, None]
    return r, P, Ad


def _log_residuals_and_jacobian(y, args):
    """``(r, dr/dy)`` of :func:`_residuals` for a per-pose whitening ``W`` (n, 6, 6): the
    (n, 6, 12) Jacobian of :func:`_log_linearisation`, formed (the reference that
    :func:`_log_gauss_newton`'s sums over poses are tested against)."""
    r, P, Ad, Jx, Jz = _log_linearisation(y, args)
    return r, jnp.concatenate([P @ Jx, -(P @ Ad) @ Jz], axis=-1)


def _log_residuals_and_jacobian_at_start(args):
    """:func:`_log_residuals_and_jacobian` at ``y = 0``: ``J_r(0) = I``, so
    ``J_i = P_i [I, -Ad_i]``, and the loop errors are those at ``(X_c, Z_c)`` themselves (the
    expression the whitening evaluates too, which XLA then computes once)."""
    A, B, Xc, Zc, W, sqrt_w = args
    r, P, Ad = _loop_linearisation(loop_errors(A, B, Xc, Zc), B, W, sqrt_w)
    return r, jnp.concatenate([P, -(P @ Ad)], axis=-1)


def _log_gauss_newton(y, args):
    """``(r, J^T J, J^T r)`` of :func:`_residuals` for a per-pose whitening ``W`` (n, 6, 6),
    from sums over poses.

    With :func:`_log_residuals_and_jacobian`'s ``J_i = P_i [Jx, -Ad_i Jz]`` (``P_i =
    sqrt(w_i) W_i L_i``) and ``Q_i = P_i^T P_i``: ``J^T J = [[Jx^T S_0 Jx, -Jx^T S_1 Jz],
    [., Jz^T S_2 Jz]]`` with ``S_0 = sum_i Q_i``, ``S_1 = sum_i Q_i Ad_i``, ``S_2 = sum_i
    Ad_i^T Q_i Ad_i``, and ``J^T r = [Jx^T sum_i P_i^T r_i, -Jz^T sum_i Ad_i^T P_i^T r_i]``:
    four products of (n, 6, 6) stacks instead of forming the (6n, 12) ``J`` and its Gram
    matrix (the LM's normal equations, see :class:`jaxcal._lm.NormalEquationsLevenbergMarquardt`).
    """
    r, P, Ad, Jx, Jz = _log_linearisation(y, args)
    Pt, Adt = jnp.swapaxes(P, -1, -2), jnp.swapaxes(Ad, -1, -2)
    Q = Pt @ P
    QA = Q @ Ad
    S0, S1, S2 = jnp.sum(Q, axis=0), jnp.sum(QA, axis=0), jnp.sum(Adt @ QA, axis=0)
    Pr = jnp.sum(Pt * r[:, None, :], axis=-1)
    gx, gz = jnp.sum(Pr, axis=0), jnp.sum(jnp.sum(Adt * Pr[:, None, :], axis=-1), axis=0)
    xz = -(Jx.T @ S1 @ Jz)
    N = jnp.block([[Jx.T @ S0 @ Jx, xz], [xz.T, Jz.T @ S2 @ Jz]])
    return r, N, jnp.concatenate([Jx.T @ gx, -(Jz.T @ gz)])


def paper_system(A, B, entry_weights, sqrt_w) -> Float[Array, "25 25"]:
    """Triangular ``R`` with ``||R [x; z; 1]||^2 = sum_i w_i ||D_i||^2`` for all ``X, Z``.

    ``D_i`` is the top 3 x 4 of ``A_i X - Z B_i``, its translation column scaled by the
    translation entry of ``entry_weights`` (the rotation entries must be 1); ``x``, ``z``
    are the top 3 x 4 of ``X``, ``Z`` row-major. The residual is linear in ``(x, z, 1)``
    (rows ``12 i + 4 r + c`` of a 12n x 25 matrix ``M``), so a 25 x 25 factor of ``M^T M``
    carries all of the paper's ``E``: the LM then works on 25 residuals whatever ``n``.
    (``||D_i||`` equals the norm of the same entries of ``E_i - I`` block by block:
    ``A_i X - Z B_i = Z B_i (E_i - I)`` with ``Z B_i`` rigid.)

    float64: Cholesky of ``M^T M`` summed pose by pose (:func:`paper_gram`; with
    :func:`~jaxcal._small_linalg.upper_cholesky` 2x faster than the QR of ``M`` on CPU,
    vmapped), with a ridge of ``1e-13`` of its trace so that an exactly consistent
    (noise-free) system, whose ``M^T M`` is singular, stays factorable; the ridge adds
    ``1e-13 tr(M^T M) (|t_X|^2 + |t_Z|^2 + 7)`` to the objective. float32: the QR of ``M``
    (forming ``M^T M`` squares the condition number, which float32 cannot spare).
    """
    if A.dtype == jnp.float64:
        G = paper_gram(A, B, entry_weights, sqrt_w)
        ridge = 1e-13 * jnp.trace(G) + jnp.finfo(A.dtype).tiny
        return upper_cholesky(G + ridge * jnp.eye(25, dtype=A.dtype))
    return jnp.linalg.qr(_paper_matrix(A, B, entry_weights, sqrt_w), mode="r")


def _paper_matrix(A, B, entry_weights, sqrt_w) -> Float[Array, "12n 25"]:
    """The 12n x 25 matrix ``M`` of :func:`paper_system`, weights applied to its rows."""
    n, dtype = A.shape[0], A.dtype
    MX = jnp.einsum("nrk,cd->nrckd", A[:, :3, :3], jnp.eye(4, dtype=dtype))
    MZ = jnp.einsum("rs,nkc->nrcsk", jnp.eye(3, dtype=dtype), B)
    const = jnp.zeros((n, 3, 4), dtype).at[:, :, 3].set(A[:, :3, 3])
    M = jnp.concatenate(
        [MX.reshape(n, 12, 12), -MZ.reshape(n, 12, 12), const.reshape(n, 12, 1)], axis=-1
    )
    M = M * entry_weights[None, :, None] * sqrt_w[:, None, None]
    return M.reshape(12 * n, 25)


def paper_gram(A, B, entry_weights, sqrt_w) -> Float[Array, "25 25"]:
    """``M^T M`` of :func:`_paper_matrix` from sums over poses, block by block.

    With row weights ``w_i om_c^2`` (``om_c``: entry weight of column ``c`` of the 3 x 4
    block) and ``R_i, t_i`` the rotation and translation of ``A_i``:
    ``XX = (sum_i w_i) I_3 (x) diag(om^2)`` (``R_i^T R_i = I``),
    ``ZZ = I_3 (x) sum_i w_i B_i diag(om^2) B_i^T``,
    ``XZ[(k, d), (s, q)] = -sum_i w_i R_i[s, k] om_d^2 B_i[q, d]``,
    ``Xc[(k, 3)] = om_3^2 sum_i w_i (R_i^T t_i)_k``, ``Zc[(s, q)] = -om_3^2 sum_i w_i t_i[s]
    B_i[q, 3]``, ``cc = om_3^2 sum_i w_i |t_i|^2``.
    """
    dtype = A.dtype
    w = sqrt_w**2
    om2 = entry_weights[:4] ** 2  # the three rows of the 3 x 4 block share column weights
    R, t = A[:, :3, :3] * w[:, None, None], A[:, :3, 3]
    eye3 = jnp.eye(3, dtype=dtype)
    Bw = B * om2[None, None, :]
    XX = jnp.sum(w) * jnp.kron(eye3, jnp.diag(om2))
    ZZ = jnp.kron(eye3, jnp.einsum("nkc,nqc->kq", Bw * w[:, None, None], B))
    XZ = -jnp.einsum("nsk,nqd->kdsq", R, Bw).reshape(12, 12)
    Xc = jnp.zeros((3, 4), dtype).at[:, 3].set(om2[3] * jnp.einsum("nrk,nr->k", R, t))
    Zc = -om2[3] * jnp.einsum("ns,nq->sq", t * w[:, None], B[:, :, 3])
    cc = om2[3] * jnp.sum(w * jnp.sum(t * t, axis=-1))
    Xc, Zc = Xc.reshape(12), Zc.reshape(12)
    return jnp.concatenate(
        [
            jnp.concatenate([XX, XZ, Xc[:, None]], axis=1),
            jnp.concatenate([XZ.T, ZZ, Zc[:, None]], axis=1),
            jnp.concatenate([Xc, Zc, cc[None]])[None],
        ],
        axis=0,
    )


def _paper_residuals(y, args, fused: bool = False):
    """``R [x; z; 1]`` of :func:`paper_system` at ``X = Xc exp(y[:6])``, ``Z = Zc exp(y[6:])``,
    as ``r_c + R_24 [x - x_c; z - z_c]``: the increments ``X_c (exp(y) - I)`` are exact to
    relative precision, so loss differences between iterates carry no round-off of ``r_c``."""
    R, r_c, Xc, Zc = args
    dX = Xc[:3, :3] @ se3_exp_minus_identity(y[:6])[:3]
    dZ = Zc[:3, :3] @ se3_exp_minus_identity(y[6:])[:3]
    d = jnp.concatenate([dX.reshape(12), dZ.reshape(12)])
    # fused: a multiply and a sum, whose Jacobian is no (25, 24) x (24, 12) product (see
    # jaxcal._lm.FusedNormalCholesky).
    return r_c + (matvec(R[:, :24], d) if fused else R[:, :24] @ d)


# The paper system's residuals, linearised once per step (see dense_jacobian), and their form
# for an LM loop compiled as one kernel (see _solve_round). (The whitened log residuals' LM
# works on _log_gauss_newton and their gradients come from _at_optimum: no linearisation.)
_dense_paper_residuals = dense_jacobian(_paper_residuals)
_fused_dense_paper_residuals = dense_jacobian(partial(_paper_residuals, fused=True), fused=True)


def _solve_round(A, B, Xc, Zc, W, sqrt_w, max_steps: int, fused: bool = False, limit=None):
    """One LM solve around ``(Xc, Zc)`` with fixed whitening ``W`` and pose weights.

    ``limit`` (traced, at most ``max_steps``): a step limit that can differ from one call of
    the same compiled loop to the next (:class:`jaxcal._lm.StepLimit`).

    The paper's weighting (``W`` an entry-weight vector) solves the 25-residual form of
    :func:`paper_system` (``optimistix.LevenbergMarquardt``); the whitened ``log(E_i)``
    residuals are solved as they are, on their normal equations in closed form
    (:func:`_log_gauss_newton`, :class:`jaxcal._lm.NormalEquationsLevenbergMarquardt`: the
    same steps to round-off; one LM step at n = 30, one problem at a time, 43.3 -> 20.1 us).
    ``fused`` (one problem, not vmapped): the LM's loop without LAPACK kernels and large
    matrix products, which XLA:CPU compiles as one kernel (see
    :class:`jaxcal._lm.FusedNormalCholesky`); the same numbers to round-off.
    """
    tolerances = _tolerances(A.dtype)
    if W.ndim == 1:
        R = paper_system(A, B, W, sqrt_w)
        v_c = jnp.concatenate([Xc[:3].reshape(12), Zc[:3].reshape(12), jnp.ones(1, A.dtype)])
        fn = _fused_dense_paper_residuals if fused else _dense_paper_residuals
        args = (R, R @ v_c, Xc, Zc)
        solver = levenberg_marquardt(*tolerances, fused=fused)
    else:
        fn, args = _residuals, (A, B, Xc, Zc, W, sqrt_w)
        solver = levenberg_marquardt(*tolerances, fused, _log_gauss_newton)
    if limit is not None:
        solver = StepLimit(solver, limit)
    whitened = W.ndim != 1
    sol = optx.least_squares(
        fn,
        solver,
        jnp.zeros(12, A.dtype),
        # whitened: no tangents into the solve; _at_optimum gives y's derivative
        args=jax.lax.stop_gradient(args) if whitened else args,
        max_steps=max_steps,
        throw=False,
    )
    y = _at_optimum(sol.value, args) if whitened else sol.value
    return Xc @ se3_exp(y[:6]), Zc @ se3_exp(y[6:]), sol.stats["num_steps"], sol.result


@jax.custom_jvp
def _at_optimum(y, args):
    """``y``, the LM's solution of the whitened problem ``args``, with the tangent of the
    implicit function theorem: ``dy = -H^-1 dg`` for the gradient ``g(y, args) = J^T r`` in
    closed form (:func:`_log_gauss_newton`), ``H = dg/dy`` the exact Hessian (``jacfwd`` of
    ``g``) and ``dg`` the JVP of ``g`` in ``args``.

    The derivative optimistix's implicit adjoint gives (to 12 digits, measured), from a
    smaller program: optimistix differentiates ``jax.grad`` of the sum of squares in
    forward mode and solves with lineax, and reverse mode then transposes both. Measured,
    ``jit(value_and_grad)`` of a function of the refined ``X, Z``, n = 8: one solve
    (``weighting="given"``) traced in 3.9 s instead of 5.5 and compiled in 10.7 s instead of
    12.4; ``refine()`` (two runs each, alternating, on a machine whose timings drifted by
    40% meanwhile) trace 9.3 / 12.7 s against 10.9 / 14.2, compile within that noise
    (23.8 / 34.4 against 28.7 / 29.3 s), the compiled gradient 5.9 / 3.8 ms per call
    against 12.9 / 9.6. The LM's solve itself gets no
    tangents (``stop_gradient`` on its arguments), so its loop is not differentiated.
    Forward mode works too (``jax.jacfwd`` equals ``jax.grad`` to 1e-13).
    """
    return y


@_at_optimum.defjvp
def _at_optimum_jvp(primals, tangents):
    y, args = primals
    _, dargs = tangents

    def gradient(y_, a):
        return _log_gauss_newton(y_, a)[2]

    H = jax.jacfwd(gradient)(y, args)
    H = 0.5 * (H + H.T)
    dg = jax.jvp(lambda a: gradient(y, a), (args,), (dargs,))[1]
    # Positive definite at a minimum; the ridge (as linearised_statistics') keeps a singular
    # H (unobservable directions) finite. Array operations, no LAPACK kernel.
    dtype = y.dtype
    ridge = relative_ridge(dtype, base=1e-12) * jnp.max(jnp.diagonal(H)) + jnp.finfo(dtype).tiny
    eye = jnp.eye(12, dtype=dtype)
    R = upper_cholesky(H + ridge * eye, floor=jnp.finfo(dtype).tiny)
    H_inv = jax.vmap(partial(cholesky_solve, R))(eye)  # rows = columns: H_inv is symmetric
    return y, -(H_inv @ dg)


def _select(condition, a, b):
    """``a`` where ``condition``, else ``b`` (pytrees of one structure)."""
    return jax.tree_util.tree_map(partial(jnp.where, condition), a, b)


def _no_solve():
    ok = optx.RESULTS.successful
    return optx.RESULTS.where(jnp.asarray(True), ok, ok)


def _refine_single(
    A,
    B,
    X0,
    Z0,
    pose_weights,
    sigmas,
    *,
    weighting: Weighting,
    loss: Loss,
    loss_scale: float,
    rounds: int,
    max_steps: int,
    frame: int | None,
    fused: bool,
):
    dtype = A.dtype
    # Relative pose weights, scaled to mean 1 over the poses in use: the noise scales'
    # degrees of freedom count poses (0/1 weights fit exactly the selected subset).
    used = pose_weights > 0
    n_eff = jnp.sum(used.astype(dtype))
    total = jnp.sum(pose_weights)
    p = pose_weights * (n_eff / jnp.where(total > 0, total, 1.0))
    s = translation_scale(A, B, p)
    An, Bn = A.at[:, :3, 3].divide(s), B.at[:, :3, 3].divide(s)
    if weighting != "paper":  # log(E_i) and its closed-form Jacobian need rigid E_i
        An, Bn = orthonormal_rotations(An), orthonormal_rotations(Bn)
    # Rigid starts: every iterate X0 exp(dx) is then exactly a rigid transform.
    X0n = orthonormal_rotations(X0.at[:3, 3].divide(s))
    Z0n = orthonormal_rotations(Z0.at[:3, 3].divide(s))
    n = A.shape[0]
    floor = 1e-20 if dtype == jnp.float64 else 1e-10  # variance floor, normalised units
    is_t = _TRANSLATION_ENTRY
    # "paper": translation entries weighted by the data scale, so that the objective is E in
    # input units although the data are normalised.
    paper_weights = jnp.where(is_t, s, 1.0).astype(dtype)
    adaptive = weighting == "auto" or loss != "squared"
    choose_frame = weighting == "auto" and frame is None
    n_rounds = (rounds if adaptive else 1) if max_steps > 0 else 0

    def variance(sq, w):
        """Per-coordinate variance from the squared norms ``sq`` (n,) of 3-vectors.

        Squared loss: ``sum_i w_i sq_i / (3 (sum_i w_i - 2))`` (the 12 parameters take 2 of
        the degrees of freedom of each coordinate). Robust losses: ``median(sq) / 2.366``
        (the median of chi^2_3), which gross outliers cannot inflate.
        """
        if loss == "squared":
            return jnp.sum(w * sq) / (3.0 * jnp.maximum(jnp.sum(w) - 2.0, 1.0)) + floor
        return weighted_median(sq, p) / CHI2_3_MEDIAN + floor

    def paper_whitening(X, Z, w):
        """Entry weights of ``E_i - I``; robust norms from the pooled per-coordinate scales
        (``||[omega]x||_F^2 = 2 ||omega||^2``: the rotation block carries 6 variances)."""
        e = _entries(loop_errors(An, Bn, X, Z))
        rot_sq, trans_sq = _block_squares(e)
        vt, vr = variance(trans_sq, w), variance(rot_sq / 2.0, w)
        scaled = e * jnp.where(is_t, jax.lax.rsqrt(vt), jax.lax.rsqrt(2.0 * vr))[None, :]
        u = jnp.sqrt(jnp.sum(scaled**2, axis=-1) + floor)
        return paper_weights, u, (vt, vr)

    def whitening(onehot, X, Z, w):
        """(whitening for :func:`_residuals`, whitened norm per pose, variances), with the
        noise in the frame ``onehot`` selects (see :func:`refine`)."""
        if weighting == "paper":
            return paper_whitening(X, Z, w)
        AdG = adjoint(noise_frame_poses(An, Bn, X, Z, onehot))
        r = jnp.einsum("nij,nj->ni", AdG, se3_log(loop_errors(An, Bn, X, Z)))
        if weighting == "given":
            vt, vr = (sigmas[0] / s) ** 2, sigmas[1] ** 2
        else:
            vt = variance(jnp.sum(r[:, :3] ** 2, axis=-1), w)
            vr = variance(jnp.sum(r[:, 3:] ** 2, axis=-1), w)
        block = jnp.concatenate([jnp.full(3, vt), jnp.full(3, vr)])
        u = jnp.sqrt(jnp.sum(r**2 / block[None, :], axis=-1) + floor)
        return jax.lax.rsqrt(block)[None, :, None] * AdG, u, (vt, vr)

    def one_round(onehot, carry, limit=None):
        """Scales re-estimated at ``carry``, then one LM solve (``limit``: a traced step
        limit below ``max_steps``, see :func:`_solve_round`)."""
        X, Z, robust, steps = carry  # robust: the robust loss's weights (1: squared)
        W, u, _ = whitening(onehot, X, Z, p * robust)
        if loss != "squared":
            robust = _robust_weights(u, loss, loss_scale)
        w = p * robust
        X, Z, num, result = _solve_round(An, Bn, X, Z, W, jnp.sqrt(w), max_steps, fused, limit)
        return (X, Z, robust, steps + num), result

    def run_rounds(onehot, carry, count: int):
        """``count`` rounds from ``carry`` in the frame ``onehot``."""
        if count == 0:  # no refinement: statistics at the initial estimate
            return carry, _no_solve()
        carry, results = jax.lax.scan(lambda c, _: one_round(onehot, c), carry, None, count)
        return carry, jax.tree_util.tree_map(lambda x: x[-1], results)

    def statistics(onehot, carry, result, leave_one_out):
        """The fit's outputs at ``carry`` and (``leave_one_out``: ``True`` or a traced flag)
        its held-out errors (zeros where the flag is false)."""
        X, Z, robust, steps = carry
        W, _, (vt, vr) = whitening(onehot, X, Z, p * robust)
        *stats, loo = linearised_statistics(
            An,
            Bn,
            X,
            Z,
            W,
            p * robust,
            model_is_exact=weighting != "paper",
            leave_one_out=leave_one_out,
            n_eff=n_eff,
        )
        held_out_errors = None
        if leave_one_out is not False:
            # Held-out loop errors log(E_i) (leave-one-out, first order), unwhitened: the
            # same quantity whichever frame whitened the fit.
            # W = diag(block)^-1/2 Ad(G_i), so W^-1 = Ad(G_i^-1) diag(block)^1/2 (G_i is
            # rigid: no LU; a batched LU beside the other LAPACK kernels risks XLA:CPU's
            # deadlock, see _xla_workaround.py).
            G_inv = se3_inverse(noise_frame_poses(An, Bn, X, Z, onehot))
            block_std = jnp.sqrt(jnp.concatenate([jnp.full(3, vt), jnp.full(3, vr)]))
            held_out = jnp.einsum("nij,nj->ni", adjoint(G_inv), loo * block_std[None, :])
            omega_sq = jnp.sum(held_out[:, 3:] ** 2, axis=-1)
            rho_sq = jnp.sum(held_out[:, :3] ** 2, axis=-1)
            if loss == "squared":  # loo is 0 for poses of weight 0
                held_out_errors = jnp.stack([jnp.sum(omega_sq), jnp.sum(rho_sq)])
            else:
                pooled = [trimmed_mean(e, used.astype(dtype)) for e in (omega_sq, rho_sq)]
                held_out_errors = jnp.stack(pooled)
        return (X, Z, robust, steps, result, *stats, jnp.stack([vt, vr])), held_out_errors

    init = (X0n, Z0n, jnp.ones(n, dtype), jnp.zeros((), jnp.int32))
    if choose_frame:
        # The first round in all four frames, one after the other, cut to
        # FRAME_CHOICE_STEPS LM steps when more rounds follow; keep the frame whose fit
        # predicts held-out rotations best (leave-one-out rotation loop errors, the same
        # quantity in every frame); among fits within FRAME_TIE of the best, the one with the
        # smallest held-out translation error. With the squared loss the other rounds run in
        # that frame only: measured on the paper's simulated noise, choosing after all rounds
        # in every frame took 3x the LM steps (74.8 against 25.1 at n = 10) and was less
        # accurate in every condition and n measured; a choice from each frame's fit
        # linearised at the start (no LM) was less accurate too. A robust loss runs all
        # rounds in every frame before choosing (its first round's weights come from the
        # start, which gross outliers pull off: choosing then gave Huber 4.1x the clean fit's
        # t_Z error, 1.89 against 0.465 mm, with 15% wrong pairings).
        # All of it is one scan over stages, so that XLA compiles one LM loop (a loop for the
        # first rounds and one for the others made calibrate()'s compile 1.6x slower): stages
        # 0 .. 4 per_frame - 1 run the first rounds frame after frame (each frame from the
        # start), the stages after them the chosen frame's other rounds. The step limit is
        # traced (StepLimit), so one loop serves both limits.
        first = min(n_rounds, 1) if loss == "squared" else n_rounds
        after = n_rounds - first
        per_frame = max(first, 1)  # no refinement (n_rounds = 0): one stage per frame, no LM
        n_stages = 4 * per_frame + after
        # A first round followed by others need not converge: FRAME_CHOICE_STEPS LM steps.
        choice_steps = min(max_steps, FRAME_CHOICE_STEPS) if after > 0 else max_steps
        eye = jnp.eye(4, dtype=dtype)

        def choose(held_out_errors):  # frames not fitted yet hold inf
            rot, trans = held_out_errors[:, 0], held_out_errors[:, 1]
            tied = rot <= (1.0 + FRAME_TIE) * jnp.min(rot)
            return jnp.argmin(jnp.where(tied, trans, jnp.inf))

        def stage(state, i):
            current, fits, held_out_errors = state
            choosing = i < 4 * per_frame
            f = jnp.where(choosing, i // per_frame, choose(held_out_errors))
            fresh = choosing & (i % per_frame == 0)  # a frame's first round starts at init
            start = _select(fresh, init[:3], current[:3])
            carry, result = (*start, current[3]), _no_solve()  # steps: summed over stages
            if n_rounds > 0:
                limit = jnp.where(choosing, choice_steps, max_steps)
                carry, result = one_round(eye[f], carry, limit)
            # The fit's outputs after a frame's first rounds (slot f) and after the last
            # stage (slot 4); the held-out errors of the former choose the frame.
            ends_frame = choosing & (i % per_frame == per_frame - 1)

            def record(fits, held_out_errors):
                # The last stage's held-out errors are not used: computed only while choosing.
                out, errors = statistics(eye[f], carry, result, leave_one_out=choosing)
                slot = jnp.where(choosing, f, 4)
                fits = jax.tree_util.tree_map(lambda a, b: a.at[slot].set(b), fits, out)
                errors = jnp.where(choosing, errors, held_out_errors[f])
                return fits, held_out_errors.at[f].set(errors)

            fits, held_out_errors = jax.lax.cond(
                ends_frame | (i == n_stages - 1),
                record,
                lambda *state: state,
                fits,
                held_out_errors,
            )
            # The chosen frame's other rounds continue from its first round's fit.
            chosen = tuple(x[choose(held_out_errors)] for x in fits[:3])
            current = _select(i == 4 * per_frame - 1, chosen, carry[:3])
            return ((*current, carry[3]), fits, held_out_errors), None

        # statistics()'s outputs, zeros (written by hand: an eval_shape would trace it once
        # more, ~0.2 s of calibrate()'s trace; a mismatch fails the scan's carry check).
        zeros = partial(jnp.zeros, dtype=dtype)
        empty = (*init, _no_solve(), zeros((12, 12)), zeros((12, 12)), zeros(()), zeros(2))
        fits = jax.tree_util.tree_map(lambda x: jnp.zeros((5, *x.shape), x.dtype), empty)
        held_out_errors = jnp.full((4, 2), jnp.inf, dtype)
        state = (init, fits, held_out_errors)
        (carry, fits, held_out_errors), _ = jax.lax.scan(stage, state, jnp.arange(n_stages))
        k = choose(held_out_errors)
        outs = jax.tree_util.tree_map(lambda x: x[4 if after > 0 else k], fits)
        outs = (*outs[:3], carry[3], *outs[4:])
        frame_index = k.astype(jnp.int32)
        # Reported as RMS (squared loss: sums over the poses in use; robust: trimmed means),
        # in degrees and input length units: the order of the statistics that chose it.
        mean = held_out_errors / (jnp.maximum(n_eff, 1.0) if loss == "squared" else 1.0)
        to_user = jnp.stack([jnp.degrees(jnp.ones((), dtype)), s])
        frame_held_out = jnp.sqrt(jnp.maximum(mean, jnp.finfo(dtype).tiny)) * to_user[None, :]
    else:
        onehot = jax.nn.one_hot(frame or 0, 4, dtype=dtype)
        outs, _ = statistics(onehot, *run_rounds(onehot, init, n_rounds), leave_one_out=False)
        frame_index = jnp.asarray(-1 if weighting == "paper" else frame or 0, jnp.int32)
        frame_held_out = jnp.zeros((4, 2), dtype)
    X, Z, w, steps, result, info, cov, objective, variances = outs
    # Back to input length units: tangent order (rho_X, omega_X, rho_Z, omega_Z).
    Ds = jnp.concatenate([jnp.full(3, s), jnp.ones(3, dtype)])
    D = jnp.concatenate([Ds, Ds])
    info_user = info / D[:, None] / D[None, :]
    cov_user = cov * D[:, None] * D[None, :]
    noise_std = jnp.sqrt(variances) * jnp.stack([s, jnp.ones((), dtype)])
    Xu, Zu = X.at[:3, 3].multiply(s), Z.at[:3, 3].multiply(s)
    D_loop = A @ _bcast(Xu, A) - _bcast(Zu, B) @ B
    E = jnp.sum(pose_weights * jnp.sum(D_loop * D_loop, axis=(-2, -1)))
    return (
        *(Xu, Zu, E, objective, w, noise_std, info_user, cov_user, steps, result),
        *(frame_index, frame_held_out),
    )


def linearised_statistics(
    A, B, X, Z, W, w, model_is_exact: bool, leave_one_out: bool | Array = False, n_eff=None
):
    """``(H, Cov, objective, loo)`` of the whitened, weighted problem linearised at ``(X, Z)``.

    ``H = sum_i J_i^T J_i`` over the per-pose residual Jacobians with respect to the
    right-multiplied tangent ``(dx, dz)``. ``Cov = H^-1 M H^-1`` with
    ``M = sum_i J_i^T S J_i`` (the sandwich form), where ``S`` is the pooled covariance of the
    residuals at the optimum, or the identity when the residual model is given
    (``model_is_exact``), in which case ``Cov = H^-1``. ``H^-1`` has a ridge of ``1e-12`` of
    its largest diagonal entry (16 eps in float32): unobservable directions get a huge
    variance. ``n_eff``: the number of poses the fit uses (default all; ``S``'s degrees of
    freedom). ``loo`` (``leave_one_out``, else ``None``): the first-order leave-one-out residuals
    ``(I - J_i H^-1 J_i^T)^-1 r_i``, divided by the square root of the pose weight (0 for a
    pose of weight 0); ``leave_one_out`` may be a traced flag (``lax.cond``: zeros where it is
    false).
    """
    dtype = A.dtype
    args = (A, B, X, Z, W, jnp.sqrt(w))
    y0 = jnp.zeros(12, dtype)
    if W.ndim == 1:  # the paper's entries: closed form (jacfwd costs 20x the residual)
        resid = _residuals(y0, args)  # (n, k)
        J = paper_jacobian(A, B, X, Z) * W[None, :, None] * jnp.sqrt(w)[:, None, None]
    else:
        resid, J = _log_residuals_and_jacobian_at_start(args)  # (n, k), (n, k, 12)
    # Sums over poses as one flat matmul: XLA:CPU runs a contraction over the two axes
    # (pose, residual) of an einsum ~3x slower.
    k = resid.shape[-1]
    J_flat = J.reshape(-1, 12)
    H = J_flat.T @ J_flat
    if model_is_exact:
        M = H
    else:
        n_used = resid.shape[0] if n_eff is None else n_eff
        S = resid.T @ resid / jnp.maximum(n_used - 12.0 / k, 1.0)
        M = J_flat.T @ (S @ J).reshape(-1, 12)
    # Inverse by Cholesky with a ridge of 1e-12 of the largest diagonal entry: exact to that
    # level when H is well conditioned, a huge variance along unobservable directions. (No
    # eigendecomposition here: two batched LAPACK eigh calls running concurrently deadlocked
    # XLA:CPU's 2-thread pool, see _xla_workaround.py.)
    Hs = 0.5 * (H + H.T)
    # 1e-12 is lost to round-off in float32, where a singular H (degenerate poses) then
    # gave a NaN covariance: at least 16 eps there.
    relative = relative_ridge(dtype, base=1e-12)
    ridge = relative * jnp.max(jnp.diagonal(Hs)) + jnp.finfo(dtype).tiny
    L = jnp.linalg.cholesky(Hs + ridge * jnp.eye(12, dtype=dtype))
    H_inv = jax.scipy.linalg.cho_solve((L, True), jnp.eye(12, dtype=dtype))
    cov = H_inv @ M @ H_inv

    def held_out():
        # (I - J_i H^-1 J_i^T) is positive semi-definite (leverages in [0, 1]): Cholesky
        # in array operations, pivots floored at eps (a pose of leverage 1 gets a huge,
        # finite error). Measured, n = 30, one device: the four frames' statistics took
        # 0.365 ms per problem with a batched LAPACK LU here, 0.278 ms with this.
        lev = J @ H_inv @ jnp.swapaxes(J, -1, -2)
        eps = jnp.finfo(dtype).eps
        R = jax.vmap(partial(upper_cholesky, floor=eps))(jnp.eye(k, dtype=dtype)[None] - lev)
        loo = jax.vmap(cholesky_solve)(R, resid)
        sw = jnp.sqrt(w)[:, None]
        return jnp.where(sw > 0, loo / jnp.where(sw > 0, sw, 1.0), 0.0)

    loo = None
    if leave_one_out is True:
        loo = held_out()
    elif leave_one_out is not False:
        loo = jax.lax.cond(leave_one_out, held_out, lambda: jnp.zeros_like(resid))
    return H, 0.5 * (cov + cov.T), jnp.sum(resid**2), loo


def refine(
    A: Float[Array, "*batch n 4 4"],
    B: Float[Array, "*batch n 4 4"],
    X0: Float[Array, "*batch 4 4"],
    Z0: Float[Array, "*batch 4 4"],
    *,
    weighting: Weighting = "auto",
    rotation_sigma: float | None = None,
    translation_sigma: float | None = None,
    noise_frame: str | None = None,
    loss: Loss = "squared",
    loss_scale: float | None = None,
    rounds: int = 4,
    max_steps: int = 100,
    weights: Float[Array, "*batch n"] | None = None,
    check: bool = True,
) -> Refinement:
    """Refine ``(X0, Z0)`` by Levenberg--Marquardt on SE(3) (see the module docstring).

    ``weighting``: ``"auto"`` (default) whitens ``log((Z B_i)^-1 A_i X)`` by a rotation and
    a translation noise scale estimated from the residuals, ``rounds`` times, in
    ``noise_frame`` (default ``None``: the frame of :data:`NOISE_FRAMES` whose first round
    has the smallest held-out rotation error); ``"given"`` uses ``rotation_sigma`` (radians) and
    ``translation_sigma`` (input length units) per coordinate in ``noise_frame`` (default
    ``"X.source"``);
    ``"paper"`` minimises the unweighted ``E = sum_i ||A_i X - Z B_i||_F^2``. ``loss``:
    ``"squared"``, ``"huber"`` or ``"cauchy"`` (iteratively reweighted per pose, threshold
    ``loss_scale`` on the whitened residual norm). Runs under ``jit``/``vmap``;
    differentiable (each LM solve by the implicit function theorem: :func:`_at_optimum` for
    the whitened residuals, optimistix's implicit adjoint for ``"paper"``; the reweighting
    rounds and noise scales by the chain rule) with respect to ``A``, ``B``, ``X0``,
    ``Z0``. ``weights`` (``(..., n)``, default all 1): relative per-pose weights of the
    squared residuals; a pose of weight 0 is left out of the fit (the noise scales and the
    covariance count the poses of positive weight). After validation it runs as one jitted
    program, compiled once per shape, dtype and options; a batch on CPU is solved one
    problem at a time (``lax.map``), elsewhere (and under a caller's ``vmap``) vmapped.
    """
    A, B, pose_weights = prepare_pose_pairs(A, B, check, weights)
    X0 = jnp.asarray(X0, A.dtype)
    Z0 = jnp.asarray(Z0, A.dtype)
    if weighting not in ("auto", "given", "paper"):
        raise ValueError(f"weighting must be 'auto', 'given' or 'paper', got {weighting!r}")
    if weighting == "given" and noise_frame is None:
        noise_frame = "X.source"
    if noise_frame is not None and noise_frame not in NOISE_FRAMES:
        raise ValueError(f"noise_frame must be one of {NOISE_FRAMES}, got {noise_frame!r}")
    if loss not in LOSS_SCALES:
        raise ValueError(f"loss must be one of {sorted(LOSS_SCALES)}, got {loss!r}")
    if weighting == "given":
        if rotation_sigma is None or translation_sigma is None:
            raise ValueError("weighting='given' needs rotation_sigma and translation_sigma")
        if not (rotation_sigma > 0 and translation_sigma > 0):
            raise ValueError(
                f"noise scales must be positive, got rotation_sigma={rotation_sigma}, "
                f"translation_sigma={translation_sigma}"
            )
    sigmas = jnp.asarray([translation_sigma or 1.0, rotation_sigma or 1.0], dtype=A.dtype)
    top_level = compile_options(A, B, X0, Z0, pose_weights)
    refine_jitted = filter_jit_with(_refine_jitted, top_level)
    return refine_jitted(
        A,
        B,
        X0,
        Z0,
        pose_weights,
        sigmas,
        weighted=weights is not None,
        weighting=weighting,
        loss=loss,
        loss_scale=LOSS_SCALES[loss] if loss_scale is None else float(loss_scale),
        rounds=int(rounds),
        max_steps=int(max_steps),
        frame=None if noise_frame is None else NOISE_FRAMES.index(noise_frame),
        fused=fused_loops(A, B, X0, Z0, pose_weights, options=top_level),
    )


def _refine_jitted(A, B, X0, Z0, pose_weights, sigmas, weighted: bool, **options) -> Refinement:
    """:func:`refine` after validation: one jitted program per set of ``options`` (static),
    shape and dtype (``weighted``: weight-0 poses given). A batch is solved one problem at
    a time with fused LM loops where ``options["fused"]`` (CPU, see
    :func:`jaxcal._jit_options.fused_loops`), else vmapped. Measured (``calibrate``, plain
    call, 256 problems, 2-core CPU, old and new alternating, two runs): vmapped 2.02 / 1.78
    (n = 10) and 3.84 / 3.33 ms (n = 30) per problem, one at a time 2.10 / 1.50 and
    3.23 / 2.96 ms; first call (compile) 15.8 / 13.9 -> 14.7 / 9.9 s and 15.6 / 11.0 ->
    11.8 / 10.3 s. Under ``vmap`` every LM loop also runs until the batch's slowest stops."""
    if weighted:
        A, B = drop_unused_poses(A, B, pose_weights)
    batch = A.shape[:-3]
    X0 = jnp.broadcast_to(X0, (*batch, 4, 4))
    Z0 = jnp.broadcast_to(Z0, (*batch, 4, 4))
    fn = partial(_refine_single, sigmas=sigmas, **options)
    if batch and options["fused"]:  # one problem at a time, each LM loop one kernel
        return Refinement(*map_each(fn, batch, A, B, X0, Z0, pose_weights))
    for _ in batch:
        fn = jax.vmap(fn)
    return Refinement(*fn(A, B, X0, Z0, pose_weights))
