"""Pose files, result files, the shared real data sets and OpenCV's conventions."""

from ._datasets import CalibrationDataset as CalibrationDataset
from ._datasets import find_datasets_dir as find_datasets_dir
from ._datasets import load_ali2019_kuka as load_ali2019_kuka
from ._datasets import load_tabb_ds1 as load_tabb_ds1
from ._opencv import from_opencv as from_opencv
from ._opencv import to_opencv as to_opencv
from ._poses import FORMATS as FORMATS
from ._poses import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from ._poses import UNITS as UNITS
from ._poses import PoseFileError as PoseFileError
from ._poses import load_poses as load_poses
from ._poses import load_result as load_result
from ._poses import result_to_dict as result_to_dict
from ._poses import save_json as save_json
from ._poses import save_poses as save_poses
from ._poses import save_result as save_result
from ._poses import save_yaml as save_yaml
