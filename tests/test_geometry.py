"""Geometry: quaternions, SO(3), SE(3), dual quaternions; values, special points, gradients."""

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from hypothesis import given, settings

import jaxcal
from helpers import ROT180, compile_log, jaxlie_call, pose, random_poses, rotation_angle_np
from jaxcal.geometry._quaternion import quaternion_canonical

AXES = {
    "x": (1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
    "xy": (1.0, 1.0, 0.0),
    "123": (1.0, 2.0, 3.0),
}


def unit(a):
    a = np.asarray(a, dtype=np.float64)
    return a / np.linalg.norm(a)


def random_rotations(seed, n):
    """Haar-random rotations (from :func:`jaxcal.random_pose`, via the shared pose pool)."""
    return random_poses(seed, n)[:, :3, :3]


def unit_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# Each test computes everything it needs in one jitted function and checks the results in
# NumPy: op-by-op (eager) JAX compiles every primitive separately, which is far slower.

# ------------------------------------------------------------------------- quaternions


def test_wxyz_xyzw_converters():
    from scipy.spatial.transform import Rotation

    q = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    to_xyzw, to_wxyz = jax.jit(jaxcal.wxyz_to_xyzw), jax.jit(jaxcal.xyzw_to_wxyz)
    np.testing.assert_array_equal(to_xyzw(q), [[2.0, 3.0, 4.0, 1.0], [6.0, 7.0, 8.0, 5.0]])
    np.testing.assert_array_equal(to_wxyz(to_xyzw(q)), q)
    # agrees with SciPy's scalar-last convention
    R = np.asarray(random_rotations(1, 20))
    q_conv = np.asarray(jax.jit(jaxcal.xyzw_to_wxyz)(Rotation.from_matrix(R).as_quat()))
    q_ours = np.asarray(jax.jit(jaxcal.quaternion_from_matrix)(R))
    np.testing.assert_allclose(np.abs(np.sum(q_conv * q_ours, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        Rotation.from_quat(np.asarray(to_xyzw(q_ours))).as_matrix(), R, atol=1e-14
    )


@jax.jit
def _quaternion_values(q, p, v):
    R = jaxcal.quaternion_to_matrix(q)
    qv = jnp.concatenate([jnp.zeros((500, 1)), v], axis=-1)
    conj = jaxcal.quaternion_conjugate(q)
    return {
        "q": q,
        "R": R,
        "Rp": jaxcal.quaternion_to_matrix(p),
        "v": v,
        "det": jnp.linalg.det(R),
        "q_back": jaxcal.quaternion_from_matrix(R),
        "q_canonical": quaternion_canonical(q),
        "R_scaled": jaxcal.quaternion_to_matrix(3.7 * q),
        "R_jaxlie": jaxlie_call(lambda: jaxlie.SO3(q).as_matrix()),
        "q_jaxlie": jaxlie_call(lambda: jaxlie.SO3.from_matrix(R).wxyz),
        "R_qp": jaxcal.quaternion_to_matrix(jaxcal.quaternion_multiply(q, p)),
        "q_conj_q": jaxcal.quaternion_multiply(q, conj),
        "qvq": jaxcal.quaternion_multiply(jaxcal.quaternion_multiply(q, qv), conj),
    }


def test_quaternions():
    rng = np.random.default_rng(0)
    q, p, v = unit_quaternions(rng, 500), unit_quaternions(rng, 500), rng.normal(size=(500, 3))
    r = {k: np.asarray(v) for k, v in _quaternion_values(q, p, v).items()}
    R = r["R"]
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(r["det"], 1.0, atol=1e-14)
    # round trip: from_matrix returns the w >= 0 representative
    np.testing.assert_allclose(r["q_back"], r["q_canonical"], atol=1e-14)
    assert (r["q_back"][:, 0] >= 0).all()
    # jaxlie uses (w, x, y, z) too
    np.testing.assert_allclose(R, r["R_jaxlie"], atol=1e-14)
    np.testing.assert_allclose(
        np.abs(np.sum(r["q_jaxlie"] * r["q_back"], axis=-1)), 1.0, atol=1e-12
    )
    # a non-unit quaternion gives the rotation of its normalisation
    np.testing.assert_allclose(r["R_scaled"], R, atol=1e-14)
    # Hamilton product: R(q p) = R(q) R(p); q q* = 1; R v = q (0, v) q*
    np.testing.assert_allclose(r["R_qp"], R @ r["Rp"], atol=1e-14)
    np.testing.assert_allclose(
        r["q_conj_q"], np.broadcast_to([1.0, 0.0, 0.0, 0.0], (500, 4)), atol=1e-15
    )
    np.testing.assert_allclose(r["qvq"][:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(r["qvq"][:, 1:], np.einsum("nij,nj->ni", R, r["v"]), atol=1e-14)


# ------------------------------------------------------------------------- SO(3), SE(3)


@jax.jit
def _lie_values(a, b, d, rho):
    # rotation vectors with angles from 1e-9 to just below pi (log's range)
    omega = (
        d
        / jnp.linalg.norm(d, axis=-1, keepdims=True)
        * jnp.linspace(1e-9, np.pi - 1e-6, 500)[:, None]
    )
    xi = jnp.concatenate([rho, omega], axis=-1)
    R = jaxcal.so3_exp(omega)
    return {
        "a": a,
        "hat_a_b": jnp.einsum("nij,nj->ni", jaxcal.hat(a), b),
        "a_cross_b": jnp.cross(a, b),
        "vee_hat": jaxcal.vee(jaxcal.hat(a)),
        "omega": omega,
        "R": R,
        "R_jaxlie": jaxlie_call(lambda: jaxlie.SO3.exp(omega).as_matrix()),
        "log_R": jaxcal.so3_log(R),
        "log_R_jaxlie": jaxlie_call(lambda: jaxlie.SO3.from_matrix(R).log()),
        "angle": jaxcal.rotation_angle(R),
        "xi": xi,
    }


@jax.jit
def _se3_values(xi):
    T = jaxcal.se3_exp(xi)
    Ti = jaxcal.se3_inverse(T)
    return {
        "T": T,
        "T_jaxlie": jaxlie_call(lambda: jaxlie.SE3.exp(xi).as_matrix()),  # tangent (v, omega)
        "log_T": jaxcal.se3_log(T),
        "log_T_jaxlie": jaxlie_call(lambda: jaxlie.SE3.from_matrix(T).log()),
        "Ti": Ti,
        "Ti_T": Ti @ T,
        "inv_T": jnp.linalg.inv(T),
        "exp_minus_xi": jaxcal.se3_exp(-xi),
    }


def test_so3_se3_vs_jaxlie():
    rng = np.random.default_rng(5)
    a, b, d, rho = (
        rng.normal(size=(50, 3)),
        rng.normal(size=(50, 3)),
        rng.normal(size=(500, 3)),
        rng.normal(size=(500, 3)),
    )
    r = {k: np.asarray(v) for k, v in _lie_values(a, b, d, 2.0 * rho).items()}
    r.update({k: np.asarray(v) for k, v in _se3_values(r["xi"]).items()})
    np.testing.assert_allclose(r["hat_a_b"], r["a_cross_b"], atol=1e-14)
    np.testing.assert_array_equal(r["vee_hat"], r["a"])
    np.testing.assert_allclose(r["R"], r["R_jaxlie"], atol=1e-14)
    np.testing.assert_allclose(r["log_R"], r["omega"], atol=1e-13)
    np.testing.assert_allclose(r["log_R"], r["log_R_jaxlie"], atol=1e-12)
    np.testing.assert_allclose(r["angle"], np.linalg.norm(r["omega"], axis=-1), atol=1e-14)
    np.testing.assert_allclose(r["T"], r["T_jaxlie"], atol=1e-13)
    np.testing.assert_allclose(r["log_T"], r["xi"], atol=1e-11)
    np.testing.assert_allclose(r["log_T"], r["log_T_jaxlie"], atol=1e-11)
    np.testing.assert_allclose(r["Ti_T"], np.broadcast_to(np.eye(4), r["T"].shape), atol=1e-13)
    np.testing.assert_allclose(r["Ti"], r["inv_T"], atol=1e-12)
    np.testing.assert_allclose(r["exp_minus_xi"], r["Ti"], atol=1e-13)


def _log_right(x):  # d log(exp(x) exp(eta)) / d eta at 0
    T = jaxcal.se3_exp(x)
    return jax.jacfwd(lambda eta: jaxcal.se3_log(T @ jaxcal.se3_exp(eta)))(jnp.zeros(6))


def _exp_right(x):  # vee(exp(x)^-1 d exp(x + d) / dd) at 0
    M = jnp.einsum(
        "ij,jkd->ikd", jaxcal.se3_inverse(jaxcal.se3_exp(x)), jax.jacfwd(jaxcal.se3_exp)(x)
    )
    return jnp.concatenate([M[:3, 3], jax.vmap(jaxcal.vee, -1, -1)(M[:3, :3])], axis=0)


def _weighted_total(f):
    return lambda x: jnp.sum(f(x) * jnp.arange(36.0).reshape(6, 6))


@jax.jit
def _se3_jacobians(xi):
    return {
        "L": jaxcal.se3_inverse_right_jacobian(xi),
        "J": jaxcal.se3_right_jacobian(xi),
        "L_autodiff": jax.vmap(_log_right)(xi),
        "J_autodiff": jax.vmap(_exp_right)(xi),
        "grad_L": jax.vmap(jax.grad(_weighted_total(jaxcal.se3_inverse_right_jacobian)))(xi),
        "grad_J": jax.vmap(jax.grad(_weighted_total(jaxcal.se3_right_jacobian)))(xi),
    }


def _jacobian_tangents(count):
    """Tangents at 0, tiny angles, both sides of the series switch (0.1 rad), near 180
    degrees, then ``count`` random ones (angles below pi: ``log(exp(xi)) = xi``)."""
    rng = np.random.default_rng(8)
    axis = unit([1.0, -2.0, 0.5])
    angles = [0.0, 1e-9, 1e-4, 0.0999, 0.1001, 1.0, 3.0, np.pi - 1e-6]
    special = [np.concatenate([[0.3, -2.0, 1.5], a * axis]) for a in angles]
    omega = rng.normal(size=(count, 3))
    omega *= rng.uniform(0.0, 3.0, size=(count, 1)) / np.linalg.norm(omega, axis=-1, keepdims=True)
    rand = np.concatenate([3.0 * rng.normal(size=(count, 3)), omega], axis=-1)
    return np.concatenate([np.stack(special), rand])


def test_se3_jacobians_closed_form():
    """``J_r`` and ``J_r^-1`` of SE(3) in closed form equal forward-mode derivatives of
    ``exp`` and ``log``: at 0, at tiny angles, on both sides of the series switch (0.1 rad),
    near 180 degrees and at random tangents; their gradients are finite."""
    xi = _jacobian_tangents(8)
    r = {k: np.asarray(v) for k, v in _se3_jacobians(jnp.asarray(xi)).items()}
    assert all(np.isfinite(v).all() for v in r.values())
    for k, ref in (("L", "L_autodiff"), ("J", "J_autodiff")):
        got, want = r[k], r[ref]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * np.abs(want).max(), err_msg=ref)
    eye = np.broadcast_to(np.eye(6), r["L"].shape)
    np.testing.assert_allclose(r["J"] @ r["L"], eye, atol=1e-12)
    # zero rotation: J_r^-1 = I + ad(xi) / 2 exactly (ad(xi)^2 = 0)
    np.testing.assert_allclose(r["L"][0], np.eye(6) + 0.5 * _ad(xi[0]), atol=1e-15)


@pytest.mark.slow
def test_se3_inverse_right_jacobian_vs_jaxlie():
    """``J_r^-1`` against jaxlie's ``jlog`` at 40 random tangents (jaxlie's small-angle
    branches are coarser than ours, so not at the special angles), and against forward-mode
    derivatives at all of them."""
    xi = _jacobian_tangents(40)
    L = np.asarray(jax.jit(jaxcal.se3_inverse_right_jacobian)(xi))
    L_jaxlie = np.asarray(
        jax.jit(lambda x: jaxlie_call(lambda: jax.vmap(lambda v: jaxlie.SE3.exp(v).jlog())(x)))(xi)
    )
    L_autodiff = np.asarray(jax.jit(jax.vmap(_log_right))(xi))
    np.testing.assert_allclose(L[8:], L_jaxlie[8:], rtol=0, atol=1e-11 * np.abs(L_jaxlie).max())
    np.testing.assert_allclose(L, L_autodiff, rtol=0, atol=1e-13 * np.abs(L_autodiff).max())


def _ad(xi):
    """``ad(xi) = [[hat(omega), hat(rho)], [0, hat(omega)]]`` (NumPy) at zero rotation."""
    K = lambda v: np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])  # noqa: E731
    return np.block([[K(xi[3:]), K(xi[:3])], [np.zeros((3, 3)), K(xi[3:])]])


@jax.jit
def _identity_values():
    I3, I4 = jnp.eye(3), jnp.eye(4)
    tiny = jnp.asarray([1e-9, -2e-9, 3e-9])
    return {
        "so3_exp": jaxcal.so3_exp(jnp.zeros(3)),
        "se3_exp": jaxcal.se3_exp(jnp.zeros(6)),
        "so3_log": jaxcal.so3_log(I3),
        "se3_log": jaxcal.se3_log(I4),
        "quaternion": jaxcal.quaternion_from_matrix(I3),
        "angle": jaxcal.rotation_angle(I3),
        "nearest": jaxcal.nearest_rotation(I3),
        "pure_translation_log": jaxcal.se3_log(jaxcal.make_pose(I3, jnp.asarray([1.0, -2.0, 3.0]))),
        "tiny": jaxcal.so3_log(jaxcal.so3_exp(tiny)),
    }


def test_identity():
    r = {k: np.asarray(v) for k, v in _identity_values().items()}
    np.testing.assert_array_equal(r["so3_exp"], np.eye(3))
    np.testing.assert_array_equal(r["se3_exp"], np.eye(4))
    np.testing.assert_array_equal(r["so3_log"], np.zeros(3))
    np.testing.assert_array_equal(r["se3_log"], np.zeros(6))
    np.testing.assert_array_equal(r["quaternion"], [1.0, 0.0, 0.0, 0.0])
    assert r["angle"] == 0.0
    np.testing.assert_allclose(r["nearest"], np.eye(3), atol=1e-15)
    np.testing.assert_array_equal(r["pure_translation_log"], [1.0, -2.0, 3.0, 0.0, 0.0, 0.0])
    # tiny angles: the Taylor branches are accurate to relative round-off
    np.testing.assert_allclose(r["tiny"], [1e-9, -2e-9, 3e-9], rtol=1e-9, atol=0)


@jax.jit
def _rot180_values(a, R, T):
    omega = jaxcal.so3_log(R)
    q = jaxcal.quaternion_from_matrix(R)
    xi = jaxcal.se3_log(T)
    return {
        "exp_pi_a": jaxcal.so3_exp(jnp.pi * a),
        "omega": omega,
        "exp_log": jaxcal.so3_exp(omega),
        "angle": jaxcal.rotation_angle(R),
        "q": q,
        "q_to_R": jaxcal.quaternion_to_matrix(q),
        "xi": xi,
        "exp_xi": jaxcal.se3_exp(xi),
        "nearest": jaxcal.nearest_rotation(R),
        "nearest_scaled": jaxcal.nearest_rotation(2.5 * R),
        "project_negative": jaxcal.project_to_so3(-0.5 * R),
    }


@pytest.mark.parametrize("name", list(AXES))
def test_180_degrees(name):
    a = unit(AXES[name])
    T = pose(ROT180[name], [0.3, -1.2, 2.0])
    r = {k: np.asarray(v) for k, v in _rot180_values(a, ROT180[name], T).items()}
    R = ROT180[name]
    assert all(np.isfinite(v).all() for v in r.values())
    # exp(pi a) is the exact 180-degree rotation
    np.testing.assert_allclose(r["exp_pi_a"], R, atol=1e-15)
    # log returns +-pi a (both are valid); the angle is exactly pi
    np.testing.assert_allclose(np.linalg.norm(r["omega"]), np.pi, atol=1e-14)
    np.testing.assert_allclose(np.abs(r["omega"] @ a), np.pi, atol=1e-14)
    np.testing.assert_allclose(r["exp_log"], R, atol=1e-15)
    np.testing.assert_allclose(r["angle"], np.pi, atol=1e-15)
    np.testing.assert_allclose(r["q"][0], 0.0, atol=1e-15)
    np.testing.assert_allclose(np.abs(r["q"][1:] @ a), 1.0, atol=1e-15)
    np.testing.assert_allclose(r["q_to_R"], R, atol=1e-15)
    # SE(3) round trip at 180 degrees
    np.testing.assert_allclose(r["exp_xi"], T, atol=1e-14)
    # the nearest rotation of a (scaled) rotation is itself
    np.testing.assert_allclose(r["nearest"], R, atol=1e-14)
    np.testing.assert_allclose(r["nearest_scaled"], R, atol=1e-14)
    np.testing.assert_allclose(r["project_negative"], R, atol=1e-14)


SPECIAL_ROTATIONS = {"identity": np.eye(3), **{f"180_{k}": v for k, v in ROT180.items()}}


@jax.jit
def _log_derivatives(R, T):
    # reverse mode (what jax.grad uses) w.r.t. the raw matrix entries
    return {
        "so3_log": jax.jacrev(jaxcal.so3_log)(R),
        "se3_log": jax.jacrev(jaxcal.se3_log)(T),
        "quaternion_from_matrix": jax.jacrev(jaxcal.quaternion_from_matrix)(R),
        "rotation_angle": jax.grad(jaxcal.rotation_angle)(R),
        # forward mode through the tangent space (on-manifold perturbations)
        "so3_log_tangent": jax.jacfwd(lambda e: jaxcal.so3_log(R @ jaxcal.so3_exp(e)))(
            jnp.zeros(3)
        ),
    }


@jax.jit
def _nearest_derivatives(R):
    e = jnp.zeros(3)
    return {
        "nearest_rotation": jax.jacrev(jaxcal.nearest_rotation)(R),
        "nearest_rotation_scaled": jax.jacrev(jaxcal.nearest_rotation)(3.0 * R),
        "project_to_so3": jax.jacrev(jaxcal.project_to_so3)(R),
        "project_to_so3_negative": jax.jacrev(jaxcal.project_to_so3)(-2.0 * R),
        "nearest_tangent": jax.jacfwd(lambda e: jaxcal.nearest_rotation(R @ jaxcal.so3_exp(e)))(e),
        "rotation_tangent": jax.jacfwd(lambda e: R @ jaxcal.so3_exp(e))(e),
    }


@jax.jit
def _exp_derivatives_at_zero():
    return {
        "so3_exp_at_zero": jax.jacrev(jaxcal.so3_exp)(jnp.zeros(3)),
        "se3_exp_at_zero": jax.jacrev(jaxcal.se3_exp)(jnp.zeros(6)),
        "so3_exp_at_zero_fwd": jax.jacfwd(jaxcal.so3_exp)(jnp.zeros(3)),
        "se3_exp_at_zero_fwd": jax.jacfwd(jaxcal.se3_exp)(jnp.zeros(6)),
    }


HATS = np.array(
    [
        [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
        [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
    ],
    dtype=np.float64,
)


def test_exp_derivatives_at_zero():
    jac = {k: np.asarray(v) for k, v in _exp_derivatives_at_zero().items()}
    assert all(np.isfinite(v).all() for v in jac.values())
    # d exp(omega) / d omega_k at 0 is hat(e_k); d exp(xi) / d rho at 0 is the translation
    for k in ("so3_exp_at_zero", "so3_exp_at_zero_fwd"):
        np.testing.assert_allclose(np.moveaxis(jac[k], -1, 0), HATS, atol=1e-15)
    for k in ("se3_exp_at_zero", "se3_exp_at_zero_fwd"):
        d = np.moveaxis(jac[k], -1, 0)
        np.testing.assert_allclose(d[3:, :3, :3], HATS, atol=1e-15)
        np.testing.assert_allclose(d[:3, :3, 3], np.eye(3), atol=1e-15)


@pytest.mark.parametrize("name", list(SPECIAL_ROTATIONS))
def test_gradients_finite_at_special_points(name):
    R = SPECIAL_ROTATIONS[name]
    T = pose(R, [0.5, -1.0, 2.0])
    jac = {**_log_derivatives(R, T), **_nearest_derivatives(R)}
    jac = {k: np.asarray(v) for k, v in jac.items()}
    bad = [k for k, v in jac.items() if not np.isfinite(v).all()]
    assert not bad, f"non-finite derivatives at {name}: {bad}"
    # on-manifold perturbations of a rotation leave the nearest rotation equal to it
    np.testing.assert_allclose(jac["nearest_tangent"], jac["rotation_tangent"], atol=1e-12)
    # the tangent Jacobian of log at R (the inverse right Jacobian) is the identity at R = I
    # and finite and invertible at 180 degrees
    if name == "identity":
        np.testing.assert_allclose(jac["so3_log_tangent"], np.eye(3), atol=1e-15)
    assert abs(np.linalg.det(jac["so3_log_tangent"])) > 1e-3


@jax.jit
def _nearest_values(M):
    return jaxcal.nearest_rotation(M), jaxcal.project_to_so3(M)


def _svd_nearest(M):
    U, _, Vt = np.linalg.svd(M)
    D = np.tile(np.eye(3), (M.shape[0], 1, 1))
    D[:, 2, 2] = np.linalg.det(U @ Vt)
    return U @ D @ Vt


def test_nearest_rotation_matches_svd():
    M = np.random.default_rng(7).normal(size=(300, 3, 3))
    det = np.linalg.det(M)
    assert (det < 0).any() and (det > 0).any()
    nearest, projected = (np.asarray(v) for v in _nearest_values(M))
    np.testing.assert_allclose(nearest, _svd_nearest(M), atol=1e-11)
    # project_to_so3 fixes the determinant sign first
    np.testing.assert_allclose(projected, _svd_nearest(np.sign(det)[:, None, None] * M), atol=1e-11)


def test_nearest_rotation_float32_and_near_rotations():
    """float32 against the float64 SVD, and near-rotations (what the solvers project) to
    round-off in both precisions; the result is a rotation to the dtype's round-off."""
    rng = np.random.default_rng(8)
    M = rng.normal(size=(2000, 3, 3))
    R32 = np.asarray(_nearest_values(jnp.asarray(M, jnp.float32))[0], dtype=np.float64)
    err = np.abs(R32 - _svd_nearest(M)).max(axis=(1, 2))
    print(f"float32, random M: median {np.median(err):.1e}, max {err.max():.1e}")
    assert np.median(err) < 1e-6 and err.max() < 1e-4
    R = np.asarray(jaxcal.random_rotation(jax.random.key(9), (2000,)))
    near = 2.7 * R + 1e-3 * rng.normal(size=R.shape)
    for dtype, tol in ((jnp.float64, 1e-13), (jnp.float32, 5e-6)):
        got = np.asarray(_nearest_values(jnp.asarray(near, dtype))[0], dtype=np.float64)
        assert np.abs(got - _svd_nearest(near)).max() < tol
        orth = np.abs(np.swapaxes(got, -1, -2) @ got - np.eye(3)).max()
        assert orth < (1e-14 if dtype == jnp.float64 else 1e-6)


@jax.jit
def _rotation_stats(R):
    return jnp.linalg.det(R), jaxcal.rotation_angle(R)


def _check_haar(R, tol):
    det, angle = (np.asarray(v, dtype=np.float64) for v in _rotation_stats(R))
    R = np.asarray(R, dtype=np.float64)
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=tol
    )
    np.testing.assert_allclose(det, 1.0, atol=tol)
    # Haar measure: E[R] = 0; the angle density is (1 - cos t) / pi, so P(angle > pi/2) = 1/2 + 1/pi
    np.testing.assert_allclose(R.mean(axis=0), np.zeros((3, 3)), atol=0.05)
    assert abs((angle > np.pi / 2).mean() - (0.5 + 1 / np.pi)) < 0.03


def test_random_rotation_and_pose():
    # float64, through random_pose (the pool every solver test draws from)
    P = random_poses(8, 4000)
    _check_haar(jnp.asarray(P[:, :3, :3]), 1e-14)
    np.testing.assert_array_equal(P[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (4000, 4)))
    t = P[:, :3, 3]
    assert abs(t.mean()) < 0.05 and abs(t.std() - 1.0) < 0.05
    # float32 from random_rotation directly
    R32 = jax.jit(jaxcal.random_rotation, static_argnums=(1, 2))(
        jax.random.key(8), (4000,), jnp.float32
    )
    assert R32.dtype == jnp.float32 and R32.shape == (4000, 3, 3)
    _check_haar(R32, 1e-5)


# ------------------------------------------------------------------------- dual quaternions


@jax.jit
def _dual_quaternion_values(T1, T2, T180):
    q1, q2 = jaxcal.dual_quaternion_from_se3(T1), jaxcal.dual_quaternion_from_se3(T2)
    q12 = jaxcal.dual_quaternion_multiply(q1, q2)
    to = jaxcal.dual_quaternion_to_se3
    return {
        "T1": T1,
        "T12": T1 @ T2,
        "q1": q1,
        "round_trip": to(q1),
        "product": to(q12),
        "product_negated": to(-q12),
        "product_scaled": to(2.0 * q12),
        "q12": q12,
        "T180_round_trip": to(jaxcal.dual_quaternion_from_se3(T180)),
    }


def test_dual_quaternion_product_matches_matrix_product():
    T180 = np.stack([pose(R, [1.0, 2.0, 3.0]) for R in ROT180.values()])
    T = random_poses(9, 400, 2.0)
    r = {k: np.asarray(v) for k, v in _dual_quaternion_values(T[:200], T[200:], T180).items()}
    # round trip and unit constraints |r| = 1, r . d = 0
    np.testing.assert_allclose(r["round_trip"], r["T1"], atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(r["q1"][:, :4], axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(r["q1"][:, :4] * r["q1"][:, 4:], axis=-1), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(r["q12"][:, :4] * r["q12"][:, 4:], axis=-1), 0.0, atol=1e-14)
    np.testing.assert_allclose(r["product"], r["T12"], atol=1e-13)
    # q and -q are the same transform; a scaled real part is normalised away
    np.testing.assert_allclose(r["product_negated"], r["T12"], atol=1e-13)
    np.testing.assert_allclose(r["product_scaled"], r["T12"], atol=1e-13)
    np.testing.assert_allclose(r["T180_round_trip"], T180, atol=1e-14)


# ------------------------------------------------------------------------- gradient checks


def _near_pi_omega(axis, margin):
    return jnp.asarray((np.pi - margin) * unit(axis))


def _fd_jacobian(f, x, h):
    """Central finite-difference Jacobian of ``f`` at ``x`` (vector input), as ``(*out, n)``."""
    E = h * jnp.eye(x.shape[0], dtype=x.dtype)
    cols = (jax.vmap(f)(x[None, :] + E) - jax.vmap(f)(x[None, :] - E)) / (2 * h)
    return jnp.moveaxis(cols, 0, -1)


def _jacobian_vs_fd(f):
    """Jitted ``(x, *params) -> (jax.jacrev of f, central differences)`` at ``x``."""

    @jax.jit
    def run(x, *params):
        g = lambda x: f(x, *params)
        return jax.jacrev(g)(x), _fd_jacobian(g, x, 1e-6)

    return run


FD_CASES = {
    "se3_exp": _jacobian_vs_fd(lambda xi, R, T: jaxcal.se3_exp(xi)),
    # on-manifold (tangent) perturbations: the log is smooth there, also near 180 degrees as
    # long as the finite-difference step does not cross the angle pi. The rotation part of
    # se3_log(T exp(e)) is so3_log(R exp(e_omega)).
    "se3_log_tangent": _jacobian_vs_fd(lambda e, R, T: jaxcal.se3_log(T @ jaxcal.se3_exp(e))),
    "rotation_angle_tangent": _jacobian_vs_fd(
        lambda e, R, T: jaxcal.rotation_angle(R @ jaxcal.so3_exp(e))
    ),
    # off-manifold: raw matrix entries
    "so3_log_raw": _jacobian_vs_fd(lambda m, R, T: jaxcal.so3_log(R + m.reshape(3, 3))),
    "nearest_rotation_raw": _jacobian_vs_fd(
        lambda m, R, T: jaxcal.nearest_rotation(1.3 * R + m.reshape(3, 3))
    ),
}


@pytest.mark.parametrize(
    "omega",
    [
        pytest.param(jnp.asarray([0.3, -0.4, 0.5]), id="generic"),
        pytest.param(jnp.asarray([1e-3, 1e-3, -5e-4]), id="small"),  # Taylor branches
        pytest.param(jnp.asarray([2.0, -1.0, 1.5]), id="large"),
        pytest.param(_near_pi_omega((1.0, 1.0, 0.0), 1e-3), id="near180_xy"),
        pytest.param(_near_pi_omega((1.0, -2.0, 3.0), 1e-3), id="near180_generic"),
        pytest.param(_near_pi_omega((0.0, 0.0, 1.0), 1e-2), id="near180_z"),
    ],
)
@pytest.mark.slow
def test_gradients_match_finite_differences(omega):
    xi = jnp.concatenate([jnp.asarray([0.7, -1.1, 0.4]), omega])
    R, T = jax.jit(jaxcal.so3_exp)(omega), jax.jit(jaxcal.se3_exp)(xi)
    near_pi = float(jnp.linalg.norm(omega)) > 3.0
    inputs = {
        "se3_exp": xi,
        "se3_log_tangent": jnp.zeros(6),
        "rotation_angle_tangent": jnp.zeros(3),
    }
    for name, run in FD_CASES.items():
        if near_pi and name.endswith("_raw"):
            # raw-matrix steps leave SO(3); near pi Shepperd's branch choice (a tie between
            # two candidates for the (1,1,0) axis) makes that direction ill-defined
            continue
        jac, fd = (np.asarray(v) for v in run(inputs.get(name, jnp.zeros(9)), R, T))
        assert np.isfinite(jac).all(), name
        np.testing.assert_allclose(
            jac, fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(fd).max()), err_msg=name
        )


# ------------------------------------------------------------------------- properties


@jax.jit
def _properties(q1, q2):
    R = jaxcal.quaternion_to_matrix(q1)
    R2 = jaxcal.quaternion_to_matrix(q2)
    omega = jaxcal.so3_log(R)
    q = jaxcal.quaternion_from_matrix(R)
    return {
        "R": R,
        "exp_log": jaxcal.so3_exp(omega),
        "angle": jaxcal.rotation_angle(R),
        "omega_norm": jnp.linalg.norm(omega),
        "q_round": jaxcal.quaternion_to_matrix(q),
        "q_w": q[0],
        "nearest": jaxcal.nearest_rotation(R),
        "nearest_scaled": jaxcal.nearest_rotation(0.25 * R),
        "project_neg": jaxcal.project_to_so3(-3.0 * R),
        "log_inv": jaxcal.so3_log(R.T),
        "omega": omega,
        "angle_12": jaxcal.rotation_angle(R.T @ R2),
        "angle_21": jaxcal.rotation_angle(R2.T @ R),
        "q_prod": jaxcal.quaternion_to_matrix(
            jaxcal.quaternion_multiply(q, jaxcal.quaternion_from_matrix(R2))
        ),
        "R2": R2,
        "se3_round": jaxcal.se3_exp(
            jaxcal.se3_log(jaxcal.make_pose(R, jnp.asarray([1.0, 2.0, 3.0])))
        ),
    }


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20)
def test_rotation_properties(seed):
    q = np.random.default_rng(seed).normal(size=(2, 4))  # Gaussian quaternions: Haar rotations
    p = {k: np.asarray(v) for k, v in _properties(q[0], q[1]).items()}
    R = p["R"]
    np.testing.assert_allclose(p["exp_log"], R, atol=1e-14)
    np.testing.assert_allclose(p["angle"], p["omega_norm"], atol=1e-14)
    np.testing.assert_allclose(p["angle"], rotation_angle_np(R), atol=1e-12)
    np.testing.assert_allclose(p["q_round"], R, atol=1e-14)
    assert p["q_w"] >= 0
    np.testing.assert_allclose(p["nearest"], R, atol=1e-14)
    np.testing.assert_allclose(p["nearest_scaled"], R, atol=1e-14)
    np.testing.assert_allclose(p["project_neg"], R, atol=1e-14)
    if p["angle"] < np.pi - 1e-6:
        np.testing.assert_allclose(p["log_inv"], -p["omega"], atol=1e-12)
    np.testing.assert_allclose(p["angle_12"], p["angle_21"], atol=1e-14)
    np.testing.assert_allclose(p["q_prod"], R @ p["R2"], atol=1e-14)
    np.testing.assert_allclose(
        p["se3_round"], jaxcal.make_pose(R, jnp.asarray([1.0, 2.0, 3.0])), atol=1e-13
    )


@jax.jit
def _axis_angle(omega):
    R = jaxcal.so3_exp(omega)
    return R, jaxcal.so3_log(R), jaxcal.rotation_angle(R)


@given(
    axis=st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False) for _ in range(3)]).filter(
        lambda a: np.linalg.norm(a) > 1e-3
    ),
    angle=st.floats(0.0, np.pi),
)
@settings(max_examples=20)
def test_axis_angle_round_trip(axis, angle):
    omega = angle * unit(axis)
    R, log, ang = (np.asarray(v) for v in _axis_angle(jnp.asarray(omega)))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(ang, angle, atol=1e-13)
    if angle < np.pi - 1e-7:
        np.testing.assert_allclose(log, omega, atol=1e-12)
    else:  # at (numerically) pi, +-omega are both valid
        assert min(np.abs(log - omega).max(), np.abs(log + omega).max()) < 1e-6


