"""Noise model of the refinement: noise frames, robust losses and their per-pose weights,
weighted medians and trimmed means over poses."""

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Float

Weighting = Literal["auto", "given", "paper", "sensor"]
Loss = Literal["squared", "huber", "cauchy", "trimmed"]

#: Fewer poses of positive weight than this: the robust losses start from the linear
#: solution and the trimmed loss keeps every pose, which makes it the squared loss (a
#: consensus of 3-pose fits, and a scale from the poses kept, cannot tell an outlier among
#: so few: docs/robustness.md).
MIN_ROBUST_POSES = 14

#: The 99.999% quantile of the chi-squared distribution with 6 degrees of freedom.
CHI2_6_99999 = 33.107057

#: Default robust-loss thresholds on the whitened 6-D residual norm (``sqrt(chi^2_6)`` has
#: mean ~2.35; about 95% of inliers are below 3.5; ``"trimmed"`` keeps the poses below the
#: 99.999% quantile, 5.75: docs/robustness.md).
LOSS_SCALES = {"huber": 3.5, "cauchy": 3.0, "trimmed": CHI2_6_99999**0.5, "squared": 1.0}

#: Frames that given noise can live in: ``G_i = I, X, Z B_i, B_i`` for ``"X.source"`` (noise
#: right-multiplied on ``B``), ``"X.target"`` (right on ``A``), ``"Z.target"`` (left on ``A``),
#: ``"Z.source"`` (left on ``B``).
NOISE_FRAMES = ("X.source", "X.target", "Z.target", "Z.source")

#: Median of the chi-squared distribution with 3 degrees of freedom.
CHI2_3_MEDIAN = 2.365974


def robust_weights(u, loss: Loss, c):
    """Per-pose weights ``psi(u) / u`` of the whitened residual norms ``u``: 1 (squared),
    ``min(1, c / u)`` (Huber), ``1 / (1 + (u / c)^2)`` (Cauchy), ``[u <= c]`` (trimmed: the
    squared loss on the poses within ``c``)."""
    if loss == "squared":
        return jnp.ones_like(u)
    if loss == "trimmed":
        return (u <= c).astype(u.dtype)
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
