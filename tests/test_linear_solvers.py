"""The four linear solvers: exact recovery, special rotations, transformations, gradients.

The default tier solves one shared catalogue of problems (:func:`catalogue`, all with 5
poses) per solver in one batched call, and compiles each solver only a few times: batched,
vmapped, on a single problem and for its gradient. Sweeps over thousands of problems, other
pose counts and float32 are in the slow tier. Every solver is called through ``jax.jit``
except where the eager, validating path is the point of the test.
"""

from functools import cache, partial

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings

import jaxcal
from helpers import (
    JIT,
    METHOD_NAMES,
    SOLVERS,
    Problem,
    loop_difference,
    nasty_cases,
    perturb,
    pose_residuals,
    poses_from,
    random_poses,
    random_problem,
    rotation_angle_np,
    solution_errors,
    stack_problems,
    total_error,
)

# Inside differentiated functions the inputs are perturbed off the exact data (and traced).
UNCHECKED = {name: partial(f, check=False) for name, f in SOLVERS.items()}

#: Zhuang fixes w(q_Z) = 1, which excludes R_Z by 180 degrees (documented); noise-free
#: sweeps drop problems whose R_Z is within this margin (radians) of 180 degrees.
ZHUANG_MARGIN = 1e-3

SWEEP_BATCH = 2000
N_GRAD = 5  # poses per problem of the nasty cases and the gradient tests
ROT_TOL = 1e-9  # rad
TRANS_TOL = 1e-7  # relative


def scale_translations(T, s):
    T = np.array(T)
    T[..., :3, 3] *= s
    return T


def zhuang_ok(Z) -> np.ndarray:
    return rotation_angle_np(np.asarray(Z)[..., :3, :3]) < np.pi - ZHUANG_MARGIN


def assert_recovered(name, sol, prob, mask=None, rot_tol=ROT_TOL, trans_tol=TRANS_TOL, scale=1.0):
    X, Z = np.asarray(sol.X), np.asarray(sol.Z)
    if mask is not None:
        X, Z, prob = X[mask], Z[mask], Problem(*(np.asarray(v)[mask] for v in prob))
    assert np.isfinite(X).all() and np.isfinite(Z).all(), f"{name}: non-finite output"
    errs = solution_errors(X, Z, prob.X, prob.Z, scale)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    assert worst["rot_X"] < rot_tol and worst["rot_Z"] < rot_tol, f"{name}: {worst}"
    assert worst["trans_X"] < trans_tol and worst["trans_Z"] < trans_tol, f"{name}: {worst}"
    return worst


NASTY = nasty_cases()
NASTY_NAMES = list(NASTY)
NASTY_BATCH = stack_problems([p for p, _ in NASTY.values()])
NASTY_Z180 = np.array([z180 for _, z180 in NASTY.values()])
N_NASTY = len(NASTY_NAMES)


@cache
def sweep_problem(n: int) -> Problem:
    """``SWEEP_BATCH`` noise-free problems; for ``n = 5`` the first ones are the nasty cases.

    (Sharing one array shape keeps the number of XLA compilations, which dominate the
    suite's run time, down.)
    """
    prob = random_problem(1000 + n, (SWEEP_BATCH,), n)
    if n == N_GRAD:
        prob = Problem(
            *(np.concatenate([a, b[N_NASTY:]]) for a, b in zip(NASTY_BATCH, prob, strict=True))
        )
    return prob


@cache
def sweep_solution(name: str, n: int):
    prob = sweep_problem(n)
    return JIT[name](prob.A, prob.B)


# ------------------------------------------------------------------------- the catalogue


