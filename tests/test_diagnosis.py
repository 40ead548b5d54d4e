"""The diagnosis before the convention check: no motion, the same file twice, swapped files,
too few stations; in the library (``report.findings``) and on the command line.

Every simulated problem has 20 stations (3 for the too-few case), so the check's batched
linear fit compiles once per size.
"""

import numpy as np
import pytest

import jaxcal
from helpers import random_poses
from jaxcal import convention_check, io
from jaxcal.__main__ import main
from jaxcal.calibration._diagnosis import (
    MIN_CHECK_STATIONS,
    RELIABLE_CHECK_STATIONS,
    in_view,
    input_findings,
    motion_spread,
    stations_finding,
)
from jaxcal.cli._demo import demo_scene
from jaxcal.geometry._host import rigid_inverse as _inv

N = 20
DATA = jaxcal.find_datasets_dir()
needs_data = pytest.mark.skipif(
    DATA is None,
    reason="real data sets not available: no shared/datasets folder next to the repository "
    "(they are kept outside it; set $JAXCAL_DATASETS to point at them)",
)


pytestmark = pytest.mark.usefixtures("fast_compile")


@pytest.fixture(scope="module")
def scene():
    return demo_scene(N, seed=21)


def kinds(report):
    return [(f.kind, f.severity) for f in report.findings]


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def write(tmp_path, name, T):
    path = tmp_path / name
    io.save_poses(path, T)
    return str(path)


def test_a_good_session_has_no_findings(scene):
    rep = convention_check(scene.robot_poses, scene.camera_poses, units="mm")
    assert rep.ok and rep.findings == ()
    s = demo_scene(N, seed=22, setup="eye-to-hand")
    rep = convention_check(s.robot_poses, s.camera_poses, "eye-to-hand")
    assert rep.ok and rep.findings == ()


def test_motion_spread():
    T = np.tile(np.eye(4), (4, 1, 1))
    assert motion_spread(T) == (0.0, 0.0)
    T[1:, :3, 3] = [0.0, 0.0, 10.0]
    rot, move = motion_spread(T)
    assert rot == 0.0 and move == pytest.approx(10.0 / np.sqrt(75.0))


@pytest.mark.parametrize("which", ["robot", "camera", "both"])
def test_identical_poses_are_no_motion(scene, which):
    """Identical poses were diagnosed as an inverted camera file; now as no motion, naming
    the list that does not move."""
    robot, camera = scene.robot_poses, scene.camera_poses
    if which in ("robot", "both"):
        robot = np.repeat(robot[:1], N, axis=0)
    if which in ("camera", "both"):
        camera = np.repeat(camera[:1], N, axis=0)
    rep = convention_check(robot, camera)
    assert not rep.ok
    assert rep.errors[0].kind == "no_motion"
    first = "the robot poses" if which != "camera" else "the camera poses"
    assert rep.message.lower().startswith(first) and "record a new pose" in rep.message
    assert "direction" not in rep.message  # no verdict on the directions


def test_nearly_identical_poses_are_no_motion(scene):
    """A station repeated with a little noise (0.1 deg, 1 mm at about 700 mm) is still no
    motion; pure translations are "no rotation"."""
    rng = np.random.default_rng(0)
    still = np.repeat(scene.robot_poses[:1], N, axis=0)
    still[:, :3, 3] += rng.uniform(-1.0, 1.0, (N, 3))
    assert input_findings(still, scene.camera_poses)[0].kind == "no_motion"
    moving = np.repeat(scene.robot_poses[:1], N, axis=0)
    moving[:, :3, 3] += rng.uniform(-100.0, 100.0, (N, 3))
    (f,) = input_findings(moving, scene.camera_poses)
    assert f.kind == "no_rotation" and "tilt the flange" in f.message


@pytest.mark.parametrize("how", ["robot twice", "camera twice", "inverse", "units"])
def test_same_poses_twice(scene, how):
    """The same file twice was diagnosed as an inverted robot file; now as the same poses."""
    R = scene.robot_poses
    other = {
        "robot twice": (R, R),
        "camera twice": (scene.camera_poses, scene.camera_poses),
        "inverse": (R, _inv(R)),
        "units": (R, R * np.array([1.0, 1.0, 1.0, 1e-3])[None, None, :]),
    }[how]
    rep = convention_check(*other)
    assert not rep.ok and rep.errors[0].kind == "same_poses", rep.format()
    assert "passed twice" in rep.message
    assert "--robot-direction" not in rep.message and "--camera-direction" not in rep.message


def test_three_stations_are_too_few(scene):
    """Three exact poses stopped with "no interpretation closes the loop"; every direction
    closes it exactly, so the check says it needs more stations, and how to skip it."""
    s = demo_scene(3, seed=5, noise=None)
    rep = convention_check(s.robot_poses, s.camera_poses)
    assert max(r.rotation_deg for r in rep.rows) < 1e-6  # every reading closes the loop
    assert not rep.ok and rep.errors[0].kind == "too_few_stations"
    assert "3 stations are too few" in rep.message
    assert f"at least {MIN_CHECK_STATIONS}" in rep.message
    assert "--skip-convention-check" in rep.message
    assert "No interpretation closes the loop" not in rep.message


