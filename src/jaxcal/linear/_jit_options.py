"""XLA compile options for the programs jaxcal jits itself (its plain calls outside ``jit``).

A plain ``calibrate(A, B)`` call compiles one program (see :mod:`jaxcal._solution`,
:func:`jaxcal.refine`, :func:`jaxcal.calibrate`); for a single problem the compile is
nearly all of the call's time. On CPU (measured with jax 0.10.2 on the 2-core development
machine, ``calibrate``, n = 20, one problem): XLA's default options compile in 5.9-6.8 s
and the program runs in 5.6-5.9 ms; with ``xla_cpu_use_fusion_emitters=False`` (XLA:CPU's
older fusion code generator) 4.6-5.2 s and 4.9-5.8 ms; with
``xla_backend_optimization_level=0`` as well 2.1-2.4 s and 18-22 ms. So a single problem
is compiled with both (:data:`FAST_COMPILE`: a one-off call never notices 20 ms), a batch
with the first only (:data:`BATCH`: it runs as fast as with the defaults). Set
``JAXCAL_FAST_COMPILE=0`` to compile single problems as batches (for loops over many
single calls). Other backends keep XLA's defaults. Inside a caller's ``jit`` the caller's
options apply: these are top-level compile options.
"""

import contextvars
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import cache

import equinox as eqx
import jax

from ..geometry._validate import is_traced

#: Options for one problem on CPU: fast to compile, ~4x slower to run.
FAST_COMPILE = (("xla_backend_optimization_level", 0), ("xla_cpu_use_fusion_emitters", False))
#: Options for a batch of problems on CPU: ~25% faster to compile, as fast to run.
BATCH = (("xla_cpu_use_fusion_emitters", False),)
#: Environment variable that, set to ``0``, compiles single problems with :data:`BATCH`.
FAST_COMPILE_ENV = "JAXCAL_FAST_COMPILE"


def compile_options(A, *arrays) -> tuple[tuple[str, object], ...]:
    """The options for a program over the poses ``A`` (``(..., n, 4, 4)``: one problem, or a
    batch when it has leading dimensions); none when ``A`` or any of ``arrays`` is traced
    (JAX takes compile options on top-level programs only)."""
    if jax.default_backend() != "cpu" or is_traced(A, *arrays):
        return ()
    if A.ndim > 3 or os.environ.get(FAST_COMPILE_ENV) == "0":
        return BATCH
    return FAST_COMPILE


@cache
def filter_jit_with(fn: Callable, options: tuple[tuple[str, object], ...]) -> Callable:
    """``equinox.filter_jit(fn)`` compiled with ``options`` (one wrapper per set)."""
    return eqx.filter_jit(fn, compiler_options=dict(options) or None)


#: Set by :func:`fused_loops_as` (a caller that knows better than the arrays it passes).
_FUSED_LOOPS: contextvars.ContextVar[bool | None] = contextvars.ContextVar(
    "jaxcal_fused_loops", default=None
)


def under_vmap(*arrays) -> bool:
    """Whether any of ``arrays`` is a ``jax.vmap`` tracer (as seen where it was passed; a
    ``jit`` inside ``vmap`` traces its body with plain tracers). ``False`` where JAX's
    private ``BatchTracer`` is not importable."""
    try:
        from jax._src.interpreters.batching import BatchTracer
    except ImportError:  # pragma: no cover
        return False
    return any(isinstance(x, BatchTracer) for x in jax.tree_util.tree_leaves(arrays))


def fused_loops(A, *arrays, options: tuple[tuple[str, object], ...] | None = None) -> bool:
    """Whether the LM loops for the poses ``A`` take their fused form (see
    :class:`jaxcal._lm.FusedNormalCholesky`): on CPU, not under ``vmap``, unless the call
    compiles with :data:`FAST_COMPILE` (a plain call on one problem: unoptimised, the fused
    loop compiled ~1 s slower and ran slower, 26-46 against 15-16 ms for ``calibrate`` at
    n = 20); or what :func:`fused_loops_as` set. A batch (``A`` of shape ``(..., n, 4, 4)``)
    then runs one problem at a time (``refine``'s ``lax.map``). ``options``: the caller's
    :func:`compile_options` for these arrays, where it has them."""
    override = _FUSED_LOOPS.get()
    if override is not None:
        return override
    if jax.default_backend() != "cpu" or A.ndim < 3 or under_vmap(A, *arrays):
        return False
    if options is None:
        options = compile_options(A, *arrays)
    return options != FAST_COMPILE


@contextmanager
def fused_loops_as(value: bool) -> Iterator[None]:
    """Make :func:`fused_loops` return ``value`` inside the block (for a program traced
    inside a ``jit`` that was called under ``vmap``: see :func:`under_vmap`)."""
    token = _FUSED_LOOPS.set(value)
    try:
        yield
    finally:
        _FUSED_LOOPS.reset(token)
