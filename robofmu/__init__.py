"""robofmu: FMI co-simulation of output-feedback robot control.

The FMU sources live in ``plant/``, ``observer/`` and ``controller/`` (thin
pythonfmu classes over the numpy-only math of ``robomodels``); this package is
the master side: building the FMUs, running scenarios, comparing results.
"""
__version__ = "0.1.0"

from .api import run  # noqa: E402

__all__ = ["run"]
