"""Shared test helpers: random problems, noise, exact 180-degree rotations, error measures.

Error measures are plain NumPy (not jaxcal's own ``rotation_angle``), so a bug in the
geometry cannot hide a bug in a solver.
"""

import contextlib
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jaxcal

METHOD_NAMES = ("dual_quaternion", "kronecker", "zhuang", "shah")
SOLVERS = {name: jaxcal.LINEAR_METHODS[name] for name in METHOD_NAMES}
#: The solvers under ``jax.jit``, shared by all test modules: XLA compilations (one per
#: solver and input shape) dominate the suite's run time, and a shared wrapper compiles
#: each shape once.
JIT = {name: jax.jit(f) for name, f in SOLVERS.items()}
pose_residuals = jax.jit(jaxcal.pose_residuals)
total_error = jax.jit(jaxcal.total_error)
loop_difference = jax.jit(jaxcal.loop_difference)


@jax.jit
def jit_calibrate(A, B):
    """``calibrate(A, B, check=False, warn=False)`` inside a caller's ``jax.jit``: one
    function for every test module, so the tests that call it with the catalogue's shape
    share one compiled program."""
    return jaxcal.calibrate(A, B, check=False, warn=False)


class Problem(NamedTuple):
    """A noise-free (or perturbed) problem as NumPy float64 arrays."""

    A: np.ndarray
    B: np.ndarray
    X: np.ndarray
    Z: np.ndarray


#: Random poses are drawn by :func:`jaxcal.random_pose` into a pool of this fixed size (one
#: XLA compilation for the whole session; JAX's random bits compile slowly on CPU, once
#: per shape) and then sliced into problems.
POOL_SIZE = 2000 * 12


@jax.jit
def _pose_pool(key):
    return jaxcal.random_pose(key, (POOL_SIZE,), 1.0, jnp.float64)


def random_poses(seed: int, count: int, translation_scale: float = 1.0) -> np.ndarray:
    """``count`` poses from :func:`jaxcal.random_pose` (Haar rotations, N(0, s^2) translations)."""
    assert count <= POOL_SIZE
    P = np.array(_pose_pool(jax.random.key(seed)))[:count]
    P[:, :3, 3] *= translation_scale
    return P


def se3_inverse_np(T):
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def random_problem(seed: int, batch=(), n=5, translation_scale=1.0) -> Problem:
    """Noise-free float64 problem(s): ``X, Z, A_i`` from :func:`jaxcal.random_pose` and
    ``B_i = inv(Z) A_i X``; shapes ``(*batch, n, 4, 4)`` and ``(*batch, 4, 4)``."""
    batch = tuple(batch)
    m = int(np.prod(batch, dtype=int))
    P = random_poses(seed, m * (n + 2), translation_scale)
    X = P[:m].reshape(*batch, 4, 4)
    Z = P[m : 2 * m].reshape(*batch, 4, 4)
    A = P[2 * m :].reshape(*batch, n, 4, 4)
    return poses_from(A, X, Z)


def poses_from(A, X, Z) -> Problem:
    """The noise-free problem with the given ``A_i``, ``X`` and ``Z``."""
    A, X, Z = (np.asarray(v, dtype=np.float64) for v in (A, X, Z))
    B = se3_inverse_np(Z)[..., None, :, :] @ A @ X[..., None, :, :]
    return Problem(A, B, X, Z)  # NumPy: slicing them costs no JAX compilation


_se3_exp = jax.jit(jaxcal.se3_exp)


def perturb(seed: int, T, rotation_sigma, translation_sigma, side="right"):
    """``T exp(xi)`` (``side="right"``, noise in T's source frame) or ``exp(xi) T`` (left),
    with ``xi = (rho, omega)``, ``rho ~ N(0, translation_sigma^2 I)`` and
    ``omega ~ N(0, rotation_sigma^2 I)``."""
    rng = np.random.default_rng(seed)
    shape = T.shape[:-2]
    xi = np.concatenate(
        [
            translation_sigma * rng.normal(size=(*shape, 3)),
            rotation_sigma * rng.normal(size=(*shape, 3)),
        ],
        axis=-1,
    )
    E = np.asarray(_se3_exp(xi))
    T = np.asarray(T)
    return T @ E if side == "right" else E @ T


