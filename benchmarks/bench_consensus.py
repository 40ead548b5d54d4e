"""The consensus start against gross outliers, simulated (table to benchmarks/results/consensus.md).

    python benchmarks/bench_consensus.py [--trials 200] [--n 20 30] [--subsets 128]
        [--subset-size 3] [--quantile 0.4] [--output benchmarks/results/consensus.md]

Problems: :func:`jaxcal.simulate_batch` (the paper's noise on A and B, millimetres, float64).
Then a fraction of the stations (0, 5, 10, 20, 30, 40, 50%; ``m = round(f n)`` of them,
drawn at random per problem) is corrupted in one of two ways:

* ``pairing``: wrong pose pairings. The chosen stations' ``B`` are permuted among
  themselves (cyclically, so each gets the ``B`` of another station); a single chosen
  station gets the ``B`` of the next station.
* ``flip``: the planar-ambiguity flip of the board pose. With ``T = B_i^-1 = T_cam<-board``
  (the PnP pose), ``c = t`` the board centre (taken as the board frame's origin) in the
  camera frame, ``v = -c / |c|`` the viewing ray from the board to the camera and
  ``u = R e_z`` the board normal (sign chosen so that ``u . v >= 0``), the second PnP
  solution is approximated by turning the board about its centre so that its normal is
  mirrored about the viewing ray: ``R' = exp(2 theta a) R``, ``t' = t``, with
  ``theta = angle(u, v)`` and ``a = u x v / |u x v|``; ``B_i = T'^-1``. (For a weak-
  perspective camera both boards project alike; the tilt ``theta`` is mirrored.)
  ``simulate_problem``'s cameras do not face the board, so these flips are large (median
  120 degrees, 1% below 15).
* ``flip10``: the same flip, its angle ``2 theta`` capped at 10 degrees (a board seen nearly
  face-on): small outliers, the harder case for the flags.

Per cell: the median over the problems of the rotation (deg) and translation (mm) errors
of ``X`` and ``Z`` of :func:`jaxcal.consensus` on the corrupted data, as ratios to the
medians of :func:`jaxcal.kronecker` on the clean data (the same problems before
corruption), in parentheses the same ratio for the oracle, :func:`jaxcal.kronecker` on the
uncorrupted stations only; and the outlier flags (``~inliers``): recall (corrupted stations flagged)
and precision (flagged stations corrupted), pooled over the problems. The 0% rows compare
the consensus with the all-pose Kronecker fit on the same (clean) data; ``dX``, ``dZ``:
median distance between the two (rotation deg / translation mm).
"""

import argparse
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402

FRACTIONS = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50)
KINDS = ("pairing", "flip", "flip10")
#: The flip of ``flip10``, degrees (a board seen nearly face-on).
SMALL_FLIP = 10.0


def chosen_stations(key, trials, n, m):
    """``(trials, m)`` distinct station indices per problem."""
    keys = jax.random.split(key, trials)
    return np.asarray(jax.vmap(lambda k: jax.random.permutation(k, n)[:m])(keys))


def corrupt_pairing(B, chosen):
    B = np.array(B)
    rows = np.arange(B.shape[0])[:, None]
    m = chosen.shape[1]
    source = np.roll(chosen, 1, axis=1) if m > 1 else (chosen + 1) % B.shape[1]
    B[rows, chosen] = np.asarray(B)[rows, source]
    return B


def flip_board(B, max_degrees=None):
    """The planar-ambiguity flip of poses ``B = T_board<-cam`` (see the module docstring),
    its angle ``2 theta`` at most ``max_degrees`` if given."""
    T = jaxcal.se3_inverse(B)
    R, t = T[..., :3, :3], T[..., :3, 3]
    v = -t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    u = R[..., :, 2]
    u = jnp.where(jnp.sum(u * v, -1, keepdims=True) < 0, -u, u)
    axis = jnp.cross(u, v)
    s = jnp.linalg.norm(axis, axis=-1, keepdims=True)
    theta = jnp.arctan2(s, jnp.sum(u * v, -1, keepdims=True))
    angle = (
        2.0 * theta if max_degrees is None else jnp.minimum(2.0 * theta, np.radians(max_degrees))
    )
    omega = angle * axis / jnp.where(s > 0, s, 1.0)
    return jaxcal.se3_inverse(jaxcal.make_pose(jaxcal.so3_exp(omega) @ R, t))


def corrupt_flip(B, chosen, max_degrees=None):
    B = np.array(B)
    rows = np.arange(B.shape[0])[:, None]
    B[rows, chosen] = np.asarray(flip_board(jnp.asarray(B[rows, chosen]), max_degrees))
    return B


