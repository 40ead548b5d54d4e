"""The noise model of the hand-eye refinement: independent loop errors at the stations,
propagated to the motions' loop logs, with two scales estimated by maximum likelihood."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..geometry._linalg import matmul, matvec, pairwise_sum, ridged_inverse, upper_cholesky
from ..geometry._se3 import se3_inverse
from ..refinement._loop import adjoint

#: Fixed-point iterations of the two scales per refinement round.
SCALE_ITERATIONS = 8


def station_map(
    B: Float[Array, "m 4 4"], first: Int[Array, " m"], second: Int[Array, " m"], stations: int
) -> Float[Array, "m 6 stations 6"]:
    """``L`` with ``e_k = sum_s L[k, :, s, :] xi_s`` to first order: the loop log ``e_k`` of
    the motion from station ``i = first_k`` to ``j = second_k`` in terms of the stations'
    loop errors ``xi_s`` (``A_s X = Z B_s exp(xi_s)``, camera frame).

    With ``A_ij = A_j^-1 A_i`` and ``B_ij = B_j^-1 B_i``: ``A_j^-1 Z = X exp(-xi_j) B_j^-1``,
    so ``(X B_ij)^-1 A_ij X = exp(-Ad(B_ij^-1) xi_j) exp(xi_i)`` and
    ``e_k = xi_i - Ad(B_ij^-1) xi_j``. A motion with ``second_k < 0`` has its own station
    (``e_k = xi_i``): independent motions."""
    dtype = B.dtype
    one_i = jax.nn.one_hot(first, stations, dtype=dtype)
    one_j = jax.nn.one_hot(second, stations, dtype=dtype)  # all zero for second < 0
    eye = jnp.eye(6, dtype=dtype)
    Ad = adjoint(se3_inverse(B))
    return (
        one_i[:, None, :, None] * eye[None, :, None, :]
        - one_j[:, None, :, None] * Ad[:, :, None, :]
    )


def group_maps(L: Float[Array, "m 6 s 6"], w: Float[Array, " m"]) -> Float[Array, "2 r r"]:
    """``P_g = W^-1/2 L (I (x) D_g) L^T W^-1/2`` (``r = 6 m``) for the translation
    (``g = 0``) and rotation (``g = 1``) coordinates ``D_g`` of every station's error;
    motions of weight 0 get zero rows. ``Sigma = s_t^2 P_0 + s_r^2 P_1`` is the covariance of
    the stacked loop logs."""
    m, _, s, _ = L.shape
    used = w > 0
    scale = jnp.where(used, 1.0 / jnp.sqrt(jnp.where(used, w, 1.0)), 0.0)
    Lw = (L * scale[:, None, None, None]).reshape(6 * m, s, 6)
    maps = []
    for g in (slice(0, 3), slice(3, 6)):
        Lg = Lw[:, :, g].reshape(6 * m, -1)
        maps.append(matmul(Lg, Lg.T))
    return jnp.stack(maps)


def covariance(P, theta, w) -> Float[Array, "r r"]:
    """``Sigma = sum_g theta_g P_g``, with the identity on the rows of motions of weight 0
    (whose residuals are zeroed), so that it stays invertible."""
    unused = jnp.repeat(w <= 0, 6).astype(P.dtype)
    return theta[0] * P[0] + theta[1] * P[1] + jnp.diag(unused)


def information(P, theta, w) -> Float[Array, "r r"]:
    """``Sigma^-1`` of :func:`covariance`, by array-operation Cholesky
    (:func:`jaxcal.geometry._linalg.ridged_inverse`: no LAPACK kernel, which under ``vmap``
    could run beside another and wedge XLA:CPU, docs/design-refinement.md)."""
    return ridged_inverse(covariance(P, theta, w))


def whitening(P, theta, w) -> Float[Array, "r r"]:
    """Upper-triangular ``W`` with ``W^T W = Sigma^-1``: the whitened loop logs are ``W e``."""
    return upper_cholesky(information(P, theta, w))


def ml_scales(e, P, theta, w, floor, iterations: int = SCALE_ITERATIONS):
    """Maximum-likelihood scales ``theta = (s_t^2, s_r^2)`` of ``e ~ N(0, Sigma(theta))`` at
    fixed ``X``: the fixed point of ``theta_g <- theta_g q_g / t_g`` with
    ``q_g = e^T Sigma^-1 P_g Sigma^-1 e`` and ``t_g = tr(Sigma^-1 P_g)`` (the stationarity
    condition ``t_g = q_g`` of ``e^T Sigma^-1 e + log det Sigma``, a multiplicative update that
    keeps ``theta > 0``), then times ``r / (r - 6)`` (``r`` the used residual rows) for the
    six parameters of ``X``; at least ``floor^2``."""
    used = jnp.repeat(w > 0, 6)
    r = e.reshape(-1) * used.astype(e.dtype)
    rows = pairwise_sum(used.astype(e.dtype))

    def step(theta, _):
        S = information(P, theta, w)
        a = matvec(S, r)
        q = jnp.stack([pairwise_sum(a * matvec(P[g], a)) for g in range(2)])
        t = jnp.stack([pairwise_sum(S * P[g], (0, 1)) for g in range(2)])
        theta = theta * q / jnp.maximum(t, jnp.finfo(e.dtype).tiny)
        return jnp.maximum(theta, floor**2), None

    theta, _ = jax.lax.scan(step, theta, None, iterations)
    return jnp.maximum(theta * rows / jnp.maximum(rows - 6.0, 1.0), floor**2)
