"""The cues of the diagnosis before the convention check, measured (printed tables).

    python benchmarks/bench_diagnosis.py [--trials 40] [--output benchmarks/results/diagnosis.md]

On the real sets (tabb_ds1, ali2019_kuka_1 from ``../shared/datasets``, skipped when absent)
and on simulated ones (the demo's eye-in-hand and eye-to-hand sessions, PnP-like camera
poses; ``jaxcal.simulate_problem``, random poses that look like no camera):

1. order cues per list, in each direction: the fraction of poses whose ``t`` lies within
   ``IN_VIEW_DEG`` of the ``z`` axis (the board in view), the fraction with ``t_z > 0``
   (board in front), the median angle of ``t`` to ``z``, the depth spread ``std|t| /
   mean|t|`` and the motion spreads (rotation, translation);
2. the fitted ``|t_X|``, ``|t_Z|`` of the reading the check chooses, with the files in the
   right order and swapped, and what the diagnosis finds;
3. the direction check on random subsets of ``n`` stations: clear and right, clear and
   wrong, unclear.
"""

import argparse
import datetime
import platform
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from jaxcal.calibration import _diagnosis as diag  # noqa: E402
from jaxcal.calibration._conventions import convention_check  # noqa: E402
from jaxcal.cli._demo import demo_scene  # noqa: E402
from jaxcal.geometry._host import rigid_inverse as inv  # noqa: E402


def sessions():
    """``{name: (T_base<-flange, T_cam<-board, setup, units)}``."""
    out = {}
    root = jaxcal.find_datasets_dir()
    if root is not None:
        tabb = jaxcal.load_tabb_ds1(root)
        out["tabb_ds1"] = (inv(tabb.B), tabb.A, "eye-in-hand", "mm")
        ali = jaxcal.load_ali2019_kuka(root)
        out["ali2019_kuka_1"] = (ali.A, inv(ali.B), "eye-in-hand", "m")
    for setup, tag in (("eye-in-hand", "eih"), ("eye-to-hand", "eth")):
        for seed in (0, 1):
            s = demo_scene(30, seed=seed, setup=setup)
            out[f"demo {tag} s{seed}"] = (s.robot_poses, s.camera_poses, setup, "mm")
    p = jaxcal.simulate_problem(jax.random.key(0), 30)
    A, B = np.asarray(p.A, np.float64), np.asarray(p.B, np.float64)
    out["simulate_problem"] = (A, inv(B), "eye-in-hand", "mm")
    return out


def _angles(T):
    t = T[:, :3, 3]
    return np.degrees(np.arccos(np.clip(t[:, 2] / np.linalg.norm(t, axis=1), -1.0, 1.0)))


