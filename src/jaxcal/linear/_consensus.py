"""Consensus start: linear fits on random pose subsets, least-quantile scored, refit on inliers."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ..geometry._linalg import matmul, matvec, pairwise_sum
from ..geometry._so3 import safe_norm, so3_log
from ..geometry._validate import drop_unused_poses, is_traced
from ._dual_quaternion import _dual_quaternion_single
from ._kronecker import check_robot_translations, kronecker_single
from ._shah import _shah_single
from ._solution import prepare_pose_pairs, translation_scale
from ._zhuang import _zhuang_single

#: The single-problem solvers ``(A, B, w) -> (X, Z)`` behind :data:`jaxcal.LINEAR_METHODS`.
_SOLVERS = {
    "dual_quaternion": _dual_quaternion_single,
    "kronecker": kronecker_single,
    "zhuang": _zhuang_single,
    "shah": _shah_single,
}

#: Default number of random subsets (hypotheses) per problem.
DEFAULT_SUBSETS = 128
#: Default quantile of the per-pose residuals that scores a hypothesis.
DEFAULT_QUANTILE = 0.4
#: A pose is an inlier if its squared normalised residual is below the chi-square quantile
#: of 6 degrees of freedom at this level (see :func:`consensus`).
INLIER_LEVEL = 0.9999
#: Refits on the inliers after the best hypothesis (each re-estimates scales and inliers).
REFITS = 3
#: A subset is degenerate if its rotation spread is below this fraction of the median
#: spread of all subsets drawn for the problem.
DEGENERATE_FRACTION = 0.05
#: Scales are at least this multiple of the dtype's epsilon (radians, and times the
#: translation scale for lengths): zero-noise data stays finite.
SCALE_FLOOR = 1e3
#: Score added to degenerate subsets: above any non-degenerate score.
_DEGENERATE_PENALTY = 1e3


def _chi2_cdf(x: float, dof: int) -> float:
    """The chi-square CDF for 3 or 6 degrees of freedom (closed forms)."""
    if dof == 3:
        return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
    return 1.0 - math.exp(-x / 2) * (1.0 + x / 2 + x * x / 8)


def _chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution (3 or 6 dof), by bisection."""
    lo, hi = 0.0, 200.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _chi2_cdf(mid, dof) < p else (lo, mid)
    return 0.5 * (lo + hi)


class Consensus(eqx.Module):
    """The result of :func:`consensus`; unpacks as ``X, Z = result``.

    Fields (batch axes first): ``X``, ``Z`` (4 x 4); ``inliers`` (bool per pose: the poses
    of the final refit); ``rotation_residuals`` (radians) and ``translation_residuals``
    (input length unit) of every pose under ``X``, ``Z``; ``normalized_residuals``
    (unitless, ``sqrt((r / s_r)^2 + (d / s_t)^2)``); ``rotation_scale`` (radians) and
    ``translation_scale`` (length), the per-component noise scales estimated from the
    inliers; ``score``, the best hypothesis's score (log of its residual quantiles).
    """

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]
    inliers: Bool[Array, "*batch n"]
    rotation_residuals: Float[Array, "*batch n"]
    translation_residuals: Float[Array, "*batch n"]
    normalized_residuals: Float[Array, "*batch n"]
    rotation_scale: Float[Array, "*batch"]
    translation_scale: Float[Array, "*batch"]
    score: Float[Array, "*batch"]

    def __iter__(self):
        yield self.X
        yield self.Z


