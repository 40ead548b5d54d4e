"""The paper's error ``E = sum_i w_i ||A_i X - Z B_i||_F^2`` as a 25-residual linear
system, its residuals at an iterate and the closed-form Jacobian of the loop-error entries."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry._linalg import upper_cholesky
from ..geometry._se3 import se3_exp_minus_identity
from ..geometry._so3 import hat
from ._lm import dense_jacobian
from ._loop import loop_errors


def paper_jacobian(A, B, X, Z) -> Float[Array, "n 12 12"]:
    """Jacobian of the entries of ``E_i - I`` (:func:`entries`) with respect to ``(dx, dz)``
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
    :func:`~jaxcal.geometry._linalg.upper_cholesky`; cheaper than the QR of ``M``,
    vmapped), with a ridge of ``1e-13`` of its trace so that an exactly consistent
    (noise-free) system, whose ``M^T M`` is singular, stays factorable; the ridge adds
    ``1e-13 tr(M^T M) (|t_X|^2 + |t_Z|^2 + 7)`` to the objective. float32: the QR of ``M``
    (forming ``M^T M`` squares the condition number, which float32 cannot spare).
    """
    if A.dtype == jnp.float64:
        G = paper_gram(A, B, entry_weights, sqrt_w)
        ridge = 1e-13 * jnp.trace(G) + jnp.finfo(A.dtype).tiny
        return upper_cholesky(G + ridge * jnp.eye(25, dtype=A.dtype))
    return jnp.linalg.qr(paper_matrix(A, B, entry_weights, sqrt_w), mode="r")


def paper_matrix(A, B, entry_weights, sqrt_w) -> Float[Array, "rows 25"]:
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
    """``M^T M`` of :func:`paper_matrix` from sums over poses, block by block.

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


def paper_residuals(y, args):
    """``R [x; z; 1]`` of :func:`paper_system` at ``X = Xc exp(y[:6])``, ``Z = Zc exp(y[6:])``,
    as ``r_c + R_24 [x - x_c; z - z_c]``: the increments ``X_c (exp(y) - I)`` are exact to
    relative precision, so loss differences between iterates carry no round-off of ``r_c``."""
    R, r_c, Xc, Zc = args
    dX = Xc[:3, :3] @ se3_exp_minus_identity(y[:6])[:3]
    dZ = Zc[:3, :3] @ se3_exp_minus_identity(y[6:])[:3]
    d = jnp.concatenate([dX.reshape(12), dZ.reshape(12)])
    return r_c + R[:, :24] @ d


#: :func:`paper_residuals` linearised once per LM step (see :func:`._lm.dense_jacobian`).
dense_paper_residuals = dense_jacobian(paper_residuals)
