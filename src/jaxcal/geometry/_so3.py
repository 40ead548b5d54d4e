"""SO(3): hat/vee, exp/log, the nearest rotation, geodesic angles and random rotations.

Rotation vectors ``omega`` (axis times angle, radians) are the tangent coordinates:
``R = exp(hat(omega))``. All functions broadcast over leading batch dimensions and are
finite, with finite gradients, at the identity and at 180 degrees.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._linalg import matmul, pairwise_sum, symmetric_3x3_adjugate
from ._quaternion import (
    quaternion_canonical,
    quaternion_from_matrix,
    quaternion_to_matrix,
)
from ._shapes import trailing

# Below this squared angle the trigonometric ratios are replaced by Taylor series whose
# truncation error is below float64 round-off (theta^6 / 5040 < 2e-16 for theta^2 < 1e-4).
_SMALL_ANGLE2 = 1e-4


def hat(omega: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """Skew-symmetric matrix ``hat(omega) = [[0, -z, y], [z, 0, -x], [-y, x, 0]]``, so that
    ``hat(a) b = a x b``.

    **Arguments:** ``omega``, vectors ``(..., 3)``.

    **Returns:** ``hat(omega)``, ``(..., 3, 3)``.
    """
    omega = trailing(omega, (3,), "hat", "omega")
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([o, -z, y], axis=-1),
            jnp.stack([z, o, -x], axis=-1),
            jnp.stack([-y, x, o], axis=-1),
        ],
        axis=-2,
    )


def vee(K: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3"]:
    """Inverse of :func:`hat`: ``vee(hat(a)) = a``; of a general ``K``, the vector of its skew
    part ``(K - K^T) / 2``.

    **Arguments:** ``K``, matrices ``(..., 3, 3)``.

    **Returns:** ``(K21 - K12, K02 - K20, K10 - K01) / 2``, ``(..., 3)``.
    """
    K = trailing(K, (3, 3), "vee", "K")
    return 0.5 * jnp.stack(
        [K[..., 2, 1] - K[..., 1, 2], K[..., 0, 2] - K[..., 2, 0], K[..., 1, 0] - K[..., 0, 1]],
        axis=-1,
    )


def safe_norm(v: Float[Array, "*batch d"], axis: int = -1) -> Float[Array, "*batch"]:
    """Euclidean norm whose gradient at ``v = 0`` is ``0`` instead of ``nan`` (and nan for
    a nan input: the zero branch is ``0 * |v|^2``)."""
    n2 = jnp.sum(v * v, axis=axis)
    positive = n2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, n2, 1.0)), 0.0 * n2)


def _theta_from_squared(theta2):
    small = theta2 < _SMALL_ANGLE2
    return small, jnp.sqrt(jnp.where(small, 1.0, theta2))


def quaternion_exp(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Unit quaternion ``(cos(theta/2), sin(theta/2) omega/theta)`` of a rotation vector."""
    theta2 = jnp.sum(omega * omega, axis=-1)
    small, theta = _theta_from_squared(theta2)
    c = jnp.where(small, 1 - theta2 / 8 + theta2**2 / 384, jnp.cos(theta / 2))
    s = jnp.where(small, 0.5 - theta2 / 48 + theta2**2 / 3840, jnp.sin(theta / 2) / theta)
    return jnp.concatenate([c[..., None], s[..., None] * omega], axis=-1)