def _loop_residuals(A, B, X, Z):
    """Rotation angle (rad) and translation length of ``A_i X`` against ``Z B_i`` per pose
    (both ``T_a<-d``; translations compared in frame ``a``). The angle comes from the chord,
    ``|R_1 - R_2|_F = 2 sqrt(2) sin(theta / 2)``: accurate at 0, no log needed."""
    RA, tA, RB, tB = A[..., :3, :3], A[..., :3, 3], B[..., :3, :3], B[..., :3, 3]
    RX, tX, RZ, tZ = X[..., None, :3, :3], X[..., None, :3, 3], Z[..., None, :3, :3], Z[..., :3, 3]
    diff = matmul(RA, RX) - matmul(RZ, RB)
    chord = safe_norm(diff.reshape(*diff.shape[:-2], 9))
    angle = 2.0 * jnp.arcsin(jnp.minimum(chord / (2.0 * math.sqrt(2.0)), 1.0))
    d = matvec(RA, tX) + tA - matvec(RZ, tB) - tZ[..., None, :]
    return angle, safe_norm(d)


def _order_statistic(x, valid, p):
    """The ``ceil(p m)``-th smallest of the entries of ``x`` (last axis) where ``valid``
    (``m`` of them); 0 where there are none."""
    m = jnp.sum(valid, axis=-1).astype(x.dtype)
    k = jnp.clip(jnp.ceil(p * m).astype(jnp.int32) - 1, 0, x.shape[-1] - 1)
    s = jnp.sort(jnp.where(valid, x, jnp.inf), axis=-1)
    q = jnp.take_along_axis(s, k[..., None], axis=-1)[..., 0]
    return jnp.where(m > 0, q, jnp.zeros_like(q))


def _draw_subsets(key, w, subsets, size):
    """``(subsets, size)`` pose indices: each row a uniform random subset of the poses of
    positive weight (the ``size`` largest of i.i.d. uniforms; weight-0 poses get -1)."""
    u = jax.random.uniform(key, (subsets, w.shape[0]), w.dtype)
    return jax.lax.top_k(jnp.where(w > 0, u, -1.0), size)[1]


def _rotation_spread(R):
    """Largest ``|w_j x w_l|`` (rad^2) over pairs of ``w_j = log(R_0^T R_j)``, ``j >= 1``:
    zero when the relative rotations of a subset are tiny or share one axis."""
    rel = so3_log(matmul(jnp.swapaxes(R[:, :1], -1, -2), R[:, 1:]))  # (S, k - 1, 3)
    k = rel.shape[1]
    pairs = [(j, l) for j in range(k) for l in range(j + 1, k)]
    a = rel[:, [j for j, _ in pairs]]
    b = rel[:, [l for _, l in pairs]]
    return jnp.max(safe_norm(jnp.cross(a, b)), axis=-1)


def _flags(r, d, s_r, s_t, valid, kappa2):
    """Inliers ``e_i^2 <= kappa2`` among ``valid`` and ``e_i = |(r_i / s_r, d_i / s_t)|``."""
    e = jnp.sqrt((r / s_r) ** 2 + (d / s_t) ** 2)
    return valid & (e * e <= kappa2), e


