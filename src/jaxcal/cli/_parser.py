"""The ``jaxcal`` argument parser, built without importing JAX or the solvers.

``jaxcal --help`` and ``jaxcal COMMAND --help`` only build this parser, so the choices of
the options are spelled out here; a test checks them against the library's
(``jaxcal.SETUPS``, ``jaxcal.NOISE_FRAMES``, ``jaxcal.LINEAR_METHODS``, ``jaxcal.io.FORMATS``).
"""

from __future__ import annotations

import argparse
import textwrap

__all__ = ["EXIT_BAD_INPUT", "EXIT_CONVENTION", "EXIT_NOT_CONVERGED", "EXIT_OK", "EXIT_USAGE"]
__all__ += ["build_parser"]

#: Exit codes: success; bad input (nothing written); bad command line, or a convention
#: check that found the given directions or units wrong (nothing written); calibrated, but
#: degenerate or not converged (the result file is still written, with its status).
EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2
EXIT_CONVENTION = 2
EXIT_NOT_CONVERGED = 3

#: ``jaxcal.LINEAR_METHODS``' names.
METHODS = ("kronecker", "dual_quaternion", "zhuang", "shah")
SIMULATE_METHODS = (*METHODS, "calibrate")
#: ``jaxcal.HAND_EYE_METHODS``' names.
HAND_EYE_METHODS = ("tsai_lenz", "park_martin", "daniilidis")
#: ``jaxcal.NOISE_FRAMES``.
NOISE_FRAMES = ("X.source", "X.target", "Z.target", "Z.source")
#: ``jaxcal.SETUPS``, ``jaxcal.ROBOT_DIRECTIONS``, ``jaxcal.CAMERA_DIRECTIONS``.
SETUPS = ("eye-in-hand", "eye-to-hand")
ROBOT_DIRECTIONS = ("base<-flange", "flange<-base")
CAMERA_DIRECTIONS = ("cam<-board", "board<-cam")
#: ``jaxcal.io.FORMATS``.
FORMATS = ("npy", "npz", "txt", "csv", "json", "yaml")
LOSSES = ("squared", "huber", "cauchy", "trimmed")
WEIGHTINGS = ("auto", "given", "paper", "sensor")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (and exit code 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog):
        super().__init__(prog, max_help_position=32, width=100)


class _Version(argparse.Action):
    """``--version``: the installed package's version, looked up only when asked for."""

    def __init__(
        self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None
    ):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import PackageNotFoundError, version

        try:
            text = version("jaxcal")
        except PackageNotFoundError:  # run from a source tree that is not installed
            text = "(not installed)"
        parser.exit(message=f"jaxcal {text}\n")


def _wrap(text: str) -> str:
    return textwrap.fill(text, width=95)


_MAIN_EPILOG = """\
Run 'jaxcal COMMAND --help' for the options of each command.

The command line compiles jaxcal's programs with XLA's fast-compile options
(JAX_DISABLE_MOST_OPTIMIZATIONS=0 switches them off) and keeps them in JAX's persistent
compilation cache, by default in ~/.cache/jaxcal/xla (JAXCAL_CACHE_DIR moves it,
JAXCAL_COMPILE_CACHE=0 switches it off, JAX_COMPILATION_CACHE_DIR wins over both): a later run
with the same number of poses and options skips most of the compile time.
"""

_CALIBRATE_EPILOG = """\
frames (T_a<-b maps coordinates in frame b to frame a):
  eye-in-hand (camera on the flange, board fixed):
      A_i = T_base<-flange_i, B_i = T_board<-cam_i,
      X = T_flange<-cam (hand-eye), Z = T_base<-board
  eye-to-hand (camera fixed, board on the flange):
      A_i = T_flange<-base_i, B_i = T_board<-cam_i,
      X = T_base<-cam, Z = T_flange<-board

The two files pair line by line: pose i of ROBOT_FILE and of CAMERA_FILE must be taken at the
same station. Before calibrating, every combination of inverting the two lists (and mixed
m/mm units) is tried with a linear fit; if the given directions do not close the loop, the
command stops and says which options to pass (see --convention-mismatch). It also stops
for poses that do not move, the same file passed twice, files that look swapped (the board
seen near the optical axis in ROBOT_FILE, not in CAMERA_FILE) and fewer than 4 stations
(--skip-convention-check calibrates anyway).

file formats: .txt (4x4 blocks or 16/12 numbers per line), .csv (columns x,y,z with qw,qx,qy,qz
or rx,ry,rz or r11..r33), .json, .yaml, .npy, .npz; see jaxcal.io.load_poses.

exit codes: 0 success; 1 bad input (nothing written); 2 bad options, or the convention check
failed (nothing written); 3 result written but degenerate or not converged.

example:
  jaxcal calibrate robot.txt camera.csv --robot-units mm --camera-units m --units mm \\
      --output calibration.json
"""