def _rotations_about(axis, angles):
    """Rotations by ``angles`` about the unit ``axis`` (NumPy, Rodrigues)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.asarray(angles)[:, None, None]
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


def _degenerate_problems(seed, per_case=2, n=N_GRAD) -> Problem:
    """Noise-free problems whose poses do not determine ``X, Z``: rotations about one axis,
    one rotation with pure translations, and ``n`` identical poses (``per_case`` each)."""
    rng = np.random.default_rng(seed)
    P = random_poses(seed, 3 * per_case * 3)
    X, Z = P[: 3 * per_case], P[3 * per_case : 6 * per_case]
    X[:, :3, 3] *= 100.0
    Z[:, :3, 3] *= 1000.0
    A = []
    for k in range(per_case):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R0 = P[6 * per_case + k, :3, :3]
        t = 300.0 * rng.normal(size=(n, 3))
        one_axis = np.zeros((n, 4, 4))
        one_axis[:, :3, :3] = R0 @ _rotations_about(axis, rng.uniform(-1.5, 1.5, n))
        one_axis[:, :3, 3], one_axis[:, 3, 3] = t, 1.0
        pure = one_axis.copy()
        pure[:, :3, :3] = R0
        same = pure.copy()
        same[:, :3, 3] = t[0]
        A += [one_axis, pure, same]
    A = np.stack(A)
    return poses_from(A, X, Z)


@cache
def catalogue() -> tuple[Problem, dict[str, slice]]:
    """The default tier's problems, all with 5 poses, in one batch: noise-free random ones,
    the nasty cases (identities, 180-degree rotations), noisy ones, the same noisy ones in
    millimetres (translations x 1000), and degenerate ones."""
    clean = random_problem(2024, (12,), N_GRAD)
    noisy = random_problem(2025, (6,), N_GRAD)
    noisy = noisy._replace(
        A=perturb(26, noisy.A, np.radians(0.5), 0.01), B=perturb(27, noisy.B, np.radians(0.5), 0.01)
    )
    noisy_mm = Problem(*(scale_translations(T, 1000.0) for T in noisy))
    parts = {
        "clean": clean,
        "nasty": NASTY_BATCH,
        "noisy": noisy,
        "noisy_mm": noisy_mm,
        "degenerate": _degenerate_problems(28),
    }
    slices, start = {}, 0
    for key, prob in parts.items():
        slices[key] = slice(start, start + len(prob.A))
        start += len(prob.A)
    return Problem(*(np.concatenate(v) for v in zip(*parts.values(), strict=True))), slices


@cache
def catalogue_solution(name: str):
    prob, _ = catalogue()
    X, Z = JIT[name](prob.A, prob.B)
    return np.asarray(X), np.asarray(Z)


def part(name: str, key: str):
    """``(problem, X, Z)`` of the catalogue's part ``key``, solved by ``name``."""
    prob, slices = catalogue()
    X, Z = catalogue_solution(name)
    k = slices[key]
    return Problem(*(T[k] for T in prob)), X[k], Z[k]


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_noise_free_recovery(name):
    """Noise-free random problems and every nasty case (identities, exact 180-degree
    rotations of X, Z, A_i and between poses): exact recovery in float64 (1e-9 rad, 1e-7
    relative), except Zhuang's documented exclusion of R_Z at 180 degrees."""
    for key in ("clean", "nasty"):
        prob, X, Z = part(name, key)
        mask = np.ones(len(X), bool)
        if name == "zhuang":
            mask = zhuang_ok(prob.Z) & (~NASTY_Z180 if key == "nasty" else True)
        labels = NASTY_NAMES if key == "nasty" else [f"clean{i}" for i in range(len(X))]
        errs = solution_errors(X, Z, prob.X, prob.Z, 1.0)
        for k, tol in (("rot_X", ROT_TOL), ("rot_Z", ROT_TOL), ("trans_X", TRANS_TOL)):
            bad = [lab for lab, e, m in zip(labels, errs[k], mask, strict=True) if m and e > tol]
            assert not bad, f"{name}: {k} above {tol} for {bad}"
        bad = [
            lab
            for lab, e, m in zip(labels, errs["trans_Z"], mask, strict=True)
            if m and e > TRANS_TOL
        ]
        assert not bad, f"{name}: trans_Z above {TRANS_TOL} for {bad}"


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_unit_equivariance_on_noisy_data(name):
    """Translations x1000 (metres -> millimetres): same rotations, translations x1000."""
    _, X, Z = part(name, "noisy")
    _, Xs, Zs = part(name, "noisy_mm")
    for T, Ts in ((X, Xs), (Z, Zs)):
        np.testing.assert_allclose(Ts[..., :3, :3], T[..., :3, :3], atol=1e-12, rtol=0)
        rel = np.linalg.norm(Ts[..., :3, 3] / 1000.0 - T[..., :3, 3], axis=-1)
        assert (rel / np.linalg.norm(T[..., :3, 3], axis=-1)).max() < 1e-12


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_degenerate_poses_give_finite_rigid_estimates(name):
    """Poses that do not determine X and Z (one rotation axis, pure translations, identical
    poses; ``calibrate`` reports them) still give finite rigid transforms, not NaN."""
    _, X, Z = part(name, "degenerate")
    for T in (X, Z):
        assert np.isfinite(T).all()
        R = T[..., :3, :3]
        np.testing.assert_allclose(
            R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-10
        )


def _project_np(M):
    """Nearest rotation to ``sign(det M) M`` by SVD (NumPy)."""
    M = np.sign(np.linalg.det(M)) * M
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def _translations_np(A, B, R_Z):
    """Least squares ``R_A_i t_X - t_Z = R_Z t_B_i - t_A_i`` (NumPy)."""
    rows = np.concatenate([np.concatenate([a[:3, :3], -np.eye(3)], axis=1) for a in A])
    rhs = np.concatenate([R_Z @ b[:3, 3] - a[:3, 3] for a, b in zip(A, B, strict=True)])
    t = np.linalg.lstsq(rows, rhs, rcond=None)[0]
    return t[:3], t[3:]


