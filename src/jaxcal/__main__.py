"""``python -m jaxcal`` / the ``jaxcal`` console script (see :mod:`jaxcal.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
