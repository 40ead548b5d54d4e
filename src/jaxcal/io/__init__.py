"""Pose files, result files, the shared real data sets and OpenCV's conventions.

:func:`load_poses` reads poses from ``.npy``/``.npz``, text matrices, CSV tables, JSON and
YAML (see :mod:`jaxcal.io._load` for the formats); :func:`save_poses` writes them;
:func:`save_result` / :func:`load_result` write and read a calibration result. A bad file
raises :class:`PoseFileError`, one line naming the file, the place and the problem.
"""

from ._common import FORMATS as FORMATS
from ._common import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from ._common import UNITS as UNITS
from ._datasets import CalibrationDataset as CalibrationDataset
from ._datasets import find_datasets_dir as find_datasets_dir
from ._datasets import load_ali2019_kuka as load_ali2019_kuka
from ._datasets import load_tabb_ds1 as load_tabb_ds1
from ._errors import PoseFileError as PoseFileError
from ._load import load_poses as load_poses
from ._opencv import from_opencv as from_opencv
from ._opencv import to_opencv as to_opencv
from ._results import load_result as load_result
from ._results import result_to_dict as result_to_dict
from ._results import save_json as save_json
from ._results import save_result as save_result
from ._results import save_yaml as save_yaml
from ._write import save_poses as save_poses

__all__ = [
    "FORMATS",
    "QUATERNION_NORM_TOLERANCE",
    "UNITS",
    "CalibrationDataset",
    "PoseFileError",
    "find_datasets_dir",
    "from_opencv",
    "load_ali2019_kuka",
    "load_poses",
    "load_result",
    "load_tabb_ds1",
    "result_to_dict",
    "save_json",
    "save_poses",
    "save_result",
    "save_yaml",
    "to_opencv",
]