def test_stations_finding_below_reliable():
    assert stations_finding(RELIABLE_CHECK_STATIONS, clear=False, given_best=True) is None
    assert stations_finding(5, clear=True, given_best=False) is None
    f = stations_finding(5, clear=False, given_best=True)
    assert f.severity == "warning" and "reliable from 8" in f.message
    f = stations_finding(5, clear=False, given_best=False)
    assert f.severity == "error" and "--skip-convention-check" in f.message


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_swapped_files(setup):
    """Robot and camera lists swapped were "OK: the given directions close the loop"; now
    an error saying they look swapped."""
    s = demo_scene(N, seed=23, setup=setup)
    assert in_view(s.camera_poses) == 1.0 and in_view(s.robot_poses) <= 0.5
    rep = convention_check(s.camera_poses, s.robot_poses, setup)
    assert not rep.ok and rep.errors[0].kind == "swapped", rep.format()
    assert "look swapped" in rep.message and "--skip-convention-check" in rep.message
    assert "look swapped" in rep.format()


def test_order_unknown_without_camera_like_poses():
    """Random (not PnP-like) camera poses: no cue decides the order, and the report says so
    (a warning; the directions are still judged)."""
    P = random_poses(7, N + 2)
    X, Z, robot = P[0], P[1], P[2:]
    X[:3, 3] *= 100.0 / np.linalg.norm(X[:3, 3])
    Z[:3, 3] *= 1000.0 / np.linalg.norm(Z[:3, 3])
    robot[:, :3, 3] *= 500.0
    camera = _inv(_inv(Z)[None] @ robot @ X[None])
    rep = convention_check(robot, camera)
    assert rep.ok and kinds(rep) == [("order_unknown", "warning")]
    assert "cannot tell which file is the robot's" in rep.warnings[0].message
    assert "warning: cannot tell" in rep.format()


@needs_data
def test_swapped_real_data():
    """The real sets (20 of their stations each), in the right order and swapped."""
    tabb, ali = jaxcal.load_tabb_ds1(DATA), jaxcal.load_ali2019_kuka(DATA)
    sets = ((tabb.B[:N], tabb.A[:N], "flange<-base"), (ali.A[-N:], _inv(ali.B[-N:]), None))
    for robot, camera, rd in sets:
        rep = convention_check(robot, camera, robot_direction=rd or "base<-flange")
        assert rep.ok and rep.findings == (), rep.format()
        rep = convention_check(camera, robot)
        assert not rep.ok and rep.errors[0].kind == "swapped", rep.format()


# The command line -------------------------------------------------------------------------


def test_cli_identical_poses(tmp_path, scene, capsys):
    robot = write(tmp_path, "robot.txt", np.repeat(scene.robot_poses[:1], N, axis=0))
    camera = write(tmp_path, "camera.txt", scene.camera_poses)
    out = tmp_path / "r.json"
    code = main(["calibrate", robot, camera, "-o", str(out)])
    line = one_line_error(capsys.readouterr().err)
    assert code == 1 and not out.exists()
    assert f"ROBOT_FILE {robot}: all {N} poses are the same" in line, line


def test_cli_same_file_twice(tmp_path, scene, capsys):
    robot = write(tmp_path, "robot.txt", scene.robot_poses)
    code = main(["calibrate", robot, robot])
    line = one_line_error(capsys.readouterr().err)
    assert code == 1 and "the same file was passed twice" in line, line
    # --skip-convention-check does not skip this check.
    assert main(["calibrate", robot, robot, "--skip-convention-check"]) == 1
    capsys.readouterr()


def test_cli_swapped_files(tmp_path, scene, capsys):
    robot = write(tmp_path, "robot.txt", scene.robot_poses)
    camera = write(tmp_path, "camera.txt", scene.camera_poses)
    out = tmp_path / "r.json"
    code = main(["calibrate", camera, robot, "-o", str(out)])
    captured = capsys.readouterr()
    line = one_line_error(captured.err)
    assert code == 2 and not out.exists()
    assert f"ROBOT_FILE {camera} and CAMERA_FILE {robot} look swapped" in line, line
    assert "Convention check" in captured.out  # the table, as for wrong directions
    # --convention-mismatch fix cannot fix a swap.
    assert main(["calibrate", camera, robot, "--convention-mismatch", "fix"]) == 2
    capsys.readouterr()


def test_cli_three_stations(tmp_path, capsys):
    s = demo_scene(3, seed=5, noise=None)
    robot = write(tmp_path, "robot.txt", s.robot_poses)
    camera = write(tmp_path, "camera.txt", s.camera_poses)
    out = tmp_path / "r.json"
    code = main(["calibrate", robot, camera, "-o", str(out)])
    line = one_line_error(capsys.readouterr().err)
    assert code == 2 and not out.exists()
    assert "3 stations are too few for the convention check" in line, line
    assert "--skip-convention-check" in line  # test_cli checks that the flag works
