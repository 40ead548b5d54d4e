"""Levenberg--Marquardt refinement of ``A_i X = Z B_i`` on SE(3) with optimistix.

Frame convention: iterates are ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` (right-multiplied
tangent increments ``(rho, omega)`` around the current centre ``X_c, Z_c``), so every iterate
is exactly a rigid transform; optimistix optimises the 12-vector ``(dx, dz)``.

The residual of pose ``i`` is written in the loop-error frame
``E_i = (Z B_i)^-1 A_i X``, which is the identity for a perfect fit. Because ``Z B_i`` is
rigid, ``||A_i X - Z B_i||_F = ||E_i - I||_F`` exactly, so

* ``weighting="paper"`` uses the 12 entries of the top of ``E_i - I`` and minimises the
  paper's ``E = sum_i ||A_i X - Z B_i||_F^2`` itself;
* ``weighting="given"`` and ``"auto"`` use the 6-vector ``r_i = log(E_i)`` whitened by a
  diagonal ``C``: ``diag(sigma_t^2 I, sigma_r^2 I)`` from given noise scales, or
  (``"auto"``) one scale per coordinate estimated from the residuals themselves,
  re-estimated for a few rounds, so that neither the unitless rotation part nor the metric
  translation part dominates.

To first order ``log(E_i) = Ad(X^-1) xi_A,i - xi_B,i`` for right-multiplied tangent noise
``xi`` on ``A_i`` and ``B_i``: its covariance is the same for every pose, but rotation noise
about a distant point (a PnP error seen from a camera 1 m away from the board) reaches the
translation part through the lever arm, which a diagonal model would count twice. The loop
error can be expressed in any of four frames (:data:`RESIDUAL_FRAMES`,
``E_f = G_i E_i G_i^-1``); by default the refinement runs in all four (vmapped) and keeps
the fit whose rotation misfit ``sum_i w_i ||R_E_i - I||_F^2`` (the same in every frame) is
smallest: in a frame where rotation noise is double-counted as translation the rotations
are pulled away from the data. On both real data sets the chosen frame is the board's, and
it keeps held-out rotation residuals at the level of Shah's rotation-only estimate.

The reported covariance is the Gauss--Newton ``H^-1`` of the whitened problem for
``"given"`` and ``"auto"``; for ``"paper"``, whose unweighted residuals have no noise model,
it is the sandwich ``H^-1 M H^-1`` with the pooled residual covariance in ``M``
(see :func:`linearised_statistics`). A full 6 x 6 covariance estimated from the residuals
was tried as the weighting and in the sandwich: with 20 poses its sampling noise made the
covariance over-confident (mean NEES 17-34 instead of 12), so it is not used.

Robust losses are iteratively reweighted: each round computes per-pose weights
``w_i = psi(u_i) / u_i`` from the whitened residual norm ``u_i`` (Huber or Cauchy).
"""

from functools import partial
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Float, Int

from ._se3 import se3_exp, se3_inverse, se3_log
from ._solution import prepare_pose_pairs, translation_scale

Weighting = Literal["auto", "given", "paper"]
Loss = Literal["squared", "huber", "cauchy"]

#: Default robust-loss thresholds on the whitened 6-D residual norm (``sqrt(chi^2_6)`` has
#: mean ~2.35; about 95% of inliers are below 3.5).
LOSS_SCALES = {"huber": 3.5, "cauchy": 3.0, "squared": 1.0}


class Refinement(eqx.Module):
    """Result of :func:`refine` (batch dimensions lead every field).

    ``X``, ``Z``: refined transforms. ``E``: the paper's unweighted
    ``sum_i ||A_i X - Z B_i||_F^2`` at them. ``objective``: the minimised weighted sum of
    squares. ``weights``: final robust weight of each pose (1 for the squared loss).
    ``residual_cov``: 6 x 6 covariance ``C`` of ``log(E_i)`` in ``(rho, omega)`` order, input
    length units. ``information``: ``J^T J`` of the whitened problem, 12 x 12 over
    ``(dx, dz)`` with translations in input units. ``num_steps``: LM steps over all rounds.
    ``result``: optimistix status of the last solve.
    """

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]
    E: Float[Array, "*batch"]
    objective: Float[Array, "*batch"]
    weights: Float[Array, "*batch n"]
    residual_cov: Float[Array, "*batch 6 6"]
    information: Float[Array, "*batch 12 12"]
    covariance: Float[Array, "*batch 12 12"]
    num_steps: Int[Array, "*batch"]
    result: optx.RESULTS


