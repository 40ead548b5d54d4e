"""``calibrate``: validation, a linear start, the refinement, status and report."""

from ._calibrate import TANGENT_NAMES as TANGENT_NAMES
from ._calibrate import Calibration as Calibration
from ._calibrate import DegenerateCalibrationWarning as DegenerateCalibrationWarning
from ._calibrate import calibrate as calibrate
from ._conventions import CAMERA_DIRECTIONS as CAMERA_DIRECTIONS
from ._conventions import FRAMES as FRAMES
from ._conventions import ROBOT_DIRECTIONS as ROBOT_DIRECTIONS
from ._conventions import SETUPS as SETUPS
from ._conventions import ConventionReport as ConventionReport
from ._conventions import convention_check as convention_check
from ._conventions import pose_pairs as pose_pairs
from ._report import format_report as format_report
from ._status import RESULTS as RESULTS
