"""Covariance honesty: NEES of ``calibrate``'s covariance by noise condition.

    python benchmarks/bench_nees.py [--trials 500] [--seed 0] [--output PATH] [--frames]

For each noise condition and ``n``, ``trials`` problems from :func:`jaxcal.simulate_problem`
(the paper's geometry) are calibrated, and the normalised estimation error squared

    ``NEES = d^T Cov^-1 d``,  ``d = (log(X^-1 X_true), log(Z^-1 Z_true))``

(12-D, body-frame tangents ``(rho_X, omega_X, rho_Z, omega_Z)``, ``Cov`` the calibration's
``covariance``) is computed per problem. An honest covariance gives ``NEES ~ chi^2_12``:
mean 12, median 11.34, 95% of the problems in ``[4.40, 23.34]``. Printed per row: mean,
median and that fraction, for the default (``weighting="auto"``), ``weighting="sensor"`` and
``weighting="paper"``, and the mean errors of the default and of ``"sensor"``.

Conditions (noise on A, on B, on both):

* ``paper``: :data:`jaxcal.studies.PAPER_NOISE` (``U(-0.5, 0.5)`` deg on each Z-Y-Z Euler
  angle, ``U(-1, 1)`` mm on each coordinate of the position).
* ``gaussian``: right-multiplied Gaussian noise, 0.3 deg and 0.5 mm per coordinate.
* ``anisotropic camera``: ``B_i exp(xi)``, ``xi = (rho, omega)`` in the camera frame with
  ``rho ~ N(0, diag(0.5, 0.5, 2.0)^2)`` mm (PnP is weakest along the optical axis ``z``)
  and ``omega ~ N(0, 0.3 deg)``; on both: the robot side as ``gaussian``.

``--frames`` instead splits the default's excess (``gaussian`` noise on ``B``, whose frame is
``"X.source"``): the default, the frame given (``noise_frame="X.source"``), and the true
noise scales given as well (``weighting="given"``), into ``results/nees_frames.md``.
"""

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from _tables import write_table  # noqa: E402
from jaxcal.studies import PAPER_NOISE, NoiseModel, perturb_poses  # noqa: E402

GAUSSIAN = NoiseModel(kind="gaussian_tangent", rotation=0.3, translation=0.5)
CHI2_12_95 = (4.4038, 23.3367)
NS = (10, 20)


def _camera_noise(key, B):
    """``B exp(xi)``: anisotropic translation noise along the camera's z axis."""
    k1, k2 = jax.random.split(key)
    rho = jax.random.normal(k1, (*B.shape[:-2], 3), B.dtype) * jnp.asarray([0.5, 0.5, 2.0])
    omega = jax.random.normal(k2, (*B.shape[:-2], 3), B.dtype) * np.radians(0.3)
    return B @ jaxcal.se3_exp(jnp.concatenate([rho, omega], axis=-1))


def problems(key, trials: int, n: int, noise: str, side: str):
    truth = jaxcal.simulate_batch(key, trials, n, noise=jaxcal.NO_NOISE)
    ka, kb = jax.random.split(jax.random.fold_in(key, 1))
    model = PAPER_NOISE if noise == "paper" else GAUSSIAN
    A, B = truth.A_true, truth.B_true
    if "A" in side:
        A = perturb_poses(ka, A, model)
    if "B" in side:
        B = _camera_noise(kb, B) if noise == "anisotropic camera" else perturb_poses(kb, B, model)
    return A, B, truth.X, truth.Z


def nees(cal, X, Z):
    d = jnp.concatenate(
        [
            jaxcal.se3_log(jaxcal.se3_inverse(cal.X) @ X),
            jaxcal.se3_log(jaxcal.se3_inverse(cal.Z) @ Z),
        ],
        axis=-1,
    )
    return np.asarray(jnp.einsum("bi,bij,bj->b", d, jnp.linalg.inv(cal.covariance), d))


def _cells(v):
    inside = np.mean((v >= CHI2_12_95[0]) & (v <= CHI2_12_95[1]))
    return f"{v.mean():.2f} | {np.median(v):.2f} | {100 * inside:.1f}%"