def quaternion_log(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Rotation vector of a unit quaternion, angle in ``[0, pi]``.

    ``theta = 2 atan2(|v|, w)`` after choosing ``w >= 0``: well conditioned for every angle,
    unlike ``arccos`` near 0 and ``arcsin`` near pi.
    """
    q = quaternion_canonical(q)
    w, v = q[..., 0], q[..., 1:]
    n2 = pairwise_sum(v * v, axis=-1)
    small = n2 < 1e-6
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    # atan(n/w)/n = (1/w)(1 - n^2/(3w^2) + n^4/(5w^4) - ...), w ~ 1 in this branch.
    r2 = n2 / jnp.where(small, w_safe * w_safe, 1.0)
    factor_small = (2.0 / jnp.where(small, w_safe, 1.0)) * (1 - r2 / 3 + r2 * r2 / 5)
    factor = jnp.where(small, factor_small, 2.0 * jnp.arctan2(n, w) / n)
    return factor[..., None] * v


def so3_exp(omega: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """``R = exp(hat(omega)) = I + sin(t)/t hat(omega) + (1 - cos t)/t^2 hat(omega)^2``,
    ``t = |omega|`` (Rodrigues), through the unit quaternion
    ``(cos(t/2), sin(t/2) omega / t)``; Taylor series below ``t = 1e-2`` keep it exact, with
    finite gradients, at ``omega = 0``.

    **Arguments:** ``omega``, rotation vectors ``(..., 3)`` (axis times angle, radians).

    **Returns:** rotation matrices ``(..., 3, 3)``. In a frame ``a``, ``exp(hat(omega))``
    rotates by ``|omega|`` about the axis ``omega`` (right-handed).
    """
    omega = trailing(omega, (3,), "so3_exp", "omega")
    return quaternion_to_matrix(quaternion_exp(omega))


def so3_log(R: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3"]:
    """``omega = log(R)``, with ``exp(hat(omega)) = R`` and ``|omega|`` in ``[0, pi]``.

    Through the quaternion ``q = (w, v)`` of :func:`quaternion_from_matrix` (``w >= 0``):
    ``omega = 2 atan2(|v|, w) v / |v|``, well conditioned at every angle (unlike ``arccos``
    of the trace near 0 and ``arcsin`` near ``pi``). At ``pi`` both ``omega`` and ``-omega``
    are valid; one of them is returned.

    **Arguments:** ``R``, rotation matrices ``(..., 3, 3)``.

    **Returns:** rotation vectors ``(..., 3)`` (radians).
    """
    R = trailing(R, (3, 3), "so3_log", "R")
    return quaternion_log(quaternion_from_matrix(R))


def rotation_angle(R: Float[ArrayLike, "..."]) -> Float[Array, "*batch"]:
    """Geodesic angle ``theta = |log(R)|`` in ``[0, pi]``: ``cos(theta) = (tr R - 1) / 2``,
    computed as ``2 atan2(|v|, |w|)`` of the quaternion ``(w, v)`` of ``R`` (no ``arccos``:
    accurate, with finite gradients, at 0 and ``pi``). ``rotation_angle(R_1^T R_2)`` is the
    angle between two rotations.

    **Arguments:** ``R``, rotation matrices ``(..., 3, 3)``.

    **Returns:** angles ``(...,)`` in radians.
    """
    R = trailing(R, (3, 3), "rotation_angle", "R")
    q = quaternion_from_matrix(R)
    return 2.0 * jnp.arctan2(safe_norm(q[..., 1:]), jnp.abs(q[..., 0]))


def _horn_matrix(M):
    m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    m10, m11, m12 = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    m20, m21, m22 = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    rows = [
        [m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, m00 - m11 - m22, m01 + m10, m02 + m20],
        [m02 - m20, m01 + m10, -m00 + m11 - m22, m12 + m21],
        [m10 - m01, m02 + m20, m12 + m21, -m00 - m11 + m22],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


#: Newton steps for the largest eigenvalue of Horn's matrix. From the upper bound the
#: iterates decrease monotonically; a near-rotation ``M`` (what the solvers project) needs 2,
#: a general ``M`` at most 15 to reach round-off (docs/design-linear.md). Where the top
#: eigenvalue is double (``M`` of rank <= 1, whose nearest rotation is not unique)
#: convergence is linear, and the result any rotation.
_HORN_NEWTON_STEPS = 20


def _horn_top_eigenvalue(K: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch"]:
    """Largest eigenvalue of a traceless symmetric 4 x 4 ``K``.

    Newton's method on ``det(K - l I) = l^4 + e2 l^2 - e3 l + e4``, whose coefficients
    follow from the power sums ``p_k = tr K^k`` (Newton's identities with ``p_1 = 0``:
    ``e2 = -p2 / 2``, ``e3 = p3 / 3``, ``e4 = p2^2 / 8 - p4 / 4``), started at the upper
    bound ``sqrt(3 p2 / 4)`` (``l_1^2 = (l_2 + l_3 + l_4)^2 <= 3 (p2 - l_1^2)``), which is
    exact for a scaled rotation. The polynomial is convex right of its largest root, so the
    iterates decrease to it monotonically.
    """
    K2 = matmul(K, K)
    p2 = pairwise_sum(K * K, (-2, -1))
    p3 = pairwise_sum(K2 * K, (-2, -1))
    p4 = pairwise_sum(K2 * K2, (-2, -1))
    e2, e3, e4 = -0.5 * p2, p3 / 3.0, 0.125 * p2 * p2 - 0.25 * p4

    def newton_step(_, lam):
        lam2 = lam * lam
        p = (lam2 + e2) * lam2 - e3 * lam + e4
        dp = (4.0 * lam2 + 2.0 * e2) * lam - e3
        positive = dp > 0
        return lam - jnp.where(positive, p / jnp.where(positive, dp, 1.0), 0.0)

    # A loop, not unrolled: it keeps the compiled program small.
    return jax.lax.fori_loop(0, _HORN_NEWTON_STEPS, newton_step, jnp.sqrt(0.75 * p2))


def _symmetric_adjugate4(T: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 4 4"]:
    """Adjugate of symmetric 4 x 4 matrices by cofactors (array operations, no LAPACK
    kernel): ``adj[i, j] = (-1)^(i + j) det(T without row j and column i)``, symmetric, so
    only ``i <= j`` is computed."""
    t = [[T[..., i, j] for j in range(4)] for i in range(4)]

    def minor(i, j):  # determinant of T without row i and column j
        r = [k for k in range(4) if k != i]
        c = [k for k in range(4) if k != j]
        a = [[t[x][y] for y in c] for x in r]
        return (
            a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
        )

    upper = {(i, j): (-1) ** (i + j) * minor(j, i) for i in range(4) for j in range(i, 4)}
    rows = [[upper[min(i, j), max(i, j)] for j in range(4)] for i in range(4)]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _adjugate_top_column(adj: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 4"]:
    """The column of ``adj`` with the largest diagonal entry, divided by its largest entry."""
    diag = jnp.abs(jnp.diagonal(adj, axis1=-2, axis2=-1))
    pick = jax.nn.one_hot(jnp.argmax(diag, axis=-1), 4, dtype=adj.dtype)
    q = pairwise_sum(adj * pick[..., None, :], axis=-1)
    size = jnp.max(jnp.abs(q), axis=-1, keepdims=True)
    return q / jnp.where(size > 0, size, 1.0)


def _horn_top_quaternion(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Top eigenvector of Horn's matrix ``K(M)`` (not normalised; 0 only for ``M = 0``).

    With ``l`` the top eigenvalue, ``adj(K - l I) = prod_{j > 1} (l_j - l) q q^T`` for the
    unit eigenvector ``q``: its column of largest diagonal entry (``|q_k| >= 1/2``) is ``q``
    up to scale. The ``q`` it gives is only as good as ``l``, and ``l`` from the polynomial
    (:func:`_horn_top_eigenvalue`) carries its coefficients' round-off; so this is done
    twice, the second time with the Rayleigh quotient of the first ``q`` (error quadratic in
    ``q``'s; one Rayleigh quotient iteration from an accurate shift), which brings the result
    to the accuracy of LAPACK's ``eigh``. (Rayleigh quotient iteration started from the upper
    bound instead of Newton's ``l`` can converge to another eigenvector.)
    """
    K = _horn_matrix(M)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=M.dtype), K.shape)

    def rayleigh_step(_, carry):
        lam, _ = carry
        q = _adjugate_top_column(_symmetric_adjugate4(K - lam[..., None, None] * eye))
        Kq = pairwise_sum(K * q[..., None, :], axis=-1)
        q2 = pairwise_sum(q * q, axis=-1)
        return pairwise_sum(q * Kq, axis=-1) / jnp.where(q2 > 0, q2, 1.0), q

    # A loop of two, so that the cofactors are compiled once.
    start = (_horn_top_eigenvalue(K), jnp.zeros(K.shape[:-1], dtype=M.dtype))
    return jax.lax.fori_loop(0, 2, rayleigh_step, start)[1]


