"""The ``jaxcal`` command line: ``calibrate``, ``simulate`` and ``demo``.

JAX and the solvers are imported inside the command functions, so that building the parser
(and ``--help``) stays cheap. Every command runs in float64.

Exit codes: 0 success; 1 bad input (one line on stderr, nothing written); 2 bad command
line, or the convention check found that the given pose directions or units do not close
the loop (nothing written); 3 calibrated, but the result is degenerate or the solver did not
converge (the result file is still written, with its status).
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from pathlib import Path

__all__ = ["build_parser", "calibrate_with_settings", "main"]

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2
EXIT_CONVENTION = 2
EXIT_NOT_CONVERGED = 3

METHODS = ("kronecker", "dual_quaternion", "zhuang", "shah")
SIMULATE_METHODS = (*METHODS, "calibrate")
#: ``jaxcal.NOISE_FRAMES``, spelled out so that building the parser imports no JAX (a test
#: checks that they agree, as for ``METHODS`` and ``jaxcal.LINEAR_METHODS``).
NOISE_FRAMES = ("X.source", "X.target", "Z.target", "Z.source")


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (and exit code 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog):
        super().__init__(prog, max_help_position=32, width=100)


def _wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, width=95)


def _one_line(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    return " ".join(text.split())


@functools.cache
def calibrate_with_settings(
    method: str,
    refine_solution: bool,
    loss: str,
    weighting: str = "auto",
    noise_frame: str | None = None,
    sigmas: tuple[float, float] | None = None,
):
    """``jaxcal.calibrate`` with these settings (cached per settings; ``calibrate`` itself
    runs as one jitted program per shape, with :mod:`jaxcal._jit_options`' compile options).

    ``sigmas``: ``(rotation_sigma in rad, translation_sigma)`` for ``weighting="given"``.
    Inputs must already be validated (``check=False``, ``warn=False`` inside): read the
    returned ``status`` and ``unobservable`` instead of warnings.
    """
    from ..calibration._calibrate import calibrate

    rotation_sigma, translation_sigma = sigmas or (None, None)

    def run(A, B, weights=None):
        return calibrate(
            A,
            B,
            method,
            refine_solution,
            loss=loss,
            weighting=weighting,  # type: ignore[arg-type]
            noise_frame=noise_frame,
            rotation_sigma=rotation_sigma,
            translation_sigma=translation_sigma,
            weights=weights,
            check=False,
            warn=False,
        )

    return run


# ---------------------------------------------------------------------------------------
# Parser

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
command stops and says which options to pass (see --convention-mismatch).

file formats: .txt (4x4 blocks or 16/12 numbers per line), .csv (columns x,y,z with qw,qx,qy,qz
or rx,ry,rz or r11..r33), .json, .yaml, .npy, .npz; see jaxcal.io.load_poses.

exit codes: 0 success; 1 bad input (nothing written); 2 bad options, or the convention check
failed (nothing written); 3 result written but degenerate or not converged.

example:
  jaxcal calibrate robot.txt camera.csv --robot-units mm --camera-units m --units mm \\
      --output calibration.json
"""

_SIMULATE_EPILOG = """\
Each trial draws a random problem (jaxcal.simulate_batch: random X, Z, robot poses within 60
deg of a mean orientation) with the noise of Li, Wang & Wu (2010) on A, B or both, solves it
with every method (batched and jitted: one compilation per method and n) and records the
rotation error (deg) and translation error (mm) of X and Z against the truth. The table holds
the median over trials.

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
    from ..calibration._conventions import CAMERA_DIRECTIONS, ROBOT_DIRECTIONS, SETUPS

    parser = _Parser(
        prog="jaxcal",
        description=("Simultaneous robot-world / hand-eye calibration, A_i X = Z B_i, in JAX."),
        epilog=(
            "Run 'jaxcal COMMAND --help' for the options of each command.\n\n"
            "Compiled programs are kept in JAX's persistent compilation cache, by default in\n"
            "~/.cache/jaxcal/xla (JAXCAL_CACHE_DIR moves it, JAXCAL_COMPILE_CACHE=0 switches it\n"
            "off, JAX_COMPILATION_CACHE_DIR wins over both): a later run with the same number of\n"
            "poses and options skips most of the compile time."
        ),
        formatter_class=_Formatter,
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"jaxcal {__version__}")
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
        choices=("npy", "npz", "txt", "csv", "json", "yaml"),
        help="format of ROBOT_FILE (default: from the extension)",
    )
    g.add_argument(
        "--camera-format",
        choices=("npy", "npz", "txt", "csv", "json", "yaml"),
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
        "--no-refine",
        action="store_true",
        help="stop at the linear estimate (no Levenberg-Marquardt refinement)",
    )
    g.add_argument(
        "--loss",
        choices=("squared", "huber", "cauchy"),
        default="squared",
        help="loss of the refinement; huber/cauchy down-weight outlier poses "
        "(default: %(default)s)",
    )
    g.add_argument(
        "--weighting",
        choices=("auto", "given", "paper"),
        default="auto",
        help="auto: rotation and translation noise scales estimated from the residuals; "
        "given: --rotation-sigma and --translation-sigma; paper: the unweighted "
        "E = sum_i ||A_i X - Z B_i||_F^2 (default: %(default)s)",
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
    p.set_defaults(func=cmd_calibrate)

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
    p.set_defaults(func=cmd_simulate)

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
    p.set_defaults(func=cmd_demo)
    return parser


# ---------------------------------------------------------------------------------------
# Entry point


def main(argv=None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors
        return int(e.code) if isinstance(e.code, int) else (0 if e.code is None else EXIT_USAGE)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    return int(args.func(args))


def _fail(command: str, message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"jaxcal {command}: error: {message}", file=sys.stderr)
    return code


# ---------------------------------------------------------------------------------------
# calibrate

_FACTOR_TO_MM = {"m": 1000.0, "mm": 1.0}


def _rescale(T, src: str | None, dst: str | None):
    if src is None or dst is None or src == dst:
        return T
    T = T.copy()
    T[:, :3, 3] *= _FACTOR_TO_MM[src] / _FACTOR_TO_MM[dst]
    return T


def _check_output_path(path: str) -> str:
    from .. import io

    suffix = Path(path).suffix.lower()
    kind = {".json": "json", ".yaml": "yaml", ".yml": "yaml"}.get(suffix)
    if kind is None:
        raise ValueError(f"--output must end in .json, .yaml or .yml, got {path!r}")
    if kind == "yaml":
        try:
            io._yaml()
        except Exception as e:  # PyYAML missing
            raise ValueError(f"cannot write YAML: {_one_line(e)}") from None
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise ValueError(f"--output: folder {str(parent)!r} does not exist")
    return kind


def _noise_options(args) -> tuple[str, str | None, tuple[float, float] | None]:
    """``(weighting, noise_frame, sigmas)`` for :func:`calibrate_with_settings`; ``ValueError`` for
    an inconsistent combination."""
    weighting = getattr(args, "weighting", "auto")
    frame = getattr(args, "noise_frame", None)
    r, t = getattr(args, "rotation_sigma", None), getattr(args, "translation_sigma", None)
    if weighting == "given":
        if r is None or t is None:
            raise ValueError("--weighting given needs --rotation-sigma and --translation-sigma")
        if not (r > 0 and t > 0 and math.isfinite(r) and math.isfinite(t)):
            raise ValueError(
                f"--rotation-sigma and --translation-sigma must be positive, got {r:g}, {t:g}"
            )
        return weighting, frame, (math.radians(r), t)
    if r is not None or t is not None:
        raise ValueError("--rotation-sigma / --translation-sigma need --weighting given")
    if weighting == "paper" and frame is not None:
        raise ValueError("--noise-frame has no effect with --weighting paper (no noise model)")
    return weighting, frame, None


def cmd_calibrate(args) -> int:
    from .. import io

    try:
        noise = _noise_options(args)
    except ValueError as e:
        return _fail("calibrate", _one_line(e), EXIT_USAGE)
    try:
        if args.output:
            _check_output_path(args.output)
        for label, f in (("ROBOT_FILE", args.robot_file), ("CAMERA_FILE", args.camera_file)):
            if not Path(f).exists():
                raise ValueError(f"{label} {f!r} does not exist")
        robot = io._load(
            args.robot_file,
            format=args.robot_format,
            units=args.robot_units,
            quaternion_order=args.quaternion_order,
            columns=_columns(args.robot_columns),
        )
        camera = io._load(
            args.camera_file,
            format=args.camera_format,
            units=args.camera_units,
            quaternion_order=args.quaternion_order,
            columns=_columns(args.camera_columns),
        )
        labels = None
        if args.pair_column:
            index = _pair_index(camera, args.pair_column, robot.poses.shape[0], args.camera_file)
            robot.poses = robot.poses[index]
            labels = [str(i) for i in index]
        elif robot.poses.shape[0] != camera.poses.shape[0]:
            raise ValueError(
                f"the files must pair line by line, but {args.robot_file} holds "
                f"{robot.poses.shape[0]} poses and {args.camera_file} holds "
                f"{camera.poses.shape[0]} (use --pair-column if the camera file names the "
                "robot pose of each row)"
            )
        ru = robot.units or camera.units or args.units
        cu = camera.units or robot.units or args.units
        out_units = args.units or ru
        robot_poses = _rescale(robot.poses, ru, out_units)
        camera_poses = _rescale(camera.poses, cu, out_units)
        return _calibrate_poses(args, noise, robot_poses, camera_poses, out_units, ru, cu, labels)
    except (ValueError, OSError) as e:  # PoseFileError is a ValueError
        return _fail("calibrate", _one_line(e))


def _columns(text: str | None):
    if text is None:
        return None
    names = [c.strip() for c in text.replace(";", ",").split(",") if c.strip()]
    if not names:
        raise ValueError(f"empty column list {text!r}")
    return names


def _pair_index(camera, column: str, n_robot: int, path) -> list[int]:
    values = camera.extra.get(column)
    if values is None:
        lower = {k.lower(): v for k, v in camera.extra.items()}
        values = lower.get(column.lower())
    if values is None:
        raise ValueError(
            f"--pair-column {column!r}: {path} has no such column (other columns: "
            f"{sorted(camera.extra) or 'none'})"
        )
    index = []
    for row, v in enumerate(values, 1):
        try:
            k = int(float(v))
        except ValueError:
            raise ValueError(f"{path} row {row}: {column} {v!r} is not an integer") from None
        if not 0 <= k < n_robot or float(v) != k:
            raise ValueError(
                f"{path} row {row}: {column} {v!r} is not a robot pose index 0..{n_robot - 1}"
            )
        index.append(k)
    if len(set(index)) != len(index):
        raise ValueError(f"{path}: the {column} values are not distinct")
    return index


def _calibrate_poses(
    args, noise, robot_poses, camera_poses, units, robot_units, camera_units, labels=None
) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .. import io
    from ..calibration._conventions import FRAMES, convention_check, pose_pairs
    from ..calibration._report import format_report, status_message, status_name
    from ..geometry._validate import check_pose_pairs

    n = robot_poses.shape[0]
    if n < 3:
        raise ValueError(f"need at least 3 stations to calibrate, got {n}")
    rd, cd = args.robot_direction, args.camera_direction
    check = convention_check(
        robot_poses,
        camera_poses,
        args.setup,
        rd,
        cd,
        units=units,
        robot_units=args.robot_units,
        camera_units=args.camera_units,
    )
    note = None
    # Inconclusive, but the given directions fit best: go on, the report shows the table.
    inconclusive_ok = not check.clear and check.best == 0 and check.units_hint is None
    if inconclusive_ok:
        note = (
            "Warning: the convention check is inconclusive (no interpretation closes the loop "
            "clearly); the given directions fit best. See the table at the end."
        )
    if not check.ok and not inconclusive_ok and args.convention_mismatch != "warn":
        fixable = check.clear and check.units_hint is None and check.best != 0
        if args.convention_mismatch == "fix" and fixable:
            rd, cd = check.recommended
            note = (
                f"Note: the convention check replaced the given directions by "
                f"--robot-direction {rd} --camera-direction {cd} (--convention-mismatch fix)."
            )
        else:
            print(check.format())
            what = check.message or "the given directions do not close the loop"
            if args.convention_mismatch == "error" and fixable:
                what += " (or pass --convention-mismatch fix)"
            return _fail("calibrate", what, EXIT_CONVENTION)

    A, B = pose_pairs(robot_poses, camera_poses, args.setup, rd, cd)
    check_pose_pairs(A, B)
    excluded = _excluded(getattr(args, "exclude", None), labels, n)
    refine = not args.no_refine
    with io._float64():
        weights = None
        if excluded:
            weights = jnp.ones(n, jnp.float64).at[jnp.asarray(excluded)].set(0.0)
        if args.method == "kronecker" and not refine:
            from ..linear._kronecker import check_robot_translations

            check_robot_translations(A, B, weights)
        cal = calibrate_with_settings(args.method, refine, args.loss, *noise)(
            jnp.asarray(A, jnp.float64), jnp.asarray(B, jnp.float64), weights
        )
        cal = _to_numpy(cal)
    frames = FRAMES[args.setup]
    report = format_report(
        cal,
        units=units,
        setup=args.setup,
        convention=check,
        refined=refine,
        loss=args.loss if refine else None,
        weighting=noise[0],
        pose_labels=labels,
        excluded=excluded,
    )
    if note:
        report = note + "\n\n" + report
    if not args.quiet:
        print(report)
    name = status_name(cal.status)
    used = np.setdiff1d(np.arange(n), excluded)
    rot = np.asarray(cal.rotation_residuals_deg)
    tr = np.asarray(cal.translation_residuals)
    print(
        f"jaxcal calibrate: {name}; {used.size} poses"
        + (f" ({len(excluded)} excluded)" if excluded else "")
        + f", median loop residual {np.median(rot[used]):.3g} deg, "
        f"{np.median(tr[used]):.3g} {units or 'input units'}"
        + (f"; wrote {args.output}" if args.output else "")
    )
    if not (np.isfinite(cal.X).all() and np.isfinite(cal.Z).all()):
        return _fail(
            "calibrate",
            f"the solution is not finite ({name}); nothing written. The poses are probably "
            "degenerate: collect stations with rotations about at least two non-parallel axes",
            EXIT_NOT_CONVERGED,
        )
    if args.output:
        from ..calibration._report import outliers

        io.save_result(
            args.output,
            cal,
            method=args.method,
            refined=refine,
            loss=args.loss if refine else None,
            weighting=noise[0],
            noise_frame_name=cal.noise_frame_name(),
            status=name,
            status_message=status_message(cal.status),
            units=units,
            setup=args.setup,
            robot_direction=rd,
            camera_direction=cd,
            X_frame=frames["X"],
            Z_frame=frames["Z"],
            A_frame=frames["A"],
            B_frame=frames["B"],
            robot_file=str(args.robot_file),
            camera_file=str(args.camera_file),
            robot_units=robot_units,
            camera_units=camera_units,
            n_poses=int(n),
            pose_labels=labels,
            excluded_poses=excluded,
            unobservable_names=cal.unobservable_names(),
            outliers=sorted(
                int(used[i]) for i in outliers(rot[used], tr[used], np.asarray(cal.weights)[used])
            ),
            convention_check=check.to_dict(),
        )
    return EXIT_OK if name == "successful" else EXIT_NOT_CONVERGED


def _excluded(text: str | None, labels, n: int) -> list[int]:
    """Row indices of the ``--exclude`` poses (named as in the report's pose column)."""
    if not text:
        return []
    names = [v.strip() for v in text.split(",") if v.strip()]
    column = [str(i) for i in range(n)] if labels is None else [str(v) for v in labels]
    rows = []
    for v in names:
        if v not in column:
            shown = "0.." + str(n - 1) if labels is None else "the robot indices in the report"
            raise ValueError(f"--exclude: no pose {v!r} (the poses are {shown})")
        rows.append(column.index(v))
    if len(set(rows)) != len(rows):
        raise ValueError(f"--exclude: a pose is named twice in {text!r}")
    if n - len(rows) < 3:
        raise ValueError(
            f"--exclude leaves {n - len(rows)} of {n} poses; at least 3 are needed to calibrate"
        )
    return sorted(rows)


def _to_numpy(cal):
    """The Calibration with NumPy leaves (cheap to format and to write)."""
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda v: np.asarray(v) if isinstance(v, jax.Array) else v, cal)


# ---------------------------------------------------------------------------------------
# simulate


class _Progress:
    """tqdm when it is installed, else a plain counter on stderr."""

    def __init__(self, total: int, enabled: bool = True):
        self.total, self.done, self.enabled = total, 0, enabled
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, unit="cell", file=sys.stderr, leave=False)
            except ImportError:
                self.bar = None

    def step(self, label: str):
        self.done += 1
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)
        else:
            print(f"\r[{self.done}/{self.total}] {label:<40}", end="", file=sys.stderr, flush=True)

    def close(self):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.close()
        else:
            print(file=sys.stderr)


