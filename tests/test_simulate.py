"""Z-Y-Z Euler angles and the Monte Carlo problem simulator (Li, Wang & Wu 2010 noise)."""

import jax

# Same settings as tests/conftest.py (harmless duplicates if it already sets them).
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxcal.geometry._euler import euler_zyz_to_matrix, matrix_to_euler_zyz  # noqa: E402
from jaxcal.geometry._se3 import make_pose, se3_inverse, se3_log  # noqa: E402
from jaxcal.geometry._so3 import random_rotation, rotation_angle  # noqa: E402
from jaxcal.studies._simulate import (  # noqa: E402
    NO_NOISE,
    PAPER_NOISE,
    NoiseModel,
    SimulatedProblem,
    perturb_poses,
    simulate_batch,
    simulate_problem,
)

FIELDS = ("A", "B", "A_true", "B_true", "X", "Z")
# One problem size throughout: eager JAX compiles each primitive once per shape, so reusing
# shapes keeps this module fast.
N = 8
TRIALS = 4
M = 20000  # sample size of the statistical tests
#: XLA options that compile fast (the tests' choice: the simulator's programs are large).
FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


def _jit(fn, **kwargs):
    return jax.jit(fn, compiler_options=FAST, **kwargs)


def _rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _wrap(x):
    return np.arctan2(np.sin(x), np.cos(x))


def _random_angles(seed, m, b_low=0.0, b_high=np.pi):
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(-np.pi, np.pi, m),
            rng.uniform(b_low, b_high, m),
            rng.uniform(-np.pi, np.pi, m),
        ],
        axis=-1,
    )


def _generic_poses(seed, m):
    """Poses whose Euler ``b`` stays away from gimbal lock (so increments are recoverable)."""
    angles = _random_angles(seed, m, 0.3, np.pi - 0.3)
    t = np.random.default_rng(seed + 1).uniform(-500, 500, (m, 3))
    return make_pose(euler_zyz_to_matrix(jnp.asarray(angles)), jnp.asarray(t)), angles


# ----------------------------------------------------------------------------- Euler angles


def test_euler_convention_is_intrinsic_zyz():
    angles = _random_angles(0, 6)
    R = np.asarray(euler_zyz_to_matrix(jnp.asarray(angles)))
    for k, (a, b, c) in enumerate(angles):
        np.testing.assert_allclose(R[k], _rz(a) @ _ry(b) @ _rz(c), atol=1e-15)


def test_euler_round_trip_random_rotations():
    R = random_rotation(jax.random.key(0), (M,))
    e = matrix_to_euler_zyz(R)
    err = jnp.max(jnp.abs(euler_zyz_to_matrix(e) - R))
    assert float(err) < 1e-12
    assert jnp.all((e[:, 1] >= 0) & (e[:, 1] <= jnp.pi))
    assert jnp.all(jnp.abs(e[:, 0]) <= jnp.pi) and jnp.all(jnp.abs(e[:, 2]) <= jnp.pi)


def test_euler_angles_recovered_away_from_gimbal_lock():
    angles = _random_angles(1, M, 1e-3, np.pi - 1e-3)
    e = np.asarray(matrix_to_euler_zyz(euler_zyz_to_matrix(jnp.asarray(angles))))
    assert np.abs(_wrap(e - angles)).max() < 1e-10  # conditioning ~ eps / sin b