def _bcast(T, like):
    return jnp.broadcast_to(T[..., None, :, :], like.shape)


def loop_errors(A, B, X, Z):
    """``E_i = (Z B_i)^-1 A_i X`` for every pose."""
    return se3_inverse(_bcast(Z, B) @ B) @ A @ _bcast(X, A)


def _paper_residuals(E):
    eye = jnp.broadcast_to(jnp.eye(4, dtype=E.dtype)[:3], E[..., :3, :].shape)
    return (E[..., :3, :] - eye).reshape(*E.shape[:-2], 12)


def _whitener(C):
    """``W`` with ``W C W^T = I`` (inverse Cholesky factor), ``C`` 6 x 6 SPD."""
    L = jnp.linalg.cholesky(C)
    return jax.scipy.linalg.solve_triangular(L, jnp.eye(6, dtype=C.dtype), lower=True)


def _robust_weights(u, loss: Loss, c):
    if loss == "squared":
        return jnp.ones_like(u)
    if loss == "huber":
        return jnp.where(u > c, c / jnp.where(u > c, u, 1.0), 1.0)
    return 1.0 / (1.0 + (u / c) ** 2)


def _tolerances(dtype):
    # Tighter than this only adds LM steps rejected for round-off (y is already exact to
    # ~1e-8 rad and 1e-8 of the data scale, which leaves E exact to far below 1e-9 relative).
    return (1e-8, 1e-8) if dtype == jnp.float64 else (1e-4, 1e-5)


#: The four frames a loop error can be expressed in: ``E_f = G_i E_i G_i^-1`` with
#: ``E_i = (Z B_i)^-1 A_i X`` and ``G_i = I, X, Z B_i, B_i``. Rotation noise far from a frame's
#: origin reaches the translation part through a lever arm; in the frame where the noise
#: "lives" (e.g. the board frame for PnP noise) rotation and translation noise decouple.
RESIDUAL_FRAMES = ("X.source", "X.target", "Z.target", "Z.source")


def _adjoint_apply(G, r):
    """``Ad(G) r`` for tangent ``r = (rho, omega)``: ``(R rho + t x R omega, R omega)``."""
    R, t = G[..., :3, :3], G[..., :3, 3]
    Rw = jnp.einsum("...ij,...j->...i", R, r[..., 3:])
    Rr = jnp.einsum("...ij,...j->...i", R, r[..., :3])
    return jnp.concatenate([Rr + jnp.cross(t, Rw), Rw], axis=-1)


def frame_residuals(A, B, X, Z, frame):
    """``log`` of the loop errors in the frame selected by the one-hot ``frame`` (4,).

    ``log(G E G^-1) = Ad(G) log(E)``; the selection is a one-hot combination of the four
    candidate ``G_i`` (exact: the others are multiplied by 0), so it can be traced.
    """
    r = se3_log(loop_errors(A, B, X, Z))
    eye = jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), A.shape)
    G = frame[0] * eye + frame[1] * _bcast(X, A) + frame[2] * (_bcast(Z, B) @ B) + frame[3] * B
    return _adjoint_apply(G, r)


def _residuals(y, args, paper: bool):
    """Whitened, weighted residuals at ``X = Xc exp(y[:6])``, ``Z = Zc exp(y[6:])``.

    ``W`` is the 6 x 6 whitening matrix of the loop error's log in the chosen ``frame``, or
    for ``paper`` a (12,) weight vector for the entries of ``E_i - I`` (1 for rotation, the
    data scale for translation entries, so that the objective is ``E`` in input units
    although the data are normalised).
    """
    A, B, Xc, Zc, W, sqrt_w, frame = args
    X, Z = Xc @ se3_exp(y[:6]), Zc @ se3_exp(y[6:])
    if paper:
        r = _paper_residuals(loop_errors(A, B, X, Z)) * W[None, :]
    else:
        r = frame_residuals(A, B, X, Z, frame) @ W.T
    return r * sqrt_w[:, None]


