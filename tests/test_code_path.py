"""One code path: a plain call, ``jax.jit``, ``jax.vmap`` and a leading batch dimension of
``calibrate`` and ``refine`` run the same algorithm (X, Z to 1e-12 and the same LM step
counts); the pose axis is padded to buckets without changing any result, so pose counts
within a bucket share one compiled program; importing jaxcal changes no process setting."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import helpers
import jaxcal


def _close(a, b, tol=1e-12):
    """``|a - b| <= tol`` times the larger of 1 and the largest entry of ``b``."""
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * max(1.0, float(np.abs(b).max())))


def _agree(batched, vmapped, plain, jitted, fields=("X", "Z")):
    """All four agree in ``fields`` to 1e-12. A batch and a caller's ``vmap`` run one
    compiled program, and so do a plain call and one inside ``jax.jit``: their LM step counts
    are equal. The batched and the single-problem programs round differently (XLA compiles
    vmapped kernels by batch size), and a termination test can fall one LM step later in
    one of them: their step counts (summed over the frame choice's four solves and the
    rounds') agree to two steps (measured: 29 against 27 in one of three problems)."""
    for other in (vmapped, plain, jitted):
        for field in fields:
            _close(getattr(other, field), getattr(batched, field))
    np.testing.assert_array_equal(vmapped.num_steps, batched.num_steps)
    np.testing.assert_array_equal(jitted.num_steps, plain.num_steps)
    steps = np.asarray(plain.num_steps) - np.asarray(batched.num_steps)
    assert np.abs(steps).max() <= 2, (plain.num_steps, batched.num_steps)
    print(f"\nLM steps: batched {batched.num_steps}, single {plain.num_steps}")


def _stack(results):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *results)


def test_calibrate_plain_jit_vmap_and_batch_agree():
    p = helpers.catalogue_batch()
    k = p.A.shape[0]

    def cal(A, B):
        return jaxcal.calibrate(A, B, check=False, warn=False)

    batched = jaxcal.calibrate(p.A, p.B)
    vmapped = jax.vmap(cal)(p.A, p.B)
    plain = _stack([jaxcal.calibrate(p.A[i], p.B[i]) for i in range(k)])
    jitted = _stack([helpers.jit_calibrate(p.A[i], p.B[i]) for i in range(k)])
    _agree(batched, vmapped, plain, jitted, fields=("X", "Z", "E"))
    assert np.all(np.asarray(batched.num_steps) > 0)
    assert batched.weights.shape == p.A.shape[:-2]


@pytest.mark.slow
def test_refine_plain_jit_vmap_and_batch_agree():
    p = helpers.catalogue_batch()
    k = p.A.shape[0]
    X0, Z0 = jaxcal.kronecker(p.A, p.B)

    def ref(A, B, X, Z):
        return jaxcal.refine(A, B, X, Z, check=False)

    batched = jaxcal.refine(p.A, p.B, X0, Z0)
    vmapped = jax.vmap(ref)(p.A, p.B, X0, Z0)
    plain = _stack([jaxcal.refine(p.A[i], p.B[i], X0[i], Z0[i]) for i in range(k)])
    jitted = _stack([jax.jit(ref)(p.A[i], p.B[i], X0[i], Z0[i]) for i in range(k)])
    _agree(batched, vmapped, plain, jitted, fields=("X", "Z", "E", "objective"))


def test_padding_with_zero_weight_poses_changes_nothing():
    """The problem of n = 5 poses (bucket 8) and the same problem with 4 more poses of
    weight 0 (n = 9, bucket 12; garbage poses: they are never read) agree in every field to
    1e-12 and in the LM step count: translation scale, noise scales' degrees of freedom,
    leave-one-out errors, the linear start and E all ignore weight-0 poses."""
    p = helpers.catalogue_problem()
    n = p.A.shape[0]
    extra = jnp.asarray(helpers.random_poses(5, 4, 3.0))
    A9 = jnp.concatenate([p.A, extra])
    B9 = jnp.concatenate([p.B, extra[::-1]])
    w9 = jnp.concatenate([jnp.ones(n), jnp.zeros(4)])
    small = jaxcal.calibrate(p.A, p.B)
    padded = jaxcal.calibrate(A9, B9, weights=w9)
    fields = ("X", "Z", "E", "covariance", "noise_std", "frame_held_out")
    for field in fields:
        _close(getattr(padded, field), getattr(small, field))
    assert int(padded.num_steps) == int(small.num_steps)
    assert int(padded.noise_frame) == int(small.noise_frame)
    assert padded.status == small.status == jaxcal.RESULTS.successful
    for field in ("rotation_residuals_deg", "translation_residuals", "weights"):
        assert getattr(padded, field).shape == (n + 4,)
        _close(getattr(padded, field)[:n], getattr(small, field))


@pytest.mark.slow
def test_pose_counts_in_one_bucket_compile_one_program():
    """``calibrate`` at n = 17, 18, 19 (bucket 24) compiles its program at most once."""
    with helpers.compile_log() as messages:
        for n in (17, 18, 19):
            p = helpers.catalogue_problem(n=n)
            jax.block_until_ready(jaxcal.calibrate(p.A, p.B).X)
    compiled = [m for m in messages if "Compiling" in m and "_calibrate_jitted" in m]
    assert len(compiled) <= 1, compiled
    assert jaxcal.refinement.pose_bucket(17) == jaxcal.refinement.pose_bucket(19) == 24


def test_pose_buckets():
    bucket = jaxcal.refinement.pose_bucket
    assert [bucket(n) for n in (3, 8, 9, 16, 17, 20, 100, 256, 257, 600)] == [
        *(8, 8, 12, 16, 24, 24, 128, 256, 384, 640)
    ]
    sizes = {bucket(n) for n in range(3, 201)}
    assert sizes == {8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256}
    # each bucket holds at most 1.5 times the poses of the smallest count it serves
    assert all(bucket(n) <= 1.5 * max(n, 8) for n in range(3, 257))


_IMPORT = """
import os, sys
import jax
before_env, before_cfg = dict(os.environ), dict(jax.config.values)
import jaxcal
after_env, after_cfg = dict(os.environ), dict(jax.config.values)
changed = {k for k in set(before_cfg) | set(after_cfg) if before_cfg.get(k) != after_cfg.get(k)}
print(after_env == before_env, sorted(changed), "XLA_FLAGS" in after_env)
"""


def test_import_changes_no_process_setting():
    env = {k: v for k, v in __import__("os").environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", _IMPORT], capture_output=True, text=True, timeout=300, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["True", "[]", "False"], proc.stdout
