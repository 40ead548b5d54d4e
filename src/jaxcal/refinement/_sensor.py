"""A noise model of the two sensors: robot pose noise in the flange frame, camera pose noise in
the camera frame, propagated to each pose's loop-error covariance, and its variances estimated
by restricted maximum likelihood.

Noise ``xi`` right-multiplied on a pose in the frame ``G_i`` moves the loop error
``log(E_i)``, ``E_i = (Z B_i)^-1 A_i X``, by ``-/+ Ad(G_i^-1) xi`` to first order
(:func:`._loop.noise_frame_poses`). The camera's pose ``B_i = T_board<-cam`` with noise in the
camera frame, ``B_i exp(xi_c)``, gives ``G_i = I``. The robot's flange pose with noise in
the flange frame gives ``G_i = X`` when ``A_i = T_base<-flange`` (eye-in-hand: ``A_i exp(xi_r)``)
and ``G_i = Z B_i`` when ``A_i = T_flange<-base`` (eye-to-hand: ``exp(-xi_r) A_i``). With
independent isotropic rotation and translation noise per sensor (the camera's translation along
its optical axis ``z`` with a scale of its own) and a rotation in the board frame
(``G_i = B_i``), the loop error of pose ``i`` has the covariance

    Sigma_i = sum_k theta_k M_ik,

``theta = (s_rr^2, s_rt^2, s_cr^2, s_cxy^2, s_cz^2, s_br^2)`` (robot rotation and translation,
camera rotation, camera lateral and depth translation, board rotation: :data:`SENSOR_SCALES`)
and ``M_ik = Ad(G_ik^-1) D_k Ad(G_ik^-1)^T`` with ``D_k`` the diagonal selector of the
coordinates (order ``(rho, omega)``) that ``theta_k`` scales. See docs/design-refinement.md,
"Sensor noise model".
"""

from functools import partial

import jax
import jax.numpy as jnp

from ..geometry._linalg import matmul, matvec, pairwise_sum, ridged_inverse, upper_cholesky
from ..geometry._se3 import se3_inverse
from ._loop import adjoint, broadcast_pose, log_residuals_and_jacobian_at_start

#: Where the robot's flange pose sits in ``A_i`` (see the module docstring).
SETUPS = ("eye-in-hand", "eye-to-hand")

#: Names of the sensor noise scales, in the order of ``theta``.
SENSOR_SCALES = (
    "robot_rotation",
    "robot_translation",
    "camera_rotation",
    "camera_lateral_translation",
    "camera_depth_translation",
    "board_rotation",
)

#: Which of ``theta`` are rotations (radians) rather than translations (length units).
ROTATION_SCALE = (True, False, True, False, False, True)

#: Ridge of the unit-diagonal Fisher information of ``theta`` (:func:`sensor_covariance`).
INFORMATION_RIDGE = 1e-8

#: Iterations of the variance update per round (:func:`sensor_variances`).
VARIANCE_ITERATIONS = 30

_SELECTORS = (
    (0, 0, 0, 1, 1, 1),
    (1, 1, 1, 0, 0, 0),
    (0, 0, 0, 1, 1, 1),
    (1, 1, 0, 0, 0, 0),
    (0, 0, 1, 0, 0, 0),
    (0, 0, 0, 1, 1, 1),
)


def sensor_components(A, B, X, Z, setup: str):
    """``M``: ``(n, 6, 6, 6)``, the loop-error covariance of pose ``i`` per unit of each
    ``theta_k`` (module docstring) at ``(X, Z)``."""
    D = jnp.asarray(_SELECTORS, A.dtype)  # (6, 6)

    def conjugated(G, selectors):  # Ad(G_i^-1) D_k Ad(G_i^-1)^T, (n, k, 6, 6)
        Ad = adjoint(se3_inverse(G))
        return matmul(Ad[:, None] * selectors[None, :, None, :], jnp.swapaxes(Ad, -1, -2)[:, None])

    G_robot = broadcast_pose(X, A) if setup == "eye-in-hand" else matmul(broadcast_pose(Z, B), B)
    camera = jnp.broadcast_to(jax.vmap(jnp.diag)(D[2:5])[None], (A.shape[0], 3, 6, 6))  # G = I
    return jnp.concatenate([conjugated(G_robot, D[:2]), camera, conjugated(B, D[5:])], axis=1)


def covariances(M, theta, floor):
    """``Sigma_i = sum_k theta_k M_ik + floor I``: ``(n, 6, 6)``."""
    eye = jnp.eye(6, dtype=M.dtype)
    return jnp.einsum("k,nkab->nab", theta, M) + floor * eye[None]