def _solve_round(A, B, Xc, Zc, W, sqrt_w, frame, paper: bool, max_steps: int):
    """One LM solve around ``(Xc, Zc)`` with fixed whitening ``W`` and pose weights."""
    residuals = partial(_residuals, paper=paper)

    rtol, atol = _tolerances(A.dtype)
    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=lx.Normal(lx.Cholesky())
    )
    y0 = jnp.zeros(12, A.dtype)
    sol = optx.least_squares(
        residuals,
        solver,
        y0,
        args=(A, B, Xc, Zc, W, sqrt_w, frame),
        max_steps=max_steps,
        throw=False,
    )
    y = sol.value
    return Xc @ se3_exp(y[:6]), Zc @ se3_exp(y[6:]), sol.stats["num_steps"], sol.result


def _pooled_cov(r, w, floor):
    """``diag(sigma_1^2, ..., sigma_6^2)`` of the weighted residuals ``r`` (n, 6).

    One scale per coordinate of the loop error (in the frame of ``(Z B_i)^-1 A_i X``, for an
    eye-in-hand set-up the camera frame, where a camera's depth noise is one axis). The full
    6 x 6 covariance is not estimated: with 20 poses its sampling noise, fed back as the
    weighting, made the reported covariance over-confident. The 12 parameters take 2 of the
    n residual degrees of freedom of each coordinate.
    """
    dof = jnp.maximum(jnp.sum(w) - 2.0, 1.0)
    diag = jnp.einsum("n,ni->i", w, r**2) / dof
    return jnp.diag(diag + 1e-9 * jnp.sum(diag) / 6.0 + floor)