@pytest.mark.slow
@pytest.mark.parametrize("b", [0.0, 1e-9, np.pi - 1e-9, np.pi])
def test_euler_near_and_at_gimbal_lock(b):
    a = np.array([-3.0, -1.0, 0.0, 0.4, 2.5, 3.1])
    c = np.array([2.0, 3.1, -0.7, 0.0, 1.0, -3.0])
    angles = jnp.asarray(np.stack([a, np.full_like(a, b), c], axis=-1))
    R = euler_zyz_to_matrix(angles)
    e = matrix_to_euler_zyz(R)
    assert jnp.all(jnp.isfinite(e))
    assert float(jnp.max(jnp.abs(euler_zyz_to_matrix(e) - R))) < 1e-12
    np.testing.assert_allclose(np.asarray(e[:, 1]), b, atol=1e-12)
    e = np.asarray(e)
    if b == 0.0:  # only a + c defined; canonical c = 0
        np.testing.assert_array_equal(e[:, 2], 0.0)
        assert np.abs(_wrap(e[:, 0] - (a + c))).max() < 1e-12
    elif b == np.pi:  # float pi: sin(pi) ~ 1e-16 < eps, treated as singular; only a - c defined
        np.testing.assert_array_equal(e[:, 2], 0.0)
        assert np.abs(_wrap(e[:, 0] - (a - c))).max() < 1e-12
    else:  # 1e-9 from lock: the defined combination is exact
        combo = a + c if b < 1 else a - c
        got = e[:, 0] + e[:, 2] if b < 1 else e[:, 0] - e[:, 2]
        assert np.abs(_wrap(got - combo)).max() < 1e-12

    J_inv = jax.vmap(jax.jacobian(matrix_to_euler_zyz))(R)
    J_fwd = jax.vmap(jax.jacobian(euler_zyz_to_matrix))(angles)
    J_rt = jax.vmap(jax.jacobian(lambda x: euler_zyz_to_matrix(matrix_to_euler_zyz(x))))(R)
    for J in (J_inv, J_fwd, J_rt):
        assert bool(jnp.all(jnp.isfinite(J)))
    g = jax.grad(lambda x: jnp.sum(matrix_to_euler_zyz(euler_zyz_to_matrix(x))))(angles)
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize(
    "diag, expected",
    [((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), ((-1.0, 1.0, -1.0), (0.0, np.pi, 0.0))],
)
def test_euler_exact_singular_matrices(diag, expected):
    R = jnp.diag(jnp.asarray(diag))  # exactly b = 0 / b = pi (R02 = R12 = 0)
    e = matrix_to_euler_zyz(R)
    np.testing.assert_allclose(np.abs(np.asarray(e)), expected, atol=1e-15)
    assert bool(jnp.all(jnp.isfinite(jax.jacobian(matrix_to_euler_zyz)(R))))
    np.testing.assert_allclose(np.asarray(euler_zyz_to_matrix(e)), np.asarray(R), atol=1e-15)


def test_euler_jacobian_of_round_trip_is_identity():
    angles = jnp.asarray(_random_angles(2, 6, 0.2, np.pi - 0.2))
    J = jax.vmap(jax.jacobian(lambda x: matrix_to_euler_zyz(euler_zyz_to_matrix(x))))(angles)
    np.testing.assert_allclose(np.asarray(J), np.broadcast_to(np.eye(3), J.shape), atol=1e-12)


def test_euler_broadcast_jit_vmap_float32():
    angles = jnp.asarray(_random_angles(3, 24).reshape(2, 3, 4, 3))
    R = euler_zyz_to_matrix(angles)
    assert R.shape == (2, 3, 4, 3, 3)
    e = matrix_to_euler_zyz(R)
    assert e.shape == (2, 3, 4, 3)
    np.testing.assert_allclose(np.asarray(jax.jit(matrix_to_euler_zyz)(R)), np.asarray(e))
    np.testing.assert_allclose(
        np.asarray(jax.vmap(jax.vmap(matrix_to_euler_zyz))(R)), np.asarray(e), atol=1e-15
    )
    R32 = R.astype(jnp.float32)
    e32 = matrix_to_euler_zyz(R32)
    assert e32.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(euler_zyz_to_matrix(e32) - R32))) < 1e-5


# ------------------------------------------------------------------------------- simulation


def _loop_error(A, B, X, Z):
    """max |A X - Z B| relative to the largest entry (translations are ~1e3 mm)."""
    D = A @ X[..., None, :, :] - Z[..., None, :, :] @ B
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(A)))
    return float(jnp.max(jnp.abs(D)) / scale)


@pytest.mark.parametrize("condition", ["A", "B", "AB"])
@pytest.mark.parametrize("kind", ["uniform_euler", "gaussian_tangent"])
def test_noise_free_problem_is_consistent(condition, kind):
    noise = NoiseModel(kind=kind, rotation=0.0, translation=0.0, condition=condition)
    p = simulate_problem(jax.random.key(4), N, noise=noise)
    assert _loop_error(p.A, p.B, p.X, p.Z) < 1e-12
    # B_true = Z^-1 A_true X, checked independently with NumPy.
    ref = np.linalg.inv(np.asarray(p.Z)) @ np.asarray(p.A_true) @ np.asarray(p.X)
    rel = np.abs(ref - np.asarray(p.B_true)).max() / np.abs(ref).max()
    assert rel < 1e-12
    np.testing.assert_allclose(np.asarray(p.A), np.asarray(p.A_true), atol=1e-12)
    np.testing.assert_allclose(np.asarray(p.B), np.asarray(p.B_true), atol=1e-12)


