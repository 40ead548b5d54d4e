"""``python -m jaxcal`` / the ``jaxcal`` console script."""

import os
import sys


def main(argv=None) -> int:
    """Run ``jaxcal`` with ``argv`` (default: the process's command line); return the exit code.

    Called from the command line (``argv=None``), the command's run time is dominated by
    compilation, not by running the small compiled programs: XLA's slow optimisation passes
    are switched off unless ``JAX_DISABLE_MOST_OPTIMIZATIONS`` is set, and compiled programs
    are kept in JAX's persistent compilation cache (``jaxcal._compile_cache``: in
    ``~/.cache/jaxcal/xla`` or ``$JAXCAL_CACHE_DIR``; ``JAXCAL_COMPILE_CACHE=0`` switches it
    off), so that the next run with the same number of poses and options loads them.
    """
    from .cli._commands import main as cli_main

    if argv is None:
        import jax

        from .cli._compile_cache import command_line_cache

        if "JAX_DISABLE_MOST_OPTIMIZATIONS" not in os.environ:
            jax.config.update("jax_disable_most_optimizations", True)
        command_line_cache()
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