def _pose_np(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _kronecker_np(A, B):
    """Li et al.'s eq. (19) by NumPy's lstsq (translations divided by their RMS length),
    projection onto SO(3) by SVD, translations re-solved given R_Z."""
    s = np.sqrt(0.5 * np.mean(np.sum(A[:, :3, 3] ** 2, -1) + np.sum(B[:, :3, 3] ** 2, -1)))
    eye3, rows, rhs = np.eye(3), [], []
    for a, b in zip(A, B, strict=True):
        RA, tA, RB, tB = a[:3, :3], a[:3, 3] / s, b[:3, :3], b[:3, 3] / s
        rows += [np.hstack([np.kron(eye3, RA), -np.kron(RB.T, eye3), np.zeros((9, 6))])]
        rows += [np.hstack([np.zeros((3, 9)), -np.kron(tB[None, :], eye3), RA, -eye3])]
        rhs += [np.zeros(9), -tA]
    u = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    R_X, R_Z = _project_np(u[:9].reshape(3, 3).T), _project_np(u[9:18].reshape(3, 3).T)
    t_X, t_Z = _translations_np(A, B, R_Z)
    return _pose_np(R_X, t_X), _pose_np(R_Z, t_Z)


def _shah_np(A, B):
    """Shah's method in NumPy: top singular vectors of ``sum_i R_B_i (x) R_A_i``."""
    K = sum(np.kron(b[:3, :3], a[:3, :3]) for a, b in zip(A, B, strict=True))
    U, _, Vt = np.linalg.svd(K)
    R_X, R_Z = _project_np(Vt[0].reshape(3, 3).T), _project_np(U[:, 0].reshape(3, 3).T)
    t_X, t_Z = _translations_np(A, B, R_Z)
    return _pose_np(R_X, t_X), _pose_np(R_Z, t_Z)


@pytest.mark.parametrize("name, reference", [("kronecker", _kronecker_np), ("shah", _shah_np)])
def test_noisy_solutions_match_numpy_references(name, reference):
    """On noisy data (where no solver is exact) Kronecker and Shah give what their papers'
    least-squares problems give, computed independently in NumPy (lstsq, SVD)."""
    prob, X, Z = part(name, "noisy")
    for i in range(len(X)):
        X_ref, Z_ref = reference(prob.A[i], prob.B[i])
        np.testing.assert_allclose(X[i], X_ref, rtol=0, atol=1e-10, err_msg=f"{name} X {i}")
        np.testing.assert_allclose(Z[i], Z_ref, rtol=0, atol=1e-10, err_msg=f"{name} Z {i}")


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_one_code_path(name):
    """A leading batch dimension, ``jax.vmap`` and single calls under ``jax.jit`` compute the
    same (to 1e-12) on the whole catalogue (single calls: on problems with a unique
    solution); the solution unpacks as ``X, Z``."""
    prob, slices = catalogue()
    X, Z = catalogue_solution(name)
    vmapped = jax.jit(jax.vmap(UNCHECKED[name]))(prob.A, prob.B)
    np.testing.assert_allclose(np.asarray(vmapped.X), X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(vmapped.Z), Z, rtol=0, atol=1e-12)
    for i in (0, slices["nasty"].start, slices["noisy"].start, slices["noisy_mm"].stop - 1):
        single = JIT[name](prob.A[i], prob.B[i])
        Xi, Zi = single
        assert Xi is single.X and Zi is single.Z
        # 1e-12 relative to the problem's length scale (translations may be in millimetres).
        tol = 1e-12 * max(1.0, float(np.abs(X[i]).max()), float(np.abs(Z[i]).max()))
        np.testing.assert_allclose(np.asarray(Xi), X[i], rtol=0, atol=tol, err_msg=str(i))
        np.testing.assert_allclose(np.asarray(Zi), Z[i], rtol=0, atol=tol, err_msg=str(i))


# ------------------------------------------------------------------------- noise-free recovery


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 5, 10])
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_noise_free_sweep(name, n):
    """Thousands of Haar-random problems, one batched call: exact recovery in float64
    (rotations to 1e-9 rad, translations to 1e-7 relative) at n = 3, 5 and 10."""
    prob = sweep_problem(n)
    first = N_NASTY if n == N_GRAD else 0  # skip the nasty cases (tested below) in the stats
    angles = rotation_angle_np(np.concatenate([prob.X[first:, :3, :3], prob.Z[first:, :3, :3]]))
    assert angles.max() > np.pi - 0.02 and angles.min() < 0.3  # all of SO(3) is visited
    mask = np.ones(SWEEP_BATCH, bool)
    if name == "zhuang":
        mask = zhuang_ok(prob.Z)
        assert (~mask[first:]).mean() < 0.005  # removes a tiny fraction (expected 2 margin/pi)
    sol = sweep_solution(name, n)
    worst = assert_recovered(name, sol, prob, mask)
    print(f"\n{name} n={n}: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


@pytest.mark.parametrize("name", METHOD_NAMES)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-3.0, 3.0))
@settings(max_examples=10)
def test_noise_free_property(name, seed, log_scale):
    """Random single problems (5 poses) with translations from 1e-3 to 1e3 units."""
    prob = random_problem(seed, (), 5)
    s = 10.0**log_scale
    prob = Problem(*(scale_translations(T, s) for T in prob))  # still A X = Z B
    if name == "zhuang":
        assume(bool(zhuang_ok(prob.Z)))
    assert_recovered(name, JIT[name](prob.A, prob.B), prob, scale=s)


# ------------------------------------------------------------------------- special rotations