def test_conditions_choose_the_noisy_side():
    key = jax.random.key(5)
    pa = simulate_problem(key, N, condition="A")
    pb = simulate_problem(key, N, condition="B")
    pab = simulate_problem(key, N)  # PAPER_NOISE.condition == "AB"
    np.testing.assert_array_equal(np.asarray(pa.B), np.asarray(pa.B_true))
    np.testing.assert_array_equal(np.asarray(pb.A), np.asarray(pb.A_true))
    for p in (pa, pab):
        assert float(jnp.max(jnp.abs(p.A - p.A_true))) > 1e-3
    for p in (pb, pab):
        assert float(jnp.max(jnp.abs(p.B - p.B_true))) > 1e-3
    # Common random numbers: same truth everywhere, same A noise for "A" and "AB", same B
    # noise for "B" and "AB".
    for name in ("A_true", "B_true", "X", "Z"):
        np.testing.assert_array_equal(np.asarray(getattr(pa, name)), np.asarray(getattr(pab, name)))
        np.testing.assert_array_equal(np.asarray(getattr(pb, name)), np.asarray(getattr(pab, name)))
    np.testing.assert_array_equal(np.asarray(pa.A), np.asarray(pab.A))
    np.testing.assert_array_equal(np.asarray(pb.B), np.asarray(pab.B))
    # The condition can also come from the noise model.
    pm = simulate_problem(key, N, noise=NoiseModel(condition="A"))
    np.testing.assert_array_equal(np.asarray(pm.A), np.asarray(pa.A))
    np.testing.assert_array_equal(np.asarray(pm.B), np.asarray(pa.B))


def test_uniform_euler_noise_statistics():
    T, _ = _generic_poses(6, M)
    T_noisy = perturb_poses(jax.random.key(7), T, PAPER_NOISE)
    d_angles = np.degrees(
        _wrap(
            np.asarray(matrix_to_euler_zyz(T_noisy[:, :3, :3]) - matrix_to_euler_zyz(T[:, :3, :3]))
        )
    )
    d_t = np.asarray(T_noisy[:, :3, 3] - T[:, :3, 3])
    np.testing.assert_array_equal(np.asarray(T_noisy[:, 3]), np.asarray(T[:, 3]))
    for d, a in ((d_angles, 0.5), (d_t, 1.0)):
        assert np.abs(d).max() <= a * (1 + 1e-9)  # within [-a, a] (round-off only)
        assert d.min(axis=0).max() < -0.99 * a and d.max(axis=0).min() > 0.99 * a
        assert np.abs(d.mean(axis=0)).max() < 0.03 * a  # std of mean ~ 0.004 a
        np.testing.assert_allclose(d.var(axis=0), a * a / 3, rtol=0.03)  # std ~ 0.6 %
        # Uniform, not just the right variance: flat histogram over [-a, a].
        for k in range(3):
            hist, _ = np.histogram(d[:, k], bins=10, range=(-a, a))
            np.testing.assert_allclose(hist / len(d), 0.1, atol=0.01)


def test_gaussian_tangent_noise_covariance():
    T, _ = _generic_poses(8, M)
    noise = NoiseModel(kind="gaussian_tangent", rotation=2.0, translation=1.5)
    T_noisy = perturb_poses(jax.random.key(9), T, noise)
    xi = np.asarray(se3_log(se3_inverse(T) @ T_noisy))  # right-multiplied: T_noisy = T exp(xi)
    sigma = np.array([1.5] * 3 + [np.radians(2.0)] * 3)
    assert np.abs(xi.mean(axis=0) / sigma).max() < 0.03
    cov = np.cov(xi, rowvar=False)
    np.testing.assert_allclose(np.diag(cov), sigma**2, rtol=0.05)
    corr = cov / np.outer(sigma, sigma)
    assert np.abs(corr - np.diag(np.diag(corr))).max() < 0.05


def test_determinism():
    p1 = simulate_problem(jax.random.key(11), N)
    p2 = simulate_problem(jax.random.key(11), N)
    p3 = simulate_problem(jax.random.key(12), N)
    for name in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(p1, name)), np.asarray(getattr(p2, name)))
        assert not np.allclose(np.asarray(getattr(p1, name)), np.asarray(getattr(p3, name)))


