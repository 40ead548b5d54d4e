"""Test configuration: float64, strict promotion rules and a small hypothesis profile.

The JAX flags are set at import time, before any test module (or jaxcal itself) builds an
array, so every test runs with ``float64`` available, with implicit rank promotion raising
(``(3,) + (n, 3)`` must be written as an explicit broadcast) and with strict dtype
promotion (no silent ``float32`` + ``float64`` mixing).
"""

import os

# The test session's compile options (the library sets none): XLA:CPU's loop emitters and
# no backend optimisation, which compile jaxcal's programs in about a third of the time
# and compute the same values to round-off. Set before JAX creates its CPU client, for this
# process and the command-line subprocesses it starts; the hang and import tests start
# theirs without XLA_FLAGS (XLA's defaults). JAXCAL_TEST_XLA_DEFAULTS=1 keeps XLA's defaults.
if os.environ.get("JAXCAL_TEST_XLA_DEFAULTS") != "1":
    _FAST = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# Runtime shape and dtype checks of every annotated jaxcal function and result class
# (jaxtyping with beartype), installed before jaxcal is imported, as optimistix's tests do.
# JAXCAL_TEST_TYPECHECK=0 leaves them off.
if os.environ.get("JAXCAL_TEST_TYPECHECK") != "0":
    from jaxtyping import install_import_hook  # noqa: E402

    install_import_hook(
        "jaxcal", "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))"
    )

import jaxcal  # noqa: E402

# The test session's choice (the library sets no cache): JAX's persistent compilation cache
# in .pytest_cache/, so that the pytest-xdist workers, the slow tier and the modules after a
# clear_caches() load the programs another one compiled. JAXCAL_TEST_COMPILE_CACHE=0 leaves
# it off; another value is the folder. Set through jax.config (enable_compilation_cache)
# only: subprocesses started by the tests see the environment as it was.
_TEST_CACHE = os.environ.get(
    "JAXCAL_TEST_COMPILE_CACHE",
    str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache"),
)
if _TEST_CACHE != "0":
    jaxcal.enable_compilation_cache(_TEST_CACHE)

# Default profile: derandomized, so the examples a run here draws are the ones CI draws (a
# property test that fails on a fresh random example must not decide whether a change lands).
# ``JAXCAL_HYPOTHESIS=explore pytest tests`` draws fresh random examples (and stores failures in
# .hypothesis/ for replay), which is how new counterexamples are looked for.
settings.register_profile(
    "jaxcal",
    deadline=None,  # the first example of a test pays for JIT compilation
    max_examples=50,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
    derandomize=True,
    database=None,
)
settings.register_profile(
    "explore",
    settings.get_profile("jaxcal"),
    derandomize=False,
    database=settings.get_profile("default").database,
)
settings.load_profile("explore" if os.environ.get("JAXCAL_HYPOTHESIS") == "explore" else "jaxcal")

import helpers  # noqa: E402  (pytest's default "prepend" import mode puts tests/ on sys.path)


@pytest.fixture
def make_problem():
    """``make_problem(seed, batch=(), n=5, translation_scale=1.0)`` -> ``Problem(A, B, X, Z)``.

    Noise-free: ``X, Z`` and the ``A_i`` from :func:`jaxcal.random_pose`, and
    ``B_i = inv(Z) A_i X``, all float64.
    """
    return helpers.random_problem


@pytest.fixture
def problem():
    """One noise-free float64 problem with 5 poses and unit-scale translations."""
    return helpers.random_problem(20240611, n=5)


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    """Drop JAX's compilation caches after each test module: one CI process compiles
    hundreds of programs, and a fresh-clone run aborted inside XLA's compiler late in the
    session (no message; memory pressure is the suspect)."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="module")
def fast_compile():
    """Compile as the ``jaxcal`` command does (XLA's fast-compile options), restored after
    the module (``pytestmark = pytest.mark.usefixtures("fast_compile")``; test_cli checks
    that ``main([...])`` itself sets nothing)."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", before)
