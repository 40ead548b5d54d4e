"""Synthetic ``A_i X = Z B_i`` problems and pose noise (Li, Wang & Wu 2010's Monte Carlo set-up).

A problem is drawn as: ground-truth hand-eye ``X`` and robot-world ``Z`` (random rigid
transforms), ``n`` robot poses ``A_i``, the exactly consistent ``B_i = Z^-1 A_i X``, then noise
on ``A`` only, on ``B`` only, or on both (the paper's three conditions).

The paper's noise (:data:`PAPER_NOISE`) adds ``U(-0.5, 0.5)`` degrees to each Z-Y-Z Euler
angle of a rotation and ``U(-1, 1)`` (mm) to each coordinate of its position. A Gaussian
alternative on the SE(3) tangent space is available (``kind="gaussian_tangent"``).

Lengths are in millimetres by default (the paper's unit), angles of the noise model in
degrees. Everything is vectorised with :mod:`jax.random`; :func:`simulate_problem` is
jittable (``n``, ``dtype``, ``condition`` and ``rotation_spread=None`` static) and
vmappable over keys, which is what :func:`simulate_batch` does.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ..geometry._euler import euler_zyz_to_matrix, matrix_to_euler_zyz
from ..geometry._quaternion import quaternion_to_matrix
from ..geometry._se3 import make_pose, se3_exp, se3_inverse
from ..geometry._so3 import so3_exp

#: Noise kinds understood by :func:`perturb_poses`.
NOISE_KINDS = ("uniform_euler", "gaussian_tangent")
#: Which poses get noise: ``A`` only, ``B`` only, or both.
NOISE_CONDITIONS = ("A", "B", "AB")

_HIGHEST = jax.lax.Precision.HIGHEST  # no TF32/bf16 passes on accelerators
_DEG = float(jnp.pi) / 180.0


class NoiseModel(eqx.Module):
    """How poses are perturbed.

    Fields:

    * ``kind`` (static): ``"uniform_euler"`` (the paper's) or ``"gaussian_tangent"``.
    * ``rotation``: degrees. For ``uniform_euler`` the half-width ``a``: ``U(-a, a)`` is added
      to each of the three Z-Y-Z Euler angles (:func:`jaxcal.euler_zyz_to_matrix` convention,
      ``R = Rz(a) Ry(b) Rz(c)``). For ``gaussian_tangent`` the standard deviation of each
      component of the rotation vector ``omega``.
    * ``translation``: length units (mm by default). For ``uniform_euler`` the half-width
      ``t``: ``U(-t, t)`` is added to each position coordinate (in the pose's parent frame).
      For ``gaussian_tangent`` the standard deviation of each component of ``rho``.
    * ``condition`` (static): ``"A"``, ``"B"`` or ``"AB"``: the default side(s) that
      :func:`simulate_problem` perturbs (ignored by :func:`perturb_poses`).

    ``rotation`` and ``translation`` are pytree leaves (scalars), so they may be traced:
    ``jax.vmap`` over noise levels works. Amplitudes of 0 switch the noise off.
    """

    kind: str = eqx.field(default="uniform_euler", static=True)
    rotation: float | Float[Array, ""] = 0.5
    translation: float | Float[Array, ""] = 1.0
    condition: str = eqx.field(default="AB", static=True)

    def __check_init__(self):
        if self.kind not in NOISE_KINDS:
            raise ValueError(f"kind must be one of {NOISE_KINDS}, got {self.kind!r}")
        if self.condition not in NOISE_CONDITIONS:
            raise ValueError(f"condition must be one of {NOISE_CONDITIONS}, got {self.condition!r}")
        for name in ("rotation", "translation"):
            value = getattr(self, name)
            if isinstance(value, int | float) and value < 0:
                raise ValueError(f"{name} amplitude must be >= 0, got {value}")


#: Li, Wang & Wu (2010): ``U(-0.5, 0.5)`` deg on each Z-Y-Z Euler angle, ``U(-1, 1)`` mm on
#: each position coordinate, on both ``A`` and ``B``.
PAPER_NOISE = NoiseModel(kind="uniform_euler", rotation=0.5, translation=1.0, condition="AB")

#: No noise at all (``A``, ``B`` exactly consistent up to round-off).
NO_NOISE = NoiseModel(kind="uniform_euler", rotation=0.0, translation=0.0, condition="AB")


class SimulatedProblem(eqx.Module):
    """A synthetic problem: noisy ``A``, ``B`` and the truth ``A_true``, ``B_true``, ``X``, ``Z``.

    ``B_true = Z^-1 A_true X`` exactly (to round-off), so ``A_true X = Z B_true``. Shapes
    ``(..., n, 4, 4)`` for the pose arrays and ``(..., 4, 4)`` for ``X``, ``Z``.
    """

    A: Float[Array, "*batch n 4 4"]
    B: Float[Array, "*batch n 4 4"]
    A_true: Float[Array, "*batch n 4 4"]
    B_true: Float[Array, "*batch n 4 4"]
    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]


def perturb_poses(
    key: PRNGKeyArray, T: Float[ArrayLike, "..."], noise: NoiseModel = PAPER_NOISE
) -> Float[Array, "*batch 4 4"]:
    """``T`` with independent noise on every pose (``noise.condition`` is not used here).

    * ``uniform_euler``: ``(a, b, c) = matrix_to_euler_zyz(R)``; the noisy rotation is
      ``euler_zyz_to_matrix((a, b, c) + deg2rad(U(-r, r)^3))`` and the noisy translation
      ``t + U(-s, s)^3`` with ``r = noise.rotation`` (deg) and ``s = noise.translation``.
      (As in the paper, the size of the resulting rotation perturbation depends on ``b``:
      near gimbal lock the ``a`` and ``c`` increments nearly add up.)
    * ``gaussian_tangent``: right-multiplied (body-frame) noise ``T_noisy = T exp(xi)``,
      ``xi = (rho, omega)`` with ``rho ~ N(0, s^2 I3)``, ``omega ~ N(0, deg2rad(r)^2 I3)``;
      so ``se3_log(T^-1 T_noisy) = xi`` has covariance ``diag(s^2 I3, deg2rad(r)^2 I3)``.

    **Arguments:**

    - `key`: a JAX PRNG key.
    - `T`: poses ``T_a<-b`` (``x_a = R x_b + t``), ``(..., 4, 4)``.
    - `noise`: the noise model (default :data:`PAPER_NOISE`).

    **Returns:**

    The perturbed poses, same shape and dtype as ``T`` (draws in ``T``'s dtype). Works for
    any leading batch shape, under ``jit``/``vmap``/``grad``.
    """
    T = jnp.asarray(T)
    if not jnp.issubdtype(T.dtype, jnp.floating):
        T = T.astype(jnp.zeros(()).dtype)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {T.shape}")
    if noise.kind not in NOISE_KINDS:
        raise ValueError(f"kind must be one of {NOISE_KINDS}, got {noise.kind!r}")
    dtype = T.dtype
    shape = (*T.shape[:-2], 6)  # (rotation 3, translation 3) per pose
    rotation_amplitude = jnp.asarray(noise.rotation, dtype) * _DEG  # radians
    translation_amplitude = jnp.asarray(noise.translation, dtype)
    # One draw of 6 numbers per pose (fewer random kernels: much faster to compile).
    if noise.kind == "uniform_euler":
        u = jax.random.uniform(key, shape, dtype, -1.0, 1.0)
        d_angles = rotation_amplitude * u[..., :3]
        d_t = translation_amplitude * u[..., 3:]
        angles = matrix_to_euler_zyz(T[..., :3, :3])
        return make_pose(euler_zyz_to_matrix(angles + d_angles), T[..., :3, 3] + d_t)

    g = jax.random.normal(key, shape, dtype)
    xi = jnp.concatenate([translation_amplitude * g[..., :3], rotation_amplitude * g[..., 3:]], -1)
    return jnp.einsum("...ij,...jk->...ik", T, se3_exp(xi), precision=_HIGHEST)


def _normalize(v):
    """``v / |v|`` along the last axis (for Gaussian ``v``: a uniform direction)."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


def simulate_problem(
    key: PRNGKeyArray,
    n: int,
    *,
    noise: NoiseModel = PAPER_NOISE,
    condition: str | None = None,
    rotation_spread: float | None = 60.0,
    translation_scale: float = 300.0,
    hand_eye_translation: float = 100.0,
    robot_world_translation: float = 1000.0,
    dtype=None,
) -> SimulatedProblem:
    """Draw one synthetic ``A_i X = Z B_i`` problem with ``n`` pose pairs.

    Ground truth (lengths in mm by default):

    * ``X`` (hand-eye): Haar-uniform rotation, translation of length ``hand_eye_translation``
      in a uniformly random direction. ``Z`` (robot-world): likewise with
      ``robot_world_translation``.
    * ``A_i`` rotations: ``R_mean exp(theta_i u_i)`` with ``R_mean`` Haar-uniform (one per
      problem), axes ``u_i`` uniform on the sphere and angles ``theta_i ~ U(0,
      rotation_spread)`` degrees, so every ``A_i`` is within ``rotation_spread`` of the mean
      orientation (pairwise within twice that). ``rotation_spread=None``: Haar-uniform
      rotations.
    * ``A_i`` positions: uniform in the cube of half-width ``translation_scale`` centred at
      ``2 * translation_scale`` from the origin in a random direction (the robot's workspace).
    * ``B_i = Z^-1 A_i X`` (``se3_inverse``, exact).

    Noise: ``noise`` (default :data:`PAPER_NOISE`) is applied by :func:`perturb_poses` to the
    side(s) given by ``condition`` (``"A"``, ``"B"`` or ``"AB"``; ``None``: ``noise.condition``).
    The unperturbed side is returned bit-for-bit equal to its truth. The truth and the noise
    of each side use separate sub-keys, so one key gives the same ``X``, ``Z``, ``A_true`` for
    every noise level and condition, and the same ``A`` noise for conditions ``"A"`` and
    ``"AB"`` (common random numbers across Monte Carlo conditions).

    **Arguments:**

    - `key`: a JAX PRNG key; `n`: the number of pose pairs.
    - `noise`, `condition`: the noise model and the noisy side(s), see above.
    - `rotation_spread` (degrees), `translation_scale`, `hand_eye_translation`,
      `robot_world_translation` (length units): the geometry, see above.
    - `dtype`: floating dtype of all outputs (default: JAX's default float).

    **Returns:**

    A :class:`SimulatedProblem` with ``A_true X = Z B_true``. Jittable with ``n``,
    ``dtype``, ``condition`` static (and ``rotation_spread`` when it is ``None``).
    """
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    condition = noise.condition if condition is None else condition
    if condition not in NOISE_CONDITIONS:
        raise ValueError(f"condition must be one of {NOISE_CONDITIONS}, got {condition!r}")
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")

    # Few random kernels (one normal for the fixed-size draws, one per n-sized block): the
    # compile time of jax.random grows with the number of calls.
    key_truth, key_noise = jax.random.split(key)
    key_fixed, key_rotations, key_uniform = jax.random.split(key_truth, 3)
    key_noise_a, key_noise_b = jax.random.split(key_noise)
    g = jax.random.normal(key_fixed, (21,), dtype)
    # g: X quaternion (4), X direction (3), Z quaternion (4), Z direction (3),
    #    mean-orientation quaternion (4), workspace-centre direction (3).
    X = make_pose(
        quaternion_to_matrix(g[0:4]),
        jnp.asarray(hand_eye_translation, dtype) * _normalize(g[4:7]),
    )
    Z = make_pose(
        quaternion_to_matrix(g[7:11]),
        jnp.asarray(robot_world_translation, dtype) * _normalize(g[11:14]),
    )
    u = jax.random.uniform(key_uniform, (n, 4), dtype)  # angle fraction (1), position (3)
    if rotation_spread is None:
        R_A = quaternion_to_matrix(jax.random.normal(key_rotations, (n, 4), dtype))  # Haar
    else:
        spread = jnp.asarray(rotation_spread, dtype) * _DEG
        theta = spread * u[:, 0]
        axes = _normalize(jax.random.normal(key_rotations, (n, 3), dtype))
        offsets = so3_exp(theta[:, None] * axes)
        R_mean = quaternion_to_matrix(g[14:18])
        R_A = jnp.einsum("ij,njk->nik", R_mean, offsets, precision=_HIGHEST)
    scale = jnp.asarray(translation_scale, dtype)
    centre = 2.0 * scale * _normalize(g[18:21])
    t_A = centre[None, :] + scale * (2.0 * u[:, 1:] - 1.0)
    A_true = make_pose(R_A, t_A)
    B_true = jnp.einsum("ij,njk,kl->nil", se3_inverse(Z), A_true, X, precision=_HIGHEST)

    A = perturb_poses(key_noise_a, A_true, noise) if "A" in condition else A_true
    B = perturb_poses(key_noise_b, B_true, noise) if "B" in condition else B_true
    return SimulatedProblem(A=A, B=B, A_true=A_true, B_true=B_true, X=X, Z=Z)


def simulate_batch(key: PRNGKeyArray, trials: int, n: int, **kwargs) -> SimulatedProblem:
    """``trials`` independent problems: :func:`simulate_problem` vmapped over split keys.

    **Arguments:**

    - `key`: a JAX PRNG key; `trials`: how many problems; `n`: pose pairs per problem.
    - `kwargs`: those of :func:`simulate_problem`.

    **Returns:**

    A :class:`SimulatedProblem` with fields of shapes ``(trials, n, 4, 4)`` (``A``, ``B``,
    ``A_true``, ``B_true``) and ``(trials, 4, 4)`` (``X``, ``Z``); trial ``i`` equals
    ``simulate_problem(jax.random.split(key, trials)[i], n, **kwargs)``.
    """
    keys = jax.random.split(key, int(trials))
    return jax.vmap(lambda k: simulate_problem(k, n, **kwargs))(keys)