def initial_variances(r, w):
    """A start for :func:`sensor_variances` from the loop errors ``r`` ``(n, 6)``: the pooled
    per-coordinate rotation and translation variances, shared equally among the components of
    each kind (the update moves them to the likelihood's maximum)."""
    total = jnp.maximum(pairwise_sum(w), 1.0)
    v_t = pairwise_sum(w * pairwise_sum(r[:, :3] ** 2)) / (3.0 * total)
    v_r = pairwise_sum(w * pairwise_sum(r[:, 3:] ** 2)) / (3.0 * total)
    rotation = jnp.asarray(ROTATION_SCALE)
    return jnp.where(rotation, v_r, v_t) / 3.0


def sensor_variances(A, B, X, Z, M, w, theta, floor, iterations: int = VARIANCE_ITERATIONS):
    """``theta`` maximising the restricted likelihood of the loop errors at ``(X, Z)``.

    The restricted (REML) log-likelihood of the log loop errors ``r_i`` with covariances
    ``Sigma_i(theta)`` and pose weights ``w_i``, the 12 parameters of ``X, Z`` linearised by
    the Jacobians ``J_i`` of ``r_i`` (``H = sum_i w_i J_i^T Sigma_i^-1 J_i``), is
    ``-(1/2) [sum_i w_i (log det Sigma_i + r_i^T Sigma_i^-1 r_i) + log det H]``. Its
    stationarity in ``theta_k``, with ``P_i = Sigma_i^-1`` and ``C_i = J_i H^-1 J_i^T``:

        sum_i w_i r_i^T P_i M_ik P_i r_i = sum_i w_i tr(P_i M_ik (I - P_i C_i)),

    which the multiplicative update ``theta_k <- theta_k num_k / den_k`` (left side over
    right side) reaches from any positive start; it keeps ``theta >= 0``. For one component
    it is ``RSS / (6 sum_i w_i - 12)`` after one step: the unbiased variance. A denominator
    below 1% of ``sum_i w_i tr(P_i M_ik)`` (a scale the fit absorbs, e.g. the translations
    of 3 poses) is raised to it.

    **Arguments:** ``A``, ``B``: ``(n, 4, 4)``; ``X``, ``Z``: the fit; ``M``:
    :func:`sensor_components`; ``w``: ``(n,)`` pose weights; ``theta``: ``(6,)`` start;
    ``floor``: variance floor; ``iterations``: updates.

    **Returns:** ``theta``, ``(6,)``.
    """
    r, J, Jt = _linearisation(A, B, X, Z)
    tiny = jnp.finfo(A.dtype).tiny

    def update(_, theta):
        _, P, C = _precisions_and_leverages(M, theta, floor, J, Jt, w)
        Pr = matvec(P, r)  # (n, 6)
        PM = jnp.einsum("nab,nkbc->nkac", P, M)  # (n, 6, 6, 6)
        num = jnp.einsum("n,na,nkab,nb->k", w, Pr, M, Pr)
        trace_PM = jnp.einsum("n,nkaa->k", w, PM)
        trace_PMPC = jnp.einsum("n,nkab,nbc,nca->k", w, PM, P, C)
        den = jnp.maximum(trace_PM - trace_PMPC, 0.01 * trace_PM)
        return theta * num / jnp.maximum(den, tiny)

    return jax.lax.fori_loop(0, iterations, update, theta)


