"""Loaders for the real robot-world / hand-eye data sets kept outside the repository.

The files live in ``../shared/datasets/`` next to the project (see that folder's README);
they are never copied into the repository. Each loader returns a :class:`CalibrationDataset`
whose ``A``, ``B`` are in jaxcal's ``A_i X = Z B_i`` form, so a loader that got a unit or a
pose direction wrong shows up as a loop that does not close.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from ..geometry._host import rigid_inverse
from ..geometry._validate import check_poses
from ._common import parse_number
from ._errors import PoseFileError
from ._load import load_poses, read_pose_table

__all__ = [
    "CalibrationDataset",
    "find_datasets_dir",
    "load_ali2019_kuka",
    "load_tabb_ds1",
]

#: Environment variable naming the data-set folder (overrides the search).
DATASETS_ENV = "JAXCAL_DATASETS"

_R_COLUMNS = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=a.dtype if isinstance(a, np.ndarray) else None)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class CalibrationDataset:
    """Pose pairs of ``A_i X = Z B_i`` from a real robot (arrays are read-only).

    Attributes:
      name: the data set's folder name.
      A, B: ``float64`` arrays ``(n, 4, 4)``.
      units: length unit of every translation (``"mm"`` or ``"m"``).
      X, Z: a published reference solution, or ``None``.
      pose_index: for each pair, the 0-based index of the robot pose it uses.
      description: what ``A``, ``B``, ``X`` and ``Z`` are, as frames.
      setup: where the camera and the robot's flange are in ``A`` and ``B``: the `setup`
        of ``calibrate(..., weighting="sensor")`` for these pairs.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    units: str
    X: np.ndarray | None = None
    Z: np.ndarray | None = None
    pose_index: np.ndarray | None = None
    description: str = ""
    setup: str | tuple[str, str] = "eye-in-hand"

    def __post_init__(self):
        for f in ("A", "B", "X", "Z", "pose_index"):
            v = getattr(self, f)
            if v is not None:
                object.__setattr__(self, f, _frozen(v))

    def __len__(self) -> int:
        return int(self.A.shape[0])


def find_datasets_dir() -> Path | None:
    """The ``shared/datasets`` folder, or ``None`` if there is none.

    Looked for in order: ``$JAXCAL_DATASETS``; ``../shared/datasets`` relative to the
    repository root (the folder holding ``src/jaxcal``); ``../shared/datasets`` and
    ``shared/datasets`` relative to the current directory.
    """
    candidates = []
    env = os.environ.get(DATASETS_ENV)
    if env:
        candidates.append(Path(env))
    repo_root = Path(__file__).resolve().parents[3]
    candidates.append(repo_root.parent / "shared" / "datasets")
    cwd = Path.cwd()
    candidates += [cwd.parent / "shared" / "datasets", cwd / "shared" / "datasets"]
    for c in candidates:
        if c.is_dir():
            return c.resolve()
    return None


def _folder(root, name: str, marker: str) -> Path:
    if root is None:
        root = find_datasets_dir()
        if root is None:
            raise FileNotFoundError(
                f"data set {name!r} not found: no shared/datasets folder next to the repository; "
                f"pass root= or set ${DATASETS_ENV}"
            )
    root = Path(root)
    for folder in (root / name, root):
        if (folder / marker).is_file():
            return folder
    raise FileNotFoundError(
        f"data set {name!r} not found under {root} (looked for {name}/{marker})"
    )


def _labelled_matrices(path: Path) -> dict[str, np.ndarray]:
    """``{label: 4x4}`` of a file of blocks ``label`` + 4 lines of 4 numbers (Tabb's output)."""
    out: dict[str, np.ndarray] = {}
    label, rows, label_line = None, [], 0
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, raw in enumerate([*lines, ""], 1):
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        tokens = s.split()
        numbers = [parse_number(t) for t in tokens]
        if any(v is None for v in numbers):
            if rows:
                raise PoseFileError(
                    path, f"matrix {label!r} has {len(rows)} rows, expected 4", f"line {i}"
                )
            label, label_line = s, i
            continue
        if label is None:
            raise PoseFileError(
                path, "expected a label line (e.g. 'X') before the matrix", f"line {i}"
            )
        if len(numbers) != 4:
            raise PoseFileError(
                path, f"expected 4 numbers per matrix row, got {len(numbers)}", f"line {i}"
            )
        rows.append(numbers)
        if len(rows) == 4:
            T = np.asarray(rows, dtype=np.float64)
            try:
                check_poses(T[None], label)
            except ValueError as e:
                raise PoseFileError(path, str(e), f"line {label_line}") from None
            out[label] = T
            label, rows = None, []
    if rows:
        raise PoseFileError(
            path, f"matrix {label!r} has {len(rows)} rows, expected 4", "end of file"
        )
    return out