def _consensus_single(A, B, w, key, subsets, size, method, quantile):
    """:func:`consensus` of one problem ``(n, 4, 4), (n, 4, 4), (n,)`` (weight-0 poses finite)."""
    solver, dt = _SOLVERS[method], A.dtype
    valid = w > 0
    eps = jnp.finfo(dt).eps
    floor_r = SCALE_FLOOR * eps
    floor_t = SCALE_FLOOR * eps * translation_scale(A, B, w)
    kappa2 = _chi2_quantile(INLIER_LEVEL, 6)

    idx = _draw_subsets(key, w, subsets, size)
    X_h, Z_h = jax.vmap(solver)(A[idx], B[idx], w[idx])
    r, d = _loop_residuals(A[None], B[None], X_h, Z_h)  # (S, n)
    q_r = _order_statistic(r, valid[None], quantile)
    q_t = _order_statistic(d, valid[None], quantile)
    score = jnp.log(q_r + floor_r) + jnp.log(q_t + floor_t)
    spread = _rotation_spread(A[idx][:, :, :3, :3])
    degenerate = spread < DEGENERATE_FRACTION * jnp.median(spread)
    score = jnp.where(degenerate, score + _DEGENERATE_PENALTY, score)
    score = jnp.where(jnp.isfinite(score), score, jnp.finfo(dt).max)
    best = jnp.argmin(score)

    c_p = math.sqrt(_chi2_quantile(quantile, 3))
    s_r = jnp.maximum(q_r[best] / c_p, floor_r)
    s_t = jnp.maximum(q_t[best] / c_p, floor_t)
    inliers, _ = _flags(r[best], d[best], s_r, s_t, valid, kappa2)
    c_half = math.sqrt(_chi2_quantile(0.5, 3))

    def refit(_, carry):
        inliers = carry[0]
        w_in = jnp.where(inliers, w, jnp.zeros_like(w))
        X, Z = solver(*drop_unused_poses(A, B, w_in), w_in)
        r, d = _loop_residuals(A, B, X, Z)
        m = pairwise_sum(inliers.astype(dt))
        shrink = jnp.sqrt(m / jnp.maximum(m - 2.0, 1.0))
        s_r = jnp.maximum(shrink * _order_statistic(r, inliers, 0.5) / c_half, floor_r)
        s_t = jnp.maximum(shrink * _order_statistic(d, inliers, 0.5) / c_half, floor_t)
        new, e = _flags(r, d, s_r, s_t, valid, kappa2)
        return new, Consensus(X, Z, inliers, r, d, e, s_r, s_t, score[best])

    eye = jnp.eye(4, dtype=dt)
    zeros = jnp.zeros_like(w)
    start = Consensus(eye, eye, inliers, zeros, zeros, zeros, s_r, s_t, score[best])
    return jax.lax.fori_loop(0, REFITS, refit, (inliers, start))[1]