def test_nasty_cases_are_special():
    """The cases are what they claim: exact identities and exact 180-degree rotations."""
    for name, (p, z180) in NASTY.items():
        aX = rotation_angle_np(p.X[:3, :3])
        aZ = rotation_angle_np(p.Z[:3, :3])
        if "X_180" in name or "XZ_180" in name:
            assert aX == pytest.approx(np.pi, abs=1e-15), name
        if z180:
            assert aZ == pytest.approx(np.pi, abs=1e-15), name
        if name.startswith("X=I") or name.startswith("X=Z=I"):
            assert aX == 0.0
        if name == "A_180":
            np.testing.assert_allclose(rotation_angle_np(p.A[:, :3, :3]), np.pi, atol=1e-15)
        if name.startswith("relative_180"):
            RA = np.asarray(p.A[:, :3, :3])
            for i, j in [(0, 1), (1, 2), (0, 3), (3, 4)]:
                assert rotation_angle_np(RA[i].T @ RA[j]) == pytest.approx(np.pi, abs=1e-12)
        np.testing.assert_allclose(p.A @ p.X, p.Z @ p.B, atol=1e-14)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_nasty_cases(name):
    """Identities and exact 180-degree rotations (of X, Z, A_i, and between poses)."""
    sol = sweep_solution(name, N_GRAD)  # its first problems are the nasty cases
    keep = ~NASTY_Z180 if name == "zhuang" else np.ones(N_NASTY, bool)
    X, Z = np.asarray(sol.X)[:N_NASTY][keep], np.asarray(sol.Z)[:N_NASTY][keep]
    assert np.isfinite(X).all() and np.isfinite(Z).all()
    errs = solution_errors(X, Z, NASTY_BATCH.X[keep], NASTY_BATCH.Z[keep], 1.0)
    names = np.array(NASTY_NAMES)[keep]
    for k, tol in [
        ("rot_X", ROT_TOL),
        ("rot_Z", ROT_TOL),
        ("trans_X", TRANS_TOL),
        ("trans_Z", TRANS_TOL),
    ]:
        bad = names[errs[k] > tol]
        assert not len(bad), f"{name}: {k} above {tol} for {list(bad)}: {errs[k][errs[k] > tol]}"


# ------------------------------------------------------------------------- jit, vmap, dtype


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_jit_vmap_and_batch_dims(name):
    prob = random_problem(7, (2, 3), 5)
    flat = Problem(*(T.reshape(6, *T.shape[2:]) for T in prob))
    batched = JIT[name](prob.A, prob.B)  # (2, 3, n, 4, 4) -> (2, 3, 4, 4)
    assert batched.X.shape == (2, 3, 4, 4) and batched.Z.shape == (2, 3, 4, 4)
    vmapped = jax.jit(jax.vmap(SOLVERS[name]))(flat.A, flat.B)
    singles = [JIT[name](flat.A[i], flat.B[i]) for i in range(6)]
    # the solution unpacks as X, Z
    X, Z = singles[0]
    assert X is singles[0].X and Z is singles[0].Z
    results = {
        "batched": (np.asarray(batched.X).reshape(6, 4, 4), np.asarray(batched.Z).reshape(6, 4, 4)),
        "vmapped": (np.asarray(vmapped.X), np.asarray(vmapped.Z)),
        "singles": (np.stack([s.X for s in singles]), np.stack([s.Z for s in singles])),
    }
    for label, (X, Z) in results.items():
        np.testing.assert_allclose(X, flat.X, atol=1e-12, err_msg=label)
        np.testing.assert_allclose(Z, flat.Z, atol=1e-12, err_msg=label)
        np.testing.assert_allclose(X, results["singles"][0], atol=1e-13, err_msg=label)
        np.testing.assert_allclose(Z, results["singles"][1], atol=1e-13, err_msg=label)


@pytest.mark.slow
def test_map_in_chunks_pads_to_equal_chunks():
    """15 problems in chunks of at most 4: 4 chunks of 4 (one padded copy), reshaped back.
    (A private helper of linear/_batching.py.)"""
    from jaxcal.linear._batching import map_in_chunks

    x = jnp.arange(3 * 5 * 2, dtype=jnp.float64).reshape(3, 5, 2)
    seen = []

    def fn(v, u):
        seen.append(v.shape)
        return {"sum": jnp.sum(v, axis=-1), "twice": 2.0 * u}

    out = map_in_chunks(fn, (3, 5), x, x[..., 0], chunk=4)
    assert seen == [(4, 2)]  # traced once, on one chunk
    np.testing.assert_array_equal(out["sum"], np.sum(np.asarray(x), axis=-1))
    np.testing.assert_array_equal(out["twice"], 2.0 * np.asarray(x[..., 0]))
    whole = map_in_chunks(fn, (3, 5), x, x[..., 0], chunk=15)  # one chunk: fn on the batch
    assert seen[-1] == (3, 5, 2) and whole["sum"].shape == (3, 5)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_large_batches_in_chunks(name):
    """A large batch of 2 x 700 noisy problems (large enough to be solved in chunks) equals
    the solver vmapped over single problems."""
    prob = random_problem(11, (2, 700), 5)
    A = perturb(12, prob.A, 0.01, 0.01)
    chunked = JIT[name](A, prob.B)
    single = jax.jit(jax.vmap(jax.vmap(UNCHECKED[name])))(A, prob.B)
    for T, ref in ((chunked.X, single.X), (chunked.Z, single.Z)):
        assert T.shape == (2, 700, 4, 4)
        np.testing.assert_allclose(T, ref, rtol=0, atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_float32(name):
    """float32 in, float32 out, accurate to float32 round-off amplified by conditioning
    (1e-3 on 1000 random 5-pose problems; Zhuang's conditioning degrades near its excluded
    R_Z of 180 degrees)."""
    prob = sweep_problem(5)
    prob = Problem(*(T[:1000] for T in prob))
    sol = JIT[name](prob.A.astype(np.float32), prob.B.astype(np.float32))
    assert sol.X.dtype == jnp.float32 and sol.Z.dtype == jnp.float32
    mask = zhuang_ok(prob.Z) if name == "zhuang" else None
    worst = assert_recovered(name, sol, prob, mask, rot_tol=1e-3, trans_tol=1e-3)
    print(f"\n{name} float32: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 4])
def test_kronecker_float32_few_poses(n):
    """float32 Kronecker with 3 and 4 poses of the paper's distribution, noise-free: the
    normal equations square condition numbers of up to 7e4, too much for float32, so
    float32 solves by QR; rotations to 1e-4 rad, translations to 1e-2 relative."""
    prob = jaxcal.simulate_batch(jax.random.key(5), 1000, n, noise=jaxcal.NO_NOISE)
    sol = JIT["kronecker"](prob.A.astype(jnp.float32), prob.B.astype(jnp.float32))
    assert sol.X.dtype == jnp.float32
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z, scale=100.0)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-4, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-2, worst


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 4])
def test_zhuang_float64_few_poses(n):
    """Zhuang in float64 with 3 and 4 poses of the paper's distribution, noise-free, ``R_Z``
    away from 180 degrees: the ridge ladder of its normal equations (16 eps first) keeps the
    rotations to 1e-8 rad."""
    prob = jaxcal.simulate_batch(jax.random.key(5), 1000, n, noise=jaxcal.NO_NOISE)
    sol = JIT["zhuang"](prob.A, prob.B)
    mask = zhuang_ok(prob.Z)
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z, scale=100.0)
    worst = {k: float(np.max(v[mask])) for k, v in errs.items()}
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-8, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-7, worst


