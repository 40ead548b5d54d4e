"""Robust losses against gross outliers, simulated (printed table).

    python benchmarks/bench_outliers.py [--batch 128] [--seeds 21 22 23] [--n 20]

Problems as in ``tests/test_refine.py``'s outlier test: X within 100 mm, Z within 1000 mm,
robot poses within 300 mm, Gaussian tangent noise (0.003 rad, 0.3 mm) right-multiplied on
``A`` and on ``B``. Then 10%, 15% or 20% of the pairs are made gross outliers, either

* ``pairing``: ``B_i`` taken from another pose (a wrong pose pairing), or
* ``flip``: ``B_i`` turned 180 degrees about the board's x axis (``B_i diag(1, -1, -1, 1)``,
  a flipped board detection).

For each case: the median over the batch of the translation error of ``Z`` and the rotation
error of ``X`` of ``calibrate`` with the squared loss on the clean data (the reference), and
on the corrupted data with the squared, Huber and Cauchy losses (``rounds=6``, the frame
chosen by ``calibrate``), as ratios to the reference; the issue's target is 1.5x for the
robust estimate. ``rej``: the fraction of outliers the robust loss down-weighted below 0.5.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402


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
    flip = jnp.diag(jnp.array([1.0, -1.0, -1.0, 1.0]))
    return B.at[:, :n_out].set(B[:, :n_out] @ flip)


def errors(T_est, T_true):
    """(rotation error (deg), translation error) per problem, numpy."""
    T_est, T_true = np.asarray(T_est), np.asarray(T_true)
    dR = np.linalg.norm(T_est[..., :3, :3] - T_true[..., :3, :3], axis=(-2, -1))
    angle = np.degrees(2 * np.arcsin(np.clip(dR / (2 * np.sqrt(2)), 0, 1)))
    return angle, np.linalg.norm(T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seeds", type=int, nargs="+", default=[21, 22, 23])
    a = ap.parse_args()
    n = a.n
    fractions = (0.10, 0.15, 0.20)
    print(f"jax {jax.__version__}, n = {n}, {a.batch} problems per seed, seeds {a.seeds}")
    print(
        "median t_Z error / clean fit's, median R_X error / clean fit's; rej: outliers "
        "down-weighted below 0.5"
    )
    head = f"{'seed':>4} {'outliers':>12} {'clean tZ':>9} {'squared tZ rX':>13}"
    head += f" {'huber tZ rX rej':>19} {'cauchy tZ rX rej':>19}"
    print(head)
    worst = {"huber": 0.0, "cauchy": 0.0}
    t0 = time.perf_counter()
    for seed in a.seeds:
        A, B, X, Z = problems(jax.random.key(seed), a.batch, n)
        clean = jaxcal.calibrate(A, B)
        rX0, tZ0 = np.median(errors(clean.X, X)[0]), np.median(errors(clean.Z, Z)[1])
        for kind in ("pairing", "flip"):
            for frac in fractions:
                n_out = int(round(frac * n))
                Bo = corrupt(B, n_out, kind)
                cells = []
                for loss in ("squared", "huber", "cauchy"):
                    kw = {} if loss == "squared" else dict(loss=loss, rounds=6)
                    cal = jaxcal.calibrate(A, Bo, warn=False, **kw)
                    rX, tZ = np.median(errors(cal.X, X)[0]), np.median(errors(cal.Z, Z)[1])
                    cell = f"{tZ / tZ0:6.2f} {rX / rX0:6.2f}"
                    if loss != "squared":
                        w = np.asarray(cal.weights)[:, :n_out]
                        cell += f" {np.mean(w < 0.5):5.2f}"
                        worst[loss] = max(worst[loss], tZ / tZ0, rX / rX0)
                    cells.append(cell)
                label = f"{kind} {n_out}/{n}"
                row = f"{seed:>4} {label:>12} {tZ0:9.3f} {cells[0]:>13}"
                print(row + f" {cells[1]:>19} {cells[2]:>19}")
    print(
        f"worst ratio over the table: huber {worst['huber']:.2f}, cauchy {worst['cauchy']:.2f}"
        f" (target 1.5); {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