# ------------------------------------------------------------------------- Euler angles


@jax.jit
def _euler_values(angles, R):
    back = jaxcal.matrix_to_euler_zyz(R)
    return {
        "R_of_angles": jaxcal.euler_zyz_to_matrix(angles),
        "angles_of_R": back,
        "R_round_trip": jaxcal.euler_zyz_to_matrix(back),
        "grad": jax.vmap(jax.grad(lambda R: jnp.sum(jaxcal.matrix_to_euler_zyz(R))))(R),
        "grad_inverse": jax.vmap(jax.grad(lambda a: jnp.sum(jaxcal.euler_zyz_to_matrix(a))))(back),
    }


def test_euler_zyz_against_scipy_and_at_gimbal_lock():
    """``R = Rz(a) Ry(b) Rz(c)`` is SciPy's intrinsic "ZYZ"; the inverse returns ``b`` in
    ``[0, pi]`` and reproduces ``R`` to round-off for every ``b``, gimbal lock (``b = 0``,
    ``pi``, and within 1e-9 of them) included, with finite gradients there."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    angles = rng.uniform(-np.pi, np.pi, size=(64, 3))
    angles[:, 1] = np.abs(angles[:, 1])
    for i, b in enumerate([0.0, 1e-9, np.pi - 1e-9, np.pi]):
        angles[i, 1] = b
    R_scipy = Rotation.from_euler("ZYZ", angles).as_matrix()
    r = {k: np.asarray(v) for k, v in _euler_values(angles, R_scipy).items()}
    np.testing.assert_allclose(r["R_of_angles"], R_scipy, atol=1e-14)
    np.testing.assert_allclose(r["R_round_trip"], R_scipy, atol=1e-14)
    b = r["angles_of_R"][:, 1]
    assert (b >= 0).all() and (b <= np.pi).all()
    regular = np.sin(angles[:, 1]) > 1e-6
    np.testing.assert_allclose(r["angles_of_R"][regular], angles[regular], atol=1e-12)
    assert np.isfinite(r["grad"]).all() and np.isfinite(r["grad_inverse"]).all()


# ------------------------------------------------------------------------- kernels vs library


def _repeated_spectrum(seed, values):
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(len(values), len(values))))
    return (Q * np.asarray(values, np.float64)) @ Q.T


@jax.jit
def _eigh_values(G, dG):
    from jaxcal.geometry._eigh import eigh_extreme

    top = lambda G: eigh_extreme(G, 1, True)  # noqa: E731
    bottom = lambda G: eigh_extreme(G, 2, False)  # noqa: E731
    # the library's, with the same selection: w[-1:] and V[:, -1:]; w[:2] and V[:, :2]
    lib_top = lambda G: tuple(x[..., -1:] for x in jnp.linalg.eigh(G))  # noqa: E731
    lib_bottom = lambda G: tuple(x[..., :2] for x in jnp.linalg.eigh(G))  # noqa: E731
    return {
        "top": jax.jvp(top, (G,), (dG,)),
        "lib_top": jax.jvp(lib_top, (G,), (dG,)),
        "bottom_w": jax.jvp(lambda G: bottom(G)[0], (G,), (dG,)),
        "lib_bottom_w": jax.jvp(lambda G: lib_bottom(G)[0], (G,), (dG,)),
        # the projector onto the selected subspace is what callers use for k > 1
        "bottom_P": jax.jvp(lambda G: bottom(G)[1] @ bottom(G)[1].T, (G,), (dG,)),
        "lib_bottom_P": jax.jvp(lambda G: lib_bottom(G)[1] @ lib_bottom(G)[1].T, (G,), (dG,)),
        "grad_top": jax.grad(lambda G: jnp.sum(top(G)[1] ** 3))(G),
        "lib_grad_top": jax.grad(lambda G: jnp.sum(lib_top(G)[1] ** 3))(G),
    }


def test_eigh_extreme_against_jnp_linalg_eigh():
    """``eigh_extreme`` returns ``jnp.linalg.eigh``'s eigenpairs and, for distinct
    eigenvalues, its derivatives; where the unselected eigenvalues are repeated (the
    solvers' noise-free normal matrices) the library's derivative is NaN and ours is the
    finite derivative of the selected pairs (checked against central differences)."""
    rng = np.random.default_rng(4)
    dG = rng.normal(size=(6, 6))
    dG = dG + dG.T
    distinct = _repeated_spectrum(1, [-2.0, 0.5, 1.0, 2.0, 3.5, 5.0])
    r = jax.tree.map(np.asarray, _eigh_values(distinct, dG))
    sign = np.sign(np.sum(r["top"][0][1] * r["lib_top"][0][1]))  # eigenvectors: up to sign
    np.testing.assert_allclose(r["top"][0][0], r["lib_top"][0][0], atol=1e-13)
    np.testing.assert_allclose(r["top"][0][1], sign * r["lib_top"][0][1], atol=1e-13)
    np.testing.assert_allclose(r["top"][1][0], r["lib_top"][1][0], atol=1e-12)
    np.testing.assert_allclose(r["top"][1][1], sign * r["lib_top"][1][1], atol=1e-12)
    np.testing.assert_allclose(r["bottom_w"][1], r["lib_bottom_w"][1], atol=1e-12)
    np.testing.assert_allclose(r["bottom_P"][1], r["lib_bottom_P"][1], atol=1e-12)
    np.testing.assert_allclose(r["grad_top"], sign * r["lib_grad_top"], atol=1e-12)

    # Unselected eigenvalues exactly repeated: 0 three times below the top ones.
    repeated = np.diag([1.0, 0.0, 3.0, 0.0, 2.0, 0.0])
    r = jax.tree.map(np.asarray, _eigh_values(repeated, dG))
    assert not np.isfinite(r["lib_grad_top"]).all()  # the defect the kernel fixes
    assert np.isfinite(r["grad_top"]).all() and np.isfinite(r["top"][1][1]).all()
    h = 1e-6
    from jaxcal.geometry._eigh import eigh_extreme

    top = jax.jit(lambda G: eigh_extreme(G, 1, True))
    wp, Vp = (np.asarray(x) for x in top(repeated + h * dG))
    wm, Vm = (np.asarray(x) for x in top(repeated - h * dG))
    Vm = Vm * np.sign(np.sum(Vm * Vp))
    np.testing.assert_allclose(r["top"][1][0], (wp - wm) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(r["top"][1][1], (Vp - Vm) / (2 * h), atol=1e-6)


def _svd_nearest_jax(M):
    U, _, Vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    return U @ jnp.diag(jnp.asarray([1.0, 1.0, 1.0]).at[2].set(d)) @ Vt


@jax.jit
def _nearest_vs_svd(M):
    return {
        "jac": jax.jacfwd(jaxcal.nearest_rotation)(M),
        "jac_svd": jax.jacfwd(_svd_nearest_jax)(M),
        "grad": jax.grad(lambda M: jnp.sum(jaxcal.nearest_rotation(M) ** 3))(M),
        "grad_svd": jax.grad(lambda M: jnp.sum(_svd_nearest_jax(M) ** 3))(M),
    }


def test_nearest_rotation_derivative_against_svd():
    """The polar-decomposition derivative of ``nearest_rotation`` equals the derivative of
    the SVD construction (``jnp.linalg.svd``) where the singular values are distinct, and
    equals central differences at a scaled rotation (the noise-free case: three equal
    singular values), where the SVD's is not (non-finite, or finite and wrong, depending on
    the machine's LAPACK)."""
    generic = np.random.default_rng(6).normal(size=(3, 3))
    r = jax.tree.map(np.asarray, _nearest_vs_svd(generic))
    np.testing.assert_allclose(r["jac"], r["jac_svd"], atol=1e-10)
    np.testing.assert_allclose(r["grad"], r["grad_svd"], atol=1e-10)
    scaled = 2.5 * np.asarray(ROT180["123"])
    r = jax.tree.map(np.asarray, _nearest_vs_svd(scaled))
    loss = jax.jit(lambda M: jnp.sum(jaxcal.nearest_rotation(M) ** 3))
    h, basis = 1e-6, np.eye(9).reshape(9, 3, 3)
    fd = np.array([(loss(scaled + h * E) - loss(scaled - h * E)) / (2 * h) for E in basis])
    np.testing.assert_allclose(r["grad"].reshape(9), fd, atol=1e-7)
    assert np.isfinite(r["jac"]).all()
    svd_right = np.isfinite(r["grad_svd"]).all() and np.allclose(r["grad_svd"].reshape(9), fd)
    assert not svd_right  # the defect the kernel fixes


# ------------------------------------------------------------------------- vmap, bad input


def _all_functions(R, T, q, xi, M):
    return {
        "hat_vee": jaxcal.vee(jaxcal.hat(xi[..., 3:])),
        "so3": jaxcal.so3_log(jaxcal.so3_exp(xi[..., 3:])),
        "angle": jaxcal.rotation_angle(R),
        "nearest": jaxcal.project_to_so3(M) @ jaxcal.nearest_rotation(M),
        "quaternion": jaxcal.quaternion_multiply(
            jaxcal.quaternion_from_matrix(R), jaxcal.quaternion_conjugate(q)
        ),
        "q_matrix": jaxcal.quaternion_to_matrix(jaxcal.xyzw_to_wxyz(jaxcal.wxyz_to_xyzw(q))),
        "se3": jaxcal.se3_log(jaxcal.se3_inverse(jaxcal.se3_exp(xi))),
        "pose": jaxcal.make_pose(R, xi[..., :3]),
        "jacobians": jaxcal.se3_right_jacobian(xi) @ jaxcal.se3_inverse_right_jacobian(xi),
        "euler": jaxcal.euler_zyz_to_matrix(jaxcal.matrix_to_euler_zyz(R)),
        "dual_quaternion": jaxcal.dual_quaternion_to_se3(
            jaxcal.dual_quaternion_multiply(
                jaxcal.dual_quaternion_from_se3(T), jaxcal.dual_quaternion_from_se3(T)
            )
        ),
    }


def _vmap_cases():
    rng = np.random.default_rng(10)
    T = random_poses(10, 6)
    return (
        T[:, :3, :3],
        T,
        rng.normal(size=(6, 4)),
        rng.normal(size=(6, 6)),
        rng.normal(size=(6, 3, 3)),
    )


def _kernels(R, T, q, xi, M):
    """The functions with loops, selects or custom derivatives."""
    return {
        "nearest": jaxcal.nearest_rotation(M),
        "quaternion": jaxcal.quaternion_from_matrix(R),
        "se3_log": jaxcal.se3_log(T),
    }


@pytest.mark.parametrize(
    "functions", [_kernels, pytest.param(_all_functions, marks=pytest.mark.slow)]
)
def test_vmap_equals_batch_dimensions(functions):
    """The public geometry functions give the same under ``jax.vmap`` as with a leading
    batch dimension (one code path): the kernels in the default tier, all in the slow one."""
    args = _vmap_cases()
    batched = jax.jit(functions)(*args)
    vmapped = jax.jit(jax.vmap(functions))(*args)
    for k in batched:
        np.testing.assert_allclose(vmapped[k], batched[k], rtol=0, atol=1e-14, err_msg=k)


def test_bad_shapes_raise():
    """Arrays without the trailing shape a function needs raise a ``ValueError`` that names
    the function and the shape, in plain calls and under ``jit`` (JAX itself would clamp the
    out-of-bounds indices and compute garbage)."""
    bad = {
        jaxcal.hat: (np.zeros(2),),
        jaxcal.so3_exp: (np.zeros((4, 2)),),
        jaxcal.so3_log: (np.zeros((3, 4)),),
        jaxcal.quaternion_to_matrix: (np.zeros(3),),
        jaxcal.quaternion_multiply: (np.zeros(4), np.zeros(3)),
        jaxcal.quaternion_from_matrix: (np.zeros((2, 2)),),
        jaxcal.se3_exp: (np.zeros(5),),
        jaxcal.se3_log: (np.zeros((3, 4)),),
        jaxcal.dual_quaternion_to_se3: (np.zeros(5),),
        jaxcal.matrix_to_euler_zyz: (np.zeros(3),),
        jaxcal.make_pose: (np.eye(3), np.zeros(2)),
        jaxcal.nearest_rotation: (np.zeros((2, 3)),),
    }
    for f, args in bad.items():
        name = f.__name__
        with pytest.raises(ValueError, match=rf"{name}: \w+ must have shape \(\.\.\., "):
            f(*args)
        with pytest.raises(ValueError, match=rf"{name}: .* got \("):
            jax.jit(f)(*args)


# ------------------------------------------------------------------ small-product kernels


def test_small_products_and_sums_match_jax_numpy():
    """``matmul``, ``matvec`` and ``pairwise_sum`` (products as multiply-and-sum loops,
    sums by halving) equal ``jnp.matmul`` and ``jnp.sum`` to round-off, batch axes
    broadcast, in values and in gradients."""
    from jaxcal.geometry._linalg import matmul, matvec, pairwise_sum

    rng = np.random.default_rng(7)
    M, P = jnp.asarray(rng.normal(size=(5, 3, 4))), jnp.asarray(rng.normal(size=(4, 2)))
    x, s = jnp.asarray(rng.normal(size=(4,))), jnp.asarray(rng.normal(size=(37, 6, 5)))

    @jax.jit
    def both(M, P, x, s):
        ours = (matmul(M, P), matvec(M, x), pairwise_sum(s, 0), pairwise_sum(s, (0, 2)))
        theirs = (M @ P, M @ x, jnp.sum(s, 0), jnp.sum(s, (0, 2)))
        f = lambda M: jnp.sum(jnp.sin(matmul(M, P)))  # noqa: E731
        g = lambda M: jnp.sum(jnp.sin(M @ P))  # noqa: E731
        return ours, theirs, jax.grad(f)(M), jax.grad(g)(M), pairwise_sum(s, None), jnp.sum(s)

    ours, theirs, grad_ours, grad_theirs, total, jnp_total = both(M, P, x, s)
    for a, b in zip(ours, theirs, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(grad_ours, grad_theirs, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(total, jnp_total, rtol=1e-13)


def test_eager_small_product_compiles_once():
    """An eager ``matmul`` reuses its compiled program on the next call (its reduction's
    reducer is one function object, not a new one per call)."""
    from jaxcal.geometry._linalg import matmul

    M = jnp.asarray(np.random.default_rng(3).normal(size=(2, 3, 3)))
    jax.block_until_ready(matmul(M, M))
    with compile_log() as messages:
        for k in range(3):
            jax.block_until_ready(matmul(M, M + k))
    assert not [m for m in messages if "Compiling" in m and "reduce" in m], messages