@pytest.mark.slow
def test_kronecker_float64_few_poses():
    """Kronecker in float64 with 3 poses of the paper's distribution, noise-free. These 1000
    problems hold one whose rotations nearly share an axis (lambda_min of the translations'
    normal matrix 3e-7 W), where a large ridge on the 6 x 6 inverse would bias the 9 x 9
    Schur complement: rotations to 1e-7 rad, translations to 1e-3 relative."""
    prob = jaxcal.simulate_batch(jax.random.key(3), 1000, 3, noise=jaxcal.NO_NOISE)
    sol = JIT["kronecker"](prob.A, prob.B)
    errs = solution_errors(sol.X, sol.Z, prob.X, prob.Z)
    worst = {k: float(np.max(v)) for k, v in errs.items()}
    print(worst)
    assert max(worst["rot_X"], worst["rot_Z"]) < 1e-7, worst
    assert max(worst["trans_X"], worst["trans_Z"]) < 1e-3, worst


def _degenerate_batch(per_case=4, n=8):
    """Noise-free problems whose poses do not determine ``X, Z``: rotations about one axis,
    one rotation with pure translations, and ``n`` identical poses (``per_case`` each)."""
    k = jax.random.split(jax.random.key(11), 6)
    T = 3 * per_case
    axis = jax.random.normal(k[0], (per_case, 1, 3))
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    angles = jax.random.uniform(k[1], (per_case, n, 1), minval=-1.5, maxval=1.5)
    R0 = jaxcal.random_rotation(k[2], (per_case, 1))
    t = 300.0 * jax.random.normal(k[3], (per_case, n, 3))
    one_rotation = jnp.broadcast_to(R0, (per_case, n, 3, 3))
    R = jnp.concatenate([R0 @ jaxcal.so3_exp(angles * axis), one_rotation, one_rotation])
    t = jnp.concatenate([t, t, jnp.broadcast_to(t[:, :1], t.shape)])
    A = jaxcal.make_pose(R, t)
    X = jaxcal.random_pose(k[4], (T,), 100.0, jnp.float64)
    Z = jaxcal.random_pose(k[5], (T,), 1000.0, jnp.float64)
    return A, jaxcal.se3_inverse(Z)[:, None] @ A @ X[:, None]


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_degenerate_poses_give_finite_values_and_gradients(name, dtype):
    """Degenerate poses (which ``calibrate`` reports) give finite estimates and gradients,
    in float32 too (where a ridge of 1e-10 is lost to round-off) and for identical poses
    (where the rounding of the Kronecker Schur complement exceeds the plain ridge)."""
    A, B = (T.astype(dtype) for T in _degenerate_batch())
    sol = JIT[name](A, B)
    for T in (sol.X, sol.Z):
        assert T.dtype == dtype and np.all(np.isfinite(np.asarray(T)))
        R = np.asarray(T[..., :3, :3], np.float64)
        np.testing.assert_allclose(
            R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5
        )

    def f(A, B):
        X, Z = UNCHECKED[name](A, B)
        return jnp.sum(X) + jnp.sum(Z)

    grads = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))(A, B)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_array_cholesky_against_numpy():
    """``upper_cholesky`` and ``cholesky_solve`` (the LAPACK-free factorisation) against
    numpy on a 12 x 12 SPD matrix of condition ~1e6; NaN, as LAPACK's, for an indefinite
    one."""
    from jaxcal.geometry import _linalg

    if not hasattr(_linalg, "upper_cholesky"):
        pytest.skip("geometry/_linalg.py has no array Cholesky")
    cholesky_solve, upper_cholesky = _linalg.cholesky_solve, _linalg.upper_cholesky

    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    N = (Q * np.logspace(0, 6, 12)) @ Q.T
    b = rng.normal(size=12)
    R = np.asarray(jax.jit(upper_cholesky)(jnp.asarray(N)))
    np.testing.assert_allclose(R, np.linalg.cholesky(N).T, rtol=0, atol=1e-12 * np.abs(R).max())
    x = np.asarray(jax.jit(cholesky_solve)(jnp.asarray(R), jnp.asarray(b)))
    expected = np.linalg.solve(N, b)
    assert np.abs(x - expected).max() < 1e-9 * np.abs(expected).max()
    assert np.isnan(np.asarray(upper_cholesky(jnp.asarray(N - 2.0 * np.eye(12))))).any()