@functools.cache
def _simulate_fn(trials: int, n: int, condition: str):
    import jax

    from ..studies._simulate import simulate_batch

    return jax.jit(
        lambda key, noise: simulate_batch(key, trials, n, noise=noise, condition=condition)
    )


COLUMNS = (
    "condition",
    "n",
    "method",
    "trials",
    "median_rot_X_deg",
    "median_trans_X_mm",
    "median_rot_Z_deg",
    "median_trans_Z_mm",
    "failures",
)


def run_simple_study(
    conditions=("AB",),
    ns=(5, 10, 20),
    methods=SIMULATE_METHODS,
    trials: int = 100,
    seed: int = 0,
    rotation_noise: float = 0.5,
    translation_noise: float = 1.0,
    progress: bool = True,
) -> list[dict]:
    """The ``jaxcal simulate`` study: one row per (condition, n, method), median errors."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..io._poses import _float64
    from ..studies._simulate import NoiseModel
    from ._demo import _linear_fn, solution_errors

    rows: list[dict] = []
    bar = _Progress(len(conditions) * len(ns) * len(methods), progress)
    try:
        with _float64():
            noise = NoiseModel(
                kind="uniform_euler",
                rotation=jnp.asarray(rotation_noise, jnp.float64),
                translation=jnp.asarray(translation_noise, jnp.float64),
            )
            for condition in conditions:
                for n in ns:
                    key = jax.random.fold_in(jax.random.key(seed), int(n))
                    prob = _simulate_fn(int(trials), int(n), condition)(key, noise)
                    for method in methods:
                        if method == "calibrate":
                            cal = calibrate_with_settings("kronecker", True, "squared")(
                                prob.A, prob.B
                            )
                            X, Z = cal.X, cal.Z
                        else:
                            X, Z, _ = _linear_fn(method)(prob.A, prob.B)
                        errs = solution_errors(np.asarray(X), np.asarray(Z), prob.X, prob.Z)
                        finite = np.all([np.isfinite(v) for v in errs.values()], axis=0)
                        row = {
                            "condition": condition,
                            "n": int(n),
                            "method": method,
                            "trials": int(trials),
                        }
                        for k, col in (
                            ("rot_X_deg", "median_rot_X_deg"),
                            ("trans_X", "median_trans_X_mm"),
                            ("rot_Z_deg", "median_rot_Z_deg"),
                            ("trans_Z", "median_trans_Z_mm"),
                        ):
                            v = errs[k][finite]
                            row[col] = float(np.median(v)) if v.size else float("nan")
                        row["failures"] = int(np.sum(~finite))
                        rows.append(row)
                        bar.step(f"{condition} n={n} {method}")
    finally:
        bar.close()
    return rows


def _format_table(rows: list[dict]) -> str:
    head = (
        f"{'cond':<5}{'n':>4}  {'method':<16}{'rot X (deg)':>12}{'trans X (mm)':>14}"
        f"{'rot Z (deg)':>12}{'trans Z (mm)':>14}{'fail':>6}"
    )
    out = [head, "-" * len(head)]
    for r in rows:
        out.append(
            f"{r['condition']:<5}{r['n']:>4}  {r['method']:<16}{r['median_rot_X_deg']:>12.4f}"
            f"{r['median_trans_X_mm']:>14.3f}{r['median_rot_Z_deg']:>12.4f}"
            f"{r['median_trans_Z_mm']:>14.3f}{r['failures']:>6d}"
        )
    return "\n".join(out)


def _write_csv(path: str, rows: list[dict]) -> None:
    import csv
    import io as stdio

    from ..io._poses import _atomic_write

    buf = stdio.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    _atomic_write(Path(path), buf.getvalue().encode("utf-8"))


def _write_figure(path: str, rows: list[dict]) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7), layout="constrained")
    FigureCanvasAgg(fig)
    panels = (
        ("median_rot_X_deg", "rotation error of X (deg)"),
        ("median_trans_X_mm", "translation error of X (mm)"),
        ("median_rot_Z_deg", "rotation error of Z (deg)"),
        ("median_trans_Z_mm", "translation error of Z (mm)"),
    )
    axes = fig.subplots(2, 2)
    conditions = sorted({r["condition"] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    styles = ["-", "--", ":", "-."]
    for ax, (col, title) in zip(axes.ravel(), panels, strict=True):
        for ci, cond in enumerate(conditions):
            for m in methods:
                pts = sorted(
                    (r["n"], r[col]) for r in rows if r["condition"] == cond and r["method"] == m
                )
                if not pts:
                    continue
                ax.plot(
                    *zip(*pts, strict=True),
                    styles[ci % len(styles)],
                    marker="o",
                    label=f"{m} ({cond})" if len(conditions) > 1 else m,
                )
        ax.set_title(title)
        ax.set_xlabel("number of pose pairs n")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize="small")
    fig.savefig(path)


def cmd_simulate(args) -> int:
    try:
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {args.trials}")
        if any(n < 3 for n in args.n):
            raise ValueError(f"every --n must be >= 3 pose pairs, got {args.n}")
        if args.rotation_noise < 0 or args.translation_noise < 0:
            raise ValueError("noise amplitudes must be >= 0")
        if args.output and Path(args.output).suffix.lower() not in (".csv", ".tsv", ".txt"):
            raise ValueError(f"--output writes CSV: use a .csv name, got {args.output!r}")
        for f in (args.output, args.figure):
            if f and not Path(f).resolve().parent.is_dir():
                raise ValueError(f"folder of {f!r} does not exist")
    except ValueError as e:
        return _fail("simulate", _one_line(e), EXIT_USAGE)
    rows = run_simple_study(
        conditions=tuple(dict.fromkeys(args.condition)),
        ns=tuple(dict.fromkeys(args.n)),
        methods=tuple(dict.fromkeys(args.methods)),
        trials=args.trials,
        seed=args.seed,
        rotation_noise=args.rotation_noise,
        translation_noise=args.translation_noise,
        progress=not args.no_progress,
    )
    print(
        f"Median errors over {args.trials} trials (noise U(+-{args.rotation_noise:g}) deg per "
        f"Z-Y-Z Euler angle, U(+-{args.translation_noise:g}) mm per coordinate):"
    )
    print(_format_table(rows))
    if args.output:
        _write_csv(args.output, rows)
        print(f"wrote {args.output}")
    if args.figure:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print(
                "jaxcal simulate: matplotlib is not installed (pip install 'jaxcal[plot]'); "
                "no figure written",
                file=sys.stderr,
            )
        else:
            _write_figure(args.figure, rows)
            print(f"wrote {args.figure}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------
# demo


def cmd_demo(args) -> int:
    from ._demo import run_demo

    if args.n < 5:
        return _fail("demo", f"--n must be at least 5 stations, got {args.n}", EXIT_USAGE)
    run_demo(args.n, args.seed, report=args.report)
    return EXIT_OK