def errors(T_est, T_true):
    """(rotation error (deg), translation error) per problem."""
    T_est, T_true = np.asarray(T_est), np.asarray(T_true)
    dR = np.swapaxes(T_est[..., :3, :3], -1, -2) @ T_true[..., :3, :3]
    cos = np.clip((np.trace(dR, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos)), np.linalg.norm(
        T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1
    )


def medians(X, Z, X_true, Z_true):
    (rx, tx), (rz, tz) = errors(X, X_true), errors(Z, Z_true)
    return np.array([np.median(rx), np.median(tx), np.median(rz), np.median(tz)])


def run(args):
    solve = jax.jit(
        lambda A, B: jaxcal.consensus(
            A,
            B,
            subsets=args.subsets,
            subset_size=args.subset_size,
            quantile=args.quantile,
            check=False,
        )
    )
    kron = jax.jit(lambda A, B, w: jaxcal.kronecker(A, B, weights=w, check=False))
    rows = []
    for n in args.n:
        prob = jaxcal.simulate_batch(jax.random.key(args.seed), args.trials, n, dtype=jnp.float64)
        ref = kron(prob.A, prob.B, jnp.ones((args.trials, n)))
        clean = medians(ref.X, ref.Z, prob.X, prob.Z)
        for kind in KINDS:
            for frac in FRACTIONS:
                if frac == 0.0 and kind != KINDS[0]:
                    continue
                m = int(round(frac * n))
                chosen = chosen_stations(jax.random.key(args.seed + 1 + m), args.trials, n, m)
                B = prob.B
                if m and kind == "pairing":
                    B = corrupt_pairing(prob.B, chosen)
                elif m:
                    B = corrupt_flip(prob.B, chosen, SMALL_FLIP if kind == "flip10" else None)
                t0 = time.perf_counter()
                res = jax.block_until_ready(solve(prob.A, jnp.asarray(B)))
                seconds = time.perf_counter() - t0
                ratio = medians(res.X, res.Z, prob.X, prob.Z) / clean
                corrupted = np.zeros((args.trials, n), bool)
                corrupted[np.arange(args.trials)[:, None], chosen] = True
                oracle = kron(prob.A, prob.B, jnp.asarray(~corrupted, jnp.float64))
                ratio = np.stack([ratio, medians(oracle.X, oracle.Z, prob.X, prob.Z) / clean])
                flagged = ~np.asarray(res.inliers)
                hit = np.sum(flagged & corrupted)
                recall = hit / corrupted.sum() if m else float("nan")
                precision = hit / flagged.sum() if m and flagged.sum() else float("nan")
                extra = ""
                if m == 0:
                    (dxr, dxt), (dzr, dzt) = errors(res.X, ref.X), errors(res.Z, ref.Z)
                    extra = (
                        f"dX {np.median(dxr):.3g} deg / {np.median(dxt):.3g} mm, "
                        f"dZ {np.median(dzr):.3g} deg / {np.median(dzt):.3g} mm; "
                        f"{flagged.sum()} of {flagged.size} flagged"
                    )
                rows.append(
                    (n, "none" if m == 0 else kind, m, clean, ratio, recall, precision, extra)
                )
                print(format_row(rows[-1]), f"({seconds:.1f} s)", flush=True)
    return rows


HEADER = (
    "|  n |    kind | outliers | clean R_X deg | clean t_X mm | clean R_Z deg | clean t_Z mm "
    "| R_X ratio (oracle) | t_X ratio (oracle) | R_Z ratio (oracle) | t_Z ratio (oracle) "
    "| recall | precision | note |"
)
RULE = "|" + "|".join("-" * (len(c) - 1) + ":" for c in HEADER.split("|")[1:-1]) + "|"


def format_row(row):
    n, kind, m, clean, ratio, recall, precision, extra = row
    cells = [f"{n:>2}", f"{kind:>7}", f"{m:>2}/{n} ({100 * m / n:.0f}%)"]
    cells += [f"{v:.3f}" for v in clean]
    cells += [f"{v:.2f} ({o:.2f})" for v, o in zip(*ratio, strict=True)]
    cells += [f"{recall:.3f}", f"{precision:.3f}", extra]
    return "| " + " | ".join(cells) + " |"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--n", type=int, nargs="+", default=[20, 30])
    ap.add_argument("--subsets", type=int, default=128)
    ap.add_argument("--subset-size", type=int, default=3)
    ap.add_argument("--quantile", type=float, default=0.4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--output", default=str(Path(__file__).parent / "results" / "consensus.md"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    print(HEADER)
    print(RULE)
    rows = run(args)
    total = time.perf_counter() - t0
    lines = [
        "## Consensus start: gross outliers (wrong pairings, planar board flips)",
        "",
        f"- command: `python benchmarks/bench_consensus.py --trials {args.trials} --n "
        f"{' '.join(map(str, args.n))} --subsets {args.subsets} --subset-size "
        f"{args.subset_size} --quantile {args.quantile}`",
        f"- machine: {platform.platform()}, python {platform.python_version()}, "
        f"jax {jax.__version__}; {total:.0f} s in all",
        "- problems: `simulate_batch` (paper's noise, mm, float64); ratios: median error of "
        "`consensus` on the corrupted data / median error of `kronecker` on the clean data "
        "(oracle: `kronecker` on the uncorrupted stations only, same ratio); "
        "recall, precision: of the outlier flags (`~inliers`), pooled over the problems",
        "",
        HEADER,
        RULE,
        *(format_row(r) for r in rows),
        "",
    ]
    if args.output:
        Path(args.output).write_text("\n".join(lines))
        print(f"written to {args.output}")


if __name__ == "__main__":
    main()
