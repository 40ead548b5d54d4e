"""Avoid a deadlock of XLA's multi-threaded Eigen CPU thread pool.

With jax 0.10.2 on CPU, the vmapped Levenberg--Marquardt of :func:`jaxcal.refine` (nested
while loops around LAPACK custom calls) was seen to hang forever on a 2-core machine: every
XLA worker idle, the main thread waiting in ``block_until_ready`` (native stacks taken with
gdb). Other JAX users report the same wedge on vmap graphs, avoided by single-threaded Eigen
(``--xla_cpu_multi_thread_eigen=false``). That flag alone did not stop it here: the native
stacks of a later hang showed two batched LAPACK ``syevd`` (``eigh``) kernels running at
once, each blocked in ``ParallelBatchMap`` waiting for the pool they occupy. jaxcal's
refinement therefore inverts its information matrix by Cholesky (no ``eigh`` beside
another), and the linear solvers chain their LAPACK kernels by data dependencies (the
nearest rotations use none; the translations' normal matrix depends on ``R_Z``): a batched
Zhuang solve whose 6 x 6 ``potrf`` ran beside Shah's ``eigh`` hung on every run (native
stacks: ``lapack_dpotrf_ffi`` and ``lapack_dsyevd_ffi``, both in ``ParallelBatchMap``).
Importing jaxcal therefore appends that flag to ``XLA_FLAGS``, unless the flag is already
set (either way) or ``JAXCAL_KEEP_XLA_FLAGS=1``. It takes effect only if no JAX computation
has run yet in the process (XLA reads its flags when the CPU backend starts), so import
jaxcal first.
"""

import os

FLAG = "--xla_cpu_multi_thread_eigen=false"


def apply_workaround() -> bool:
    """Append :data:`FLAG` to ``XLA_FLAGS`` unless opted out; ``True`` if it was added."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" in flags or os.environ.get("JAXCAL_KEEP_XLA_FLAGS") == "1":
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


apply_workaround()