_SIMULATE_EPILOG = """\
The study is jaxcal.run_study: each trial draws a random problem (jaxcal.simulate_problem:
random X, Z, robot poses within 60 deg of a mean orientation) with the noise of Li, Wang & Wu
(2010) on A, B or both, solves it with every method (batched and jitted: one compilation per
method and n) and records the rotation error (deg) and translation error (mm) of X and Z
against the truth. The table holds the median over the trials whose errors are finite; the
fail column counts the others.

example:
  jaxcal simulate --condition AB --n 5 10 20 --trials 100 --output table.csv --figure fig.png
"""

_DEMO_EPILOG = """\
The demo generates a realistic eye-in-hand session itself (camera on the flange looking at a
chessboard from 20 stations, robot poses T_base<-flange, PnP camera poses T_cam<-board, in mm,
with the paper's noise on both), calibrates it with every linear method and with calibrate()
(Kronecker + Levenberg-Marquardt), and prints each estimate's error against the truth. It reads
and writes no files.
"""


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxcal`` argument parser: ``calibrate``, ``simulate`` and ``demo``.

    Each command's namespace holds ``command``, the name of the module of
    :mod:`jaxcal.cli` that runs it (:func:`jaxcal.cli.main` imports it, and JAX, only then).
    """
    parser = _Parser(
        prog="jaxcal",
        description=("Simultaneous robot-world / hand-eye calibration, A_i X = Z B_i, in JAX."),
        epilog=_MAIN_EPILOG,
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action=_Version, help="show jaxcal's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    # calibrate ---------------------------------------------------------------------------
    p = sub.add_parser(
        "calibrate",
        help="calibrate from a robot pose file and a camera pose file",
        description=_wrap(
            "Calibrate hand-eye X and robot-world Z from paired robot and camera poses: load "
            "both files, build A_i, B_i for the set-up, check the pose directions, solve, "
            "print a report and (with --output) write the result."
        ),
        epilog=_CALIBRATE_EPILOG,
        formatter_class=_Formatter,
    )
    p.add_argument("robot_file", metavar="ROBOT_FILE", help="robot poses, one per station")
    p.add_argument("camera_file", metavar="CAMERA_FILE", help="camera (board) poses, same order")
    g = p.add_argument_group("conventions")
    g.add_argument(
        "--setup",
        choices=SETUPS,
        default="eye-in-hand",
        help="eye-in-hand: camera on the flange, board fixed; eye-to-hand: camera fixed, "
        "board on the flange (default: %(default)s)",
    )
    g.add_argument(
        "--robot-direction",
        choices=ROBOT_DIRECTIONS,
        default="base<-flange",
        help="what the robot poses are: base<-flange (the pose of the flange in the base "
        "frame, what controllers report) or its inverse (default: %(default)s)",
    )
    g.add_argument(
        "--camera-direction",
        choices=CAMERA_DIRECTIONS,
        default="cam<-board",
        help="what the camera poses are: cam<-board (the board in the camera frame, what "
        "solvePnP returns) or its inverse (default: %(default)s)",
    )
    g.add_argument(
        "--convention-mismatch",
        choices=("error", "fix", "warn"),
        default="error",
        help="when the check finds other directions close the loop: stop with exit code 2 "
        "(error), use the directions that close it (fix), or go on as given (warn) "
        "(default: %(default)s)",
    )
    g.add_argument(
        "--skip-convention-check",
        action="store_true",
        help="calibrate with the directions as given, without judging them (needed below 4 "
        "stations, where every direction closes the loop); the checks for poses that do "
        "not move or a file passed twice still run",
    )
    g = p.add_argument_group("units and formats")
    g.add_argument(
        "--robot-units",
        choices=("m", "mm"),
        help="length unit of ROBOT_FILE (default: as declared by the file, else "
        "that of the camera file, else --units)",
    )
    g.add_argument(
        "--camera-units",
        choices=("m", "mm"),
        help="length unit of CAMERA_FILE (default: as declared, else that of the "
        "robot file, else --units)",
    )
    g.add_argument(
        "--units",
        choices=("m", "mm"),
        help="length unit of the output (default: the robot file's unit)",
    )
    g.add_argument(
        "--robot-format",
        choices=FORMATS,
        help="format of ROBOT_FILE (default: from the extension)",
    )
    g.add_argument(
        "--camera-format",
        choices=FORMATS,
        help="format of CAMERA_FILE (default: from the extension)",
    )
    g.add_argument(
        "--quaternion-order",
        choices=("wxyz", "xyzw"),
        help="order of unnamed quaternion columns (q0..q3) or JSON lists",
    )
    g.add_argument(
        "--robot-columns",
        metavar="NAMES",
        help="column names of a ROBOT_FILE table without a header row, "
        "comma-separated (e.g. index,x,y,z,qw,qx,qy,qz; unknown names are ignored)",
    )
    g.add_argument(
        "--camera-columns",
        metavar="NAMES",
        help="column names of a CAMERA_FILE table without a header row, "
        "comma-separated (e.g. index,r11,r12,r13,r21,r22,r23,r31,r32,r33,tx,ty,tz)",
    )
    g.add_argument(
        "--robot-key",
        metavar="NAME",
        help="the array of a ROBOT_FILE .npz archive, or the entry of a JSON/YAML mapping, "
        "that holds the poses (default: the only array; the 'poses' entry)",
    )
    g.add_argument(
        "--camera-key",
        metavar="NAME",
        help="the same for CAMERA_FILE",
    )
    g.add_argument(
        "--pair-column",
        metavar="NAME",
        help="a column of CAMERA_FILE holding the 0-based index of the robot pose "
        "each row pairs with (for camera files that skip stations); default: pair "
        "line by line",
    )
    g = p.add_argument_group("solver")
    g.add_argument(
        "--method",
        choices=METHODS,
        default="kronecker",
        help="linear method for the initial estimate (default: %(default)s)",
    )
    g.add_argument(
        "--hand-eye",
        choices=HAND_EYE_METHODS,
        metavar="METHOD",
        help="solve only X from the motions between consecutive stations, A_k X = X B_k, "
        "with METHOD (tsai_lenz, park_martin, daniilidis), refined unless --no-refine",
    )
    g.add_argument(
        "--no-refine",
        action="store_true",
        help="stop at the linear estimate (no Levenberg-Marquardt refinement)",
    )
    g.add_argument(
        "--loss",
        choices=LOSSES,
        default="trimmed",
        help="loss of the refinement; huber/cauchy down-weight outlier poses, trimmed "
        "drops them (the robust ones start from a consensus of 3-pose fits; "
        "default: %(default)s)",
    )
    g.add_argument(
        "--weighting",
        choices=WEIGHTINGS,
        default="auto",
        help="auto: rotation and translation noise scales estimated from the residuals; "
        "given: --rotation-sigma and --translation-sigma; paper: the unweighted "
        "E = sum_i ||A_i X - Z B_i||_F^2; sensor: robot noise in the flange frame and "
        "camera noise in the camera frame, their scales estimated (default: %(default)s)",
    )
    g.add_argument(
        "--noise-frame",
        choices=NOISE_FRAMES,
        help="frame the noise lives in (X.source: right-multiplied on B_i, X.target: right "
        "on A_i, Z.target: left on A_i, Z.source: left on B_i); default: auto chooses by "
        "leave-one-out loop error, given uses X.source",
    )
    g.add_argument(
        "--rotation-sigma",
        type=float,
        metavar="DEG",
        help="with --weighting given: rotation noise per axis, degrees",
    )
    g.add_argument(
        "--translation-sigma",
        type=float,
        metavar="LENGTH",
        help="with --weighting given: translation noise per coordinate, in the --units",
    )
    g.add_argument(
        "--exclude",
        metavar="POSES",
        help="comma-separated poses to leave out of the fit, as the report's pose column "
        "names them (0-based station index, or the robot index with --pair-column); they "
        "are still reported, as held-out poses",
    )
    g = p.add_argument_group("output")
    g.add_argument(
        "-o",
        "--output",
        metavar="RESULT",
        help="write the result to RESULT (.json, or .yaml/.yml with PyYAML)",
    )
    g.add_argument(
        "--quiet", action="store_true", help="print only the summary line, not the report"
    )
    p.set_defaults(command="_calibrate")

    # simulate ----------------------------------------------------------------------------
    p = sub.add_parser(
        "simulate",
        help="a Monte Carlo study of the methods on synthetic problems",
        description="A small Monte Carlo study of the solvers on synthetic problems.",
        epilog=_SIMULATE_EPILOG,
        formatter_class=_Formatter,
    )
    p.add_argument(
        "--condition",
        nargs="+",
        choices=("A", "B", "AB"),
        default=["AB"],
        help="which poses get noise: A, B or both (AB); several allowed (default: AB)",
    )
    p.add_argument(
        "--n",
        nargs="+",
        type=int,
        default=[5, 10, 20],
        metavar="N",
        help="numbers of pose pairs (default: 5 10 20)",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        choices=SIMULATE_METHODS,
        default=list(SIMULATE_METHODS),
        metavar="METHOD",
        help=f"methods to compare, of {', '.join(SIMULATE_METHODS)} (calibrate = "
        "kronecker + refinement) (default: all)",
    )
    p.add_argument("--trials", type=int, default=100, help="trials per cell (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument(
        "--rotation-noise",
        type=float,
        default=0.5,
        metavar="DEG",
        help="half-width of the uniform noise on each Z-Y-Z Euler angle, degrees "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--translation-noise",
        type=float,
        default=1.0,
        metavar="MM",
        help="half-width of the uniform noise on each coordinate, mm (default: %(default)s)",
    )
    p.add_argument("-o", "--output", metavar="TABLE", help="write the table as CSV")
    p.add_argument(
        "--figure",
        metavar="FIG",
        help="plot median errors against n (PNG, PDF, SVG; needs matplotlib)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(command="_simulate")

    # demo --------------------------------------------------------------------------------
    p = sub.add_parser(
        "demo",
        help="calibrate a built-in simulated session with every method",
        description="Calibrate a built-in, realistic simulated session with every method.",
        epilog=_DEMO_EPILOG,
        formatter_class=_Formatter,
    )
    p.add_argument("--n", type=int, default=20, help="number of stations (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument(
        "--report", action="store_true", help="also print the full report of the refined result"
    )
    p.set_defaults(command="_demo")
    return parser
