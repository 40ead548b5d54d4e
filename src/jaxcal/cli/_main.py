"""The entry point of the ``jaxcal`` command line: parse, then import and run one command."""

from __future__ import annotations

import importlib

from ._parser import EXIT_USAGE, build_parser


def main(argv=None, *, configure_jax: bool | None = None) -> int:
    """Run the command line ``argv``; return the exit code.

    Parsing (and ``--help``, ``--version`` and usage errors) imports no JAX; the command's
    module, and with it JAX and the solvers, is imported only to run it.

    **Arguments:**

    - ``argv``: the arguments after ``jaxcal``; default ``sys.argv[1:]``.
    - ``configure_jax``: apply the command line's compile options and compilation cache
      (:func:`jaxcal.cli._compile_cache.configure_command_line`) before running the command;
      they are process-wide. Default: only when ``argv`` is ``None``, i.e. when this process
      is the ``jaxcal`` command, not a program calling ``main([...])``.

    **Returns:** the exit code (see ``jaxcal calibrate --help``).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors
        return int(e.code) if isinstance(e.code, int) else (0 if e.code is None else EXIT_USAGE)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    if configure_jax if configure_jax is not None else argv is None:
        from ._compile_cache import configure_command_line

        configure_command_line()
    module = importlib.import_module(f"{__package__}.{args.command}")
    return int(module.run(args))
