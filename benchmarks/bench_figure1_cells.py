"""Figure 1 cell by cell: the default refinement against the LM on the paper's E.

    python benchmarks/bench_figure1_cells.py [--trials 1000] [--seed 0] [--output PATH]

The paper's Monte Carlo protocol (:func:`jaxcal.simulate_batch`, the paper's noise on ``A``,
on ``B`` or on both) at the Figure-1 pose counts. Every problem is solved by ``calibrate``
three ways: its defaults (trimmed loss, noise scales estimated, frame chosen), the squared
loss (``run_study``'s ``"refined"``) and ``weighting="paper"`` (the LM on the paper's
``E = sum_i ||A_i X - Z B_i||_F^2``, ``run_study``'s ``"refined_paper"``). Printed per
condition and ``n``: the medians over the trials (Figure 1's statistic) of ``sigma_1 =
||X_est - X||_F`` and ``sigma_2 = ||Z_est - Z||_F`` for each, and the ratios default /
paper E. A cell is *worse* where the default's median exceeds paper E's; the summary counts
them, and those where it exceeds it by more than 5%.
"""

import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from _tables import table_arguments, write_table  # noqa: E402

NS = (3, 5, 10, 15, 20, 25, 30)
CONDITIONS = ("A", "B", "AB")
OPTIONS = {
    "default": dict(),
    "squared": dict(loss="squared"),
    "paper E": dict(weighting="paper"),
}
CHUNK = 250


def _sigmas(cal, truth):
    """``(sigma_1, sigma_2)``: Frobenius errors of the 4 x 4 ``X`` and ``Z``."""
    s1 = np.linalg.norm(np.asarray(cal.X - truth.X), axis=(-2, -1))
    s2 = np.linalg.norm(np.asarray(cal.Z - truth.Z), axis=(-2, -1))
    return s1, s2


def measure(key, trials: int, n: int, condition: str):
    """Per option, the medians of sigma_1 and sigma_2 over ``trials`` problems."""
    out = {name: ([], []) for name in OPTIONS}
    for start in range(0, trials, CHUNK):
        size = min(CHUNK, trials - start)
        p = jaxcal.simulate_batch(jax.random.fold_in(key, start), size, n, condition=condition)
        for name, kw in OPTIONS.items():
            s1, s2 = _sigmas(jaxcal.calibrate(p.A, p.B, check=False, warn=False, **kw), p)
            out[name][0].append(s1)
            out[name][1].append(s2)
    medians = lambda vals: tuple(float(np.median(np.concatenate(v))) for v in vals)  # noqa: E731
    return {name: medians(vals) for name, vals in out.items()}


HEADER = (
    "| noise on | n | sigma_1: default / squared / paper E | sigma_2: default / squared / paper E "
    "| default / paper E: sigma_1, sigma_2 |\n|---|---|---|---|---|"
)


def main():
    args, ns = table_arguments(__doc__, "figure1_cells.md", 1000, NS)
    lines = [
        "# Figure 1 cell by cell: the default against the LM on the paper's E",
        "",
        f"`python benchmarks/bench_figure1_cells.py --trials {args.trials} --seed {args.seed}"
        f" --ns {args.ns}` (jax {jax.__version__}, {jax.devices()[0].platform}). Medians over "
        "the trials of sigma_1 = ||X_est - X||_F and sigma_2 = ||Z_est - Z||_F (mm-scale "
        "translations: the paper's protocol).",
        "",
        HEADER,
    ]
    print("\n".join(lines), flush=True)
    t0 = time.perf_counter()
    worse, clearly = [], []
    key = jax.random.key(args.seed)
    for c, condition in enumerate(CONDITIONS):
        for n in ns:
            cell_key = jax.random.fold_in(jax.random.fold_in(key, c), n)
            m = measure(cell_key, args.trials, n, condition)
            ratios = [m["default"][k] / m["paper E"][k] for k in (0, 1)]
            for k, r in enumerate(ratios):
                cell = f"{condition}, n = {n}, sigma_{k + 1} ({r:.3f})"
                if r > 1.0:
                    worse.append(cell)
                if r > 1.05:
                    clearly.append(cell)
            s1, s2 = (" / ".join(f"{m[o][k]:.4g}" for o in OPTIONS) for k in (0, 1))
            lines.append(f"| {condition} | {n} | {s1} | {s2} | {ratios[0]:.3f}, {ratios[1]:.3f} |")
            print(lines[-1], flush=True)
    cells = 2 * len(CONDITIONS) * len(ns)
    lines += [
        "",
        f"Cells where the default's median is above paper E's: {len(worse)} of {cells}"
        + (f" ({'; '.join(worse)})" if worse else "")
        + ".",
        f"Above by more than 5%: {len(clearly)} of {cells}"
        + (f" ({'; '.join(clearly)})" if clearly else "")
        + ".",
    ]
    print("\n".join(lines[-3:]))
    write_table(lines, args.output, t0)


if __name__ == "__main__":
    main()
