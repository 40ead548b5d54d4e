"""Transitional names for the calibration layer's old imports from ``jaxcal.io._poses``.

``calibration/_report.py`` and ``calibration/_conventions.py`` import these until they use
:func:`jaxcal.geometry._host.float64`, the quaternion conversion of the geometry layer and
the calibration layer's own status names (a layer never imports a later one); then this
module goes. Nothing in ``io`` or ``cli`` imports it.
"""

from ..geometry._host import float64 as _float64
from ._results import status_names as _enumeration_names
from ._rotations import matrices_to_quaternions as _matrices_to_quaternions

__all__ = ["_enumeration_names", "_float64", "_matrices_to_quaternions"]
