"""Robust losses against gross outliers, simulated (printed table).

    python benchmarks/bench_outliers.py [--batch 64] [--n 20] [--seed 21] [--fractions ...]

Problems: X within 100 mm, Z within 1000 mm, robot poses within 300 mm, Gaussian tangent noise
(0.003 rad, 0.3 mm) right-multiplied on ``A`` and on ``B``. Then 0 to 50% of the pairs are made
gross outliers, either

* ``pairing``: ``B_i`` taken from another pose (a wrong pose pairing), or
* ``flip``: the planar-ambiguity flip of the board pose (``bench_consensus.flip_board``).

For each case and loss (squared, Huber, Cauchy and ``calibrate``'s trimmed default; the robust
ones start from ``jaxcal.consensus``): the median X and Z errors over the batch as ratios to the
squared-loss fit of the clean data, and the recall and precision of the outlier flags (robust
weight below 0.5). Targets (issue 31): within 2x, recall and precision >= 95%.
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_consensus import flip_board  # noqa: E402


def _noisy(key, T, rotation_sigma, translation_sigma):
    """``T exp(xi)``, ``xi = (rho, omega)`` Gaussian (noise in T's source frame)."""
    kr, kt = jax.random.split(key)
    shape = T.shape[:-2]
    rho = translation_sigma * jax.random.normal(kt, (*shape, 3), dtype=T.dtype)
    omega = rotation_sigma * jax.random.normal(kr, (*shape, 3), dtype=T.dtype)
    return T @ jaxcal.se3_exp(jnp.concatenate([rho, omega], axis=-1))


def problems(key, batch, n):
    kx, kz, ka, kna, knb = jax.random.split(key, 5)
    X = jaxcal.random_pose(kx, (batch,), 100.0, jnp.float64)
    Z = jaxcal.random_pose(kz, (batch,), 1000.0, jnp.float64)
    A = jaxcal.random_pose(ka, (batch, n), 300.0, jnp.float64)
    B = jaxcal.se3_inverse(Z)[:, None] @ A @ X[:, None]
    return _noisy(kna, A, 0.003, 0.3), _noisy(knb, B, 0.003, 0.3), X, Z


def corrupt(B, n_out, kind):
    if kind == "pairing":
        return B.at[:, :n_out].set(jnp.roll(B, 7, axis=1)[:, :n_out])
    return B.at[:, :n_out].set(flip_board(B[:, :n_out]))


def errors(T_est, T_true):
    """(rotation error (deg), translation error) per problem, numpy."""
    T_est, T_true = np.asarray(T_est), np.asarray(T_true)
    dR = np.linalg.norm(T_est[..., :3, :3] - T_true[..., :3, :3], axis=(-2, -1))
    angle = np.degrees(2 * np.arcsin(np.clip(dR / (2 * np.sqrt(2)), 0, 1)))
    return angle, np.linalg.norm(T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument(
        "--fractions", type=float, nargs="+", default=[0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5]
    )
    a = ap.parse_args()
    n = a.n
    print(f"jax {jax.__version__}, n = {n}, {a.batch} problems, seed {a.seed}")
    print(
        "median errors of X and Z / the clean squared-loss fit's (rot X, trans X, rot Z, trans Z);"
        " recall, precision: outliers flagged by a robust weight below 0.5"
    )
    head = f"{'outliers':>14} {'loss':>8} {'R_X':>6} {'t_X':>6} {'R_Z':>6} {'t_Z':>6}"
    print(head + f" {'recall':>7} {'precision':>9} {'within 2x':>9}")
    t0 = time.perf_counter()
    A, B, X, Z = problems(jax.random.key(a.seed), a.batch, n)
    clean = jaxcal.calibrate(A, B, loss="squared")
    ref = np.array([np.median(e) for T, T0 in ((clean.X, X), (clean.Z, Z)) for e in errors(T, T0)])
    for kind in ("pairing", "flip"):
        for frac in a.fractions:
            n_out = int(round(frac * n))
            if frac > 0 and n_out == 0:
                continue
            Bo = corrupt(B, n_out, kind) if n_out else B
            for loss in ("squared", "huber", "cauchy", "trimmed"):
                cal = jaxcal.calibrate(A, Bo, warn=False, loss=loss)
                got = np.array(
                    [np.median(e) for T, T0 in ((cal.X, X), (cal.Z, Z)) for e in errors(T, T0)]
                )
                ratio = got / ref
                flagged = np.asarray(cal.weights) < 0.5
                truth = np.zeros_like(flagged)
                truth[:, :n_out] = True
                tp = np.sum(flagged & truth)
                recall = tp / max(truth.sum(), 1) if n_out else float("nan")
                precision = tp / max(flagged.sum(), 1) if flagged.sum() else float("nan")
                ok = "yes" if np.all(ratio <= 2.0) else "no"
                cells = " ".join(f"{r:6.2f}" for r in ratio)
                label = f"{kind} {n_out}/{n}"
                print(f"{label:>14} {loss:>8} {cells} {recall:>7.3f} {precision:>9.3f} {ok:>9}")
    print(
        f"clean medians: R_X {ref[0]:.3g} deg, t_X {ref[1]:.3g} mm, R_Z {ref[2]:.3g} deg, "
        f"t_Z {ref[3]:.3g} mm; {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
