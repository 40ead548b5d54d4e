"""``jaxcal calibrate``: load the robot and camera pose files, check their conventions,
calibrate, print the report and write the result.

Every error is one line on stderr naming the file, the place and the flag to change, with
exit code 1 (bad input) or 2 (bad options, or the convention check failed); nothing is
written then.
"""

from __future__ import annotations

import math
from pathlib import Path

from ._messages import fail, file_flags, one_line
from ._parser import EXIT_CONVENTION, EXIT_NOT_CONVERGED, EXIT_OK, EXIT_USAGE
from ._solve import calibrate_with_settings, to_numpy

__all__ = ["run"]

_FACTOR_TO_MM = {"m": 1000.0, "mm": 1.0}


def _rescale(T, src: str | None, dst: str | None):
    if src is None or dst is None or src == dst:
        return T
    T = T.copy()
    T[:, :3, 3] *= _FACTOR_TO_MM[src] / _FACTOR_TO_MM[dst]
    return T


def _check_output_path(path: str) -> str:
    """``"json"`` or ``"yaml"`` for ``--output``; ``ValueError`` if it cannot be written."""
    from ..io._structured import yaml_module

    suffix = Path(path).suffix.lower()
    kind = {".json": "json", ".yaml": "yaml", ".yml": "yaml"}.get(suffix)
    if kind is None:
        raise ValueError(f"--output must end in .json, .yaml or .yml, got {path!r}")
    if kind == "yaml":
        try:
            yaml_module()
        except ImportError as e:  # PyYAML missing
            raise ValueError(f"--output: cannot write YAML: {one_line(e)}") from None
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
    if weighting in ("paper", "sensor") and frame is not None:
        raise ValueError(
            f"--noise-frame has no effect with --weighting {weighting} "
            "(paper: no noise model; sensor: each sensor's own frame)"
        )
    return weighting, frame, None


def run(args) -> int:
    """Run ``jaxcal calibrate`` with the parsed ``args``; return the exit code."""
    from ..io._errors import Spelling
    from ..io._load import load

    try:
        noise = _noise_options(args)
    except ValueError as e:
        return fail("calibrate", one_line(e), EXIT_USAGE)
    try:
        if args.output:
            _check_output_path(args.output)
        for label, f in (("ROBOT_FILE", args.robot_file), ("CAMERA_FILE", args.camera_file)):
            if not Path(f).exists():
                raise ValueError(f"{label} {f!r} does not exist")
        robot = load(
            args.robot_file,
            format=args.robot_format,
            units=args.robot_units,
            quaternion_order=args.quaternion_order,
            columns=_columns(args.robot_columns, "--robot-columns"),
            key=args.robot_key,
            spell=Spelling(file_flags("robot")),
        )
        camera = load(
            args.camera_file,
            format=args.camera_format,
            units=args.camera_units,
            quaternion_order=args.quaternion_order,
            columns=_columns(args.camera_columns, "--camera-columns"),
            key=args.camera_key,
            spell=Spelling(file_flags("camera")),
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
    except (ValueError, OSError, ImportError) as e:  # PoseFileError is a ValueError
        return fail("calibrate", one_line(e))


def _columns(text: str | None, flag: str):
    """The column names of ``--robot-columns`` / ``--camera-columns`` (``flag``)."""
    if text is None:
        return None
    names = [c.strip() for c in text.replace(";", ",").split(",") if c.strip()]
    if not names:
        raise ValueError(f"{flag}: empty column list {text!r}")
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

    from ..calibration._conventions import FRAMES, convention_check, pose_pairs
    from ..calibration._diagnosis import input_findings
    from ..calibration._report import format_report, outliers, status_message
    from ..geometry._host import float64
    from ..geometry._validate import check_pose_pairs
    from ..io._results import save_result, status_names

    n = robot_poses.shape[0]
    if n < 3:
        raise ValueError(f"need at least 3 stations to calibrate, got {n}")
    rd, cd = args.robot_direction, args.camera_direction
    names = (f"ROBOT_FILE {args.robot_file}", f"CAMERA_FILE {args.camera_file}")
    problems = input_findings(robot_poses, camera_poses, *names)
    if problems:
        return fail("calibrate", problems[0].message)
    if getattr(args, "skip_convention_check", False):
        check, note = None, "Note: convention check skipped (--skip-convention-check)."
    else:
        check = convention_check(
            robot_poses,
            camera_poses,
            args.setup,
            rd,
            cd,
            units=units,
            robot_units=args.robot_units,
            camera_units=args.camera_units,
            robot_name=names[0],
            camera_name=names[1],
        )
        note = None
        for w in check.warnings:
            print(f"jaxcal calibrate: warning: {w.message}")
    # Inconclusive, but the given directions fit best: go on, the report shows the table.
    inconclusive_ok = check is not None and not check.errors and not check.clear
    inconclusive_ok = inconclusive_ok and check.best == 0 and check.units_hint is None
    if inconclusive_ok:
        note = (
            "Warning: the convention check is inconclusive (no interpretation closes the loop "
            "clearly); the given directions fit best. See the table at the end."
        )
    stop = check is not None and not check.ok and not inconclusive_ok
    if stop and args.convention_mismatch != "warn":
        fixable = check.clear and check.units_hint is None and check.best != 0
        fixable = fixable and not check.errors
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
            return fail("calibrate", what, EXIT_CONVENTION)

    A, B = pose_pairs(robot_poses, camera_poses, args.setup, rd, cd)
    check_pose_pairs(A, B)
    excluded = _excluded(getattr(args, "exclude", None), labels, n)
    refine = not args.no_refine
    if getattr(args, "hand_eye", None):
        from ._hand_eye import run_hand_eye

        return run_hand_eye(args, A, B, excluded, units, note)
    with float64():
        weights = None
        if excluded:
            weights = jnp.ones(n, jnp.float64).at[jnp.asarray(excluded)].set(0.0)
        if args.method == "kronecker" and not refine:
            _check_kronecker(A, B, weights)
        settings = calibrate_with_settings(args.method, refine, args.loss, *noise, args.setup)
        cal = settings(jnp.asarray(A, jnp.float64), jnp.asarray(B, jnp.float64), weights)
        cal = to_numpy(cal)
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
    name = status_names(cal.status)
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
        return fail(
            "calibrate",
            f"the solution is not finite ({name}); nothing written. The poses are probably "
            "degenerate: collect stations with rotations about at least two non-parallel axes",
            EXIT_NOT_CONVERGED,
        )
    if args.output:
        save_result(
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
            convention_check=check.to_dict() if check is not None else None,
        )
    return EXIT_OK if name == "successful" else EXIT_NOT_CONVERGED


def _check_kronecker(A, B, weights) -> None:
    """``--method kronecker --no-refine`` needs robot translations; the library's message
    names its Python methods, this one the flags."""
    from ..linear._kronecker import check_robot_translations

    try:
        check_robot_translations(A, B, weights)
    except ValueError as e:
        reason = one_line(e).split(". The Kronecker system")[0].removeprefix("kronecker: ")
        raise ValueError(
            f"--method kronecker --no-refine: {reason}; the linear Kronecker estimate takes its "
            "rotations' scale from them. Pass --method dual_quaternion, shah or zhuang, or "
            "drop --no-refine"
        ) from None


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
