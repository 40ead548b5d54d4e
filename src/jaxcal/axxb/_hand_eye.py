"""``hand_eye``: a closed-form start, a Levenberg--Marquardt refinement of ``A_k X = X B_k``
with estimated noise scales, its covariance and its verdict."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..calibration._calibrate import null_directions
from ..calibration._status import RESULTS
from ..calibration._verdict import (
    COORDINATE_SHARE,
    MAX_RELATIVE_TRANSLATION_STD,
    MAX_ROTATION_STD_DEG,
    _block_eigen,
)
from ..geometry._linalg import matmul, matvec, pairwise_sum
from ..geometry._se3 import se3_exp, se3_log
from ..linear._solution import translation_scale
from ..refinement._lm import levenberg_marquardt
from ..refinement._loop import loop_errors
from ..refinement._solve import tolerances
from ._linear import SINGLE_SOLVERS, prepare_motions
from ._motions import relative_motions
from ._station_model import group_maps, ml_scales, station_map, whitening

#: Rounds of the refinement: each re-estimates the two noise scales and refits ``X``.
ROUNDS = 3
#: The noise scales' floor, relative to the motions' RMS translation and to 1 rad, float64
#: and float32: whitened round-off stays far below the LM's tolerances, so noise-free data
#: stop after one step instead of shrinking the trust region on round-off.
SCALE_FLOOR = {"float64": 1e-7, "float32": 1e-3}
#: Most LM steps per round.
MAX_STEPS = 64
#: The tangent coordinates of ``X`` (``X_true = X exp(dx)``), in the order of the covariance.
HAND_EYE_TANGENT_NAMES = ("t_X.x", "t_X.y", "t_X.z", "R_X.x", "R_X.y", "R_X.z")


class HandEye(eqx.Module):
    """Result of :func:`hand_eye`; leading batch axes, if any, lead every field.

    ``X`` ``(4, 4)`` (eye-in-hand ``T_flange<-cam``). Fit: ``rotation_residuals_deg`` and
    ``translation_residuals`` ``(m,)``, the rotation angle and translation length of
    ``log((X B_k)^-1 A_k X)``; ``noise_std`` ``(2,)``, the estimated per-coordinate scales
    ``(s_t, s_r)`` of the stations' loop errors (input units, radians). Uncertainty:
    ``covariance`` ``(6, 6)`` over ``(rho_X, omega_X)`` with ``X_true = X exp(dx)``;
    ``rotation_std_deg`` and ``translation_std`` ``(3,)``, its marginal one-sigma errors
    (body-frame axes; components of ``t_X``); ``principal_std`` ``(2, 3)``, one-sigma errors
    along the principal axes of the translation (turned into the flange frame) and rotation
    blocks, largest first; ``poorly_determined_directions`` ``(6,)`` over
    :data:`HAND_EYE_TANGENT_NAMES`; ``unobservable`` ``(6,)``. ``information_eigenvalues``
    ``(6,)``: of the information in normalised units, over the largest, ascending.
    ``translation_scale``: the motions' RMS translation (the relative bound's unit).
    Solver: ``num_steps`` (all rounds), ``status`` (a :class:`jaxcal.RESULTS`), ``method``.
    """

    X: Float[Array, "*batch 4 4"]
    rotation_residuals_deg: Float[Array, "*batch m"]
    translation_residuals: Float[Array, "*batch m"]
    noise_std: Float[Array, "*batch 2"]
    covariance: Float[Array, "*batch 6 6"]
    rotation_std_deg: Float[Array, "*batch 3"]
    translation_std: Float[Array, "*batch 3"]
    principal_std: Float[Array, "*batch 2 3"]
    poorly_determined_directions: Bool[Array, "*batch 6"]
    unobservable: Bool[Array, "*batch 6"]
    information_eigenvalues: Float[Array, "*batch 6"]
    translation_scale: Float[Array, "*batch"]
    num_steps: Int[Array, "*batch"]
    status: RESULTS
    method: str = eqx.field(static=True)


def loop_log(X, A, B) -> Float[Array, "m 6"]:
    """``log((X B_k)^-1 A_k X)`` ``(rho, omega)``: zero where ``A_k X = X B_k``. Camera noise
    ``B_k exp(e)`` enters it as ``-e``, robot noise ``A_k exp(e)`` as ``Ad(X^-1) e``."""
    return se3_log(loop_errors(A, B, X, X))


def _whitened(y, args):
    X0, A, B, used, W = args
    e = loop_log(matmul(X0, se3_exp(y)), A, B) * used[:, None]
    return matvec(W, e.reshape(-1))


def initial_scales(e, w, floor) -> Float[Array, " 2"]:
    """``(s_t^2, s_r^2)`` to start :func:`ml_scales` from: the weighted mean square of the
    translation and rotation coordinates of the loop logs ``e`` ``(m, 6)``, at least
    ``floor^2``."""
    rss = jnp.stack([pairwise_sum(w * pairwise_sum(e[:, g : g + 3] ** 2)) for g in (0, 3)])
    return jnp.maximum(rss / jnp.maximum(3.0 * pairwise_sum(w), 1.0), floor**2)


def _refine_single(X, A, B, w, P, rounds: int):
    dtype = A.dtype
    s = translation_scale(A, B, w)
    floor = SCALE_FLOOR[jnp.dtype(dtype).name] * jnp.stack([s, jnp.ones((), dtype)])
    rtol, atol = tolerances(dtype)
    solver = levenberg_marquardt(rtol, atol)
    used = (w > 0).astype(dtype)

    def one_round(carry, _):
        X, theta, _ = carry
        args = (X, A, B, used, whitening(P, theta, w))
        sol = optx.least_squares(
            _whitened, solver, jnp.zeros(6, dtype), args, max_steps=MAX_STEPS, throw=False
        )
        X_new = matmul(X, se3_exp(sol.value))
        theta_new = ml_scales(loop_log(X_new, A, B), P, theta, w, floor)
        return (X_new, theta_new, RESULTS.promote(sol.result)), sol.stats["num_steps"]

    e0 = loop_log(X, A, B)
    theta0 = ml_scales(e0, P, initial_scales(e0, w, floor), w, floor)
    if rounds == 0:
        return X, theta0, jnp.zeros((), jnp.int32), RESULTS.successful, s
    (X, theta, result), steps = jax.lax.scan(
        one_round, (X, theta0, RESULTS.successful), None, rounds
    )
    return X, theta, jnp.sum(steps), result, s


def _statistics(X, A, B, w, W, s, r_bound, t_bound):
    dtype = A.dtype
    args = (X, A, B, (w > 0).astype(dtype), W)
    J = jax.jacfwd(_whitened)(jnp.zeros(6, dtype), args)  # (6m, 6)
    D = jnp.concatenate([jnp.full(3, s, dtype), jnp.ones(3, dtype)])
    Jn = J * D[None, :]
    lam, V, eig, unobservable, degenerate = null_directions(matmul(Jn.T, Jn))
    lam_max = jnp.maximum(lam[-1], jnp.finfo(dtype).tiny)
    cov = matmul(V / jnp.maximum(lam, 1e-12 * lam_max)[None, :], V.T) * D[:, None] * D[None, :]
    R = X[:3, :3]
    blocks = jnp.stack([matmul(matmul(R, cov[:3, :3]), R.T), cov[3:, 3:]])
    lam_b, axes = _block_eigen(blocks)
    principal = jnp.sqrt(lam_b) * jnp.asarray([[1.0], [180.0 / np.pi]], dtype)
    weak_axes = principal > jnp.stack([t_bound, r_bound])[:, None]
    weak = jnp.any((jnp.abs(axes) >= COORDINATE_SHARE) & weak_axes[..., None], axis=1)
    return cov, principal, weak.reshape(6), unobservable, eig, degenerate


def _hand_eye_single(start, motions, bounds, method: str, rounds: int, stations: int):
    A0, B0, w0 = start
    A, B, w, first, second = motions
    X0 = SINGLE_SOLVERS[method](A0, B0, w0)
    P = group_maps(station_map(B, first, second, stations), w)
    X, theta, steps, result, s = _refine_single(X0, A, B, w, P, rounds)
    t_bound = jnp.where(jnp.isnan(bounds[1]), bounds[2] * s, bounds[1])
    cov, principal, weak, unobservable, eig, degenerate = _statistics(
        X, A, B, w, whitening(P, theta, w), s, bounds[0], t_bound
    )
    e = loop_log(X, A, B)
    rot = jnp.degrees(jnp.sqrt(pairwise_sum(e[:, 3:] ** 2)))
    trans = jnp.sqrt(pairwise_sum(e[:, :3] ** 2))
    finite = jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(cov))
    poor = jnp.any(weak)
    status = RESULTS.where(poor & (result == RESULTS.successful), RESULTS.poorly_determined, result)
    status = RESULTS.where(degenerate, RESULTS.degenerate, status)
    status = RESULTS.where(finite, status, RESULTS.nonfinite)
    R = X[:3, :3]
    t_var = jnp.diagonal(matmul(matmul(R, cov[:3, :3]), R.T))
    r_var = jnp.diagonal(cov[3:, 3:])
    return HandEye(
        X=X,
        rotation_residuals_deg=rot,
        translation_residuals=trans,
        noise_std=jnp.sqrt(theta),
        covariance=cov,
        rotation_std_deg=jnp.degrees(jnp.sqrt(jnp.maximum(r_var, 0.0))),
        translation_std=jnp.sqrt(jnp.maximum(t_var, 0.0)),
        principal_std=principal,
        poorly_determined_directions=weak,
        unobservable=unobservable,
        information_eigenvalues=eig,
        translation_scale=s,
        num_steps=steps,
        status=status,
        method=method,
    )


@eqx.filter_jit
def _hand_eye_jitted(start, motions, bounds, method: str, rounds: int, stations: int) -> HandEye:
    batch = bounds.shape[:-1]

    def single(start_, motions_, bounds_):
        return _hand_eye_single(start_, motions_, bounds_, method, rounds, stations)

    if not batch:
        return single(start, motions, bounds)
    size = int(np.prod(batch))

    def flat(x):
        return x.reshape(size, *x.shape[len(batch) :])

    out = jax.vmap(single)(*jax.tree_util.tree_map(flat, (start, motions, bounds)))
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), out)


def hand_eye(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    method: str = "park_martin",
    *,
    pairing: str | None = None,
    weights: Float[ArrayLike, "..."] | None = None,
    refine: bool = True,
    max_rotation_std_deg: float | Float[ArrayLike, "..."] = MAX_ROTATION_STD_DEG,
    max_translation_std: float | Float[ArrayLike, "..."] | None = None,
    max_relative_translation_std: float | Float[ArrayLike, "..."] = MAX_RELATIVE_TRANSLATION_STD,
    check: bool = True,
) -> HandEye:
    """Solve the hand-eye equation ``A_k X = X B_k`` for ``X``, with its uncertainty.

    A closed-form start (`method`), then, with `refine`, :data:`ROUNDS` rounds of
    Levenberg--Marquardt (optimistix) on ``X exp(dx)`` minimising ``e^T Sigma^-1 e`` over the
    stacked loop logs ``e_k = log((X B_k)^-1 A_k X)`` (:func:`loop_log`, camera frame).
    ``Sigma`` models independent loop errors ``xi_s`` of the stations,
    ``A_s X = Z B_s exp(xi_s)``, ``xi_s ~ N(0, diag(s_t^2 I3, s_r^2 I3))``: the motion from
    station ``i`` to ``j`` has ``e = xi_i - Ad(B_ij^-1) xi_j``, so motions that share a
    station are correlated (:func:`jaxcal.axxb._station_model.station_map`); motions passed
    directly are independent. Each round refits ``X`` at fixed scales, then re-estimates
    ``(s_t^2, s_r^2)`` by maximum likelihood (:func:`ml_scales`). With a `pairing`, the start
    uses the pairing's motions and the refinement the chain of stations (consecutive motions
    for ``"consecutive"`` and ``"all"``, the keyframe chain for ``"keyframes"``). The
    covariance is the inverse Gauss--Newton information of the whitened problem at the
    optimum (docs/hand-eye.md).

    The status is ``degenerate`` when some direction of ``X`` is unobservable (rotations
    about one axis, fewer than two distinct axes: an information eigenvalue in normalised
    units below 1e-9 of the largest, as for ``calibrate``),
    ``poorly_determined`` when a principal one-sigma error of ``R_X`` exceeds
    `max_rotation_std_deg` or one of ``t_X`` exceeds the translation bound, else the LM's
    status (``successful`` when it converged).

    **Arguments:**

    - ``A``, ``B``: relative motions ``(..., m, 4, 4)`` with ``A_k X = X B_k``, ``m >= 2``
      (eye-in-hand ``A_k = T_flange_j<-flange_i``, ``B_k = T_cam_j<-cam_i``); or, with
      `pairing`, absolute pose pairs of ``A_i X = Z B_i`` (as for :func:`jaxcal.calibrate`),
      turned into motions by :func:`jaxcal.relative_motions`. Leading axes are a batch.
    - ``method``: the start, one of :data:`jaxcal.HAND_EYE_METHODS` (``"tsai_lenz"``,
      ``"park_martin"``, ``"daniilidis"``).
    - ``pairing``: ``None`` (``A``, ``B`` are motions) or a pairing of
      :func:`jaxcal.relative_motions`.
    - ``weights``: per-motion weights ``(..., m)`` (with `pairing`, only for
      ``"consecutive"``); weight 0 leaves a motion out.
    - ``refine``: refine the start (``False``: the closed-form ``X``, with the statistics
      evaluated there).
    - ``max_rotation_std_deg``: the rotation bound of the verdict, degrees.
    - ``max_translation_std``: the translation bound, input units; ``None``: relative.
    - ``max_relative_translation_std``: the translation bound as a fraction of the motions'
      RMS translation (``HandEye.translation_scale``).
    - ``check``: validate concrete input (``ValueError`` naming the bad motion or argument).

    **Returns:** a :class:`HandEye`. Jittable, vmappable and differentiable in ``A``, ``B``.
    """
    if method not in SINGLE_SOLVERS:
        raise ValueError(f"method must be one of {tuple(SINGLE_SOLVERS)}, got {method!r}")
    if pairing is None:
        A, B, w = prepare_motions(A, B, weights, check)
        m = A.shape[-3]
        index = jnp.broadcast_to(jnp.arange(m), w.shape)
        start = (A, B, w)
        motions = (A, B, w, index, jnp.full_like(index, -1))
        stations = m
    else:
        if weights is not None and pairing != "consecutive":
            raise ValueError(
                f"weights with pairing={pairing!r}: only pairing='consecutive' (one weight per "
                "motion) or motions passed directly (pairing=None) take weights"
            )
        given = relative_motions(A, B, pairing, check=check)
        start = prepare_motions(
            given.A, given.B, given.weights if weights is None else weights, check
        )
        chain = given if pairing != "all" else relative_motions(A, B, "consecutive", check=False)
        cA, cB, cw = prepare_motions(chain.A, chain.B, start[2] if chain is given else None, False)
        motions = (cA, cB, cw, chain.first, chain.second)
        stations = jnp.shape(A)[-3]
    dtype = start[0].dtype
    batch = start[0].shape[:-3]
    t_abs = jnp.nan if max_translation_std is None else max_translation_std
    bounds = jnp.stack(
        [
            jnp.broadcast_to(jnp.asarray(x, dtype), batch)
            for x in (max_rotation_std_deg, t_abs, max_relative_translation_std)
        ],
        axis=-1,
    )
    return _hand_eye_jitted(start, motions, bounds, method, ROUNDS if refine else 0, stations)
