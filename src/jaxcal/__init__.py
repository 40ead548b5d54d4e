"""jaxcal: simultaneous robot-world and hand-eye calibration, ``A_i X = Z B_i``, in JAX.

Quaternions are scalar first, ``(w, x, y, z)``, everywhere. Poses are 4 x 4 homogeneous
matrices ``T_a<-b`` with ``x_a = R x_b + t``; arrays of poses are ``(..., n, 4, 4)``.
"""

from . import _xla_workaround  # noqa: F401  (first: sets XLA_FLAGS before JAX starts)
from . import io as io
from ._calibrate import RESULTS as RESULTS
from ._calibrate import TANGENT_NAMES as TANGENT_NAMES
from ._calibrate import Calibration as Calibration
from ._calibrate import DegenerateCalibrationWarning as DegenerateCalibrationWarning
from ._calibrate import calibrate as calibrate
from ._compile_cache import default_cache_dir as default_cache_dir
from ._compile_cache import enable_compilation_cache as enable_compilation_cache
from ._conventions import CAMERA_DIRECTIONS as CAMERA_DIRECTIONS
from ._conventions import FRAMES as FRAMES
from ._conventions import ROBOT_DIRECTIONS as ROBOT_DIRECTIONS
from ._conventions import SETUPS as SETUPS
from ._conventions import ConventionReport as ConventionReport
from ._conventions import convention_check as convention_check
from ._conventions import pose_pairs as pose_pairs
from ._datasets import CalibrationDataset as CalibrationDataset
from ._datasets import find_datasets_dir as find_datasets_dir
from ._datasets import load_ali2019_kuka as load_ali2019_kuka
from ._datasets import load_tabb_ds1 as load_tabb_ds1
from ._dual_quaternion import dual_quaternion_from_se3 as dual_quaternion_from_se3
from ._dual_quaternion import dual_quaternion_multiply as dual_quaternion_multiply
from ._dual_quaternion import dual_quaternion_to_se3 as dual_quaternion_to_se3
from ._dual_quaternion_solver import dual_quaternion as dual_quaternion
from ._euler import euler_zyz_to_matrix as euler_zyz_to_matrix
from ._euler import matrix_to_euler_zyz as matrix_to_euler_zyz
from ._kronecker import kronecker as kronecker
from ._montecarlo import STUDY_METHODS as STUDY_METHODS
from ._montecarlo import STUDY_METRICS as STUDY_METRICS
from ._montecarlo import StudyResult as StudyResult
from ._montecarlo import pose_errors as pose_errors
from ._montecarlo import run_study as run_study
from ._montecarlo import study_problems as study_problems
from ._opencv import from_opencv as from_opencv
from ._opencv import to_opencv as to_opencv
from ._plot import plot_figure1 as plot_figure1
from ._quaternion import quaternion_conjugate as quaternion_conjugate
from ._quaternion import quaternion_from_matrix as quaternion_from_matrix
from ._quaternion import quaternion_multiply as quaternion_multiply
from ._quaternion import quaternion_to_matrix as quaternion_to_matrix
from ._quaternion import wxyz_to_xyzw as wxyz_to_xyzw
from ._quaternion import xyzw_to_wxyz as xyzw_to_wxyz
from ._refine import NOISE_FRAMES as NOISE_FRAMES
from ._refine import Refinement as Refinement
from ._refine import refine as refine
from ._report import format_report as format_report
from ._residuals import PoseResiduals as PoseResiduals
from ._residuals import loop_difference as loop_difference
from ._residuals import pose_residuals as pose_residuals
from ._residuals import total_error as total_error
from ._se3 import make_pose as make_pose
from ._se3 import random_pose as random_pose
from ._se3 import se3_exp as se3_exp
from ._se3 import se3_inverse as se3_inverse
from ._se3 import se3_inverse_right_jacobian as se3_inverse_right_jacobian
from ._se3 import se3_log as se3_log
from ._se3 import se3_right_jacobian as se3_right_jacobian
from ._shah import shah as shah
from ._simulate import NO_NOISE as NO_NOISE
from ._simulate import PAPER_NOISE as PAPER_NOISE
from ._simulate import NoiseModel as NoiseModel
from ._simulate import SimulatedProblem as SimulatedProblem
from ._simulate import perturb_poses as perturb_poses
from ._simulate import simulate_batch as simulate_batch
from ._simulate import simulate_problem as simulate_problem
from ._so3 import hat as hat
from ._so3 import nearest_rotation as nearest_rotation
from ._so3 import project_to_so3 as project_to_so3
from ._so3 import random_rotation as random_rotation
from ._so3 import rotation_angle as rotation_angle
from ._so3 import so3_exp as so3_exp
from ._so3 import so3_log as so3_log
from ._so3 import vee as vee
from ._solution import LinearSolution as LinearSolution
from ._validate import RIGID_TOLERANCE as RIGID_TOLERANCE
from ._validate import check_pose_pairs as check_pose_pairs
from ._validate import pose_pairs_status as pose_pairs_status
from ._zhuang import zhuang as zhuang

#: The linear solvers by name.
LINEAR_METHODS = {
    "dual_quaternion": dual_quaternion,
    "kronecker": kronecker,
    "zhuang": zhuang,
    "shah": shah,
}

__version__ = "0.1.0"
