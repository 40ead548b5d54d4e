"""Start agreement: does the default refinement reach one optimum from every start?

    python benchmarks/bench_start_agreement.py [--trials 1000] [--seed 0] [--output PATH]

Paper-protocol problems (:func:`jaxcal.simulate_batch`, the paper's noise on ``A`` and ``B``)
for ``n`` = 3 to 30. Each problem is refined with ``calibrate``'s default options (automatic
noise scales, the frame chosen, the trimmed loss with the consensus inliers where ``n >=
MIN_ROBUST_POSES``) by :func:`jaxcal.refine` from six starts: the four linear solutions
(dual quaternion, Kronecker, Zhuang, Shah), the consensus and the truth (the consensus and
its inliers of the problem padded as ``calibrate`` pads it: ``calibrate``'s). Two fits
*agree* when each of ``R_X``, ``t_X``, ``R_Z``, ``t_Z`` differs by less than ``TOLERANCE`` of its
one-sigma error (``calibrate``'s covariance). Printed per ``n``: the fraction of problems
where every start agrees with the start from the truth, the fraction where
``calibrate(A, B)`` (the library's answer) agrees with it, how often a start chose another
noise frame than the truth's, and the largest disagreement (in sigmas). On the same clean
problems, the default's cost against ``loss="squared"``: how many problems had a pose
dropped, and the ratio of the median and of the mean ``t_X`` error (default / squared).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from _tables import table_arguments, write_table  # noqa: E402
from jaxcal.refinement._noise import MIN_ROBUST_POSES  # noqa: E402

METHODS = ("dual_quaternion", "kronecker", "zhuang", "shah")
TOLERANCE = 0.01  # of a one-sigma error
NS = (3, 4, 5, 6, 8, 10, 15, 20, 30)


def _rotation_deg(Ra, Rb):
    c = (jnp.trace(jnp.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return jnp.degrees(jnp.arccos(jnp.clip(c, -1.0, 1.0)))


def _sigmas(fit, ref, cal):
    """The four differences of ``fit`` from ``ref`` over ``cal``'s one-sigma errors."""
    std = lambda v: np.maximum(np.linalg.norm(np.asarray(v), axis=-1), 1e-300)  # noqa: E731
    d = [
        np.asarray(_rotation_deg(fit.X[..., :3, :3], ref.X[..., :3, :3]))
        / std(cal.X_rotation_std_deg),
        np.linalg.norm(np.asarray(fit.X[..., :3, 3] - ref.X[..., :3, 3]), axis=-1)
        / std(cal.X_translation_std),
        np.asarray(_rotation_deg(fit.Z[..., :3, :3], ref.Z[..., :3, :3]))
        / std(cal.Z_rotation_std_deg),
        np.linalg.norm(np.asarray(fit.Z[..., :3, 3] - ref.Z[..., :3, 3]), axis=-1)
        / std(cal.Z_translation_std),
    ]
    return np.max(np.stack(d), axis=0)


def _padded_consensus(A, B):
    """:func:`jaxcal.consensus` of the problem as ``calibrate`` pads it (identity poses of
    weight 0 up to :func:`jaxcal.refinement.pose_bucket`; the subsets drawn depend on the
    padded size), cut back to ``n``: the start and inliers of ``calibrate``'s trimmed loss."""
    n = A.shape[-3]
    pad = jaxcal.refinement.pose_bucket(n) - n
    eye = jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), (*A.shape[:-3], pad, 4, 4))
    w = jnp.concatenate([jnp.ones(A.shape[:-2]), jnp.zeros(eye.shape[:-2])], axis=-1)
    cons = jaxcal.consensus(
        jnp.concatenate([A, eye], axis=-3), jnp.concatenate([B, eye], axis=-3), weights=w
    )
    return cons.X, cons.Z, cons.inliers[..., :n]


def measure(key, trials: int, n: int):
    p = jaxcal.simulate_batch(key, trials, n)
    A, B = p.A, p.B
    cal = jaxcal.calibrate(A, B, warn=False)
    squared = jaxcal.calibrate(A, B, loss="squared", warn=False)
    t_err = lambda c: np.linalg.norm(np.asarray(c.X[..., :3, 3] - p.X[..., :3, 3]), axis=-1)  # noqa: E731
    starts = {m: jaxcal.LINEAR_METHODS[m](A, B) for m in METHODS}
    if n >= MIN_ROBUST_POSES:
        X_c, Z_c, inliers = _padded_consensus(A, B)
        starts["consensus"] = (X_c, Z_c)
    else:
        inliers = jnp.ones(A.shape[:-2], bool)
    starts["truth"] = (p.X, p.Z)
    fits = {
        name: jaxcal.refine(A, B, X0, Z0, loss="trimmed", inliers=inliers, check=False)
        for name, (X0, Z0) in starts.items()
    }
    truth = fits["truth"]
    off = {name: _sigmas(f, truth, cal) for name, f in fits.items() if name != "truth"}
    frame = {name: np.asarray(f.noise_frame != truth.noise_frame) for name, f in fits.items()}
    worst = np.max(np.stack(list(off.values())), axis=0)
    return dict(
        all_agree=worst < TOLERANCE,
        cal_agrees=_sigmas(cal, truth, cal) < TOLERANCE,
        other_frame=np.any(np.stack(list(frame.values())), axis=0),
        worst=worst,
        per_start={name: v < TOLERANCE for name, v in off.items()},
        dropped=np.any(np.asarray(cal.weights) == 0, axis=-1),
        t_err=t_err(cal),
        t_err_squared=t_err(squared),
    )


HEADER = (
    "| n | trials | every start agrees | calibrate agrees | a start chose another frame "
    "| per start (dq / kron / zhuang / shah / consensus) | largest disagreement (sigma) "
    "| default dropped a pose | t_X error default / squared (median, mean) |\n"
    "|---|---|---|---|---|---|---|---|---|"
)


def row(n, r):
    trials = r["all_agree"].size
    per = " / ".join(
        f"{100 * r['per_start'][m].mean():.1f}" if m in r["per_start"] else "-"
        for m in (*METHODS, "consensus")
    )
    return (
        f"| {n} | {trials} | {100 * r['all_agree'].mean():.1f}% | "
        f"{100 * r['cal_agrees'].mean():.1f}% | {100 * r['other_frame'].mean():.1f}% | {per} | "
        f"{r['worst'].max():.3g} | {100 * r['dropped'].mean():.1f}% | "
        f"{np.median(r['t_err']) / np.median(r['t_err_squared']):.3f}, "
        f"{r['t_err'].mean() / r['t_err_squared'].mean():.3f} |"
    )


def main():
    args, ns = table_arguments(__doc__, "start_agreement.md", 1000, NS)
    lines = [
        "# Start agreement of the default refinement",
        "",
        f"`python benchmarks/bench_start_agreement.py --trials {args.trials} --seed {args.seed}"
        f" --ns {args.ns}`"
        f" (jax {jax.__version__}, {jax.devices()[0].platform}). A start agrees when "
        f"R_X, t_X, R_Z, t_Z are within {TOLERANCE} sigma of the fit from the truth.",
        "",
        HEADER,
    ]
    print("\n".join(lines))
    t0 = time.perf_counter()
    for i, n in enumerate(ns):
        r = measure(jax.random.fold_in(jax.random.key(args.seed), i), args.trials, n)
        lines.append(row(n, r))
        print(lines[-1], flush=True)
    write_table(lines, args.output, t0)


if __name__ == "__main__":
    main()
