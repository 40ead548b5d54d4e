"""The ``jaxcal`` command line, run in-process through ``main([...])``.

All calibrations use 20 stations (the demo's size), so the jitted ``calibrate`` and the
convention check compile once for the whole module.
"""

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from jaxcal import io
from jaxcal.__main__ import main
from jaxcal.cli._demo import demo_scene, solution_errors
from jaxcal.geometry._host import rigid_inverse as _inv
from test_io import _damaged_numpy_files

N = 20


pytestmark = pytest.mark.usefixtures("fast_compile")


@pytest.fixture(scope="module")
def scene():
    return demo_scene(N, seed=11)


@pytest.fixture
def files(tmp_path, scene):
    """Robot poses T_base<-flange (.txt, mm); camera poses T_cam<-board (.csv, m, quaternions)."""
    robot = tmp_path / "robot.txt"
    camera = tmp_path / "camera.csv"
    io.save_poses(robot, scene.robot_poses)
    cam_m = scene.camera_poses.copy()
    cam_m[:, :3, 3] /= 1000.0
    io.save_poses(camera, cam_m, rotation="quaternion")
    assert camera.read_text().splitlines()[0] == "x,y,z,qw,qx,qy,qz"
    return robot, camera


UNITS = ["--robot-units", "mm", "--camera-units", "m", "--units", "mm"]


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.slow
def test_demo_prints_every_method_and_the_report(capsys):
    assert main(["demo", "--report"]) == 0
    out = capsys.readouterr().out
    for label in ("dual_quaternion", "kronecker", "zhuang", "shah", "calibrate (kronecker + LM)"):
        assert label in out
    assert "rot X (deg)" in out and "trans Z (mm)" in out
    row = next(ln for ln in out.splitlines() if ln.startswith("calibrate (kronecker"))
    rot_x, trans_x, rot_z, trans_z = (float(v) for v in row[28:].split()[:4])
    assert rot_x < 1.0 and rot_z < 1.0 and trans_x < 10.0 and trans_z < 10.0
    assert "jaxcal calibration report" in out
    noise = next(ln for ln in out.splitlines() if ln.startswith("Noise:"))
    assert noise.startswith("Noise:    estimated, per coordinate rotation")
    assert "per frame, * chosen:" in out