CONDITIONS = [
    ("paper", "A"),
    ("paper", "B"),
    ("paper", "AB"),
    ("gaussian", "A"),
    ("gaussian", "B"),
    ("gaussian", "AB"),
    ("anisotropic camera", "B"),
    ("anisotropic camera", "AB"),
]
HEADER = (
    "| noise | on | n | default: mean | median | in 95% interval "
    "| sensor: mean | median | in 95% interval "
    "| paper E: mean | median | in 95% interval "
    "| mean error default / sensor: R_X (deg) | t_X (mm) | R_Z (deg) | t_Z (mm) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def errors(cal, X, Z):
    """Mean ``(R_X, t_X, R_Z, t_Z)`` errors (deg, mm) of the batch."""
    out = []
    for T, T_true in ((cal.X, X), (cal.Z, Z)):
        d = np.asarray(jaxcal.se3_log(jaxcal.se3_inverse(T) @ T_true))
        out += [np.degrees(np.linalg.norm(d[:, 3:], axis=-1)).mean()]
        out += [
            np.linalg.norm(np.asarray(T)[:, :3, 3] - np.asarray(T_true)[:, :3, 3], axis=-1).mean()
        ]
    return out


FRAME_ROWS = {
    "default (frame chosen)": dict(),
    'noise_frame="X.source" (the noise\'s frame)': dict(noise_frame="X.source"),
    'weighting="given", the true scales, "X.source"': dict(
        weighting="given",
        rotation_sigma=float(np.radians(0.3)),
        translation_sigma=0.5,
        noise_frame="X.source",
    ),
}


def frames(trials: int, seed: int):
    """The ``--frames`` table's rows."""
    rows = []
    for j, n in enumerate(NS):
        key = jax.random.fold_in(jax.random.key(seed), 1000 + j)
        A, B, X, Z = problems(key, trials, n, "gaussian", "B")
        for name, kw in FRAME_ROWS.items():
            v = nees(jaxcal.calibrate(A, B, warn=False, **kw), X, Z)
            rows.append(f"| {name} | {n} | {_cells(v)} |")
            print(rows[-1], flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default=None, help="default: results/nees.md (nees_frames.md)")
    parser.add_argument("--frames", action="store_true", help="the frame-choice table instead")
    args = parser.parse_args()
    name = "nees_frames.md" if args.frames else "nees.md"
    output = args.output or str(Path(__file__).parent / "results" / name)
    if args.frames:
        lines = [
            "# NEES of calibrate's covariance: frame choice and estimated scales",
            "",
            f"`python benchmarks/bench_nees.py --frames --trials {args.trials} --seed {args.seed}` "
            f"(jax {jax.__version__}, {jax.devices()[0].platform}). Gaussian noise on B "
            "(0.3 deg, 0.5 mm, right-multiplied: the X.source frame). chi^2_12: mean 12, "
            "median 11.34, 95% interval [4.40, 23.34].",
            "",
            "| calibrate | n | mean | median | in 95% interval |",
            "|---|---|---|---|---|",
        ]
        print("\n".join(lines), flush=True)
        t0 = time.perf_counter()
        lines += frames(args.trials, args.seed)
        write_table(lines, output, t0)
        return
    lines = [
        "# NEES of calibrate's covariance by noise condition",
        "",
        f"`python benchmarks/bench_nees.py --trials {args.trials} --seed {args.seed}` "
        f"(jax {jax.__version__}, {jax.devices()[0].platform}). chi^2_12: mean 12, median "
        "11.34, 95% interval [4.40, 23.34].",
        "",
        HEADER,
    ]
    print("\n".join(lines), flush=True)
    t0 = time.perf_counter()
    for i, (noise, side) in enumerate(CONDITIONS):
        for j, n in enumerate(NS):
            key = jax.random.fold_in(jax.random.key(args.seed), 100 * i + j)
            A, B, X, Z = problems(key, args.trials, n, noise, side)
            cal = jaxcal.calibrate(A, B, warn=False)
            sensor = jaxcal.calibrate(A, B, weighting="sensor", warn=False)
            paper = nees(jaxcal.calibrate(A, B, weighting="paper", warn=False), X, Z)
            cells = " | ".join(_cells(v) for v in (nees(cal, X, Z), nees(sensor, X, Z), paper))
            pairs = zip(errors(cal, X, Z), errors(sensor, X, Z), strict=True)
            accuracy = " | ".join(f"{a:.4g} / {b:.4g}" for a, b in pairs)
            lines.append(f"| {noise} | {side} | {n} | {cells} | {accuracy} |")
            print(lines[-1], flush=True)
    write_table(lines, output, t0)


if __name__ == "__main__":
    main()