def _indices(path: Path, values: list[str], column: str) -> np.ndarray:
    out = []
    for r, v in enumerate(values, 1):
        try:
            out.append(int(v))
        except ValueError:
            raise PoseFileError(
                path, f"column {column!r} is not an integer: {v!r}", f"row {r}"
            ) from None
    return np.asarray(out, dtype=np.int64)


def load_tabb_ds1(root=None) -> CalibrationDataset:
    """Tabb & Ahmad Yousef (2017) data set 1: 88 stations, eye-in-hand, millimetres.

    ``A_i = T_camera<-board`` (``cali_extrinsics.txt``, solvePnP's direction),
    ``B_i = T_hand<-base`` (``robot_cali.txt`` as given: the inverse of the usual robot
    pose). The reference ``X = T_board<-base`` and ``Z = T_camera<-hand`` are Tabb's
    published AA_RPI result (``transformations_rwhe_AA_RPI.txt``). This is OpenCV's
    ``calibrateRobotWorldHandEye`` convention.

    **Arguments:** ``root``: the ``shared/datasets`` folder or the ``tabb_ds1`` folder
    itself; default :func:`find_datasets_dir`.

    **Returns:** the :class:`CalibrationDataset` (88 pairs, ``units="mm"``, with ``X``,
    ``Z``; ``setup=("Z.target", "Z.source")``: the camera is ``A``'s target frame, the
    hand ``B``'s). **Raises:** ``FileNotFoundError`` without the data;
    :class:`PoseFileError` for a damaged file.
    """
    folder = _folder(root, "tabb_ds1", "robot_cali.txt")
    robot = load_poses(folder / "robot_cali.txt", format="txt")
    camera_path = folder / "cali_extrinsics.txt"
    camera, extra = read_pose_table(camera_path, columns=["index", *_R_COLUMNS, "tx", "ty", "tz"])
    index = _indices(camera_path, extra["index"], "index")
    if len(set(index.tolist())) != index.size or index.min() < 0 or index.max() >= robot.shape[0]:
        raise PoseFileError(
            camera_path, f"image indices must be distinct and in 0..{robot.shape[0] - 1}"
        )
    ref = _labelled_matrices(folder / "transformations_rwhe_AA_RPI.txt")
    X = ref.get("X")
    Z = ref.get("Z 0", ref.get("Z"))
    return CalibrationDataset(
        name="tabb_ds1",
        A=camera,
        B=robot[index],
        units="mm",
        X=X,
        Z=Z,
        pose_index=index,
        description=(
            "A_i = T_camera<-board (PnP), B_i = T_hand<-base (inverse robot pose); "
            "X = T_board<-base, Z = T_camera<-hand (Tabb AA_RPI reference)"
        ),
        setup=("Z.target", "Z.source"),
    )


def load_ali2019_kuka(root=None) -> CalibrationDataset:
    """Ali et al. (2019) real KUKA set 1: 30 poses, eye-in-hand, metres.

    ``A_i = T_base<-tcp_i`` (``RobotPosesVec.txt``, the usual robot pose) and
    ``B_i = T_board<-camera_i``, the inverse of ``camera_poses_opencv.txt``'s
    ``T_camera<-board``, paired by its ``pose_index`` column (images without a board
    detection are simply absent). Then ``X = T_tcp<-camera`` (hand-eye) and
    ``Z = T_base<-board``. There is no reference solution.

    **Arguments:** ``root``: the ``shared/datasets`` folder or the ``ali2019_kuka_1`` folder
    itself; default :func:`find_datasets_dir`.

    **Returns:** the :class:`CalibrationDataset` (``units="m"``, no reference solution).
    **Raises:** ``FileNotFoundError`` without the data; :class:`PoseFileError` for a damaged
    file.
    """
    folder = _folder(root, "ali2019_kuka_1", "RobotPosesVec.txt")
    robot = load_poses(folder / "RobotPosesVec.txt", format="txt")
    camera_path = folder / "camera_poses_opencv.txt"
    camera, extra = read_pose_table(
        camera_path, columns=["pose_index", "image", *_R_COLUMNS, "tx", "ty", "tz", "rms_px"]
    )
    index = _indices(camera_path, extra["pose_index"], "pose_index")
    if index.min() < 0 or index.max() >= robot.shape[0]:
        bad = int(index[(index < 0) | (index >= robot.shape[0])][0])
        raise PoseFileError(
            camera_path,
            f"pose_index {bad} is out of range: RobotPosesVec.txt holds {robot.shape[0]} poses",
        )
    if len(set(index.tolist())) != index.size:
        raise PoseFileError(camera_path, "pose_index values must be distinct")
    return CalibrationDataset(
        name="ali2019_kuka_1",
        A=robot[index],
        B=rigid_inverse(camera),
        units="m",
        pose_index=index,
        description=(
            "A_i = T_base<-tcp (robot pose), B_i = T_board<-camera (inverse PnP); "
            "X = T_tcp<-camera (hand-eye), Z = T_base<-board"
        ),
        setup="eye-in-hand",
    )
