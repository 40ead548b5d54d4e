"""jaxcal: simultaneous robot-world and hand-eye calibration, ``A_i X = Z B_i``, in JAX.

Quaternions are scalar first, ``(w, x, y, z)``, everywhere. Poses are 4 x 4 homogeneous
matrices ``T_a<-b`` with ``x_a = R x_b + t``; arrays of poses are ``(..., n, 4, 4)``.
"""

from . import io as io
from .calibration import CAMERA_DIRECTIONS as CAMERA_DIRECTIONS
from .calibration import FRAMES as FRAMES
from .calibration import RESULTS as RESULTS
from .calibration import ROBOT_DIRECTIONS as ROBOT_DIRECTIONS
from .calibration import SETUPS as SETUPS
from .calibration import TANGENT_NAMES as TANGENT_NAMES
from .calibration import Calibration as Calibration
from .calibration import ConventionReport as ConventionReport
from .calibration import DegenerateCalibrationWarning as DegenerateCalibrationWarning
from .calibration import calibrate as calibrate
from .calibration import convention_check as convention_check
from .calibration import format_report as format_report
from .calibration import pose_pairs as pose_pairs
from .cli._compile_cache import default_cache_dir as default_cache_dir
from .cli._compile_cache import enable_compilation_cache as enable_compilation_cache
from .geometry import RIGID_TOLERANCE as RIGID_TOLERANCE
from .geometry import check_pose_pairs as check_pose_pairs
from .geometry import dual_quaternion_from_se3 as dual_quaternion_from_se3
from .geometry import dual_quaternion_multiply as dual_quaternion_multiply
from .geometry import dual_quaternion_to_se3 as dual_quaternion_to_se3
from .geometry import euler_zyz_to_matrix as euler_zyz_to_matrix
from .geometry import hat as hat
from .geometry import make_pose as make_pose
from .geometry import matrix_to_euler_zyz as matrix_to_euler_zyz
from .geometry import nearest_rotation as nearest_rotation
from .geometry import pose_pairs_status as pose_pairs_status
from .geometry import project_to_so3 as project_to_so3
from .geometry import quaternion_conjugate as quaternion_conjugate
from .geometry import quaternion_from_matrix as quaternion_from_matrix
from .geometry import quaternion_multiply as quaternion_multiply
from .geometry import quaternion_to_matrix as quaternion_to_matrix
from .geometry import random_pose as random_pose
from .geometry import random_rotation as random_rotation
from .geometry import rotation_angle as rotation_angle
from .geometry import se3_exp as se3_exp
from .geometry import se3_inverse as se3_inverse
from .geometry import se3_inverse_right_jacobian as se3_inverse_right_jacobian
from .geometry import se3_log as se3_log
from .geometry import se3_right_jacobian as se3_right_jacobian
from .geometry import so3_exp as so3_exp
from .geometry import so3_log as so3_log
from .geometry import vee as vee
from .geometry import wxyz_to_xyzw as wxyz_to_xyzw
from .geometry import xyzw_to_wxyz as xyzw_to_wxyz
from .io import CalibrationDataset as CalibrationDataset
from .io import find_datasets_dir as find_datasets_dir
from .io import from_opencv as from_opencv
from .io import load_ali2019_kuka as load_ali2019_kuka
from .io import load_tabb_ds1 as load_tabb_ds1
from .io import to_opencv as to_opencv
from .linear import LINEAR_METHODS as LINEAR_METHODS
from .linear import LinearSolution as LinearSolution
from .linear import dual_quaternion as dual_quaternion
from .linear import kronecker as kronecker
from .linear import shah as shah
from .linear import zhuang as zhuang
from .refinement import NOISE_FRAMES as NOISE_FRAMES
from .refinement import PoseResiduals as PoseResiduals
from .refinement import Refinement as Refinement
from .refinement import loop_difference as loop_difference
from .refinement import pose_residuals as pose_residuals
from .refinement import refine as refine
from .refinement import total_error as total_error
from .studies import NO_NOISE as NO_NOISE
from .studies import PAPER_NOISE as PAPER_NOISE
from .studies import STUDY_METHODS as STUDY_METHODS
from .studies import STUDY_METRICS as STUDY_METRICS
from .studies import NoiseModel as NoiseModel
from .studies import SimulatedProblem as SimulatedProblem
from .studies import StudyResult as StudyResult
from .studies import perturb_poses as perturb_poses
from .studies import plot_figure1 as plot_figure1
from .studies import pose_errors as pose_errors
from .studies import run_study as run_study
from .studies import simulate_batch as simulate_batch
from .studies import simulate_problem as simulate_problem
from .studies import study_problems as study_problems

__version__ = "0.1.0"
