"""The ``jaxcal`` command line: ``calibrate``, ``simulate`` and ``demo``.

:func:`main` parses the arguments without importing JAX (``_parser``), then imports the
command's module (``_calibrate``, ``_simulate``, ``_demo``) and runs it. Every command
runs in float64. Exit codes: 0 success; 1 bad input (one line on stderr, nothing written);
2 bad command line, or the convention check found that the given pose directions or units
do not close the loop (nothing written); 3 calibrated, but the result is degenerate or the
solver did not converge (the result file is still written, with its status).
"""

from ._main import main as main

__all__ = ["main"]