def test_translation_pair_inverse():
    """The closed-form inverse of ``[[W I, -M], [-M^T, W I]] + delta I`` (the translations'
    normal matrix) against numpy: well posed and nearly singular with the ridge
    ``16 eps W``, singular (a single rotation) with ``RIDGE W``."""
    from scipy.spatial.transform import Rotation

    from jaxcal.geometry._linalg import RIDGE, translation_pair_inverse

    R = random_poses(5, 6)[:, :3, :3]
    w = np.linspace(0.5, 2.0, 6)
    W = np.sum(w)
    eps16 = 16.0 * np.finfo(np.float64).eps
    # Nearly singular: rotations about axes 1e-4 apart, lambda_min(N) = 1e-8 W.
    angles = np.linspace(0.3, 2.5, 6)[:, None]
    tilt = 1e-4 * np.random.default_rng(6).normal(size=(6, 3))
    R_near = Rotation.from_rotvec(angles * (np.array([[0.0, 0.0, 1.0]]) + tilt)).as_matrix()
    # Singular N: the ridged matrix has condition ~1 / RIDGE, so both inverses are exact only
    # to ~1e10 eps. Nearly singular: condition 1e8, numpy's inverse exact to ~2e-8 (with the
    # singular case's ridge they would differ by 1e-2). Well posed: round-off.
    cases = (
        (np.sum(w[:, None, None] * R, axis=0), eps16, 1e-12),
        (np.sum(w[:, None, None] * R_near, axis=0), eps16, 1e-8),
        (W * R[0], RIDGE, 1e-4),
    )
    for M, ridge, tol in cases:
        N = np.block([[W * np.eye(3), -np.asarray(M)], [-np.asarray(M).T, W * np.eye(3)]])
        print(f"lambda_min(N) / W = {np.linalg.eigvalsh(N)[0] / float(W):.1e}")
        expected = np.linalg.inv(N + ridge * float(W) * np.eye(6))
        got = np.asarray(jax.jit(translation_pair_inverse)(W, M))
        assert np.all(np.isfinite(got))
        err = np.abs(got - expected).max() / np.abs(expected).max()
        print(f"ridge {ridge:.1e}: {err:.1e} of the largest entry from numpy")
        assert err < tol


@pytest.mark.slow
def test_translation_moments_from_pose_product():
    """The moments read from the poses' product ``sum w B (x) A`` (the Kronecker solver's
    path) equal the direct sums (Shah's and Zhuang's), weights included."""
    from jaxcal.linear._translation import pose_product, translation_moments

    prob = random_problem(21, (), 7)
    A, B = jnp.asarray(prob.A), jnp.asarray(prob.B)
    w = jnp.linspace(0.0, 2.0, 7)
    direct = translation_moments(A, B, w)
    via_product = translation_moments(A, B, w, pose_product(A, B, w))
    for name, a, b in zip(direct._fields, direct, via_product, strict=True):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=1e-13, atol=1e-11, err_msg=name
        )
    RA, tA, tB = np.asarray(A)[:, :3, :3], np.asarray(A)[:, :3, 3], np.asarray(B)[:, :3, 3]
    wn = np.asarray(w)
    np.testing.assert_allclose(np.asarray(direct.S_A), np.einsum("n,nij->ij", wn, RA), rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(direct.tB_RA), np.einsum("n,na,nce->ace", wn, tB, RA), rtol=1e-13, atol=1e-11
    )
    np.testing.assert_allclose(
        np.asarray(direct.RAt_tA), np.einsum("n,nce,nc->e", wn, RA, tA), rtol=1e-13, atol=1e-11
    )


# ------------------------------------------------------------------------- gradients


def _objective(name):
    """``f(eps, A, B, W1, W2) = sum(X W1) + sum(Z W2)`` for the solution of the perturbed
    problem ``A_i exp(eps_i)``, ``B_i exp(eps_(n+i))``."""

    def f(eps, A, B, W1, W2):
        Ap = A @ jaxcal.se3_exp(eps[:N_GRAD])
        Bp = B @ jaxcal.se3_exp(eps[N_GRAD:])
        X, Z = UNCHECKED[name](Ap, Bp)
        return jnp.sum(X * W1) + jnp.sum(Z * W2)

    return f


FD_STEP = 1e-6
N_DIRECTIONS = 3


@cache
def _value_and_grad(name):
    """Jitted, vmapped ``value_and_grad`` of the objective: one compilation per solver gives
    both the gradients (at eps = 0) and the finite differences (values at eps = +-h d)."""
    f = _objective(name)
    return jax.jit(jax.vmap(jax.value_and_grad(f), in_axes=(0, 0, 0, None, None)))


