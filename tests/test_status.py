"""The status enumeration: printed names, ``status_names`` on batches, the report's line."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import jaxcal
from jaxcal.calibration._status import STATUS_NAMES, status_message


def test_every_status_is_listed_and_named():
    """``STATUS_NAMES`` lists every member (equinox offers no public way to list them), and
    every member's message starts with its name, so printing a status names it."""
    assert len(STATUS_NAMES) == len(set(STATUS_NAMES)) == len(jaxcal.RESULTS)
    for name in STATUS_NAMES:
        item = getattr(jaxcal.RESULTS, name)
        assert jaxcal.RESULTS[item].startswith(name), name
        assert f"RESULTS<{name}" in repr(item)
        assert jaxcal.status_names(item) == name
    assert str(jaxcal.RESULTS.successful) == "jaxcal.RESULTS<successful>"
    assert "degenerate" in repr(jaxcal.RESULTS.degenerate)


def test_optimistix_results_still_promote():
    """``RESULTS.promote`` maps optimistix's results onto jaxcal's (what ``calibrate`` does
    with the LM's result), names preserved; optimistix's own messages are unchanged."""
    for name in ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence"):
        promoted = jaxcal.RESULTS.promote(getattr(optx.RESULTS, name))
        assert bool(promoted == getattr(jaxcal.RESULTS, name))
        assert jaxcal.status_names(getattr(optx.RESULTS, name)) == name
    assert optx.RESULTS[optx.RESULTS.successful] == ""
    status = jaxcal.RESULTS.where(jnp.asarray(False), jaxcal.RESULTS.degenerate, promoted)
    assert jaxcal.status_names(status) == "nonlinear_divergence"


def test_status_names_of_a_batch():
    """A batch of statuses (as ``calibrate`` returns under ``vmap``) reads as an array of
    names of the batch's shape; a single status as a 0-d array."""

    def status_of(code):
        s = jaxcal.RESULTS.where(code == 1, jaxcal.RESULTS.degenerate, jaxcal.RESULTS.successful)
        return jaxcal.RESULTS.where(code == 2, jaxcal.RESULTS.nonfinite_poses, s)

    codes = jnp.asarray([[0, 1, 2], [2, 0, 0]])
    batch = jax.jit(jax.vmap(jax.vmap(status_of)))(codes)
    names = jaxcal.status_names(batch)
    assert names.shape == (2, 3) and names.dtype == object
    np.testing.assert_array_equal(
        names,
        [["successful", "degenerate", "nonfinite_poses"], ["nonfinite_poses"] + 2 * ["successful"]],
    )
    single = jaxcal.status_names(jaxcal.RESULTS.degenerate)
    assert single.shape == () and str(single) == "degenerate" and single.item() == "degenerate"


def test_status_names_bad_input():
    with pytest.raises(TypeError, match="jaxcal.RESULTS or optimistix.RESULTS"):
        jaxcal.status_names(0)
    with pytest.raises(TypeError, match="outside jax.jit"):
        jax.jit(jaxcal.status_names)(jaxcal.RESULTS.successful)
    with pytest.raises(ValueError, match="one status"):
        status_message(jax.vmap(lambda _: jaxcal.RESULTS.successful)(jnp.zeros(2)))


def test_status_message():
    assert status_message(jaxcal.RESULTS.successful) == "successful"
    assert status_message(jaxcal.RESULTS.degenerate).startswith(
        "degenerate: The poses do not determine X and Z"
    )


def test_report_names_the_status_and_quaternions():
    """``format_report`` (on any object with a calibration's fields) prints the status by name
    and each transform's quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    from types import SimpleNamespace

    R180 = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: q = (0, 1, 0, 0)
    X = np.eye(4)
    X[:3, :3] = R180
    cal = SimpleNamespace(X=X, Z=np.eye(4), status=jaxcal.RESULTS.degenerate, method="shah")
    text = jaxcal.format_report(cal)
    assert "Status:   degenerate: The poses do not determine X and Z" in text
    assert "quaternion (w, x, y, z):   0.00000000  1.00000000  0.00000000  0.00000000" in text
    assert "quaternion (w, x, y, z):   1.00000000  0.00000000  0.00000000  0.00000000" in text
    assert "Observability: DEGENERATE" in text
    ok = jaxcal.format_report(SimpleNamespace(X=X, Z=X, status=jaxcal.RESULTS.successful))
    assert "Status:   successful\n" in ok