def _refine_single(
    A,
    B,
    X0,
    Z0,
    sigmas,
    *,
    weighting: Weighting,
    loss: Loss,
    loss_scale: float,
    rounds: int,
    max_steps: int,
    residual_frame: str,
):
    dtype = A.dtype
    s = translation_scale(A, B)
    An, Bn = A.at[:, :3, 3].divide(s), B.at[:, :3, 3].divide(s)
    X0n, Z0n = X0.at[:3, 3].divide(s), Z0.at[:3, 3].divide(s)
    n = A.shape[0]
    paper = weighting == "paper"
    floor = 1e-30 if dtype == jnp.float64 else 1e-20
    if weighting == "given":
        sig_t, sig_r = sigmas[0] / s, sigmas[1]
        C0 = jnp.diag(jnp.concatenate([jnp.full(3, sig_t**2), jnp.full(3, sig_r**2)]))
    else:
        C0 = jnp.eye(6, dtype=dtype)
    adaptive = weighting == "auto" or loss != "squared"
    # Entries of the top 3 x 4 of E_i - I, row-major: translations are entries 3, 7, 11.
    paper_weights = jnp.where(jnp.arange(12) % 4 == 3, s, 1.0).astype(dtype)

    def whitening(C):
        return paper_weights if paper else _whitener(C)

    def reweight(X, Z, w, C, frame):
        """New (whitening covariance, pose weights) from the residuals at ``(X, Z)``."""
        if paper:
            if loss == "squared":
                return C, w
            e = _paper_residuals(loop_errors(An, Bn, X, Z)) * paper_weights[None, :]
            sigma2 = jnp.sum(w[:, None] * e**2) / jnp.maximum(jnp.sum(w) * 12.0 - 12.0, 1.0)
            u = jnp.sqrt(jnp.sum(e**2, axis=-1) / (sigma2 + floor) / 2.0 + floor)
            return C, _robust_weights(u, loss, loss_scale)
        r = frame_residuals(An, Bn, X, Z, frame)
        if weighting == "auto":
            C = _pooled_cov(r, w, floor)
        u = jnp.sqrt(jnp.sum((r @ _whitener(C).T) ** 2, axis=-1) + floor)
        return C, _robust_weights(u, loss, loss_scale)

    # Fixed weights still get two rounds: the restart (fresh trust region, re-centred chart)
    # takes the final Gauss-Newton steps that round-off-driven step rejections stall on.
    n_rounds = (rounds if adaptive else 2) if max_steps > 0 else 0

    def run(frame):
        def one_round(carry, _):
            X, Z, w, C, steps = carry
            if adaptive:
                C, w = reweight(X, Z, w, C, frame)
            X, Z, num, result = _solve_round(
                An, Bn, X, Z, whitening(C), jnp.sqrt(w), frame, paper, max_steps
            )
            return (X, Z, w, C, steps + num), result

        init = (X0n, Z0n, jnp.ones(n, dtype), C0, jnp.zeros((), jnp.int32))
        if n_rounds == 0:  # no refinement: statistics at the initial estimate
            ok = optx.RESULTS.successful
            return init, optx.RESULTS.where(jnp.asarray(True), ok, ok)
        carry, results = jax.lax.scan(one_round, init, None, length=n_rounds)
        return carry, jax.tree_util.tree_map(lambda x: x[-1], results)

    if residual_frame != "auto" or paper:
        index = 0 if paper else RESIDUAL_FRAMES.index(residual_frame)
        frame = jax.nn.one_hot(index, 4, dtype=dtype)
        (X, Z, w, C, steps), result = run(frame)
    else:
        # Refine in all four frames (vmapped) and keep the fit whose rotations agree best
        # (the rotation residual is the same in every frame): a frame in which rotation
        # noise is double-counted as translation pulls the rotations away from it.
        frames = jnp.eye(4, dtype=dtype)
        (Xs, Zs, ws, Cs, stepss), results = jax.vmap(run)(frames)
        rot_entries = jnp.asarray([0, 1, 2, 4, 5, 6, 8, 9, 10])

        def rotation_misfit(X, Z, w):
            e = _paper_residuals(loop_errors(An, Bn, X, Z))[:, rot_entries]
            return jnp.sum(w[:, None] * e**2)

        k = jnp.argmin(jax.vmap(rotation_misfit)(Xs, Zs, ws))
        frame = frames[k]
        X, Z, w, C = Xs[k], Zs[k], ws[k], Cs[k]
        steps = jnp.sum(stepss)
        result = jax.tree_util.tree_map(lambda x: x[k], results)
    # Noise covariance, information and covariance at the optimum (normalised units).
    r = frame_residuals(An, Bn, X, Z, frame)
    if weighting == "auto":
        C = _pooled_cov(r, w, floor)
    stats = linearised_statistics(
        An, Bn, X, Z, whitening(C), w, frame, paper, model_is_exact=not paper
    )
    info, cov, objective = stats
    # Back to input length units: tangent order (rho_X, omega_X, rho_Z, omega_Z).
    Ds = jnp.concatenate([jnp.full(3, s), jnp.ones(3, dtype)])
    D = jnp.concatenate([Ds, Ds])
    info_user = info / D[:, None] / D[None, :]
    cov_user = cov * D[:, None] * D[None, :]
    C_user = C * Ds[:, None] * Ds[None, :]
    Xu, Zu = X.at[:3, 3].multiply(s), Z.at[:3, 3].multiply(s)
    D_loop = A @ _bcast(Xu, A) - _bcast(Zu, B) @ B
    E = jnp.sum(D_loop * D_loop)
    return Xu, Zu, E, objective, w, C_user, info_user, cov_user, steps, result