@cache
def gradient_problems():
    """Noise-free random problems, the nasty cases, and noisy problems, all with 5 poses."""
    clean = random_problem(11, (4,), N_GRAD)
    noisy = random_problem(12, (4,), N_GRAD)
    noisy = noisy._replace(A=perturb(13, noisy.A, 0.01, 0.01), B=perturb(14, noisy.B, 0.01, 0.01))
    degenerate = _degenerate_problems(29, per_case=1)
    A = np.concatenate([clean.A, NASTY_BATCH.A, noisy.A, degenerate.A])
    B = np.concatenate([clean.B, NASTY_BATCH.B, noisy.B, degenerate.B])
    labels = [f"clean{i}" for i in range(4)] + NASTY_NAMES + [f"noisy{i}" for i in range(4)]
    labels += [f"degenerate{i}" for i in range(len(degenerate.A))]
    z180 = np.concatenate([np.zeros(4, bool), NASTY_Z180, np.zeros(4 + len(degenerate.A), bool)])
    return A, B, labels, z180


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_gradients_match_finite_differences(name):
    """d(sum X W1 + Z W2)/d(tangent perturbations of A_i, B_i) is finite and matches FD.

    On noise-free data (exactly zero singular values / eigenvalue gaps among unused
    eigenvectors), on every nasty case (identities, 180 degrees) and on noisy data; on
    degenerate poses (not compared: their solution is not unique) it is finite.
    """
    A, B, labels, z180 = gradient_problems()
    rng = np.random.default_rng(15)
    W1, W2 = rng.normal(size=(2, 4, 4))
    D = rng.normal(size=(A.shape[0], N_DIRECTIONS, 2 * N_GRAD, 6))
    nb, k = A.shape[0], N_DIRECTIONS
    # per problem: eps = 0, then +h d_j and -h d_j for each direction
    eps = np.concatenate([np.zeros_like(D[:, :1]), FD_STEP * D, -FD_STEP * D], axis=1)
    rep = lambda T: np.repeat(T, 2 * k + 1, axis=0)
    values, grads = _value_and_grad(name)(eps.reshape(-1, 2 * N_GRAD, 6), rep(A), rep(B), W1, W2)
    values = np.asarray(values).reshape(nb, 2 * k + 1)
    g = np.asarray(grads).reshape(nb, 2 * k + 1, 2 * N_GRAD, 6)[:, 0]
    fd = (values[:, 1 : k + 1] - values[:, k + 1 :]) / (2 * FD_STEP)
    keep = ~z180 if name == "zhuang" else np.ones(len(labels), bool)
    finite = np.isfinite(g).all(axis=(1, 2))
    assert finite[keep].all(), f"{name}: non-finite gradient for {np.array(labels)[keep & ~finite]}"
    keep &= ~np.char.startswith(np.array(labels), "degenerate")
    directional = np.einsum("bij,bkij->bk", g, np.asarray(D))
    scale = np.linalg.norm(g.reshape(len(labels), -1), axis=-1)[:, None]
    assert (scale[keep] > 0).all()  # a zero gradient would make the comparison vacuous
    err = np.abs(directional - fd) / np.maximum(np.abs(fd), 0.1 * scale)
    worst = err.max(axis=1)
    bad = [
        (lab, float(e))
        for lab, e, kept in zip(labels, worst, keep, strict=True)
        if kept and e > 1e-5
    ]
    assert not bad, f"{name}: gradient vs finite differences: {bad}"
    print(
        f"\n{name}: gradient vs central differences, worst relative error {worst[keep].max():.1e}"
    )


# ------------------------------------------------------------------------- unit equivariance