@jax.custom_jvp
def nearest_rotation(M: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """The rotation closest to ``M`` in the Frobenius norm: ``argmax_R tr(R^T M)`` over SO(3).

    Equals ``U diag(1, 1, det(U V^T)) V^T`` for the SVD ``M = U S V^T`` (the rotation factor of
    the polar decomposition when ``det M > 0``). Computed as ``R(q)`` for the top eigenvector
    ``q`` of Horn's symmetric 4 x 4 matrix ``K(M)``, ``q^T K q = tr(R(q)^T M)``: the
    eigenvalue by Newton's method on the characteristic polynomial, ``q`` from the adjugate of
    ``K - l I``, in array operations only (no LAPACK kernel).

    The derivative is the polar decomposition's, ``dR = R hat(w)`` with
    ``(tr(H) I - H) w = vee(R^T dM - dM^T R)``, ``H = R^T M``, which is finite wherever the
    nearest rotation is unique (``M`` of rank >= 2): the SVD's derivative divides by
    ``s_i^2 - s_j^2``, which is zero for a scaled rotation, the noise-free case of every
    solver. Where the matrix is singular (rank <= 1) the derivative is set to 0.

    The sign of ``M`` is respected: for ``det M < 0`` this is the nearest rotation, not the
    nearest orthogonal matrix (for ``M = -R``, ``R`` a rotation, it is not ``R``);
    :func:`project_to_so3` fixes the determinant's sign first.

    **Arguments:** ``M``, matrices ``(..., 3, 3)``.

    **Returns:** rotation matrices ``(..., 3, 3)``.
    """
    M = trailing(M, (3, 3), "nearest_rotation", "M")
    return quaternion_to_matrix(_horn_top_quaternion(M))


@nearest_rotation.defjvp
def _nearest_rotation_jvp(primals, tangents):
    (M,), (dM,) = primals, tangents
    R = quaternion_to_matrix(_horn_top_quaternion(M))
    Rt = jnp.swapaxes(R, -1, -2)
    H = matmul(Rt, M)
    H = 0.5 * (H + jnp.swapaxes(H, -1, -2))
    trace = jnp.trace(H, axis1=-2, axis2=-1)
    G = trace[..., None, None] * jnp.broadcast_to(jnp.eye(3, dtype=M.dtype), H.shape) - H
    G_adj, G_det = symmetric_3x3_adjugate(G)
    scale = jnp.abs(trace) ** 3
    ok = jnp.abs(G_det) > 64.0 * jnp.finfo(M.dtype).eps * scale
    inv_det = jnp.where(ok, 1.0 / jnp.where(ok, G_det, 1.0), 0.0)
    a = vee(Rt @ dM - jnp.swapaxes(dM, -1, -2) @ R)
    omega = jnp.sum(G_adj * a[..., None, :], axis=-1) * inv_det[..., None]
    return R, R @ hat(omega)


def det3(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """Determinant of 3 x 3 matrices by cofactors (no LAPACK LU kernel under ``vmap``)."""
    return jnp.sum(M[..., 0, :] * jnp.cross(M[..., 1, :], M[..., 2, :]), axis=-1)


def project_to_so3(M: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """``nearest_rotation(sign(det M) M)``: the rotation closest to ``M`` up to its sign.

    What a linear solver whose rotation unknowns have an arbitrary sign (a singular vector) or
    a slightly negative scale needs; it matches OpenCV's ``normalizeRotation`` (scale by
    ``sign(det) / |det|^(1/3)``, then ``U V^T``). Differentiable as :func:`nearest_rotation`.

    **Arguments:** ``M``, matrices ``(..., 3, 3)``.

    **Returns:** rotation matrices ``(..., 3, 3)``.
    """
    M = trailing(M, (3, 3), "project_to_so3", "M")
    sign = jnp.where(det3(M) < 0, -1.0, 1.0).astype(M.dtype)
    return nearest_rotation(M * sign[..., None, None])


def random_rotation(key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> Array:
    """Rotations drawn uniformly (Haar measure) from SO(3): ``R(q)`` of Gaussian ``q``.

    **Arguments:**

    - ``key``: a JAX random key.
    - ``shape``: batch shape (default ``()``: one rotation).
    - ``dtype``: floating dtype (default: JAX's default float, float64 with x64 enabled).

    **Returns:** rotation matrices of shape ``(*shape, 3, 3)``.
    """
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    q = jax.random.normal(key, (*shape, 4), dtype=dtype)
    return quaternion_to_matrix(q)


def is_rotation_error(R: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """``max(|R^T R - I|, |det R - 1|)``: how far ``R`` is from SO(3) (0 for a rotation)."""
    RtR = jnp.swapaxes(R, -1, -2) @ R
    eye = jnp.broadcast_to(jnp.eye(3, dtype=R.dtype), RtR.shape)
    ortho = jnp.max(jnp.abs(RtR - eye), axis=(-2, -1))
    return jnp.maximum(ortho, jnp.abs(det3(R) - 1.0))
