"""``calibrate``: validation, a linear start, the refinement, status and report."""

from ._calibrate import Calibration as Calibration
from ._calibrate import DegenerateCalibrationWarning as DegenerateCalibrationWarning
from ._calibrate import calibrate as calibrate
from ._convention_report import ConventionReport as ConventionReport
from ._convention_report import ConventionRow as ConventionRow
from ._conventions import convention_check as convention_check
from ._report import format_report as format_report
from ._setups import CAMERA_DIRECTIONS as CAMERA_DIRECTIONS
from ._setups import FRAMES as FRAMES
from ._setups import ROBOT_DIRECTIONS as ROBOT_DIRECTIONS
from ._setups import SETUPS as SETUPS
from ._setups import pose_pairs as pose_pairs
from ._status import RESULTS as RESULTS
from ._status import status_name as status_name
from ._status import status_names as status_names
from ._verdict import TANGENT_NAMES as TANGENT_NAMES
from ._verdict import Determination as Determination
from ._verdict import determination as determination
from ._verdict import pose_translation_scale as pose_translation_scale
from ._verdict import verdict as verdict
from ._verdict import weak_coordinate_names as weak_coordinate_names
from ._verdict import weak_directions as weak_directions
