"""An opt-in, process-wide XLA:CPU setting: small while loops compiled as one kernel.

XLA:CPU runs a program operation by operation, each a few microseconds of dispatch. A while
loop that holds no custom call (no LAPACK kernel), no matrix product large enough for Eigen,
and touches fewer bytes than the backend option ``xla_cpu_small_while_loop_byte_threshold``
is compiled as one kernel instead. The refinement's LM loop of one problem has that form
(its Cholesky is array operations), so a study that solves its problems one at a time
(``run_study(map_mode={"refined": "map"})``) runs them without the per-operation dispatch.

The option is a backend option that XLA reads from ``XLA_FLAGS`` when its CPU backend
starts, for the whole process; it cannot be given to one program. ``import jaxcal`` never
sets it: a caller that wants it calls :func:`enable_loop_kernels` before the first JAX
computation. Measurements: ``docs/performance.md``.
"""

import os

#: The backend option of :func:`enable_loop_kernels`.
THRESHOLD_OPTION = "xla_cpu_small_while_loop_byte_threshold"
#: XLA:CPU's experimental YNNPACK fusions take the LM's multiply-and-sum reductions and keep
#: its loop from being one kernel; :func:`enable_loop_kernels` turns them off.
NO_YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def enable_loop_kernels(byte_threshold: int = 10_000_000) -> tuple[str, ...]:
    """Opt in to compiling small while loops as one XLA:CPU kernel, for this process.

    Appends ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=N`` and
    :data:`NO_YNN_FUSION_FLAG` to ``os.environ["XLA_FLAGS"]`` (each unless ``XLA_FLAGS``
    already sets its option, which is then left as it is). XLA reads them when its CPU
    backend starts: call this before the process's first JAX computation; later it has no
    effect. Subprocesses inherit the environment, and with it the flags.

    **Arguments:**

    - `byte_threshold`: loops whose operations touch fewer bytes are one kernel (the default,
      10 MB, holds the refinement's loop of one problem up to a few hundred poses).

    **Returns:**

    The flags appended (empty when ``XLA_FLAGS`` already set both options).
    """
    if isinstance(byte_threshold, bool) or not isinstance(byte_threshold, int):
        raise TypeError(f"byte_threshold must be an int, got {byte_threshold!r}")
    if byte_threshold < 1:
        raise ValueError(f"byte_threshold must be >= 1, got {byte_threshold}")
    flags = os.environ.get("XLA_FLAGS", "")
    threshold = f"--xla_backend_extra_options={THRESHOLD_OPTION}={byte_threshold}"
    wanted = (
        ("xla_backend_extra_options", threshold),
        ("xla_cpu_experimental_ynn_fusion_type", NO_YNN_FUSION_FLAG),
    )
    added = tuple(flag for option, flag in wanted if option not in flags)
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return added
