"""The batched refinement that once wedged XLA:CPU's thread pool (two batched LAPACK kernels
running at once, each waiting for the pool the other occupies) finishes, in fresh processes
with no XLA flag set, several times over: ``calibrate`` with a leading batch dimension,
``jit(vmap(refine))`` and the four linear solvers vmapped (see docs/design-refinement.md).

The wedge was a matter of scheduling at run time, so the runs share one shape and a
persistent compilation cache: the first process compiles, the others load its programs and
run them on other data.
"""

import os
import subprocess
import sys

import pytest

_BATCHED = """
import os, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import jaxcal
assert "XLA_FLAGS" not in os.environ
batch, n, seed = (int(a) for a in sys.argv[1:4])
p = jaxcal.simulate_batch(jax.random.key(seed), batch, n)
for _ in range(3):
    cal = jax.block_until_ready(jaxcal.calibrate(p.A, p.B, check=False, warn=False))
X0, Z0 = jaxcal.kronecker(p.A, p.B)
ref = jax.jit(jax.vmap(lambda *a: jaxcal.refine(*a, weighting="paper", check=False)))
r = jax.block_until_ready(ref(p.A, p.B, X0, Z0))
for solve in jaxcal.LINEAR_METHODS.values():
    jax.block_until_ready(jax.jit(jax.vmap(solve))(p.A, p.B))
print(bool(np.isfinite(np.asarray(cal.X)).all() and np.isfinite(np.asarray(r.X)).all()))
"""

#: The problems of every run: a batch of 128 problems of 20 poses.
BATCH, N_POSES = 128, 20


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """The runs' shared persistent compilation cache."""
    return tmp_path_factory.mktemp("xla-hang-cache")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_refinement_finishes_without_xla_flags(seed, cache_dir):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(
        JAX_COMPILATION_CACHE_DIR=str(cache_dir), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"
    )
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _BATCHED, str(BATCH), str(N_POSES), str(seed)],
            capture_output=True,
            text=True,
            timeout=900,
            env=env,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"batched refinement (seed {seed}) did not finish in 900 s")
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.strip().splitlines()[-1] == "True"