@cache
def noisy_problem():
    prob = sweep_problem(10)
    # 0.5 degree / 1% of the translation scale
    return prob._replace(
        A=perturb(21, prob.A, np.radians(0.5), 0.01), B=perturb(22, prob.B, np.radians(0.5), 0.01)
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_unit_equivariance(name):
    """Translations x1000 (metres -> millimetres): same rotations, translations x1000."""
    prob = noisy_problem()
    s = 1000.0
    sol = JIT[name](prob.A, prob.B)
    sol_s = JIT[name](scale_translations(prob.A, s), scale_translations(prob.B, s))
    for T, Ts in ((sol.X, sol_s.X), (sol.Z, sol_s.Z)):
        T, Ts = np.asarray(T), np.asarray(Ts)
        np.testing.assert_allclose(Ts[..., :3, :3], T[..., :3, :3], atol=1e-12, rtol=0)
        rel = np.linalg.norm(Ts[..., :3, 3] / s - T[..., :3, 3], axis=-1) / np.linalg.norm(
            T[..., :3, 3], axis=-1
        )
        assert rel.max() < 1e-12, rel.max()


@pytest.mark.slow
@pytest.mark.parametrize("weighted", [False, True])
def test_kronecker_solves_the_papers_tall_system(weighted):
    """The block-eliminated normal equations give the least-squares solution of eq. (19):
    the explicit 12n x 24 system (translations divided by the solver's scale, rows weighted
    by sqrt(w_i)) solved by numpy's lstsq, before the projection onto SO(3)."""
    from jaxcal.linear._kronecker import _unprojected_solution
    from jaxcal.linear._solution import translation_scale

    prob = noisy_problem()
    A, B = jnp.asarray(prob.A[0]), jnp.asarray(prob.B[0])
    n = A.shape[0]
    w = jnp.linspace(0.5, 2.0, n) if weighted else jnp.ones(n)
    x, z, t, _ = jax.jit(_unprojected_solution)(A, B, w)
    s = float(translation_scale(A, B, w))
    An, Bn, wn = np.asarray(A), np.asarray(B), np.asarray(w)
    eye3, rows, rhs = np.eye(3), [], []
    for i in range(n):
        RA, tA, RB, tB = An[i, :3, :3], An[i, :3, 3] / s, Bn[i, :3, :3], Bn[i, :3, 3] / s
        rot = np.hstack([np.kron(eye3, RA), -np.kron(RB.T, eye3), np.zeros((9, 6))])
        tra = np.hstack([np.zeros((3, 9)), -np.kron(tB[None, :], eye3), RA, -eye3])
        rows += [np.sqrt(wn[i]) * rot, np.sqrt(wn[i]) * tra]
        rhs += [np.zeros(9), -np.sqrt(wn[i]) * tA]
    u, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    np.testing.assert_allclose(np.asarray(x), u[:9], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(z), u[9:18], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(t) / s, u[18:], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_dual_quaternion_gram_equals_the_stacked_systems_gram():
    """The Gram matrix from the dual quaternions' second moment equals ``sum_i w_i T_i^T T_i``
    of the stacked 8n x 16 system (numpy), on noisy data and at SO(3)'s special points."""
    from jaxcal.linear._dual_quaternion import dual_quaternion_gram, dual_quaternion_system

    prob = noisy_problem()
    cases = [(prob.A[0], prob.B[0])]
    cases += [(p.A, p.B) for p, _ in nasty_cases().values()]
    for A, B in cases:
        w = jnp.linspace(0.0, 2.0, A.shape[0])  # one pose of weight 0
        T = np.asarray(jax.jit(dual_quaternion_system)(A, B, w))
        expected = np.einsum("nji,n,njk->ik", T, np.asarray(w), T)
        G = np.asarray(jax.jit(dual_quaternion_gram)(A, B, w))
        scale = np.abs(expected).max()
        np.testing.assert_allclose(G, expected, rtol=0, atol=1e-14 * scale)


# ------------------------------------------------------------------------- residuals


def test_residuals_zero_on_exact_solutions(problem):
    A, B, X_true, Z_true = problem
    assert float(total_error(A, B, X_true, Z_true)) < 1e-26
    r = pose_residuals(A, B, X_true, Z_true)
    assert r.rotation_deg.shape == (5,) and r.translation.shape == (5,)
    assert float(np.max(r.rotation_deg)) < 1e-10 and float(np.max(r.translation)) < 1e-13
    D = np.asarray(loop_difference(A, B, X_true, Z_true))
    assert D.shape == (5, 4, 4) and np.abs(D).max() < 1e-14
    for name in METHOD_NAMES:
        X, Z = JIT[name](A, B)
        assert float(total_error(A, B, X, Z)) < 1e-24, name
        r = pose_residuals(A, B, X, Z)
        assert float(np.max(r.rotation_deg)) < 1e-9 and float(np.max(r.translation)) < 1e-12, name


def test_residuals_match_numpy():
    prob = noisy_problem()
    A, B = np.asarray(prob.A[:20]), np.asarray(prob.B[:20])
    X, Z = np.asarray(prob.X[:20]), np.asarray(prob.Z[:20])
    E = np.asarray(total_error(A, B, X, Z))
    res = pose_residuals(A, B, X, Z)
    res_rot, res_trans = np.asarray(res.rotation_deg), np.asarray(res.translation)
    assert res_rot.shape == (20, 10)
    for b in range(20):
        D = [A[b, i] @ X[b] - Z[b] @ B[b, i] for i in range(10)]
        np.testing.assert_allclose(E[b], sum(np.sum(d * d) for d in D), rtol=1e-12)
        for i in range(10):
            AX, ZB = A[b, i] @ X[b], Z[b] @ B[b, i]
            dR = AX[:3, :3].T @ ZB[:3, :3]
            ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            np.testing.assert_allclose(res_rot[b, i], ang, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(
                res_trans[b, i], np.linalg.norm(AX[:3, 3] - ZB[:3, 3]), rtol=1e-12
            )
    # and E splits into a rotation and a translation part
    RA, tA, RB, tB = A[..., :3, :3], A[..., :3, 3], B[..., :3, :3], B[..., :3, 3]
    RX, tX, RZ, tZ = X[:, None, :3, :3], X[:, None, :3, 3], Z[:, None, :3, :3], Z[:, None, :3, 3]
    rot = np.sum((RA @ RX - RZ @ RB) ** 2, axis=(-3, -2, -1))
    tr = np.sum(
        (
            np.einsum("bnij,bnj->bni", RA, np.broadcast_to(tX, tA.shape))
            + tA
            - np.einsum("bnij,bnj->bni", np.broadcast_to(RZ, RA.shape), tB)
            - tZ
        )
        ** 2,
        axis=(-2, -1),
    )
    np.testing.assert_allclose(E, rot + tr, rtol=1e-12)
