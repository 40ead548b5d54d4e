"""The command line's compile settings: XLA's fast-compile options and JAX's persistent
compilation cache, both process-wide, so applied only by the ``jaxcal`` command.

A command's run time is dominated by compiling jaxcal's programs, not by running them. The
``jaxcal`` process therefore (:func:`configure_command_line`) compiles with
``jax_disable_most_optimizations`` (unless ``JAX_DISABLE_MOST_OPTIMIZATIONS`` is set, e.g. to
``0``) and keeps the executables in :func:`default_cache_dir` (unless
``JAXCAL_COMPILE_CACHE=0``, or ``JAX_COMPILATION_CACHE_DIR``, JAX's own setting, is set), so
that a later run with the same shapes, dtypes, options, jax version and XLA flags loads them
instead of compiling again.

``import jaxcal`` changes none of this. Library users who want the cache call
:func:`enable_compilation_cache` themselves. The cache is trusted code: keep it in a folder
only you can write.
"""

import os
from pathlib import Path

#: Environment variable that moves the command line's cache.
CACHE_DIR_ENV = "JAXCAL_CACHE_DIR"
#: Environment variable that, set to ``0``, switches the command line's cache off.
CACHE_SWITCH_ENV = "JAXCAL_COMPILE_CACHE"


def default_cache_dir() -> Path:
    """The cache folder of the command line: ``$JAXCAL_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/jaxcal/xla``, else ``~/.cache/jaxcal/xla``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcal" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Opt in to JAX's persistent compilation cache: store every compiled program in ``path``.

    Sets ``jax_compilation_cache_dir`` and caches programs whatever their compile time
    (``jax_persistent_cache_min_compile_time_secs = 0``; JAX's default keeps only those
    over 1 s). Takes effect for the whole process; call it before the first compile, since
    JAX keeps the first folder it used.

    **Arguments:** ``path``: the folder; default :func:`default_cache_dir`.

    **Returns:** the folder, or ``None`` (cache left off) if it cannot be created or written.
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


def configure_command_line() -> Path | None:
    """The ``jaxcal`` process's settings: fast-compile options (unless
    ``JAX_DISABLE_MOST_OPTIMIZATIONS`` is set) and :func:`command_line_cache`.

    **Returns:** the cache folder, or ``None`` when the cache is left off.
    """
    import jax

    if "JAX_DISABLE_MOST_OPTIMIZATIONS" not in os.environ:
        jax.config.update("jax_disable_most_optimizations", True)
    return command_line_cache()


def command_line_cache() -> Path | None:
    """The command line's choice: :func:`enable_compilation_cache` unless switched off
    (``JAXCAL_COMPILE_CACHE=0``) or JAX's own ``JAX_COMPILATION_CACHE_DIR`` is set (then
    JAX uses that folder and this returns ``None``)."""
    if os.environ.get(CACHE_SWITCH_ENV, "1").strip().lower() in ("0", "off", "false", "no"):
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    return enable_compilation_cache()
