"""A noise model of the two sensors: robot pose noise in the flange frame, camera pose noise in
the camera frame, propagated to each pose's loop-error covariance, and its variances estimated
by restricted maximum likelihood.

Noise ``xi`` in the coordinates of one of the four frames of :data:`NOISE_FRAMES` moves the
loop error ``log(E_i)``, ``E_i = (Z B_i)^-1 A_i X``, by ``-/+ Ad(G_i^-1) xi`` to first order,
``G_i`` = ``I``, ``X``, ``Z B_i``, ``B_i`` (:func:`._loop.frame_pose`). ``A_i`` maps
``X.target`` to ``Z.target`` and ``B_i`` maps ``X.source`` to ``Z.source``, so the robot's
flange is one frame of one pose and the camera one frame of the other; the camera pose's
other frame is the board. A set-up names the camera's and the flange's frames
(:data:`SETUP_FRAMES`: eye-in-hand with ``A_i = T_base<-flange``, ``B_i = T_board<-cam``
has the camera at ``X.source``, the flange at ``X.target`` and the board at ``Z.source``;
OpenCV's ``A_i = T_cam<-board``, ``B_i = T_flange<-base`` has them at ``Z.target``,
``Z.source`` and ``X.target``). With independent isotropic rotation and translation noise
per sensor (the camera's translation along its optical axis ``z`` with a scale of its own)
and a rotation in the board frame, the loop error of pose ``i`` has the covariance

    Sigma_i = sum_k theta_k M_ik,

``theta = (s_rr^2, s_rt^2, s_cr^2, s_cxy^2, s_cz^2, s_br^2)`` (robot rotation and translation,
camera rotation, camera lateral and depth translation, board rotation: :data:`SENSOR_SCALES`)
and ``M_ik = Ad(G_ik^-1) D_k Ad(G_ik^-1)^T`` with ``D_k`` the diagonal selector of the
coordinates (order ``(rho, omega)``) that ``theta_k`` scales, in the frame of its sensor.
See docs/design-refinement.md, "Sensor noise model".
"""

from functools import partial

import jax
import jax.numpy as jnp

from ..geometry._linalg import matmul, matvec, pairwise_sum, ridged_inverse, upper_cholesky
from ..geometry._se3 import se3_inverse
from ._loop import adjoint, frame_pose, log_residuals_and_jacobian_at_start
from ._noise import NOISE_FRAMES

#: Named set-ups of :func:`jaxcal.pose_pairs` (see the module docstring).
SETUPS = ("eye-in-hand", "eye-to-hand")

#: The frames (:data:`NOISE_FRAMES` names) of the camera and of the robot's flange in the
#: pairs of each named set-up: eye-to-hand's ``A_i = T_flange<-base`` has the flange at
#: ``Z.target``.
SETUP_FRAMES = {"eye-in-hand": ("X.source", "X.target"), "eye-to-hand": ("X.source", "Z.target")}

#: The two frames of each pose, as :data:`NOISE_FRAMES` indices: ``A_i`` (``X.target``,
#: ``Z.target``) and ``B_i`` (``X.source``, ``Z.source``).
_POSE_FRAMES = ((1, 2), (0, 3))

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


def sensor_frames(setup) -> tuple[int, int, int]:
    """The :data:`NOISE_FRAMES` indices ``(camera, flange, board)`` of a set-up.

    **Arguments:** `setup`: a name of :data:`SETUPS`, or a pair ``(camera frame, flange
    frame)`` of :data:`NOISE_FRAMES` names, frames of different poses.

    **Returns:** three ints; the board is the camera pose's other frame.
    **Raises:** ``ValueError`` naming what is wrong.
    """
    if isinstance(setup, str) and setup in SETUP_FRAMES:
        setup = SETUP_FRAMES[setup]
    if (
        isinstance(setup, str)
        or not isinstance(setup, tuple | list)
        or len(setup) != 2
        or any(f not in NOISE_FRAMES for f in setup)
    ):
        raise ValueError(
            f"setup must be one of {SETUPS} or a pair (camera frame, flange frame) of "
            f"{NOISE_FRAMES}, got {setup!r}"
        )
    camera, flange = (NOISE_FRAMES.index(f) for f in setup)
    pose = next(frames for frames in _POSE_FRAMES if camera in frames)
    if flange in pose:
        raise ValueError(
            f"setup={tuple(setup)!r}: the camera and the flange must be frames of different "
            "poses (A_i's frames are X.target and Z.target, B_i's X.source and Z.source)"
        )
    board = pose[1] if pose[0] == camera else pose[0]
    return camera, flange, board


def sensor_components(A, B, X, Z, frames: tuple[int, int, int]):
    """``M``: ``(n, 6, 6, 6)``, the loop-error covariance of pose ``i`` per unit of each
    ``theta_k`` (module docstring) at ``(X, Z)``; `frames`: :func:`sensor_frames`."""
    D = jnp.asarray(_SELECTORS, A.dtype)  # (6, 6)

    def conjugated(index, selectors):  # Ad(G_i^-1) D_k Ad(G_i^-1)^T, (n, k, 6, 6)
        Ad = adjoint(se3_inverse(frame_pose(A, B, X, Z, index)))
        return matmul(Ad[:, None] * selectors[None, :, None, :], jnp.swapaxes(Ad, -1, -2)[:, None])

    camera, flange, board = frames
    blocks = [conjugated(flange, D[:2]), conjugated(camera, D[2:5]), conjugated(board, D[5:])]
    return jnp.concatenate(blocks, axis=1)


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
