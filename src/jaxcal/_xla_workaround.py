"""XLA flags for jaxcal's programs on CPU, appended to ``XLA_FLAGS`` at import.

1. Avoid a deadlock of XLA's multi-threaded Eigen CPU thread pool. With jax 0.10.2 on CPU,
the vmapped Levenberg--Marquardt of :func:`jaxcal.refine` (nested while loops around LAPACK
custom calls) was seen to hang forever on a 2-core machine: every XLA worker idle, the main
thread waiting in ``block_until_ready`` (native stacks taken with gdb). Other JAX users
report the same wedge on vmap graphs, avoided by single-threaded Eigen
(``--xla_cpu_multi_thread_eigen=false``). That flag alone did not stop it here: the native
stacks of a later hang showed two batched LAPACK ``syevd`` (``eigh``) kernels running at
once, each blocked in ``ParallelBatchMap`` waiting for the pool they occupy. jaxcal's
refinement therefore inverts its information matrix by Cholesky (no ``eigh`` beside
another), and the linear solvers chain their LAPACK kernels by data dependencies (the
nearest rotations use none; the translations' normal matrix depends on ``R_Z``): a batched
Zhuang solve whose 6 x 6 ``potrf`` ran beside Shah's ``eigh`` hung on every run (native
stacks: ``lapack_dpotrf_ffi`` and ``lapack_dsyevd_ffi``, both in ``ParallelBatchMap``).

2. Compile small while loops as one kernel. XLA:CPU runs a program operation by operation
(a "thunk" each), which costs microseconds per operation: the LM step of one problem is
~150 small operations. A while loop without custom calls and without matrix products
large enough for Eigen, whose operations touch fewer bytes than
``xla_cpu_small_while_loop_byte_threshold`` (a backend option, default a few hundred
bytes), is compiled as one kernel instead. jaxcal's LM loops of one problem take that form
(:class:`jaxcal._lm.FusedNormalCholesky`); :data:`FLAGS` raise the threshold to 10 MB
(enough for the LM loop of one problem with n = 200 poses) and turn off XLA:CPU's
experimental YNNPACK fusions, which take the LM's multiply-and-sum reductions and keep the
loop from qualifying.

Importing jaxcal appends :data:`FLAGS`, each unless its option is already set (either way)
or ``JAXCAL_KEEP_XLA_FLAGS=1``. They take effect only if no JAX computation has run yet in
the process (XLA reads its flags when the CPU backend starts), so import jaxcal first.
"""

import os

#: The deadlock work-around (1. above).
FLAG = "--xla_cpu_multi_thread_eigen=false"
#: Small while loops as one kernel (2. above).
SMALL_LOOP_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=10000000"
NO_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
#: ``(option, flag)``: the flag is appended unless ``XLA_FLAGS`` mentions the option.
FLAGS = (
    ("xla_cpu_multi_thread_eigen", FLAG),
    ("xla_backend_extra_options", SMALL_LOOP_FLAG),
    ("xla_cpu_experimental_ynn_fusion_type", NO_YNN_FLAG),
)


def apply_workaround() -> bool:
    """Append :data:`FLAGS` to ``XLA_FLAGS`` unless opted out; ``True`` if any was added."""
    if os.environ.get("JAXCAL_KEEP_XLA_FLAGS") == "1":
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    added = [flag for option, flag in FLAGS if option not in flags]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return bool(added)


apply_workaround()
