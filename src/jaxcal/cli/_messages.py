"""One-line error messages of the command line, naming its flags."""

from __future__ import annotations

import sys

from ._parser import EXIT_BAD_INPUT


def one_line(err: BaseException) -> str:
    """The text of ``err`` on one line (its type's name if it has none)."""
    text = str(err) or type(err).__name__
    return " ".join(text.split())


def fail(command: str, message: str, code: int = EXIT_BAD_INPUT) -> int:
    """Print ``jaxcal COMMAND: error: MESSAGE`` on stderr; return the exit code ``code``."""
    print(f"jaxcal {command}: error: {message}", file=sys.stderr)
    return code


def file_flags(which: str) -> dict[str, str]:
    """``jaxcal.io``'s keyword arguments -> the flags of ``calibrate`` that set them for the
    ``"robot"`` or ``"camera"`` file (:class:`jaxcal.io._errors.Spelling`'s ``flags``)."""
    return {
        "format": f"--{which}-format",
        "units": f"--{which}-units",
        "columns": f"--{which}-columns",
        "key": f"--{which}-key",
        "quaternion_order": "--quaternion-order",
    }
