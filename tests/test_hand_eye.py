"""The hand-eye equation ``A_k X = X B_k``: relative motions, the three closed-form solvers,
the refinement, its covariance and its verdict.

Every refined fit uses one shape: a batch of :data:`BATCH` problems of :data:`N` stations,
consecutive motions (one compiled program per start method).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from helpers import perturb, pose, random_problem, rot180, se3_inverse_np
from jaxcal.axxb._hand_eye import ROUNDS

BATCH, N = 16, 8
METHODS = tuple(jaxcal.HAND_EYE_METHODS)


def exact_problem(seed=0):
    return random_problem(seed, (BATCH,), N)


def motions_of(A, B, pairing="consecutive"):
    m = jaxcal.relative_motions(A, B, pairing)
    return np.asarray(m.A), np.asarray(m.B), np.asarray(m.weights)


def special_X():
    """Identity, 180 degrees about x and about a skew axis, and a random ``X``."""
    p = exact_problem(3)
    Xs = np.array(p.X)
    Xs[0] = np.eye(4)
    Xs[1] = pose(rot180([1.0, 0.0, 0.0]), [0.1, -0.2, 0.3])
    Xs[2] = pose(rot180([1.0, 2.0, -0.5]), [0.0, 0.0, 0.0])
    B = se3_inverse_np(p.Z)[:, None] @ p.A @ Xs[:, None]
    return p.A, B, Xs


@pytest.mark.parametrize("pairing", jaxcal.PAIRINGS)
def test_relative_motions_satisfy_the_hand_eye_equation(pairing):
    p = exact_problem()
    m = jaxcal.relative_motions(p.A, p.B, pairing, min_rotation_deg=60.0)
    count = {"consecutive": N - 1, "all": N * (N - 1) // 2, "keyframes": N - 1}[pairing]
    assert m.A.shape == (BATCH, count, 4, 4)
    X = p.X[:, None]
    assert np.max(np.abs(np.asarray(m.A) @ X - X @ np.asarray(m.B))) < 1e-12
    first, second = np.asarray(m.first), np.asarray(m.second)
    Ai = np.take_along_axis(p.A, first[..., None, None], axis=1)
    Aj = np.take_along_axis(p.A, second[..., None, None], axis=1)
    assert np.allclose(np.asarray(m.A), se3_inverse_np(Aj) @ Ai, atol=1e-12)
    if pairing == "keyframes":
        angle = np.degrees(np.asarray(jaxcal.rotation_angle(np.asarray(m.A)[..., :3, :3])))
        w = np.asarray(m.weights)
        assert np.all((w > 0) == (angle >= 60.0))
        assert 0 < w.sum() < w.size


@pytest.mark.parametrize("method", METHODS)
def test_closed_form_solvers_recover_X_exactly(method):
    A, B, X = special_X()
    mA, mB, _ = motions_of(A, B)
    X_est = np.asarray(jaxcal.HAND_EYE_METHODS[method](mA, mB))
    err = np.max(np.abs(X_est - X), axis=(-2, -1))
    # Tsai--Lenz divides by cos(theta_X / 2): a 180-degree X is its singular case.
    tol = np.where(np.arange(BATCH) < 3, 1e-9 if method != "tsai_lenz" else 1e-6, 1e-9)
    assert np.all(err[3:] < 1e-9)
    assert np.all(err < tol), err


def test_refined_noise_free_fit_is_exact_with_a_tiny_covariance():
    A, B, X = special_X()
    he = jaxcal.hand_eye(A, B, "park_martin", pairing="consecutive")
    assert np.max(np.abs(np.asarray(he.X) - X)) < 1e-9
    assert np.all(np.asarray(jaxcal.status_names(he.status)) == "successful")
    assert np.all(np.isfinite(np.asarray(he.covariance)))
    assert np.max(np.asarray(he.rotation_std_deg)) < 1e-3
    assert np.all(np.asarray(he.num_steps) <= 2 * ROUNDS)


def small_motion_problem(seed, noise):
    """Stations within 50 degrees of one pose (every motion turns less than 100 degrees),
    translations scaled so that the motions' RMS translation is 1, pose noise ``noise``."""
    p = exact_problem(seed)
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(BATCH, N, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    omega = axis * rng.uniform(0.0, np.radians(50.0), size=(BATCH, N, 1))
    A = np.array(p.A)
    A[..., :3, :3] = p.A[:, :1, :3, :3] @ np.asarray(jaxcal.so3_exp(omega))
    B = se3_inverse_np(p.Z)[:, None] @ A @ p.X[:, None]
    A, B = perturb(seed + 1, A, noise, noise), perturb(seed + 2, B, noise, noise)
    mA, mB, w = motions_of(A, B, "all")
    s = float(np.sqrt(np.mean(np.sum(mA[0, :, :3, 3] ** 2 + mB[0, :, :3, 3] ** 2, -1)) / 2))
    A[..., :3, 3] /= s
    B[..., :3, 3] /= s
    X = np.array(p.X[0])
    X[:3, 3] /= s
    return A[0], B[0], X


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("noise", [0.0, 2e-3])
def test_closed_form_solvers_agree_with_opencv(method, noise):
    """OpenCV's ``calibrateHandEye`` on the same stations (all pairs, as it pairs them).
    Agreement holds where both solve the same equations: motions below 120 degrees (OpenCV's
    quaternions have no fixed sign beyond, so its Tsai and Daniilidis rows lose theirs) and a
    unit RMS translation (OpenCV's Daniilidis does not normalise the length unit)."""
    cv2 = pytest.importorskip("cv2")
    flag = {"tsai_lenz": "TSAI", "park_martin": "PARK", "daniilidis": "DANIILIDIS"}[method]
    A, B, X = small_motion_problem(5, noise)
    mA, mB, _ = motions_of(A, B, "all")
    ours = np.asarray(jaxcal.HAND_EYE_METHODS[method](mA, mB))
    Hc = se3_inverse_np(B)  # T_cam<-board
    R, t = cv2.calibrateHandEye(
        list(A[:, :3, :3]),
        list(A[:, :3, 3]),
        list(Hc[:, :3, :3]),
        list(Hc[:, :3, 3]),
        method=getattr(cv2, f"CALIB_HAND_EYE_{flag}"),
    )
    # OpenCV 5.1's Tsai differs from its published equations on noisy data (by 3e-4 here;
    # tsai_reference, a NumPy transcription of them, agrees with jaxcal to round-off).
    tol = 1e-3 if (method == "tsai_lenz" and noise > 0) else 1e-9
    assert np.max(np.abs(ours[:3, :3] - R)) < tol
    assert np.max(np.abs(ours[:3, 3] - t[:, 0])) < tol
    if method == "tsai_lenz":
        assert np.max(np.abs(ours[:3, :3] - tsai_reference(mA, mB))) < 1e-12
    if noise == 0.0:
        assert np.max(np.abs(ours - X)) < 1e-9


def tsai_reference(A, B):
    """Tsai & Lenz's rotation in NumPy: ``P = 2 sin(theta/2) axis`` from the angle and axis of
    each motion, ``skew(P_A + P_B) P' = P_B - P_A`` by ``lstsq``, ``P = 2 P' / sqrt(1 + |P'|^2)``
    and Rodrigues' formula for the rotation by ``2 asin(|P| / 2)`` about ``P``."""

    def modified_rodrigues(R):
        angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        return 2 * np.sin(angle / 2) * axis / np.linalg.norm(axis)

    def skew(v):
        return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])

    rows, rhs = [], []
    for a, b in zip(A, B, strict=True):
        pa, pb = modified_rodrigues(a[:3, :3]), modified_rodrigues(b[:3, :3])
        rows.append(skew(pa + pb))
        rhs.append(pb - pa)
    p = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    P = 2 * p / np.sqrt(1 + p @ p)
    angle = 2 * np.arcsin(np.linalg.norm(P) / 2)
    K = skew(P / np.linalg.norm(P))
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_refinement_beats_the_closed_form_and_its_covariance_is_calibrated():
    """Noise on every absolute pose; the refinement's station model is the loop-error model
    of the absolute poses, so its covariance should have NEES near 6 (chi^2_6)."""
    errors, nees = {}, []
    for seed in range(4):
        p = exact_problem(10 + seed)
        A = perturb(20 + seed, p.A, 1e-3, 1e-3)
        B = perturb(30 + seed, p.B, 1e-3, 1e-3)
        mA, mB, _ = motions_of(A, B)
        he = jaxcal.hand_eye(A, B, "park_martin", pairing="consecutive")
        for refine, X in ((False, jaxcal.park_martin(mA, mB)), (True, he.X)):
            d = np.asarray(jaxcal.se3_log(se3_inverse_np(np.asarray(X)) @ p.X))
            errors.setdefault(refine, []).append(np.linalg.norm(d[:, :3], axis=1))
        C = np.asarray(he.covariance)
        nees.append(np.einsum("bi,bij,bj->b", d, np.linalg.inv(C), d))
    e_lin, e_ref = (np.median(np.concatenate(errors[k])) for k in (False, True))
    print(f"t_X error median: closed form {e_lin:.3g}, refined {e_ref:.3g}")
    assert e_ref < 0.8 * e_lin
    mean = float(np.mean(np.concatenate(nees)))
    print(f"mean NEES {mean:.2f} (chi^2_6: 6)")
    assert 4.5 < mean < 8.0


