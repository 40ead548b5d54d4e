"""Hand-eye ``A_k X = X B_k``: jaxcal's solvers and refinement against OpenCV's
``calibrateHandEye``.

    python benchmarks/bench_hand_eye.py [--trials 200] [--seed 0] [--ns 5,10,20] [--output PATH]

Per noise condition (the paper's noise, :data:`jaxcal.studies.PAPER_NOISE`, on the robot
poses ``A``, the camera poses ``B``, or both) and number of stations ``n``, ``trials``
problems of the paper's geometry (:func:`jaxcal.simulate_batch`) are solved from their
absolute poses:

* jaxcal's Tsai--Lenz, Park--Martin and Daniilidis on all pairs of stations (OpenCV's
  pairing), and ``jaxcal.hand_eye`` (Park--Martin start, refined with the station noise
  model, ``pairing="all"``);
* OpenCV's five ``calibrateHandEye`` methods on the same stations;
* ``jaxcal.calibrate`` (``A_i X = Z B_i``, the default), whose ``X`` uses ``Z`` as well.

Printed per row: the median rotation (deg) and translation (mm) error of ``X``; for
``hand_eye`` also the mean NEES of its 6 x 6 covariance (chi^2_6: mean 6, median 5.35) and
the share of ``successful`` statuses; and, per shared method, the median and largest
difference between jaxcal's and OpenCV's ``X`` together with the share of problems in which
some motion turns by more than 120 degrees (beyond it OpenCV's quaternions have no fixed
sign).
"""

import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from _tables import table_arguments, write_table  # noqa: E402
from jaxcal.studies import PAPER_NOISE, perturb_poses  # noqa: E402

OPENCV = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
SHARED = {"tsai_lenz": "TSAI", "park_martin": "PARK", "daniilidis": "DANIILIDIS"}


def problems(key, trials, n, side):
    truth = jaxcal.simulate_batch(key, trials, n, noise=jaxcal.NO_NOISE)
    ka, kb = jax.random.split(jax.random.fold_in(key, 1))
    A, B = truth.A_true, truth.B_true
    if "A" in side:
        A = perturb_poses(ka, A, PAPER_NOISE)
    if "B" in side:
        B = perturb_poses(kb, B, PAPER_NOISE)
    return np.asarray(A), np.asarray(B), np.asarray(truth.X)


def errors(X, X_true):
    d = np.asarray(jaxcal.se3_log(jaxcal.se3_inverse(jnp.asarray(X)) @ jnp.asarray(X_true)))
    rot = np.degrees(np.linalg.norm(d[:, 3:], axis=-1))
    trans = np.linalg.norm(np.asarray(X)[:, :3, 3] - np.asarray(X_true)[:, :3, 3], axis=-1)
    return d, rot, trans


def opencv_batch(A, B, flag):
    out = []
    for a, b in zip(A, B, strict=True):
        Hc = np.linalg.inv(b)  # T_cam<-board
        R, t = cv2.calibrateHandEye(
            list(a[:, :3, :3]),
            list(a[:, :3, 3]),
            list(Hc[:, :3, :3]),
            list(Hc[:, :3, 3]),
            method=flag,
        )
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, t[:, 0]
        out.append(X)
    return np.stack(out)


def main():
    args, ns = table_arguments(__doc__, "hand_eye.md", 200, (5, 10, 20))
    started = time.perf_counter()
    lines = [
        "# Hand-eye A X = X B: jaxcal against OpenCV's calibrateHandEye",
        "",
        f"`python benchmarks/bench_hand_eye.py --trials {args.trials} --seed {args.seed} "
        f"--ns {args.ns}` (jax {jax.__version__}, OpenCV {cv2.__version__}, "
        f"{jax.default_backend()}). The paper's noise and geometry (mm); medians over the "
        "problems of the rotation (deg) and translation (mm) error of X.",
        "",
        "| noise on | n | method | R_X (deg) | t_X (mm) | NEES mean / median | successful |",
        "|---|---|---|---|---|---|---|",
    ]
    agreement = [
        "",
        "## jaxcal against OpenCV, the same method on the same stations",
        "",
        "| noise on | n | method | median max abs difference | largest | problems with a "
        "motion over 120 deg |",
        "|---|---|---|---|---|---|",
    ]
    for j, n in enumerate(ns):
        for side in ("A", "B", "AB"):
            key = jax.random.fold_in(
                jax.random.key(args.seed), 100 * j + len(side) + 3 * ("B" in side)
            )
            A, B, X = problems(key, args.trials, n, side)
            motions = jaxcal.relative_motions(A, B, "all")
            angle = np.degrees(np.asarray(jaxcal.rotation_angle(motions.A[..., :3, :3])))
            large = float(np.mean(np.max(angle, axis=-1) > 120.0))
            rows = {}
            for name, solve in jaxcal.HAND_EYE_METHODS.items():
                rows[f"jaxcal {name}"] = (np.asarray(solve(motions.A, motions.B)), None)
            he = jaxcal.hand_eye(A, B, "park_martin", pairing="all")
            rows["jaxcal hand_eye (refined)"] = (np.asarray(he.X), he)
            for name, flag in OPENCV.items():
                rows[f"OpenCV {name}"] = (opencv_batch(A, B, flag), None)
            cal = jaxcal.calibrate(A, B, warn=False)
            rows["jaxcal calibrate (A X = Z B)"] = (np.asarray(cal.X), None)
            for name, (Xe, fit) in rows.items():
                d, rot, trans = errors(Xe, X)
                extra = "- | -"
                if fit is not None:
                    nees = np.einsum(
                        "bi,bij,bj->b", d, np.linalg.inv(np.asarray(fit.covariance)), d
                    )
                    ok = np.mean(np.asarray(jaxcal.status_names(fit.status)) == "successful")
                    extra = f"{nees.mean():.2f} / {np.median(nees):.2f} | {100 * ok:.1f}%"
                lines.append(
                    f"| {side} | {n} | {name} | {np.median(rot):.4g} | {np.median(trans):.4g} | "
                    f"{extra} |"
                )
                print(lines[-1], flush=True)
            for ours, theirs in SHARED.items():
                diff = np.max(
                    np.abs(rows[f"jaxcal {ours}"][0] - rows[f"OpenCV {theirs}"][0]), (1, 2)
                )
                agreement.append(
                    f"| {side} | {n} | {ours} / {theirs} | {np.median(diff):.3g} | "
                    f"{diff.max():.3g} | {100 * large:.0f}% |"
                )
                print(agreement[-1], flush=True)
    write_table(lines + agreement, args.output, started)


if __name__ == "__main__":
    main()
