"""jaxcal: simultaneous robot-world and hand-eye calibration, ``A_i X = Z B_i``, in JAX.

Quaternions are scalar first, ``(w, x, y, z)``, everywhere. Poses are 4 x 4 homogeneous
matrices ``T_a<-b`` with ``x_a = R x_b + t``; arrays of poses are ``(..., n, 4, 4)``.

The names below are imported on first use (:func:`__getattr__`), so that ``import jaxcal``
and the command line's ``jaxcal --help`` import no JAX; ``jaxcal.calibrate`` and every other
name work as plain attributes.
"""

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: ``{public name: the subpackage it comes from}``; ``""`` for a subpackage itself.
_EXPORTS = {
    "io": "",
    "CAMERA_DIRECTIONS": ".calibration",
    "FRAMES": ".calibration",
    "RESULTS": ".calibration",
    "ROBOT_DIRECTIONS": ".calibration",
    "SETUPS": ".calibration",
    "TANGENT_NAMES": ".calibration",
    "Calibration": ".calibration",
    "ConventionReport": ".calibration",
    "DegenerateCalibrationWarning": ".calibration",
    "calibrate": ".calibration",
    "convention_check": ".calibration",
    "Determination": ".calibration",
    "determination": ".calibration",
    "format_report": ".calibration",
    "pose_pairs": ".calibration",
    "status_names": ".calibration",
    "default_cache_dir": ".cli._compile_cache",
    "enable_compilation_cache": ".cli._compile_cache",
    "enable_loop_kernels": ".cli._loop_kernels",
    "RIGID_TOLERANCE": ".geometry",
    "check_pose_pairs": ".geometry",
    "dual_quaternion_from_se3": ".geometry",
    "dual_quaternion_multiply": ".geometry",
    "dual_quaternion_to_se3": ".geometry",
    "euler_zyz_to_matrix": ".geometry",
    "hat": ".geometry",
    "make_pose": ".geometry",
    "matrix_to_euler_zyz": ".geometry",
    "nearest_rotation": ".geometry",
    "pose_pairs_status": ".geometry",
    "project_to_so3": ".geometry",
    "quaternion_conjugate": ".geometry",
    "quaternion_from_matrix": ".geometry",
    "quaternion_multiply": ".geometry",
    "quaternion_to_matrix": ".geometry",
    "random_pose": ".geometry",
    "random_rotation": ".geometry",
    "rotation_angle": ".geometry",
    "se3_exp": ".geometry",
    "se3_inverse": ".geometry",
    "se3_inverse_right_jacobian": ".geometry",
    "se3_log": ".geometry",
    "se3_right_jacobian": ".geometry",
    "so3_exp": ".geometry",
    "so3_log": ".geometry",
    "vee": ".geometry",
    "wxyz_to_xyzw": ".geometry",
    "xyzw_to_wxyz": ".geometry",
    "HAND_EYE_METHODS": ".axxb",
    "HAND_EYE_TANGENT_NAMES": ".axxb",
    "PAIRINGS": ".axxb",
    "HandEye": ".axxb",
    "Motions": ".axxb",
    "daniilidis": ".axxb",
    "hand_eye": ".axxb",
    "park_martin": ".axxb",
    "relative_motions": ".axxb",
    "tsai_lenz": ".axxb",
    "CalibrationDataset": ".io",
    "find_datasets_dir": ".io",
    "from_opencv": ".io",
    "load_ali2019_kuka": ".io",
    "load_tabb_ds1": ".io",
    "to_opencv": ".io",
    "LINEAR_METHODS": ".linear",
    "Consensus": ".linear",
    "LinearSolution": ".linear",
    "consensus": ".linear",
    "dual_quaternion": ".linear",
    "kronecker": ".linear",
    "shah": ".linear",
    "zhuang": ".linear",
    "NOISE_FRAMES": ".refinement",
    "PoseResiduals": ".refinement",
    "Refinement": ".refinement",
    "loop_difference": ".refinement",
    "pose_residuals": ".refinement",
    "refine": ".refinement",
    "total_error": ".refinement",
    "NO_NOISE": ".studies",
    "PAPER_NOISE": ".studies",
    "STUDY_METHODS": ".studies",
    "STUDY_METRICS": ".studies",
    "NoiseModel": ".studies",
    "SimulatedProblem": ".studies",
    "StudyResult": ".studies",
    "perturb_poses": ".studies",
    "plot_figure1": ".studies",
    "pose_errors": ".studies",
    "run_study": ".studies",
    "simulate_batch": ".studies",
    "simulate_problem": ".studies",
    "study_problems": ".studies",
}

__all__ = sorted(_EXPORTS)

#: The layers, also reachable as attributes (``jaxcal.geometry``) after ``import jaxcal``.
_SUBPACKAGES = ("geometry", "linear", "refinement", "calibration", "axxb", "studies", "io", "cli")


def __getattr__(name: str):
    """Import the public ``name`` from its subpackage on first use (then it is cached)."""
    if name in _SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = (
        importlib.import_module(f"{__name__}.{name}")
        if module == ""
        else getattr(importlib.import_module(module, __name__), name)
    )
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *_EXPORTS, *_SUBPACKAGES})


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from . import io as io
    from .axxb import HAND_EYE_METHODS as HAND_EYE_METHODS
    from .axxb import HAND_EYE_TANGENT_NAMES as HAND_EYE_TANGENT_NAMES
    from .axxb import PAIRINGS as PAIRINGS
    from .axxb import HandEye as HandEye
    from .axxb import Motions as Motions
    from .axxb import daniilidis as daniilidis
    from .axxb import hand_eye as hand_eye
    from .axxb import park_martin as park_martin
    from .axxb import relative_motions as relative_motions
    from .axxb import tsai_lenz as tsai_lenz
    from .calibration import CAMERA_DIRECTIONS as CAMERA_DIRECTIONS
    from .calibration import FRAMES as FRAMES
    from .calibration import RESULTS as RESULTS
    from .calibration import ROBOT_DIRECTIONS as ROBOT_DIRECTIONS
    from .calibration import SETUPS as SETUPS
    from .calibration import TANGENT_NAMES as TANGENT_NAMES
    from .calibration import Calibration as Calibration
    from .calibration import ConventionReport as ConventionReport
    from .calibration import DegenerateCalibrationWarning as DegenerateCalibrationWarning
    from .calibration import Determination as Determination
    from .calibration import calibrate as calibrate
    from .calibration import convention_check as convention_check
    from .calibration import determination as determination
    from .calibration import format_report as format_report
    from .calibration import pose_pairs as pose_pairs
    from .calibration import status_names as status_names
    from .cli._compile_cache import default_cache_dir as default_cache_dir
    from .cli._compile_cache import enable_compilation_cache as enable_compilation_cache
    from .cli._loop_kernels import enable_loop_kernels as enable_loop_kernels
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
    from .linear import Consensus as Consensus
    from .linear import LinearSolution as LinearSolution
    from .linear import consensus as consensus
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