def test_keyframe_pairing_refines_on_the_keyframe_chain():
    """With ``pairing="keyframes"`` the motions between keyframes are used (the other slots
    have weight 0): noise-free recovery, and residuals only where a keyframe was kept."""
    p = exact_problem(4)
    he = jaxcal.hand_eye(p.A, p.B, pairing="keyframes")
    assert np.max(np.abs(np.asarray(he.X) - p.X)) < 1e-9
    kept = np.asarray(jaxcal.relative_motions(p.A, p.B, "keyframes").weights) > 0
    assert np.all(np.asarray(he.translation_residuals)[~kept] == 0.0)
    with pytest.raises(ValueError, match="weights with pairing='keyframes'"):
        jaxcal.hand_eye(p.A, p.B, pairing="keyframes", weights=np.ones(N - 1))


def test_batch_jit_and_vmap_compute_the_same_fit():
    p = exact_problem(7)
    A = perturb(8, p.A, 1e-3, 1e-3)

    def fit(a, b):
        return jaxcal.hand_eye(a, b, pairing="consecutive", check=False)

    batch = fit(A, p.B)
    jitted = jax.jit(fit)(A[0], p.B[0])
    mapped = jax.vmap(fit)(A, p.B)
    first = jax.tree_util.tree_map(lambda x: x[0], batch)
    for other, ref in ((jitted, first), (mapped, batch)):
        assert np.max(np.abs(np.asarray(other.X) - np.asarray(ref.X))) < 1e-12
        assert np.allclose(np.asarray(other.covariance), np.asarray(ref.covariance), rtol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_closed_form_gradient_matches_finite_differences(method):
    p = exact_problem(9)
    A = perturb(10, p.A, 1e-2, 1e-2)
    mA, mB, _ = motions_of(A, p.B)
    mA, mB = jnp.asarray(mA[0]), jnp.asarray(mB[0])
    solve = jaxcal.HAND_EYE_METHODS[method]
    direction = np.random.default_rng(0).normal(size=mA.shape)
    direction[..., 3, :] = 0.0
    direction[..., :3, :3] = 0.0  # translations only: the motions stay rigid

    def f(a):
        return jnp.sum(solve(a, mB, check=False)[:3, :])

    g = jax.grad(f)(mA)
    eps = 1e-6
    fd = (f(mA + eps * direction) - f(mA - eps * direction)) / (2 * eps)
    assert np.isfinite(np.asarray(g)).all()
    assert abs(float(jnp.sum(g * direction)) - float(fd)) < 1e-6 * max(1.0, abs(float(fd)))


@pytest.mark.slow
def test_gradient_through_the_refinement_is_finite():
    p = exact_problem(11)
    A = perturb(12, p.A, 1e-3, 1e-3)

    def f(a):
        return jnp.sum(jaxcal.hand_eye(a, p.B, pairing="consecutive", check=False).X[:, :3, 3])

    g = jax.grad(f)(jnp.asarray(A))
    assert np.isfinite(np.asarray(g)).all()
    assert float(jnp.max(jnp.abs(g))) > 0.0


def test_verdict_flags_rotations_about_one_axis_and_passes_random_motions():
    p = exact_problem(13)
    A = np.array(p.A)
    axis = np.array([0.0, 0.0, 1.0])
    angles = np.linspace(0.2, 2.0, N)
    for i, a in enumerate(angles):
        A[:, i, :3, :3] = np.asarray(jaxcal.so3_exp(a * axis))
    B = se3_inverse_np(p.Z)[:, None] @ A @ p.X[:, None]
    he = jaxcal.hand_eye(perturb(14, A, 1e-4, 1e-4), B, pairing="consecutive")
    names = np.asarray(jaxcal.status_names(he.status))
    assert np.all(np.isin(names, ["degenerate", "poorly_determined"])), names
    good = jaxcal.hand_eye(perturb(15, p.A, 1e-4, 1e-4), p.B, pairing="consecutive")
    assert np.all(np.asarray(jaxcal.status_names(good.status)) == "successful")


def test_bad_input_raises_errors_that_name_the_problem():
    p = exact_problem()
    mA, mB, _ = motions_of(p.A, p.B)
    with pytest.raises(ValueError, match="at least 2"):
        jaxcal.hand_eye(mA[0, :1], mB[0, :1])
    with pytest.raises(ValueError, match="method"):
        jaxcal.hand_eye(mA, mB, "horaud")
    with pytest.raises(ValueError, match="pairing"):
        jaxcal.relative_motions(p.A, p.B, "random")
    bad = np.array(mA[0])
    bad[3, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"A\[3\]"):
        jaxcal.park_martin(bad, mB[0])
    with pytest.raises(ValueError, match="weights"):
        jaxcal.hand_eye(mA[0], mB[0], weights=-np.ones(N - 1))
    with pytest.raises(ValueError, match="positive weight"):
        jaxcal.tsai_lenz(mA[0], mB[0], weights=np.eye(N - 1)[0])
