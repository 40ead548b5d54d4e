"""JAX's persistent compilation cache for jaxcal's programs.

Compiling ``calibrate`` takes seconds on a CPU (XLA compiles the LM loop, the statistics
and the initialiser; for n = 20 on a 2-core machine ~4 s for a plain call, whose single
problem gets XLA:CPU's fast-compile options (:mod:`jaxcal._jit_options`), ~6-8 s with XLA's
defaults), running it milliseconds. With
the cache a later process that jits the same program (same shapes, dtypes, options, jax
version and XLA flags) loads the executable from disk instead of compiling it again.

The ``jaxcal`` command line enables it in :func:`default_cache_dir` unless
``JAXCAL_COMPILE_CACHE=0`` or ``JAX_COMPILATION_CACHE_DIR`` (JAX's own setting) is set.
Library users call :func:`enable_compilation_cache` themselves; jaxcal never changes JAX's
configuration on import. The cache is trusted code: keep it in a folder only you can write.
"""

import os
from pathlib import Path

#: Environment variable that moves the command line's cache.
CACHE_DIR_ENV = "JAXCAL_CACHE_DIR"
#: Environment variable that, set to ``0``, switches the command line's cache off.
CACHE_SWITCH_ENV = "JAXCAL_COMPILE_CACHE"


def default_cache_dir() -> Path:
    """``$JAXCAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxcal/xla``, else
    ``~/.cache/jaxcal/xla``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcal" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Store every compiled program in ``path`` (default :func:`default_cache_dir`).

    Sets ``jax_compilation_cache_dir`` and caches programs whatever their compile time
    (``jax_persistent_cache_min_compile_time_secs = 0``; JAX's default keeps only those
    over 1 s). Takes effect for the whole process; call it before the first compile, since
    JAX keeps the first folder it used. Returns the folder, or ``None`` (cache left off) if
    it cannot be created or written.
    """
    import jax

    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK | os.X_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder


def command_line_cache() -> Path | None:
    """The command line's choice: :func:`enable_compilation_cache` unless switched off
    (``JAXCAL_COMPILE_CACHE=0``) or JAX's own ``JAX_COMPILATION_CACHE_DIR`` is set (then
    JAX uses that folder and this returns ``None``)."""
    if os.environ.get(CACHE_SWITCH_ENV, "1").strip().lower() in ("0", "off", "false", "no"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    return enable_compilation_cache()
