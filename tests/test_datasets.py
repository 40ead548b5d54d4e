"""The real data sets in ../shared/datasets load in A_i X = Z B_i form and close the loop."""

import dataclasses
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxcal
from jaxcal.geometry._host import rigid_inverse as _invert
from jaxcal.io._datasets import (
    CalibrationDataset,
    find_datasets_dir,
    load_ali2019_kuka,
    load_tabb_ds1,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"

needs_data = pytest.mark.skipif(
    not DATA.is_dir(),
    reason=f"real data sets not available: {DATA} does not exist (kept outside the repository)",
)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def loop_residuals(A, B, X, Z):
    """Per-pose rotation angle (deg) of (R_A R_X)^T R_Z R_B, translation error, ||dR||_F^2."""
    AX = A @ X
    ZB = Z @ B
    dR = np.swapaxes(AX[:, :3, :3], 1, 2) @ ZB[:, :3, :3]
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    dt = np.linalg.norm(AX[:, :3, 3] - ZB[:, :3, 3], axis=1)
    fro2 = np.sum((AX[:, :3, :3] - ZB[:, :3, :3]) ** 2, axis=(1, 2))
    return angle, dt, fro2


def solve(A, B):
    X, Z = jaxcal.shah(A, B)
    return np.asarray(X, dtype=np.float64), np.asarray(Z, dtype=np.float64)


@pytest.fixture(scope="module")
def tabb():
    return load_tabb_ds1(DATA)


@pytest.fixture(scope="module")
def ali():
    return load_ali2019_kuka(DATA)


@needs_data
def test_find_datasets_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXCAL_DATASETS", raising=False)
    assert find_datasets_dir() == DATA.resolve()
    monkeypatch.setenv("JAXCAL_DATASETS", str(tmp_path))
    assert find_datasets_dir() == tmp_path.resolve()
    with pytest.raises(FileNotFoundError, match="data set 'tabb_ds1' not found under"):
        load_tabb_ds1(tmp_path)


@needs_data
def test_tabb_shapes_and_conventions(tabb):
    assert isinstance(tabb, CalibrationDataset)
    assert len(tabb) == 88 and tabb.units == "mm"
    for T in (tabb.A, tabb.B):
        assert T.shape == (88, 4, 4) and T.dtype == np.float64
    assert tabb.X.shape == (4, 4) and tabb.Z.shape == (4, 4)
    np.testing.assert_array_equal(tabb.pose_index, np.arange(88))
    # A_0: first line of cali_extrinsics.txt (T_camera<-board, mm); B_0: first robot_cali matrix
    np.testing.assert_array_equal(tabb.A[0, :3, 3], [-267.636, 270.545, 2122.28])
    np.testing.assert_array_equal(tabb.A[0, 0, :3], [0.0750129, 0.985976, 0.149076])
    np.testing.assert_array_equal(tabb.B[0, 0], [-0.178668, 0.983906, -0.002544, -525.397105])
    np.testing.assert_array_equal(tabb.X[:3, 3], [-382.141, 44.7342, -2201.57])
    np.testing.assert_array_equal(tabb.Z[:3, 3], [8.98549, 29.718, -2.96242])
    with pytest.raises(ValueError):
        tabb.A[0, 0, 0] = 1.0  # read-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        tabb.units = "m"


@needs_data
def test_tabb_reference_solution_closes_the_loop(tabb):
    angle, dt, fro2 = loop_residuals(tabb.A, tabb.B, tabb.X, tabb.Z)
    # the figures the data set's README gives for Tabb's AA_RPI result
    assert angle.mean() == pytest.approx(0.388, abs=5e-4)
    assert np.mean(dt**2) == pytest.approx(342.79, rel=1e-4)
    assert fro2.mean() == pytest.approx(0.000129623, rel=1e-4)
    # with B in the wrong direction the reference does not close the loop at all
    angle_bad, dt_bad, _ = loop_residuals(tabb.A, _invert(tabb.B), tabb.X, tabb.Z)
    assert angle_bad.mean() > 30 and dt_bad.mean() > 1000


@needs_data
def test_ali_shapes_and_conventions(ali):
    assert len(ali) == 30 and ali.units == "m"
    assert ali.X is None and ali.Z is None
    np.testing.assert_array_equal(ali.pose_index, np.arange(30))
    # A_0: first line of RobotPosesVec.txt (T_base<-tcp, metres)
    np.testing.assert_array_equal(ali.A[0, :3, 3], [1.204997681, -0.808000305, 0.523998047])
    # B_0 = inverse of camera pose 0 (T_camera<-board): [[R^T, -R^T t], [0, 1]]
    R = np.reshape(
        [
            -0.999851767,
            -0.015611029,
            0.007262267,
            0.015188593,
            -0.998371980,
            -0.054979046,
            0.008108723,
            -0.054860593,
            0.998461098,
        ],
        (3, 3),
    )
    t = np.array([0.011456359, -0.013255358, 1.278221075])
    np.testing.assert_allclose(ali.B[0, :3, :3], R.T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ali.B[0, :3, 3], -R.T @ t, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ali.B[0, 3], [0, 0, 0, 1])


@needs_data
def test_ali_loop_closes_only_with_the_right_directions_and_units(ali):
    X, Z = solve(ali.A, ali.B)
    angle, dt, _ = loop_residuals(ali.A, ali.B, X, Z)
    assert angle.mean() < 0.1 and dt.mean() < 0.003  # ~0.05 deg, ~1.3 mm
    for A, B in [(_invert(ali.A), ali.B), (ali.A, _invert(ali.B))]:
        Xw, Zw = solve(A, B)
        angle_w, dt_w, _ = loop_residuals(A, B, Xw, Zw)
        assert angle_w.mean() > 5 and dt_w.mean() > 0.1
    # robot poses in mm with camera poses in m: rotations still fit, translations do not
    A_mm = ali.A.copy()
    A_mm[:, :3, 3] *= 1000
    Xu, Zu = solve(A_mm, ali.B)
    angle_u, dt_u_mm, _ = loop_residuals(A_mm, ali.B, Xu, Zu)
    assert angle_u.mean() < 0.1 and dt_u_mm.mean() > 100 * (1000 * dt.mean())


@needs_data
def test_ali_pairs_by_pose_index(ali, tmp_path):
    src = DATA / "ali2019_kuka_1"
    dst = tmp_path / "ali2019_kuka_1"
    dst.mkdir()
    shutil.copy(src / "RobotPosesVec.txt", dst)
    lines = (src / "camera_poses_opencv.txt").read_text().splitlines()
    kept = [s for s in lines if not (s.startswith("5 ") or s.startswith("17 "))]
    assert len(kept) == len(lines) - 2
    (dst / "camera_poses_opencv.txt").write_text("\n".join(kept) + "\n")
    ds = load_ali2019_kuka(tmp_path)
    expected = [i for i in range(30) if i not in (5, 17)]
    np.testing.assert_array_equal(ds.pose_index, expected)
    np.testing.assert_array_equal(ds.A, ali.A[expected])
    np.testing.assert_array_equal(ds.B, ali.B[expected])
    # the folder itself is accepted as root, and a bad index is reported
    (dst / "camera_poses_opencv.txt").write_text(
        kept[0] + "\n" + "30" + kept[3][kept[3].index(" ") :] + "\n"
    )
    with pytest.raises(
        ValueError, match=r"camera_poses_opencv\.txt: pose_index 30 is out of range"
    ):
        load_ali2019_kuka(dst)


def _random_poses(rng, n, scale=300.0):
    Q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    Q = Q * np.sign(np.linalg.det(Q))[:, None, None]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Q
    T[:, :3, 3] = scale * rng.normal(size=(n, 3))
    return T


def _rows(T):
    """``r11..r33 t1 t2 t3`` of each pose, as text."""
    return [" ".join(repr(float(v)) for v in [*P[:3, :3].ravel(), *P[:3, 3]]) for P in T]


def _blocks(T):
    return "\n\n".join("\n".join(" ".join(repr(float(v)) for v in row) for row in P) for P in T)


def test_loaders_on_files_in_the_data_sets_layout(tmp_path):
    """Without the real data: synthetic files in Tabb's and Ali's layouts load in
    A_i X = Z B_i form, paired by their index columns, and the loop closes."""
    rng = np.random.default_rng(3)
    X, Z = _random_poses(rng, 2)
    robot = _random_poses(rng, 7)
    index = [0, 1, 2, 4, 5, 6]  # station 3 has no camera pose

    tabb = tmp_path / "tabb_ds1"
    tabb.mkdir()
    (tabb / "robot_cali.txt").write_text(_blocks(robot) + "\n")  # B_i = T_hand<-base
    A = Z @ robot[index] @ _invert(X)  # T_camera<-board
    rows = [f"{i} {r}" for i, r in zip(index, _rows(A), strict=True)]
    (tabb / "cali_extrinsics.txt").write_text("\n".join(rows) + "\n")
    (tabb / "transformations_rwhe_AA_RPI.txt").write_text(
        "X\n" + _blocks(X[None]) + "\nZ\n" + _blocks(Z[None]) + "\n"
    )
    ds = load_tabb_ds1(tmp_path)
    assert len(ds) == 6 and ds.units == "mm"
    np.testing.assert_array_equal(ds.pose_index, index)
    np.testing.assert_array_equal(ds.B, robot[index])
    np.testing.assert_allclose(ds.A, A, atol=1e-9)
    np.testing.assert_array_equal(ds.X, X)
    np.testing.assert_array_equal(ds.Z, Z)
    np.testing.assert_allclose(ds.A @ ds.X, ds.Z @ ds.B, atol=1e-9)

    ali = tmp_path / "ali2019_kuka_1"
    ali.mkdir()
    lines = [" ".join(repr(float(v)) for v in P.ravel()) for P in robot]  # T_base<-tcp
    (ali / "RobotPosesVec.txt").write_text("\n".join(lines) + "\n")
    B = _invert(Z) @ robot[index] @ X  # T_board<-camera
    camera = _invert(B)  # T_camera<-board, as OpenCV's PnP gives it
    rows = [f"{i} img{i}.png {r} 0.25" for i, r in zip(index, _rows(camera), strict=True)]
    (ali / "camera_poses_opencv.txt").write_text("\n".join(rows) + "\n")
    ds = load_ali2019_kuka(tmp_path)
    assert len(ds) == 6 and ds.units == "m" and ds.X is None
    np.testing.assert_array_equal(ds.pose_index, index)
    np.testing.assert_array_equal(ds.A, robot[index])
    np.testing.assert_allclose(ds.B, B, atol=1e-9)
    np.testing.assert_allclose(ds.A @ X, Z @ ds.B, atol=1e-9)
    assert not ds.A.flags.writeable
