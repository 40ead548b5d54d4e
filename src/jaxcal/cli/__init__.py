"""The ``jaxcal`` command line."""