def test_simulate_batch_shapes_and_trials():
    key = jax.random.key(13)
    # jit: one compilation instead of eager vmap's many per-primitive ones.
    batch = _jit(simulate_batch, static_argnums=(1, 2))(
        key, TRIALS, N, noise=NoiseModel(kind="gaussian_tangent")
    )
    assert isinstance(batch, SimulatedProblem)
    for name in ("A", "B", "A_true", "B_true"):
        assert getattr(batch, name).shape == (TRIALS, N, 4, 4)
    assert batch.X.shape == (TRIALS, 4, 4) and batch.Z.shape == (TRIALS, 4, 4)
    assert not np.allclose(np.asarray(batch.X[0]), np.asarray(batch.X[1]))
    single = _jit(simulate_problem, static_argnums=(1,))(
        jax.random.split(key, TRIALS)[2], N, noise=NoiseModel(kind="gaussian_tangent")
    )
    for name in FIELDS:
        np.testing.assert_allclose(
            np.asarray(getattr(batch, name)[2]), np.asarray(getattr(single, name)), atol=1e-9
        )
    # perturb_poses broadcasts over leading batch dims; zero amplitude is (almost) identity.
    T = batch.A_true  # (TRIALS, N, 4, 4)
    perturb = _jit(perturb_poses)
    for kind in ("uniform_euler", "gaussian_tangent"):
        off = NoiseModel(kind=kind, rotation=0.0, translation=0.0)
        np.testing.assert_allclose(
            np.asarray(perturb(jax.random.key(0), T, off)), np.asarray(T), atol=1e-12
        )
        on = perturb(jax.random.key(0), T, NoiseModel(kind=kind))
        assert on.shape == T.shape and float(jnp.max(jnp.abs(on - T))) > 1e-3


def test_geometry_of_ground_truth():
    p = simulate_problem(
        jax.random.key(14), N, noise=NO_NOISE, rotation_spread=45.0, translation_scale=200.0
    )
    np.testing.assert_allclose(float(jnp.linalg.norm(p.X[:3, 3])), 100.0, rtol=1e-12)
    np.testing.assert_allclose(float(jnp.linalg.norm(p.Z[:3, 3])), 1000.0, rtol=1e-12)
    R = p.A_true[:, :3, :3]
    pairwise = rotation_angle(jnp.swapaxes(R, -1, -2)[:, None] @ R[None, :])
    assert float(jnp.max(pairwise)) <= np.radians(90.0) + 1e-9
    t = np.asarray(p.A_true[:, :3, 3])
    assert np.ptp(t, axis=0).max() <= 400.0 and np.ptp(t, axis=0).min() > 100.0
    haar = simulate_problem(jax.random.key(14), N, noise=NO_NOISE, rotation_spread=None)
    R = haar.A_true[:, :3, :3]
    pairwise = rotation_angle(jnp.swapaxes(R, -1, -2)[:, None] @ R[None, :])
    assert float(jnp.max(pairwise)) > np.radians(150.0)


def test_jit_float32_and_vmap_over_noise_level():
    f = _jit(simulate_problem, static_argnames=("n", "condition", "dtype"))
    p32 = f(jax.random.key(15), n=N, condition="B", dtype=jnp.float32)
    for name in FIELDS:
        assert getattr(p32, name).dtype == jnp.float32
    assert _loop_error(p32.A_true, p32.B_true, p32.X, p32.Z) < 1e-6
    assert float(jnp.max(jnp.abs(p32.B - p32.B_true))) > 1e-3
    np.testing.assert_array_equal(np.asarray(p32.A), np.asarray(p32.A_true))
    # Noise amplitudes are pytree leaves: sweep noise levels (and keys) with vmap.
    levels = jnp.array([0.0, 0.5, 1.0, 2.0])
    keys = jax.random.split(jax.random.key(16), TRIALS)
    swept = _jit(
        jax.vmap(lambda k, r: simulate_problem(k, N, noise=NoiseModel(rotation=r, translation=r)))
    )(keys, levels)
    dev = jnp.max(jnp.abs(swept.A - swept.A_true), axis=(1, 2, 3))
    assert float(dev[0]) < 1e-12
    assert float(dev[0]) < float(dev[1]) < float(dev[2]) < float(dev[3])


def test_invalid_configuration():
    with pytest.raises(ValueError, match="kind"):
        NoiseModel(kind="laplace")
    with pytest.raises(ValueError, match="condition"):
        NoiseModel(condition="C")
    with pytest.raises(ValueError, match="amplitude"):
        NoiseModel(rotation=-1.0)
    with pytest.raises(ValueError, match="condition"):
        simulate_problem(jax.random.key(0), N, condition="BA")
