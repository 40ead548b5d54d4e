"""``python -m jaxcal`` / the ``jaxcal`` console script."""

import os
import sys


def main(argv=None) -> int:
    """Run ``jaxcal`` with ``argv`` (default: the process's command line); return the exit code.

    Called from the command line (``argv=None``), XLA's slow optimisation passes are switched
    off unless ``JAX_DISABLE_MOST_OPTIMIZATIONS`` is set: the command's run time is
    dominated by compilation, not by running the small compiled programs.
    """
    from ._cli import main as cli_main

    if argv is None and "JAX_DISABLE_MOST_OPTIMIZATIONS" not in os.environ:
        import jax

        jax.config.update("jax_disable_most_optimizations", True)
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
