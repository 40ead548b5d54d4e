"""jaxcal: simultaneous robot-world and hand-eye calibration, ``A_i X = Z B_i``, in JAX.

Quaternions are scalar first, ``(w, x, y, z)``, everywhere. Poses are 4 x 4 homogeneous
matrices ``T_a<-b`` with ``x_a = R x_b + t``; arrays of poses are ``(..., n, 4, 4)``.
"""

from ._dual_quaternion import (
    dual_quaternion_from_se3 as dual_quaternion_from_se3,
    dual_quaternion_multiply as dual_quaternion_multiply,
    dual_quaternion_to_se3 as dual_quaternion_to_se3,
)
from ._dual_quaternion_solver import dual_quaternion as dual_quaternion
from ._kronecker import kronecker as kronecker
from ._opencv import from_opencv as from_opencv, to_opencv as to_opencv
from ._quaternion import (
    quaternion_conjugate as quaternion_conjugate,
    quaternion_from_matrix as quaternion_from_matrix,
    quaternion_multiply as quaternion_multiply,
    quaternion_to_matrix as quaternion_to_matrix,
    wxyz_to_xyzw as wxyz_to_xyzw,
    xyzw_to_wxyz as xyzw_to_wxyz,
)
from ._residuals import (
    PoseResiduals as PoseResiduals,
    loop_difference as loop_difference,
    pose_residuals as pose_residuals,
    total_error as total_error,
)
from ._se3 import (
    make_pose as make_pose,
    random_pose as random_pose,
    se3_exp as se3_exp,
    se3_inverse as se3_inverse,
    se3_log as se3_log,
)
from ._shah import shah as shah
from ._so3 import (
    hat as hat,
    nearest_rotation as nearest_rotation,
    project_to_so3 as project_to_so3,
    random_rotation as random_rotation,
    rotation_angle as rotation_angle,
    so3_exp as so3_exp,
    so3_log as so3_log,
    vee as vee,
)
from ._solution import LinearSolution as LinearSolution
from ._validate import (
    RIGID_TOLERANCE as RIGID_TOLERANCE,
    check_pose_pairs as check_pose_pairs,
    pose_pairs_status as pose_pairs_status,
)
from ._zhuang import zhuang as zhuang

#: The linear solvers by name.
LINEAR_METHODS = {
    "dual_quaternion": dual_quaternion,
    "kronecker": kronecker,
    "zhuang": zhuang,
    "shah": shah,
}

__version__ = "0.1.0"
from ._refine import Refinement as Refinement, refine as refine
from ._calibrate import (
    RESULTS as RESULTS,
    TANGENT_NAMES as TANGENT_NAMES,
    Calibration as Calibration,
    DegenerateCalibrationWarning as DegenerateCalibrationWarning,
    calibrate as calibrate,
)
from ._datasets import (
    CalibrationDataset as CalibrationDataset,
    find_datasets_dir as find_datasets_dir,
    load_ali2019_kuka as load_ali2019_kuka,
    load_tabb_ds1 as load_tabb_ds1,
)
from ._euler import (
    euler_zyz_to_matrix as euler_zyz_to_matrix,
    matrix_to_euler_zyz as matrix_to_euler_zyz,
)
from ._simulate import (
    NO_NOISE as NO_NOISE,
    PAPER_NOISE as PAPER_NOISE,
    NoiseModel as NoiseModel,
    SimulatedProblem as SimulatedProblem,
    perturb_poses as perturb_poses,
    simulate_batch as simulate_batch,
    simulate_problem as simulate_problem,
)
from . import io as io  # noqa: E402
from ._conventions import (  # noqa: E402
    CAMERA_DIRECTIONS as CAMERA_DIRECTIONS,
    FRAMES as FRAMES,
    ROBOT_DIRECTIONS as ROBOT_DIRECTIONS,
    SETUPS as SETUPS,
    ConventionReport as ConventionReport,
    convention_check as convention_check,
    pose_pairs as pose_pairs,
)
from ._refine import RESIDUAL_FRAMES as RESIDUAL_FRAMES  # noqa: E402
from ._report import format_report as format_report  # noqa: E402