def linearised_statistics(A, B, X, Z, W, w, frame, paper: bool, model_is_exact: bool):
    """``(H, Cov, objective)`` of the whitened, weighted problem linearised at ``(X, Z)``.

    ``H = sum_i J_i^T J_i`` over the per-pose residual Jacobians with respect to the
    right-multiplied tangent ``(dx, dz)``. ``Cov = H^-1 M H^-1`` with
    ``M = sum_i J_i^T S J_i`` (the sandwich form), where ``S`` is the pooled covariance of the
    residuals at the optimum, or the identity when the residual model is given
    (``model_is_exact``), in which case ``Cov = H^-1``. Directions with an eigenvalue of ``H``
    below ``1e-12`` of the largest are given a huge variance (they are unobservable).
    """
    dtype = A.dtype
    args = (A, B, X, Z, W, jnp.sqrt(w), frame)
    y0 = jnp.zeros(12, dtype)
    resid = _residuals(y0, args, paper)  # (n, k)
    J = jax.jacfwd(lambda y: _residuals(y, args, paper))(y0)  # (n, k, 12)
    H = jnp.einsum("nki,nkj->ij", J, J)
    if model_is_exact:
        M = H
    else:
        k = resid.shape[-1]
        S = jnp.einsum("ni,nj->ij", resid, resid) / jnp.maximum(resid.shape[0] - 12.0 / k, 1.0)
        M = jnp.einsum("nki,kl,nlj->ij", J, S, J)
    lam, V = jnp.linalg.eigh(0.5 * (H + H.T))
    lam_max = jnp.max(lam)
    ok = lam > 1e-12 * lam_max
    inv_lam = jnp.where(
        ok, 1.0 / jnp.where(ok, lam, 1.0), 1e12 / jnp.where(lam_max > 0, lam_max, 1.0)
    )
    H_inv = (V * inv_lam[None, :]) @ V.T
    cov = H_inv @ M @ H_inv
    return H, 0.5 * (cov + cov.T), jnp.sum(resid**2)


def refine(
    A: Float[Array, "*batch n 4 4"],
    B: Float[Array, "*batch n 4 4"],
    X0: Float[Array, "*batch 4 4"],
    Z0: Float[Array, "*batch 4 4"],
    *,
    weighting: Weighting = "auto",
    rotation_sigma: float | None = None,
    translation_sigma: float | None = None,
    loss: Loss = "squared",
    loss_scale: float | None = None,
    rounds: int = 4,
    max_steps: int = 100,
    residual_frame: str = "auto",
    check: bool = True,
) -> Refinement:
    """Refine ``(X0, Z0)`` by Levenberg--Marquardt on SE(3) (see the module docstring).

    ``weighting``: ``"paper"`` minimises the unweighted ``E = sum_i ||A_i X - Z B_i||_F^2``;
    ``"given"`` whitens ``log((Z B_i)^-1 A_i X)`` by ``rotation_sigma`` (radians) and
    ``translation_sigma`` (input length units); ``"auto"`` (default) estimates the 6 x 6
    residual covariance from the residuals, ``rounds`` times. ``loss``: ``"squared"``,
    ``"huber"`` or ``"cauchy"`` (iteratively reweighted per pose, threshold ``loss_scale``
    on the whitened residual norm). ``residual_frame``: where the loop error is expressed
    (:data:`RESIDUAL_FRAMES`; default ``"auto"``: refine in all four, vmapped, and keep the
    fit with the smallest rotation misfit, which is the same quantity in every frame).
    Runs under ``jit``/``vmap``; differentiable (optimistix's implicit adjoint) with respect
    to ``A``, ``B``, ``X0``, ``Z0``.
    """
    A, B = prepare_pose_pairs(A, B, check)
    X0 = jnp.asarray(X0, A.dtype)
    Z0 = jnp.asarray(Z0, A.dtype)
    if weighting not in ("auto", "given", "paper"):
        raise ValueError(f"weighting must be 'auto', 'given' or 'paper', got {weighting!r}")
    if residual_frame != "auto" and residual_frame not in RESIDUAL_FRAMES:
        raise ValueError(
            f"residual_frame must be 'auto' or one of {RESIDUAL_FRAMES}, got {residual_frame!r}"
        )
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
    c = LOSS_SCALES[loss] if loss_scale is None else float(loss_scale)

    def single(A, B, X0, Z0):
        return _refine_single(
            A,
            B,
            X0,
            Z0,
            sigmas,
            weighting=weighting,
            loss=loss,
            loss_scale=c,
            rounds=rounds,
            max_steps=max_steps,
            residual_frame=residual_frame,
        )

    batch = A.shape[:-3]
    X0 = jnp.broadcast_to(X0, (*batch, 4, 4))
    Z0 = jnp.broadcast_to(Z0, (*batch, 4, 4))
    fn = single
    for _ in batch:
        fn = jax.vmap(fn)
    out = fn(A, B, X0, Z0)
    return Refinement(*out)
