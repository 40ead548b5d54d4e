"""Levenberg--Marquardt refinement of ``A_i X = Z B_i`` on SE(3), residuals and statistics."""

from ._noise import LOSS_SCALES as LOSS_SCALES
from ._noise import MIN_ROBUST_POSES as MIN_ROBUST_POSES
from ._refine import NOISE_FRAMES as NOISE_FRAMES
from ._refine import POSE_BUCKETS as POSE_BUCKETS
from ._refine import Refinement as Refinement
from ._refine import pose_bucket as pose_bucket
from ._refine import refine as refine
from ._residuals import PoseResiduals as PoseResiduals
from ._residuals import loop_difference as loop_difference
from ._residuals import pose_residuals as pose_residuals
from ._residuals import total_error as total_error