def consensus(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    *,
    subsets: int = DEFAULT_SUBSETS,
    subset_size: int = 3,
    method: str = "kronecker",
    quantile: float = DEFAULT_QUANTILE,
    key=None,
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
) -> Consensus:
    """A high-breakdown start for ``A_i X = Z B_i``: the best of many linear fits to random
    pose subsets, refit on its inliers.

    ``subsets`` subsets of ``subset_size`` poses are drawn uniformly (without replacement
    within a subset) from the poses of positive weight, and ``method`` solves each (one
    batched call). A hypothesis ``(X, Z)`` gives every pose the loop residuals
    ``r_i = angle(R_A_i R_X, R_Z R_B_i)`` (radians) and
    ``d_i = |R_A_i t_X + t_A_i - R_Z t_B_i - t_Z|`` (length, frame ``a``), and the score

        ``log(q_r + f_r) + log(q_t + f_t)``,

    ``q_r``, ``q_t`` the ``quantile`` order statistics of the ``r_i`` and the ``d_i`` over
    all poses of positive weight, ``f`` tiny floors (:data:`SCALE_FLOOR` times epsilon,
    times the RMS translation for ``f_t``). It is the profiled Gaussian likelihood with
    unknown rotation and translation scales, ``3n (log s_r + log s_t)``, with the scales
    replaced by robust quantiles: changing the length unit adds a constant, so the choice
    does not depend on units. Subsets whose relative robot rotations ``w_j =
    log(R_A_0^T R_A_j)`` are tiny or share an axis (``max |w_j x w_l|`` below
    :data:`DEGENERATE_FRACTION` of the median over all subsets) are penalised in the score.

    The best hypothesis's scales ``s = q / sqrt(chi2_3^-1(quantile))`` mark as inliers the
    poses with ``(r_i / s_r)^2 + (d_i / s_t)^2 <= chi2_6^-1(`` :data:`INLIER_LEVEL` ``)``;
    then :data:`REFITS` times ``method`` is refit on the inliers, the scales re-estimated
    from the inliers' medians (``median / sqrt(chi2_3^-1(1/2))``, times
    ``sqrt(m / (m - 2))`` for the 12 parameters fit to the ``6 m`` residuals of ``m``
    inliers) and the inliers re-marked; the last refit's inliers are returned.

    Everything is ``jit``- and ``vmap``-able: the subsets come from ``key``, a fixed key by
    default, so results are deterministic, and the same key serves every problem of a batch.

    **Arguments:**

    - ``A``, ``B``: the pose pairs ``(..., n, 4, 4)``, ``n >= subset_size``; leading axes are a
      batch of independent problems. ``A_i = T_a<-b_i`` and ``B_i = T_c<-d_i`` for the
      unknowns ``X = T_b<-d`` and ``Z = T_a<-c`` (eye-in-hand: ``A_i = T_base<-flange_i``,
      ``B_i = T_board<-cam_i``; see :func:`jaxcal.pose_pairs`).
    - ``subsets``: how many subsets (hypotheses) per problem (static).
    - ``subset_size``: poses per subset, at least 3 (static).
    - ``method``: the linear solver, a key of :data:`jaxcal.LINEAR_METHODS` (static).
    - ``quantile``: the order statistic of the score, in ``(0, 1]``: the score ignores up
      to a fraction ``1 - quantile`` of gross outliers (static).
    - ``key``: a JAX PRNG key for the subsets (default ``jax.random.key(0)``).
    - ``weights``: optional per-pose weights ``(..., n)``; poses of weight 0 are never drawn,
      never counted and never inliers (their residuals are those of their data).
    - ``check``: validate concrete inputs, raising ``ValueError`` naming the problem.

    **Returns:** a :class:`Consensus` (unpacks as ``X, Z``): ``X``, ``Z``, ``inliers``,
    ``rotation_residuals``, ``translation_residuals``, ``normalized_residuals``,
    ``rotation_scale``, ``translation_scale``, ``score``.
    """
    if method not in _SOLVERS:
        raise ValueError(f"consensus: method must be one of {sorted(_SOLVERS)}, got {method!r}")
    if not isinstance(subset_size, int) or subset_size < 3:
        raise ValueError(f"consensus: subset_size must be an integer >= 3, got {subset_size!r}")
    if not isinstance(subsets, int) or subsets < 1:
        raise ValueError(f"consensus: subsets must be a positive integer, got {subsets!r}")
    if not 0.0 < float(quantile) <= 1.0:
        raise ValueError(f"consensus: quantile must be in (0, 1], got {quantile!r}")
    A, B, w = prepare_pose_pairs(A, B, check, weights)
    n = A.shape[-3]
    if n < subset_size:
        raise ValueError(
            f"consensus: {n} pose pairs are fewer than subset_size = {subset_size}; "
            "pass more poses or a smaller subset_size"
        )
    if check and not is_traced(w):
        positive = np.asarray(w > 0).sum(axis=-1)
        if (positive < subset_size).any():
            raise ValueError(
                f"consensus: only {int(positive.min())} poses have a positive weight, fewer "
                f"than subset_size = {subset_size}"
            )
    if check and method == "kronecker":
        check_robot_translations(A, B, w)
    key = jax.random.key(0) if key is None else key
    return _consensus_jitted(A, B, w, key, subsets, subset_size, method, float(quantile))


def consensus_single(A, B, w) -> Consensus:
    """:func:`consensus` of one validated problem (poses of weight 0 already replaced by
    identities) with the default options: the start of :func:`jaxcal.calibrate`'s robust
    losses."""
    key = jax.random.key(0)
    return _consensus_single(A, B, w, key, DEFAULT_SUBSETS, 3, "kronecker", DEFAULT_QUANTILE)


@eqx.filter_jit
def _consensus_jitted(A, B, w, key, subsets, size, method, quantile) -> Consensus:
    finite = jnp.isfinite(A).all(axis=(-2, -1)) & jnp.isfinite(B).all(axis=(-2, -1))
    A, B = drop_unused_poses(A, B, jnp.where(finite, 1.0, w))
    batch = A.shape[:-3]
    n = A.shape[-3]

    def single(A, B, w):
        return _consensus_single(A, B, w, key, subsets, size, method, quantile)

    flat = jax.vmap(single)(A.reshape(-1, n, 4, 4), B.reshape(-1, n, 4, 4), w.reshape(-1, n))
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), flat)