def cue_table(data) -> list[str]:
    lines = [
        f"| set | list | direction | in view (<= {diag.IN_VIEW_DEG:.0f} deg) | t_z > 0 | "
        "median angle deg | depth spread | rot spread deg | trans spread |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, (robot, camera, _setup, _u) in data.items():
        for lst, T, given in (("robot", robot, "base<-flange"), ("camera", camera, "cam<-board")):
            rot, move = diag.motion_spread(T)
            for direction, P in ((given, T), ("inverse", inv(T))):
                t = P[:, :3, 3]
                d = np.linalg.norm(t, axis=1)
                frac = np.mean(_angles(P) <= diag.IN_VIEW_DEG)
                lines.append(
                    f"| {name} | {lst} | {direction} | {100 * frac:.0f}% | "
                    f"{100 * np.mean(t[:, 2] > 0):.0f}% | {np.median(_angles(P)):.1f} | "
                    f"{np.std(d) / np.mean(d):.2f} | {rot:.1f} | {move:.2f} |"
                )
    return lines


def order_table(data) -> list[str]:
    lines = [
        "| set | setup | order | in view: robot list / camera list | chosen reading | "
        "abs t_X | abs t_Z | hand-mounted shorter | findings |",
        "|---|---|---|---:|---|---:|---:|---|---|",
    ]
    for name, (robot, camera, setup, units) in data.items():
        for order, (P, Q) in (("right", (robot, camera)), ("swapped", (camera, robot))):
            rep = convention_check(P, Q, setup, units=units)
            r = rep.best_row
            short = r.t_X < r.t_Z if setup == "eye-in-hand" else r.t_Z < r.t_X
            found = ", ".join(f"{f.kind} ({f.severity})" for f in rep.findings) or "none"
            lines.append(
                f"| {name} | {setup} | {order} | {100 * diag.in_view(P):.0f}% / "
                f"{100 * diag.in_view(Q):.0f}% | {r.robot_direction} / {r.camera_direction} | "
                f"{r.t_X:.4g} {units} | {r.t_Z:.4g} {units} | {'yes' if short else 'no'} | "
                f"{found} |"
            )
    return lines


def stations_table(data, trials: int, sizes=(3, 4, 5, 6, 8, 10)) -> list[str]:
    """Random subsets of each set, half of them with the robot list inverted."""
    rng = np.random.default_rng(0)
    lines = [
        f"| n | set | clear, right | clear, wrong | unclear (of {trials}) |",
        "|---:|---|---:|---:|---:|",
    ]
    for n in sizes:
        for name, (robot, camera, setup, units) in data.items():
            if name == "simulate_problem":
                continue
            right = wrong = unclear = 0
            # ali2019_kuka_1's first 13 poses only translate: draw from all, skip those.
            for t in range(trials):
                while True:
                    idx = rng.choice(robot.shape[0], n, replace=False)
                    if diag.motion_spread(robot[idx])[0] >= diag.MOTION_ROTATION_DEG:
                        break
                flip = t % 2 == 1
                R = inv(robot[idx]) if flip else robot[idx]
                rep = convention_check(R, camera[idx], setup, units=units)
                truth = ("flange<-base" if flip else "base<-flange", "cam<-board")
                if not rep.clear:
                    unclear += 1
                elif rep.recommended == truth:
                    right += 1
                else:
                    wrong += 1
            lines.append(f"| {n} | {name} | {right} | {wrong} | {unclear} |")
    return lines


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True)
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=40, help="subsets per n and set")
    ap.add_argument("--output", help="also write the tables (markdown) to this file")
    args = ap.parse_args(argv)
    data = sessions()
    if "tabb_ds1" not in data:
        print("note: ../shared/datasets not found; real sets left out", file=sys.stderr)
    out = [
        "## Diagnosis before the convention check: measured cues",
        "",
        "- command: `python benchmarks/bench_diagnosis.py "
        + " ".join(argv if argv is not None else sys.argv[1:])
        + "`",
        f"- date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"- machine: {platform.platform()}; python {platform.python_version()}, "
        f"jax {jax.__version__}; commit `{_commit()}`",
        f"- thresholds (`jaxcal.calibration._diagnosis`): in view = within {diag.IN_VIEW_DEG:g} "
        f"deg of z; camera-like list >= {diag.CAMERA_IN_VIEW:g} in view, robot-like <= "
        f"{diag.ROBOT_IN_VIEW:g}; no motion: rotation spread < {diag.MOTION_ROTATION_DEG:g} deg "
        f"and translation spread < {diag.MOTION_TRANSLATION:g}; check needs >= "
        f"{diag.MIN_CHECK_STATIONS} stations, reliable from {diag.RELIABLE_CHECK_STATIONS}",
        "",
        "### 1. Order cues per list (both directions of each)",
        "",
        "The robot list as `T_base<-flange`, the camera list as `T_cam<-board`; 'inverse' is "
        "the other direction. Depth spread: std/mean of |t|. Spreads: max over stations of the "
        "rotation angle and of |t_i - t_0| / rms|t| from station 0.",
        "",
        *cue_table(data),
        "",
        "### 2. Fitted translations with the files in the right order and swapped",
        "",
        "The reading the check chooses (after its board-in-front tie-break). The loop closes "
        "equally well in both orders (`A X = Z B` is `B X^-1 = Z^-1 A`).",
        "",
        *order_table(data),
        "",
        "### 3. The direction check on random subsets of n stations",
        "",
        "Half of the subsets with the robot list inverted; the claimed directions are the "
        "defaults. Subsets without rotation are redrawn.",
        "",
        *stations_table(data, args.trials),
        "",
    ]
    text = "\n".join(out)
    print(text)
    if args.output:
        Path(args.output).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