def sensor_covariance(A, B, X, Z, M, w, theta, floor):
    """The ``12 x 12`` covariance of ``(dx, dz)`` at the fit, with the uncertainty of the
    estimated ``theta`` propagated into the loop-error covariances.

    With ``theta`` estimated, the precision ``Sigma_i(theta_hat)^-1`` is on average larger
    than ``Sigma_i(theta)^-1`` (it is convex in ``theta``), by
    ``sum_kl V_kl P_i M_ik P_i M_il P_i`` to second order, ``V`` the covariance of
    ``theta_hat``: the inverse of the restricted Fisher information
    ``I_kl = (1/2) sum_i w_i tr(Q_i M_ik Q_i M_il)``, ``Q_i = P_i - P_i C_i P_i``
    (:func:`sensor_variances`' notation, per pose). So the covariance is ``H_c^-1`` with each
    pose's loop-error covariance raised to ``Sigma_i + sum_kl V_kl M_ik P_i M_il``, which has
    that inverse to first order in ``V`` and stays positive definite; for one component
    it is ``theta M (1 + 2 / nu)``, ``nu = 6 sum_i w_i - 12``: the Student-t variance
    ``nu / (nu - 2)`` to first order in ``1 / nu``.

    **Returns:** ``(covariance, Sigma_c)``: ``(12, 12)`` and the raised ``(n, 6, 6)``.
    """
    tiny = jnp.finfo(A.dtype).tiny
    _, J, Jt = _linearisation(A, B, X, Z)
    Sigma, P, C = _precisions_and_leverages(M, theta, floor, J, Jt, w)
    Q = P - matmul(P, matmul(C, P))
    QM = jnp.einsum("nab,nkbc->nkac", Q, M)
    info = 0.5 * jnp.einsum("n,nkab,nlba->kl", w, QM, QM)
    # V = R^T R: the raise sum_m N_m P_i N_m, N_m = sum_k R_mk M_ik, is positive
    # semi-definite term by term, whatever the rounding in V.
    R = upper_cholesky(_scaled_inverse(info), floor=tiny)
    N = jnp.einsum("mk,nkab->nmab", R, M)
    raise_ = jnp.sum(matmul(N, matmul(P[:, None], N)), axis=1)
    Sigma_c = Sigma + 0.5 * (raise_ + jnp.swapaxes(raise_, -1, -2))
    H_c = _information(J, Jt, _precisions(Sigma_c), w)
    return ridged_inverse(H_c, floor=tiny), Sigma_c


def _precisions(Sigma):
    """``Sigma_i^-1`` per pose (:func:`ridged_inverse`, pivots floored at the smallest normal
    number)."""
    return jax.vmap(partial(ridged_inverse, floor=jnp.finfo(Sigma.dtype).tiny))(Sigma)


def _information(J, Jt, P, w):
    """``H = sum_i w_i J_i^T P_i J_i``: ``(12, 12)``."""
    return pairwise_sum(w[:, None, None] * matmul(Jt, matmul(P, J)), 0)


def _precisions_and_leverages(M, theta, floor, J, Jt, w):
    """``(Sigma_i, P_i = Sigma_i^-1, C_i = J_i H^-1 J_i^T)`` per pose at ``theta``
    (:func:`sensor_variances`' notation)."""
    Sigma = covariances(M, theta, floor)
    P = _precisions(Sigma)
    H_inv = ridged_inverse(_information(J, Jt, P, w), floor=jnp.finfo(M.dtype).tiny)
    return Sigma, P, matmul(matmul(J, H_inv[None]), Jt)


def _scaled_inverse(F):
    """``F^-1`` of the Fisher information ``F`` of ``theta``, scaled to a unit diagonal and
    ridged by ``INFORMATION_RIDGE``: components that the poses cannot tell apart (the
    flange's and the camera's translation in eye-in-hand) make ``F`` singular, and a
    combination ``u`` with ``sum_k u_k M_ik = 0`` then gets a large but bounded variance,
    which adds nothing to the covariances (rounding aside)."""
    dtype = F.dtype
    d = jnp.sqrt(jnp.maximum(jnp.diagonal(F), jnp.finfo(dtype).tiny))
    eye = jnp.eye(F.shape[-1], dtype=dtype)
    F_unit = F / d[:, None] / d[None, :] + INFORMATION_RIDGE * eye
    return ridged_inverse(F_unit, floor=INFORMATION_RIDGE) / d[:, None] / d[None, :]


def _linearisation(A, B, X, Z):
    """``(r, J, J^T)``: the unwhitened log loop errors ``(n, 6)`` at ``(X, Z)`` and their
    Jacobians ``(n, 6, 12)`` in ``(dx, dz)``."""
    n = A.shape[0]
    eye = jnp.broadcast_to(jnp.eye(6, dtype=A.dtype), (n, 6, 6))
    r, J = log_residuals_and_jacobian_at_start((A, B, X, Z, eye, jnp.ones(n, A.dtype)))
    return r, J, jnp.swapaxes(J, -1, -2)


def sensor_whitening(M, theta, floor):
    """``(W, Sigma)``: per-pose ``W_i`` with ``W_i^T W_i = Sigma_i^-1`` (the upper Cholesky
    factor of the inverse), ``(n, 6, 6)``, and the covariances ``Sigma_i``."""
    Sigma = covariances(M, theta, floor)
    P = _precisions(Sigma)
    W = jax.vmap(partial(upper_cholesky, floor=jnp.finfo(M.dtype).tiny))(
        0.5 * (P + jnp.swapaxes(P, -1, -2))
    )
    return W, Sigma
