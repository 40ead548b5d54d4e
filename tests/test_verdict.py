"""The verdict: ``determination`` on calibrate's covariances, its text, the report's first line."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal.calibration import (
    determination,
    pose_translation_scale,
    verdict,
    weak_coordinate_names,
    weak_directions,
)
from jaxcal.calibration._verdict import TANGENT_NAMES

N = 8


def _one_axis_problem(key):
    """Stations turning about the flange's z axis only, the paper's noise on ``A`` and ``B``:
    the rotation about that axis and the translation along it are (nearly) unobservable."""
    truth = jaxcal.simulate_problem(key, 1)
    k0, k1, ka, kb = jax.random.split(key, 4)
    theta = jnp.linspace(-1.5, 1.5, N)
    A0 = jaxcal.make_pose(jaxcal.random_rotation(k0), jnp.asarray([400.0, -300.0, 500.0]))
    turn = jaxcal.so3_exp(theta[:, None] * jnp.asarray([[0.0, 0, 1]]))
    A_true = A0 @ jaxcal.make_pose(turn, jnp.zeros((N, 3)))
    B_true = jaxcal.se3_inverse(truth.Z) @ A_true @ truth.X
    A = jaxcal.perturb_poses(ka, A_true)
    B = jaxcal.perturb_poses(kb, B_true)
    return A, B, truth.X


@pytest.fixture(scope="module")
def cals():
    """One batch (one compile): a one-axis set, a well-posed set, a noise-free one, and three
    stations of a well-posed set (the other poses of weight 0)."""
    A1, B1, X1 = _one_axis_problem(jax.random.key(1))
    good = jaxcal.simulate_problem(jax.random.key(2), N)
    exact = jaxcal.simulate_problem(jax.random.key(3), N, noise=jaxcal.NO_NOISE)
    few = jaxcal.simulate_problem(jax.random.key(4), N)
    A = jnp.stack([A1, good.A, exact.A, few.A])
    B = jnp.stack([B1, good.B, exact.B, few.B])
    weights = jnp.ones((4, N)).at[3, 3:].set(0.0)
    cal = jaxcal.calibrate(A, B, weights=weights, warn=False)
    scale = pose_translation_scale(A, B)
    return SimpleNamespace(cal=cal, scale=scale, A=A, B=B, X_true=X1)


def _det(cals, i, **bounds):
    c = cals.cal
    return determination(c.covariance[i], c.X[i], c.Z[i], cals.scale[i], **bounds)


def test_one_axis_set_is_poorly_determined_along_its_axis(cals):
    det = _det(cals, 0)
    assert bool(det.poorly_determined)
    assert jaxcal.status_names(cals.cal.status)[0] == "poorly_determined"
    # t_X: along the flange z axis (the parent frame of X); R_X: about R_X^T z (body frame).
    assert bool(det.principal_weak[0, 0]) and bool(det.principal_weak[1, 0])
    axis_t = np.asarray(det.principal_axes[0, 0])
    np.testing.assert_allclose(np.abs(axis_t), [0, 0, 1], atol=0.02)
    R_X = np.asarray(cals.cal.X[0, :3, :3])
    assert abs(float(np.asarray(det.principal_axes[1, 0]) @ (R_X.T @ [0, 0, 1]))) > 0.99
    # t_Z moves with both (the turn about the axis swings it on a lever of about 1 m).
    assert bool(det.principal_weak[2, 0])
    names = weak_coordinate_names(det.weak)
    assert {"t_X.z", "t_Z.x", "t_Z.y", "t_Z.z"} <= set(names)
    text = weak_directions(det, "mm")
    assert text.startswith("t_X along (0.00, 0.00, 1.00) 1σ ") and " mm; R_X about (" in text
    # The truth lies where the covariance says: the t_X error is along z.
    err = np.asarray(cals.cal.X[0, :3, 3] - cals.X_true[:3, 3])
    assert abs(err[2]) > 0.9 * np.linalg.norm(err)


def test_well_posed_and_noise_free_sets_are_not_flagged(cals):
    for i in (1, 2):
        det = _det(cals, i)
        assert not bool(det.poorly_determined), i
        assert not np.asarray(det.weak).any()
        assert np.isfinite(np.asarray(det.principal_std)).all()
        assert weak_directions(det) == ""
    assert float(np.max(_det(cals, 2).principal_std)) < 1e-3  # ~0 covariance


def test_three_stations_leave_the_translation_noise_unknown(cals):
    """With three stations the fit reproduces the translations exactly (their scale has no
    degrees of freedom left), so the estimated scales say nothing about the translation
    error: the covariance is finite but huge there, the set poorly determined, not degenerate
    (before, the collapsed scale gave 1σ of nanometres; docs/design-refinement.md)."""
    det = _det(cals, 3)
    assert bool(det.poorly_determined)
    assert jaxcal.status_names(cals.cal.status)[3] == "poorly_determined"
    assert {"t_X.x", "t_X.y", "t_X.z"} <= set(weak_coordinate_names(det.weak))
    assert np.isfinite(np.asarray(cals.cal.covariance[3])).all()
    assert float(np.min(np.asarray(cals.cal.X_translation_std[3]))) > 1e3  # mm


def test_bounds_are_settable(cals):
    assert bool(_det(cals, 1, max_translation_std=1e-6).poorly_determined)
    assert bool(_det(cals, 1, max_rotation_std_deg=1e-6).poorly_determined)
    assert bool(_det(cals, 1, max_relative_translation_std=1e-9).poorly_determined)
    loose = _det(cals, 0, max_rotation_std_deg=1e9, max_translation_std=1e12)
    assert not bool(loose.poorly_determined)
    np.testing.assert_allclose(np.asarray(loose.bound), [1e12, 1e9, 1e12, 1e9])
    rel = _det(cals, 0, max_relative_translation_std=0.5)
    np.testing.assert_allclose(float(rel.bound[0]), 0.5 * float(cals.scale[0]))
    with pytest.raises(ValueError, match="needs `scale`"):
        determination(cals.cal.covariance[0], cals.cal.X[0], cals.cal.Z[0])


def test_jit_and_vmap_agree(cals):
    c = cals.cal
    batch = determination(c.covariance, c.X, c.Z, cals.scale)
    vmapped = jax.vmap(determination)(c.covariance, c.X, c.Z, cals.scale)
    bound = jnp.asarray([1.0, 2.0, 3.0, 4.0])
    jitted = jax.jit(
        jax.vmap(lambda C, X, Z, s, b: determination(C, X, Z, s, max_rotation_std_deg=b))
    )(c.covariance, c.X, c.Z, cals.scale, bound)
    for i in range(4):
        one = _det(cals, i, max_rotation_std_deg=float(bound[i]))
        for a, b in ((batch, _det(cals, i)), (vmapped, _det(cals, i)), (jitted, one)):
            for f in ("poorly_determined", "weak", "principal_weak"):
                np.testing.assert_array_equal(getattr(a, f)[i], getattr(b, f))
            np.testing.assert_allclose(a.principal_std[i], b.principal_std, rtol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_singular_huge_zero_and_nonfinite_covariances(dtype):
    eye = jnp.eye(4, dtype=dtype)
    rank1 = jnp.zeros((12, 12), dtype).at[2, 2].set(1e6)
    covs = jnp.stack(
        [
            jnp.zeros((12, 12), dtype),
            rank1,
            jnp.full((12, 12), 1e30 if dtype == jnp.float32 else 1e300, dtype),
            jnp.full((12, 12), jnp.nan, dtype),
            jnp.eye(12, dtype=dtype).at[0, 0].set(jnp.inf),
        ]
    )
    det = jax.jit(jax.vmap(lambda C: determination(C, eye, eye, max_translation_std=10.0)))(covs)
    np.testing.assert_array_equal(det.poorly_determined, [False, True, True, True, True])
    assert not np.isnan(np.asarray(det.principal_std)).any()
    assert not np.isnan(np.asarray(det.principal_axes)).any()
    np.testing.assert_array_equal(det.weak[1], np.arange(12) == 2)  # t_X.z, 1σ 1000
    np.testing.assert_allclose(det.principal_std[1, 0, 0], 1e3, rtol=1e-5)
    assert np.asarray(det.weak[3]).all() and np.asarray(det.weak[4]).all()
    assert "not finite" in weak_directions(jax.tree.map(lambda x: x[3], det))


def test_names_match_tangent_names():
    assert TANGENT_NAMES is jaxcal.TANGENT_NAMES
    assert TANGENT_NAMES[:4] == ("t_X.x", "t_X.y", "t_X.z", "R_X.x")
    assert TANGENT_NAMES[6] == "t_Z.x" and TANGENT_NAMES[-1] == "R_Z.z"
    assert weak_coordinate_names(np.arange(12) % 6 == 5) == ["R_X.z", "R_Z.z"]
    with pytest.raises(ValueError, match="12 bools"):
        weak_coordinate_names([True])


def test_poorly_determined_status_is_distinct():
    assert jaxcal.RESULTS.poorly_determined != jaxcal.RESULTS.degenerate
    assert jaxcal.status_names(jaxcal.RESULTS.poorly_determined) == "poorly_determined"
    assert jaxcal.RESULTS[jaxcal.RESULTS.poorly_determined].startswith("poorly_determined: ")


def _unbatched(cals, i):
    return jax.tree.map(lambda x: x[i], cals.cal)


def test_report_first_line_is_the_verdict(cals):
    one_axis, good = _unbatched(cals, 0), _unbatched(cals, 1)
    first = lambda text: text.splitlines()[0]  # noqa: E731
    report = jaxcal.format_report(one_axis, A=cals.A[0], B=cals.B[0], units="mm")
    assert first(report).startswith("Verdict: poorly determined (t_X along (0.00, 0.00, 1.00) 1σ")
    assert "jaxcal calibration report" in report and "Status:   poorly_determined" in report
    assert first(jaxcal.format_report(good, A=cals.A[1], B=cals.B[1])) == "Verdict: good"
    # Without the poses: the translation scale is the calibration's own.
    assert first(jaxcal.format_report(good)) == "Verdict: good"
    assert first(jaxcal.format_report(one_axis)).startswith("Verdict: poorly determined (t_X")
    loose = dict(max_rotation_std_deg=90.0, max_translation_std=1e9)
    assert first(jaxcal.format_report(one_axis, **loose)) == "Verdict: good"
    # Outliers: robust weights below 0.5, by label, excluded poses left out.
    w = np.ones(N)
    w[[2, 5]] = 0.1
    low = SimpleNamespace(**{**vars_of(good), "weights": w})
    assert verdict(low) == "outliers (poses 2, 5)"
    assert verdict(low, excluded=[5], pose_labels=list("abcdefgh")) == "outliers (pose c)"
    both = SimpleNamespace(**{**vars_of(one_axis), "weights": w})
    assert verdict(both, A=cals.A[0], B=cals.B[0]).endswith("; outliers (poses 2, 5)")
    # Degenerate: the unobservable coordinates.
    mask = np.zeros(12, bool)
    mask[[2, 5]] = True
    degen = SimpleNamespace(X=np.eye(4), Z=np.eye(4), unobservable=mask)
    assert first(jaxcal.format_report(degen)) == "Verdict: degenerate (t_X.z, R_X.z)"
    # The status poorly_determined (calibrate with other bounds) names its mask.
    status = SimpleNamespace(
        X=np.eye(4),
        Z=np.eye(4),
        status=jaxcal.RESULTS.poorly_determined,
        poorly_determined_directions=np.arange(12) == 8,
    )
    assert verdict(status) == "poorly determined (t_Z.z)"
    failed = SimpleNamespace(X=np.eye(4), Z=np.eye(4), status=jaxcal.RESULTS.max_steps_reached)
    assert verdict(failed) == "failed (max_steps_reached)"


def vars_of(cal):
    return {f: getattr(cal, f) for f in cal.__dataclass_fields__}