def rot180(axis) -> np.ndarray:
    """The exact rotation by 180 degrees about ``axis``: ``2 a a^T - I``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return 2.0 * np.outer(a, a) - np.eye(3)


#: Exact 180-degree rotations (entries exactly representable where possible).
ROT180 = {
    "x": np.diag([1.0, -1.0, -1.0]),
    "y": np.diag([-1.0, 1.0, -1.0]),
    "z": np.diag([-1.0, -1.0, 1.0]),
    "xy": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),  # (1,1,0)/sqrt2
    "123": rot180([1.0, 2.0, 3.0]),
}


def pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# ----------------------------------------------------------------------------- errors


def rotation_angle_np(R) -> np.ndarray:
    """Geodesic angle of rotation matrices (NumPy, atan2 of the skew and trace parts)."""
    R = np.asarray(R, dtype=np.float64)
    s = 0.5 * np.linalg.norm(
        np.stack(
            [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
            axis=-1,
        ),
        axis=-1,
    )
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def rotation_error(T, T_true) -> np.ndarray:
    """Angle (rad) of ``R^T R_true``."""
    T, T_true = np.asarray(T, np.float64), np.asarray(T_true, np.float64)
    return rotation_angle_np(np.swapaxes(T[..., :3, :3], -1, -2) @ T_true[..., :3, :3])


def translation_error(T, T_true, scale=None) -> np.ndarray:
    """``|t - t_true| / max(|t_true|, scale)``: relative, but not blown up by a tiny ``t``.

    ``scale`` (default 0) is the problem's translation scale; the floor only matters for
    the rare random truth with ``|t_true|`` far below it.
    """
    T, T_true = np.asarray(T, np.float64), np.asarray(T_true, np.float64)
    err = np.linalg.norm(T[..., :3, 3] - T_true[..., :3, 3], axis=-1)
    ref = np.linalg.norm(T_true[..., :3, 3], axis=-1)
    if scale is not None:
        ref = np.maximum(ref, scale)
    return err / ref


def solution_errors(X, Z, X_true, Z_true, scale=None) -> dict[str, np.ndarray]:
    return {
        "rot_X": rotation_error(X, X_true),
        "rot_Z": rotation_error(Z, Z_true),
        "trans_X": translation_error(X, X_true, scale),
        "trans_Z": translation_error(Z, Z_true, scale),
    }


def jaxlie_call(fn, *args):
    """Run ``fn`` (a jaxlie computation) with the default, permissive promotion rules.

    jaxlie broadcasts ``(3, 3)`` against ``(n, 3, 3)`` implicitly, which the suite's
    ``jax_numpy_rank_promotion="raise"`` forbids.
    """
    with jax.numpy_rank_promotion("allow"), jax.numpy_dtype_promotion("standard"):
        return fn(*args)


# ----------------------------------------------------------------------------- nasty cases


def nasty_cases(seed: int = 0) -> dict[str, tuple[Problem, bool]]:
    """Noise-free problems (5 poses each) at the special points of SO(3).

    Returns ``name -> (problem, z_is_180)``; ``z_is_180`` marks the cases where ``R_Z`` is a
    180-degree rotation, Zhuang's documented degeneracy.
    """
    rng = np.random.default_rng(seed)
    pool = iter(random_poses(seed, 200))

    def rand_pose():
        return next(pool)

    def rand_poses(n=5):
        return np.stack([rand_pose() for _ in range(n)])

    I4 = np.eye(4)
    t = np.array([0.3, -0.2, 0.5])
    cases: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, bool]] = {
        "X=I": (I4, rand_pose(), rand_poses(), False),
        "Z=I": (rand_pose(), I4, rand_poses(), False),
        "X=Z=I": (I4, I4, rand_poses(), False),
        "X=Z=I_rotations_only": (pose(np.eye(3), t), pose(np.eye(3), -t), rand_poses(), False),
    }
    for k, R in ROT180.items():
        other = ROT180["xy"] if k != "xy" else ROT180["x"]
        cases[f"X_180_{k}"] = (pose(R, t), rand_pose(), rand_poses(), False)
        cases[f"Z_180_{k}"] = (rand_pose(), pose(R, t), rand_poses(), True)
        cases[f"XZ_180_{k}"] = (pose(R, t), pose(other, -t), rand_poses(), True)
    A180 = np.stack([pose(R, rng.normal(size=3)) for R in ROT180.values()])
    cases["A_180"] = (rand_pose(), rand_pose(), A180, False)
    cases["A_180_X=Z=I"] = (I4, I4, A180, False)
    A_first_identity = rand_poses()
    A_first_identity[0] = I4
    cases["A_0=I"] = (rand_pose(), rand_pose(), A_first_identity, False)
    # relative rotations of exactly 180 degrees between poses (a chain), generic otherwise.
    # (All-pairwise-180 sets such as {P, P R_x, P R_y, P R_z} make the rotation-only problem
    # ambiguous, a property of the data; this chain is not degenerate.)
    P = rand_pose()
    R = {k: pose(v, rng.normal(size=3)) for k, v in ROT180.items()}
    chain = np.stack([P, P @ R["x"], P @ R["x"] @ R["xy"], P @ R["123"], P @ R["123"] @ R["y"]])
    cases["relative_180"] = (rand_pose(), rand_pose(), chain, False)
    cases["relative_180_X_180"] = (pose(ROT180["xy"], t), rand_pose(), chain, False)
    return {k: (poses_from(A, X, Z), z180) for k, (X, Z, A, z180) in cases.items()}


def stack_problems(problems) -> Problem:
    return Problem(*(np.stack(v) for v in zip(*problems, strict=True)))


#: The shared catalogue: few shapes (each new pose bucket, batch size and option set
#: compiles ``calibrate`` for seconds), float64, fixed seeds, noise 0.003 rad and 0.003 of
#: the translation scale on the ``B_i`` (right).
CATALOGUE_N = 5
CATALOGUE_BATCH = 3


def catalogue_problem(n: int = CATALOGUE_N, seed: int = 0) -> Problem:
    """One noisy float64 problem of ``n`` poses (unit-scale translations)."""
    p = random_problem(1000 + seed, n=n)
    return p._replace(B=perturb(2000 + seed, p.B, 0.003, 0.003))


def catalogue_batch(k: int = CATALOGUE_BATCH, n: int = CATALOGUE_N, seed: int = 0) -> Problem:
    """``k`` noisy float64 problems of ``n`` poses, stacked (``catalogue_problem`` seeds
    ``seed .. seed + k - 1``)."""
    return stack_problems([catalogue_problem(n, seed + i) for i in range(k)])


class _Messages(logging.Handler):
    def __init__(self, messages):
        super().__init__()
        self.messages = messages

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def compile_log():
    """``with compile_log() as messages:`` the ``jax`` logger's messages while the block
    runs under ``jax.log_compiles()`` (``"Compiling ..."`` for each program compiled)."""
    messages = []
    handler, logger = _Messages(messages), logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles():
            yield messages
    finally:
        logger.removeHandler(handler)


#: Noise of the sensor model's tests: radians, and units of the unit-scale translations.
SENSOR_SIGMA_R, SENSOR_SIGMA_T = 0.005, 0.01


def sensor_problems(side="AB", n=12, trials=64, seed=0, setup="eye-in-hand") -> Problem:
    """Gaussian noise of the sensor model's own kind: on the flange (``A_i`` right-multiplied
    for eye-in-hand; for eye-to-hand ``A_i = T_flange<-base``, the inverse right-multiplied)
    and on the camera (``B_i`` right-multiplied), ``trials`` problems stacked."""
    probs = []
    for k in range(trials):
        p = random_problem(seed + k, n=n)
        A, B = p.A, p.B
        if "A" in side:
            if setup == "eye-in-hand":
                A = perturb(10_000 + seed + k, A, SENSOR_SIGMA_R, SENSOR_SIGMA_T)
            else:
                inv = np.linalg.inv
                A = inv(perturb(10_000 + seed + k, inv(A), SENSOR_SIGMA_R, SENSOR_SIGMA_T))
        if "B" in side:
            B = perturb(20_000 + seed + k, B, SENSOR_SIGMA_R, SENSOR_SIGMA_T)
        probs.append(p._replace(A=A, B=B))
    return stack_problems(probs)
