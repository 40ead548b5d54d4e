"""Named set-ups close the loop, and the convention check finds wrong pose directions.

Every problem here has 20 stations, so the batched linear fit of the check compiles once.
"""

import numpy as np
import pytest

from helpers import random_poses
from jaxcal import FRAMES, convention_check, pose_pairs
from jaxcal.cli._demo import demo_scene
from jaxcal.geometry._host import rigid_inverse as _inv

N = 20


@pytest.fixture(scope="module")
def eye_in_hand():
    return demo_scene(N, seed=3, setup="eye-in-hand")


@pytest.fixture(scope="module")
def eye_to_hand():
    return demo_scene(N, seed=4, setup="eye-to-hand")


def loop_error(A, B, X, Z):
    D = A @ X[None] - Z[None] @ B
    return np.max(np.abs(D[:, :3, :3])), np.max(np.abs(D[:, :3, 3]))


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_pose_pairs_close_the_loop(setup):
    scene = demo_scene(N, seed=1, setup=setup, noise=None)
    # The camera poses are PnP-like: the board is in front of the camera.
    assert np.all(scene.camera_poses[:, 2, 3] > 0)
    A, B = pose_pairs(scene.robot_poses, scene.camera_poses, setup)
    rot, trans = loop_error(A, B, scene.X, scene.Z)
    assert rot < 1e-12 and trans < 1e-9
    # The frames are as documented: eye-in-hand A = T_base<-flange, eye-to-hand its inverse.
    if setup == "eye-in-hand":
        np.testing.assert_allclose(A, scene.robot_poses)
    else:
        np.testing.assert_allclose(A, _inv(scene.robot_poses), atol=1e-9)
    np.testing.assert_allclose(B, _inv(scene.camera_poses), atol=1e-9)
    # Given inverted lists and the matching directions, the same A, B come out.
    A2, B2 = pose_pairs(
        _inv(scene.robot_poses), _inv(scene.camera_poses), setup, "flange<-base", "board<-cam"
    )
    np.testing.assert_allclose(A2, A, atol=1e-9)
    np.testing.assert_allclose(B2, B, atol=1e-9)
    assert set(FRAMES[setup]) >= {"A", "B", "X", "Z"}


def test_pose_pairs_rejects_bad_input():
    T = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(ValueError, match="pair one to one"):
        pose_pairs(T, T[:2])
    with pytest.raises(ValueError, match="setup"):
        pose_pairs(T, T, setup="eye-on-hand")
    with pytest.raises(ValueError, match="robot_direction"):
        pose_pairs(T, T, robot_direction="base->flange")


VARIANTS = [
    (False, False, ("base<-flange", "cam<-board")),
    (True, False, ("flange<-base", "cam<-board")),
    (False, True, ("base<-flange", "board<-cam")),
    (True, True, ("flange<-base", "board<-cam")),
]


@pytest.mark.parametrize(("invert_robot", "invert_camera", "truth"), VARIANTS)
def test_check_finds_the_directions(eye_in_hand, invert_robot, invert_camera, truth):
    robot = _inv(eye_in_hand.robot_poses) if invert_robot else eye_in_hand.robot_poses
    camera = _inv(eye_in_hand.camera_poses) if invert_camera else eye_in_hand.camera_poses
    # The user claims the usual directions.
    rep = convention_check(robot, camera, "eye-in-hand", units="mm")
    assert rep.clear and rep.margin > 5
    assert rep.recommended == truth
    assert rep.ok == (truth == ("base<-flange", "cam<-board"))
    assert rep.units_hint is None
    if not rep.ok:
        for flag, value in zip(("--robot-direction", "--camera-direction"), truth, strict=True):
            if value not in ("base<-flange", "cam<-board"):
                assert f"{flag} {value}" in rep.message
    text = rep.format()
    assert "closes the loop" in text and "given" in text
    # Claiming the right directions: accepted.
    rep2 = convention_check(robot, camera, "eye-in-hand", *truth)
    assert rep2.ok and rep2.best == 0 and rep2.message == ""


def test_check_eye_to_hand(eye_to_hand):
    s = eye_to_hand
    rep = convention_check(s.robot_poses, s.camera_poses, "eye-to-hand")
    assert rep.ok
    # The same data read as eye-in-hand looks like inverted robot poses; the message says
    # that it may be the set-up instead.
    rep = convention_check(s.robot_poses, s.camera_poses, "eye-in-hand")
    assert not rep.ok and rep.recommended == ("flange<-base", "cam<-board")
    assert "--setup eye-to-hand" in rep.message


@pytest.mark.parametrize("factor", [1e-3, 1e3])
def test_check_units_hint(eye_in_hand, factor):
    camera = eye_in_hand.camera_poses.copy()
    camera[:, :3, 3] *= factor  # camera in m (or um) while the robot is in mm
    rep = convention_check(eye_in_hand.robot_poses, camera, robot_units="mm", camera_units="mm")
    assert not rep.ok
    assert rep.recommended == ("base<-flange", "cam<-board")
    assert rep.units_hint is not None
    assert rep.best_row.unit_factor == pytest.approx(1 / factor)
    expected = "--camera-units m --robot-units mm" if factor < 1 else "--camera-units mm"
    assert expected in rep.message


def test_check_tie_break_without_cheirality():
    """Random (not PnP-like) camera poses: the weaker translation-length prior decides."""
    P = random_poses(7, N + 2)
    X, Z, robot = P[0], P[1], P[2:]
    X[:3, 3] *= 100.0 / np.linalg.norm(X[:3, 3])  # |t_X| = 100 < |t_Z| = 1000
    Z[:3, 3] *= 1000.0 / np.linalg.norm(Z[:3, 3])
    robot[:, :3, 3] *= 500.0
    camera = _inv(_inv(Z)[None] @ robot @ X[None])  # T_cam<-board = inv(B)
    rep = convention_check(robot, camera)
    assert rep.ok, rep.format()
    rep = convention_check(_inv(robot), _inv(camera))
    assert rep.recommended == ("flange<-base", "board<-cam")
    assert "weak evidence" in rep.tie_break