def test_calibrate_writes_result(files, scene, tmp_path, capsys):
    robot, camera = files
    out = tmp_path / "result.json"
    code = main(["calibrate", str(robot), str(camera), *UNITS, "--output", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = captured.out
    for text in (
        "X = T_flange<-cam",
        "Z = T_base<-board",
        "quaternion (w, x, y, z)",
        "±",
        "Status:   successful",
        "Observability: all 12",
        "Convention check",
        "OK: the given directions close the loop",
        "Noise:    estimated, per coordinate rotation",
        "per frame, * chosen:",
    ):
        assert text in report
    result = io.load_result(out)
    errs = solution_errors(result["X"], result["Z"], scene.X, scene.Z)
    assert errs["rot_X_deg"] < 1.0 and errs["trans_X"] < 10.0
    assert errs["rot_Z_deg"] < 1.0 and errs["trans_Z"] < 10.0
    assert result["units"] == "mm"
    assert result["setup"] == "eye-in-hand"
    assert result["robot_direction"] == "base<-flange"
    assert result["camera_direction"] == "cam<-board"
    assert result["method"] == "kronecker"
    assert result["status"] == "successful"
    assert result["X_frame"] == "T_flange<-cam"
    assert len(result["rotation_residuals_deg"]) == N


def test_hand_eye_solves_x_alone(files, scene, capsys):
    robot, camera = files
    code = main(["calibrate", str(robot), str(camera), *UNITS, "--hand-eye", "park_martin"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "Hand-eye X (A_k X = X B_k, 19 consecutive motions, park_martin, refined)" in (
        captured.out
    )
    assert "Status:   successful" in captured.out
    row = captured.out.split("translation (mm): ")[1].splitlines()[0]
    t = np.array([float(v.split(" ± ")[0]) for v in row.split(", ")])
    assert np.linalg.norm(t - scene.X[:3, 3]) < 10.0
    code = main(
        [
            "calibrate",
            str(robot),
            str(camera),
            *UNITS,
            "--hand-eye",
            "tsai_lenz",
            "--output",
            "x.json",
        ]
    )
    assert code == 2
    assert "--output is not available with --hand-eye" in capsys.readouterr().err


def test_exclude_leaves_poses_out_and_reports_them_held_out(files, scene, tmp_path, capsys):
    """A station with a wrong camera pose: flagged by the plain run, left out by --exclude."""
    robot, camera = files
    cam = io.load_poses(camera)
    cam[5] = cam[12]  # the board pose of another station: a gross outlier
    bad = tmp_path / "camera_bad.npz"
    np.savez(bad, other=cam[:3], poses=cam)  # two arrays: --camera-key chooses
    args = ["calibrate", str(robot), str(bad), *UNITS, "--camera-key", "poses"]
    assert main([*args, "-o", str(tmp_path / "plain.json")]) in (0, 3)
    plain = capsys.readouterr().out
    assert any(ln.split()[:1] == ["5"] and "OUTLIER" in ln for ln in plain.splitlines())
    out = tmp_path / "excluded.json"
    code = main([*args, "--exclude", "5", "-o", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = captured.out
    assert "19 fitted + 1 excluded" in report and "Held out (excluded)" in report
    row = next(ln for ln in report.splitlines() if ln.split()[:1] == ["5"])
    assert "EXCLUDED (held out)" in row
    assert "OUTLIER" not in report.replace("No outliers", "")
    result = io.load_result(out)
    assert result["excluded_poses"] == [5] and result["outliers"] == []
    errs = solution_errors(result["X"], result["Z"], scene.X, scene.Z)
    assert errs["rot_X_deg"] < 1.0 and errs["trans_X"] < 10.0
    assert errs["rot_Z_deg"] < 1.0 and errs["trans_Z"] < 10.0
    # the held-out station's residual is that of the wrong pose: far above the others
    held_out = result["translation_residuals"][5]
    assert held_out > 10 * np.median(np.delete(result["translation_residuals"], 5))


@pytest.mark.slow
def test_noise_model_options(files, scene, tmp_path, capsys):
    """--weighting given/paper and --noise-frame reach calibrate, the report and the file."""
    robot, camera = files
    base = ["calibrate", str(robot), str(camera), *UNITS]
    out = tmp_path / "given.json"
    given = ["--weighting", "given", "--rotation-sigma", "0.05", "--translation-sigma", "0.5"]
    code = main([*base, *given, "--noise-frame", "Z.source", "-o", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    line = next(ln for ln in captured.out.splitlines() if ln.startswith("Noise:"))
    assert line.startswith("Noise:    given, per coordinate rotation 0.05 deg, translation 0.5 mm")
    assert "in frame Z.source (left-multiplied on B_i)" in line
    assert "* chosen" not in captured.out
    result = io.load_result(out)
    assert result["weighting"] == "given" and result["noise_frame_name"] == "Z.source"
    np.testing.assert_allclose(result["noise_std"], [0.5, np.radians(0.05)], rtol=1e-12)
    errs = solution_errors(result["X"], result["Z"], scene.X, scene.Z)
    assert errs["rot_X_deg"] < 1.0 and errs["trans_X"] < 10.0

    assert main([*base, "--weighting", "paper"]) == 0
    assert "Noise:    unweighted E (the paper's)" in capsys.readouterr().out

    for extra, message in [
        (["--weighting", "given"], "needs --rotation-sigma and --translation-sigma"),
        (["--rotation-sigma", "1"], "need --weighting given"),
        ([*given[:3], "-1", *given[4:]], "must be positive"),
        (["--weighting", "paper", "--noise-frame", "X.source"], "no effect"),
    ]:
        code = main([*base, *extra])
        msg = one_line_error(capsys.readouterr().err)
        assert code == 2 and message in msg, (extra, msg)


@pytest.mark.parametrize(
    "value, message",
    [("25", "no pose '25'"), ("3,3", "named twice"), (",".join(map(str, range(18))), "leaves 2")],
)
def test_exclude_bad_values(files, tmp_path, capsys, value, message):
    robot, camera = files
    out = tmp_path / "result.json"
    code = main(["calibrate", str(robot), str(camera), *UNITS, "--exclude", value, "-o", str(out)])
    msg = one_line_error(capsys.readouterr().err)
    assert code != 0 and message in msg and not out.exists()


def test_wrong_direction_is_detected(files, tmp_path, capsys, scene):
    robot, camera = files
    inverted = tmp_path / "robot_inv.txt"
    io.save_poses(inverted, _inv(scene.robot_poses))  # T_flange<-base
    out = tmp_path / "result.json"
    code = main(["calibrate", str(inverted), str(camera), *UNITS, "--output", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    msg = one_line_error(captured.err)
    assert "flange<-base" in msg and "--robot-direction flange<-base" in msg
    assert "Convention check" in captured.out  # the table, so the user sees the evidence
    assert not out.exists()
    # Following the advice works; so does --convention-mismatch fix.
    code = main(
        ["calibrate", str(inverted), str(camera), *UNITS, "--robot-direction", "flange<-base"]
    )
    assert code == 0
    capsys.readouterr()
    code = main(
        ["calibrate", str(inverted), str(camera), *UNITS, "--convention-mismatch", "fix",
         "-o", str(out)]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0 and out.exists()
    assert "replaced the given directions" in captured.out
    assert io.load_result(out)["robot_direction"] == "flange<-base"


def test_skip_convention_check(files, tmp_path, capsys):
    """--skip-convention-check calibrates with the directions as given, and says so."""
    robot, camera = files
    out = tmp_path / "result.json"
    code = main(["calibrate", str(robot), str(camera), *UNITS, "--skip-convention-check",
                 "-o", str(out)])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "convention check skipped" in captured.out
    assert "Convention check (" not in captured.out
    assert io.load_result(out)["convention_check"] is None


def test_units_mismatch_is_detected(files, tmp_path, capsys):
    robot, camera = files  # camera file is in metres; claim mm
    out = tmp_path / "result.json"
    code = main(["calibrate", str(robot), str(camera), "--units", "mm", "-o", str(out)])
    msg = one_line_error(capsys.readouterr().err)
    assert code == 2 and "--camera-units m" in msg
    assert not out.exists()


@pytest.mark.parametrize(
    "case", ["garbage", "count", "missing", "extension", "not_rigid", "bad_option"]
)
def test_bad_input(files, tmp_path, capsys, case):
    robot, camera = files
    out = tmp_path / "result.json"
    args = [str(robot), str(camera), *UNITS, "--output", str(out)]
    if case == "garbage":
        bad = tmp_path / "bad.txt"
        lines = robot.read_text().splitlines()
        lines[3] = "1.0 0.0 banana 2.0"
        bad.write_text("\n".join(lines) + "\n")
        args[0] = str(bad)
    elif case == "count":
        short = tmp_path / "short.csv"
        short.write_text("\n".join(camera.read_text().splitlines()[:-1]) + "\n")
        args[1] = str(short)
    elif case == "missing":
        args[0] = str(tmp_path / "nope.txt")
    elif case == "extension":
        out = tmp_path / "result.txt"
        args[-1] = str(out)
    elif case == "not_rigid":
        bad = tmp_path / "scaled.npy"
        T = io.load_poses(robot)
        T[4, :3, :3] *= 1.1
        np.save(bad, T)
        args[0] = str(bad)
    else:
        args += ["--setup", "eye-on-hand"]
    code = main(["calibrate", *args])
    msg = one_line_error(capsys.readouterr().err)
    assert code != 0
    assert msg.startswith("jaxcal calibrate: error:")
    assert not out.exists()


@pytest.mark.parametrize("command", [[], ["calibrate"], ["simulate"], ["demo"]])
def test_help(command, capsys):
    assert main([*command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: jaxcal")
    if command == ["calibrate"]:
        for flag in ("--setup", "--robot-direction", "--camera-direction", "--robot-units",
                     "--units", "--method", "--no-refine", "--loss", "--output",
                     "--weighting", "--noise-frame", "--rotation-sigma",
                     "--quaternion-order", "T_flange<-cam"):  # fmt: skip
            assert flag in out


def test_parser_choices_match_the_library():
    """The parser spells out the library's choices (it imports no JAX); they agree."""
    import jaxcal
    from jaxcal.cli import _parser

    assert set(_parser.METHODS) == set(jaxcal.LINEAR_METHODS)
    assert _parser.NOISE_FRAMES == jaxcal.NOISE_FRAMES
    assert _parser.SETUPS == jaxcal.SETUPS
    assert _parser.ROBOT_DIRECTIONS == jaxcal.ROBOT_DIRECTIONS
    assert _parser.CAMERA_DIRECTIONS == jaxcal.CAMERA_DIRECTIONS
    assert _parser.FORMATS == jaxcal.io.FORMATS
    assert set(_parser.HAND_EYE_METHODS) == set(jaxcal.HAND_EYE_METHODS)


_HELP_WITHOUT_JAX = """
import contextlib, io, runpy, sys
for argv in ([], ["calibrate"], ["simulate"], ["demo"]):
    sys.argv = ["jaxcal", *argv, "--help"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        runpy.run_module("jaxcal", run_name="__main__", alter_sys=True)
    assert out.getvalue().startswith("usage: jaxcal"), out.getvalue()
    loaded = sorted(m for m in sys.modules if m == "jax" or m.startswith(("jax.", "jaxlib")))
    assert not loaded, (argv, loaded[:5])
# The library itself leaves JAX's process-wide settings alone.
import jax
import jaxcal
jaxcal.calibrate, jaxcal.io.load_poses, jaxcal.enable_compilation_cache
assert jax.config.read("jax_disable_most_optimizations") is False
assert jax.config.jax_compilation_cache_dir is None
print("ok")
"""


def test_help_imports_no_jax():
    """``jaxcal --help`` and ``jaxcal COMMAND --help`` (run as ``python -m jaxcal``) import no
    JAX; ``import jaxcal`` and its names change no JAX setting."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "JAXCAL_"))}
    r = subprocess.run(
        [sys.executable, "-c", _HELP_WITHOUT_JAX],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_top_level_names_resolve_on_first_use():
    """``jaxcal``'s names are imported on first use: every one of ``__all__`` resolves, and
    ``dir(jaxcal)`` lists them."""
    import jaxcal

    assert {"calibrate", "Calibration", "RESULTS", "refine", "io", "run_study"} <= set(
        jaxcal.__all__
    )
    assert set(jaxcal.__all__) <= set(dir(jaxcal))
    for name in jaxcal.__all__:
        assert getattr(jaxcal, name) is not None, name
    assert jaxcal.io.load_poses is io.load_poses
    with pytest.raises(AttributeError, match="no attribute 'calibrat'"):
        jaxcal.calibrat  # noqa: B018


def test_command_line_bad_file_is_one_line(files, tmp_path):
    """The ``jaxcal`` process itself: a corrupted .npz is one line on stderr, exit code 1,
    no traceback, nothing written."""
    robot, _ = files
    message = _damaged_numpy_files(tmp_path)["crc.npz"]
    out = tmp_path / "result.json"
    env = {**os.environ, "JAXCAL_COMPILE_CACHE": "0"}
    r = subprocess.run(
        [sys.executable, "-m", "jaxcal", "calibrate", str(robot), str(tmp_path / "crc.npz"),
         "-o", str(out)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert r.returncode == 1, r.stderr
    line = one_line_error(r.stderr)
    assert line.startswith(f"jaxcal calibrate: error: {tmp_path / 'crc.npz'}: ")
    assert re.search(message, line), line
    assert not out.exists()


@pytest.mark.parametrize("name", ["short.npz", "crc.npz", "noise.npy", "header.npy", "empty.npy"])
def test_damaged_numpy_file(files, tmp_path, capsys, name):
    """Truncated or corrupted .npz/.npy and random bytes: exit code 1, one line naming the
    file and the problem."""
    robot, _ = files
    message = _damaged_numpy_files(tmp_path)[name]
    out = tmp_path / "result.json"
    code = main(["calibrate", str(robot), str(tmp_path / name), *UNITS, "-o", str(out)])
    line = one_line_error(capsys.readouterr().err)
    assert code == 1 and line.startswith(f"jaxcal calibrate: error: {tmp_path / name}: ")
    assert re.search(message, line) and "allow_pickle" not in line, line
    assert not out.exists()


def _flag_case(tmp_path, scene, case):
    """``(arguments after ROBOT_FILE CAMERA_FILE, robot, camera, expected text)``."""
    robot, camera = tmp_path / "robot.txt", tmp_path / "camera.csv"
    io.save_poses(robot, scene.robot_poses)
    io.save_poses(camera, scene.camera_poses, rotation="quaternion")
    rows = camera.read_text().splitlines()
    if case == "no header":
        camera.write_text("\n".join(rows[1:]) + "\n")
        return [], robot, camera, "pass --camera-columns"
    if case == "columns count":
        camera.write_text("\n".join(rows[1:]) + "\n")
        return (
            ["--camera-columns", "x,y,z,qw,qx,qy"],
            robot,
            camera,
            ("missing quaternion column(s) 'qz'"),
        )
    if case == "columns width":
        camera.write_text("\n".join(rows[1:]) + "\n")
        return (
            ["--camera-columns", "i,x,y,z,qw,qx,qy,qz"],
            robot,
            camera,
            ("as in the --camera-columns list"),
        )
    if case == "q0..q3":
        camera.write_text("\n".join(["x,y,z,q0,q1,q2,q3", *rows[1:]]) + "\n")
        return [], robot, camera, "pass --quaternion-order wxyz or --quaternion-order xyzw"
    if case == "order contradicts":
        return (
            ["--quaternion-order", "xyzw"],
            robot,
            camera,
            ("--quaternion-order xyzw contradicts the column names"),
        )
    if case == "declared units":
        robot = tmp_path / "robot.json"
        io.save_poses(robot, scene.robot_poses, units="mm")
        return ["--robot-units", "m"], robot, camera, "--robot-units m was passed"
    if case == "extension":
        robot = tmp_path / "robot.pose"
        robot.write_bytes((tmp_path / "robot.txt").read_bytes())
        return [], robot, camera, "pass --robot-format one of"
    if case == "columns on npy":
        robot = tmp_path / "robot.npy"
        np.save(robot, scene.robot_poses)
        return ["--robot-columns", "x,y,z"], robot, camera, "--robot-columns describes a table"
    if case == "npz arrays":
        robot = tmp_path / "robot.npz"
        np.savez(robot, a=scene.robot_poses, b=scene.robot_poses)
        return [], robot, camera, "choose one with --robot-key"
    if case == "key on list":
        robot = tmp_path / "robot.json"
        robot.write_text("[" + ",".join(str(T.tolist()) for T in scene.robot_poses) + "]")
        return ["--robot-key", "poses"], robot, camera, "--robot-key poses given"
    if case == "json quaternion":
        robot = tmp_path / "robot.json"
        io.save_poses(robot, scene.robot_poses, rotation="quaternion")
        robot.write_text(robot.read_text().replace('"quaternion_order": "wxyz",', ""))
        return [], robot, camera, "or pass --quaternion-order"
    if case == "text width":
        robot.write_text("0 1 2 3 4 5 6\n")
        return [], robot, camera, "pass --robot-columns"
    if case == "empty columns":
        return ["--robot-columns", ","], robot, camera, "--robot-columns: empty column list"
    raise AssertionError(case)


FLAG_CASES = ["no header", "columns count", "columns width", "q0..q3", "order contradicts",
              "declared units", "extension", "columns on npy", "npz arrays", "key on list",
              "json quaternion", "text width", "empty columns"]  # fmt: skip


@pytest.mark.parametrize("case", FLAG_CASES)
def test_messages_name_flags_not_parameters(tmp_path, scene, capsys, case):
    """A bad file or option: one line with exit code 1 that names the command-line flag to
    change (``--camera-columns``), never the Python parameter (``columns=``)."""
    extra, robot, camera, expected = _flag_case(tmp_path, scene, case)
    code = main(["calibrate", str(robot), str(camera), *extra])
    line = one_line_error(capsys.readouterr().err)
    assert code == 1 and line.startswith("jaxcal calibrate: error:"), line
    assert expected in line, line
    assert not re.search(r"\b(format|units|to_units|columns|quaternion_order|key)=", line), line


def test_kronecker_without_translations_names_flags(tmp_path, scene, capsys):
    """``--method kronecker --no-refine`` on robot poses without translations: the message
    names the flags to pass instead of the Python method names."""
    R = scene.robot_poses.copy()
    R[:, :3, 3] = 0.0
    robot, camera = tmp_path / "robot.txt", tmp_path / "camera.txt"
    io.save_poses(robot, R)
    io.save_poses(camera, _inv(_inv(scene.Z) @ R @ scene.X))  # T_cam<-board
    code = main(["calibrate", str(robot), str(camera), "--no-refine", "--convention-mismatch",
                 "warn"])  # fmt: skip
    line = one_line_error(capsys.readouterr().err)
    assert code == 1 and "--method kronecker --no-refine" in line, line
    assert "--method dual_quaternion" in line and "drop --no-refine" in line, line


def test_main_in_process_leaves_jax_settings(files, capsys, monkeypatch):
    """``main([...])`` called by a program changes no JAX setting; the ``jaxcal`` process's
    settings are opt-ins with switches."""
    import jax

    from jaxcal.cli._compile_cache import configure_command_line

    jax.config.update("jax_disable_most_optimizations", False)
    before = False
    robot, camera = files
    assert main(["calibrate", str(robot), str(camera), "--robot-columns", "x"]) == 1
    capsys.readouterr()
    assert jax.config.read("jax_disable_most_optimizations") == before
    monkeypatch.setenv("JAXCAL_COMPILE_CACHE", "0")
    monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
    assert configure_command_line() is None  # both switched off: nothing changed
    assert jax.config.read("jax_disable_most_optimizations") == before
    monkeypatch.delenv("JAX_DISABLE_MOST_OPTIMIZATIONS")
    try:
        assert configure_command_line() is None
        assert jax.config.read("jax_disable_most_optimizations") is True
    finally:
        jax.config.update("jax_disable_most_optimizations", True)  # the module's setting


def _demo_rows(stdout: str) -> list[list[str]]:
    """The demo's table rows without the time column."""
    rows = [ln.split() for ln in stdout.splitlines() if ln.startswith(("kronecker", "calibrate"))]
    assert len(rows) == 2, stdout
    return [r[:-1] for r in rows]


@pytest.mark.slow
def test_command_line_keeps_compiled_programs(tmp_path):
    """``jaxcal demo`` twice: the first run fills the compilation cache, the second loads
    from it and prints the same calibration."""
    cache = tmp_path / "cache"
    env = {**os.environ, "JAXCAL_CACHE_DIR": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("JAXCAL_COMPILE_CACHE", None)
    runs = []
    for _ in range(2):
        r = subprocess.run(
            [sys.executable, "-m", "jaxcal", "demo"],
            capture_output=True, text=True, timeout=300, env=env,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        runs.append(r.stdout)
        entries = sorted(p.name for p in cache.iterdir())
        assert len(entries) >= 5, entries  # one per compiled program of the demo
    assert sorted(p.name for p in cache.iterdir()) == entries  # nothing compiled again
    assert _demo_rows(runs[0]) == _demo_rows(runs[1])


def test_command_line_cache_switches(tmp_path, monkeypatch):
    from jaxcal.cli._compile_cache import (
        command_line_cache,
        default_cache_dir,
        enable_compilation_cache,
    )

    monkeypatch.setenv("JAXCAL_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("JAXCAL_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "jaxcal" / "xla"
    # Switched off, or JAX's own folder set: nothing is configured, no folder is made.
    monkeypatch.setenv("JAXCAL_COMPILE_CACHE", "0")
    assert command_line_cache() is None
    monkeypatch.setenv("JAXCAL_COMPILE_CACHE", "1")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert command_line_cache() is None
    assert not (tmp_path / "xdg").exists()
    # A folder that cannot be made (its parent is a file): cache left off.
    (tmp_path / "file").write_text("")
    assert enable_compilation_cache(tmp_path / "file" / "cache") is None


def test_enable_loop_kernels_appends_its_flags_once(monkeypatch):
    from jaxcal import enable_loop_kernels

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    added = enable_loop_kernels(1000)
    assert added == (
        "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000",
        "--xla_cpu_experimental_ynn_fusion_type=",
    )
    assert os.environ["XLA_FLAGS"] == " ".join(added)
    assert enable_loop_kernels() == ()  # both options set already: left as they are
    assert os.environ["XLA_FLAGS"] == " ".join(added)
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=mine=1")
    assert enable_loop_kernels() == ("--xla_cpu_experimental_ynn_fusion_type=",)
    assert os.environ["XLA_FLAGS"].startswith("--xla_backend_extra_options=mine=1 ")
    with pytest.raises(ValueError, match="byte_threshold"):
        enable_loop_kernels(0)
    with pytest.raises(TypeError, match="byte_threshold"):
        enable_loop_kernels(1e7)


def test_simulate_table_and_figure(tmp_path, capsys, monkeypatch):
    table, fig = tmp_path / "table.csv", tmp_path / "fig.png"
    args = ["simulate", "--n", "6", "--trials", "3", "--methods", "shah", "--no-progress",
            "--output", str(table)]  # fmt: skip
    assert main([*args, "--figure", str(fig)]) == 0
    out = capsys.readouterr().out
    assert "shah" in out and "rot X (deg)" in out
    rows = table.read_text().splitlines()
    assert rows[0].startswith("condition,n,method") and len(rows) == 2
    assert fig.stat().st_size > 0
    # Without matplotlib: one line saying so, the table is still written.
    table.unlink()
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert main([*args, "--figure", str(tmp_path / "fig2.png")]) == 0
    err = capsys.readouterr().err
    assert "matplotlib is not installed" in one_line_error(err)
    assert table.exists() and not (tmp_path / "fig2.png").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--trials", "0"], "--trials must be >= 1"),
        (["--n", "2"], "every --n must be >= 3"),
        (["--rotation-noise", "-1"], "--rotation-noise and --translation-noise must be >= 0"),
        (["--output", "table.json"], "--output writes CSV"),
        (["--figure", "fig.xyz"], "--figure: use a name ending in .png"),
        (["--figure", "missing/fig.png"], "--figure: the folder of"),
    ],
)
def test_simulate_bad_options(tmp_path, capsys, monkeypatch, extra, message):
    """Bad simulate options: exit code 2 and one line naming the flag, before any work."""
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", "--no-progress", *extra])
    line = one_line_error(capsys.readouterr().err)
    assert code == 2 and message in line, line


@pytest.mark.slow
def test_simulate_calibrate_method(tmp_path, capsys):
    """``--methods calibrate`` is Kronecker + refinement: its median errors are no larger
    than the Kronecker estimate it starts from (the same problems for both)."""
    table = tmp_path / "t.csv"
    args = ["simulate", "--n", "8", "--trials", "8", "--methods", "kronecker", "calibrate",
            "--no-progress", "--output", str(table)]  # fmt: skip
    assert main(args) == 0
    capsys.readouterr()
    header, *rows = [r.split(",") for r in table.read_text().splitlines()]
    rows = {r[2]: dict(zip(header, r, strict=True)) for r in rows}
    assert set(rows) == {"kronecker", "calibrate"}
    for col in ("median_rot_X_deg", "median_trans_X_mm", "median_rot_Z_deg"):
        assert float(rows["calibrate"][col]) <= 1.5 * float(rows["kronecker"][col]), col
    assert rows["calibrate"]["failures"] == "0"


def test_eye_to_hand(tmp_path, capsys):
    s = demo_scene(N, seed=12, setup="eye-to-hand")
    robot, camera, out = tmp_path / "robot.json", tmp_path / "camera.txt", tmp_path / "r.yaml"
    io.save_poses(robot, s.robot_poses, units="mm")  # JSON declares its unit
    io.save_poses(camera, s.camera_poses, layout="rows")
    code = main(["calibrate", str(robot), str(camera), "--setup", "eye-to-hand", "-o", str(out)])
    report = capsys.readouterr().out
    assert code == 0
    assert "X = T_base<-cam" in report and "Z = T_flange<-board" in report
    result = io.load_result(out)
    assert result["units"] == "mm" and result["setup"] == "eye-to-hand"
    errs = solution_errors(result["X"], result["Z"], s.X, s.Z)
    assert errs["rot_X_deg"] < 1.0 and errs["trans_X"] < 10.0


def planar_files(tmp_path, noise):
    """Rotations about one axis only: t_X.z and t_Z.z are not determined."""
    from jaxcal.cli._demo import _noisy, _pose, _rot
    from jaxcal.studies._simulate import NoiseModel

    s = demo_scene(N, seed=11, noise=None)
    angles = np.random.default_rng(0).uniform(-90, 90, N)
    A = np.stack(
        [_pose(_rot([0, 0, 1], a), [400 + 100 * np.cos(a), 100 * np.sin(a), 300.0]) for a in angles]
    )
    cam = _inv(_inv(s.Z) @ A @ s.X)
    if noise:
        small = NoiseModel(rotation=0.01, translation=0.01)
        A, cam = _noisy(5, A, small), _noisy(6, cam, small)
    robot, camera = tmp_path / "planar_robot.txt", tmp_path / "planar_camera.txt"
    io.save_poses(robot, A)
    io.save_poses(camera, cam)
    return robot, camera


def test_degenerate_poses_are_reported(tmp_path, capsys):
    robot, camera = planar_files(tmp_path, noise=True)
    out = tmp_path / "r.json"
    code = main(["calibrate", str(robot), str(camera), "-o", str(out)])
    report = capsys.readouterr().out
    assert code in (0, 3)  # 3 once calibrate() flags this as degenerate
    assert "inconclusive" in report  # the convention check cannot be sure either
    line = next(ln for ln in report.splitlines() if ln.startswith("Observability"))
    assert ("WEAKLY for t_X.z, t_Z.z" in line) or ("DEGENERATE" in line and "t_X.z" in line)


def test_exactly_degenerate_poses(tmp_path, capsys):
    """Rotations about one axis only, no noise: the rotation about that axis and a translation
    are not determined, so round-off picks the linear fits' null-space components. Either the
    convention check finds no clear interpretation and says the rotations must vary about two
    axes (exit 2), or the calibration runs and is flagged (exit 3); never ``successful``."""
    robot, camera = planar_files(tmp_path, noise=False)
    out = tmp_path / "r.json"
    code = main(["calibrate", str(robot), str(camera), "-o", str(out)])
    captured = capsys.readouterr()
    if code == 2:
        assert "at least two axes" in one_line_error(captured.err)
        assert not out.exists()
        return
    assert code == 3
    if out.exists():  # a finite, flagged result is written with its status
        assert io.load_result(out)["status"] != "successful"
    else:  # a non-finite one is not
        assert "not finite" in one_line_error(captured.err)
