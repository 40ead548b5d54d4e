"""``jaxcal simulate``: a small Monte Carlo study of the solvers on synthetic problems,
run by :func:`jaxcal.run_study` and printed as a table of median errors."""

from __future__ import annotations

import sys
from pathlib import Path

from ._messages import fail, one_line
from ._parser import EXIT_OK, EXIT_USAGE, SIMULATE_METHODS

__all__ = ["COLUMNS", "run", "simulate_table"]

#: Figure formats of ``--figure`` (matplotlib's common ones).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps")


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

#: The command's method names -> :func:`jaxcal.run_study`'s (``calibrate``: Kronecker, then
#: the Levenberg--Marquardt refinement).
STUDY_NAMES = {"calibrate": "refined"}
_MEDIANS = (
    ("rotation_X_deg", "median_rot_X_deg"),
    ("translation_X", "median_trans_X_mm"),
    ("rotation_Z_deg", "median_rot_Z_deg"),
    ("translation_Z", "median_trans_Z_mm"),
)


def simulate_table(
    conditions=("AB",),
    ns=(5, 10, 20),
    methods=SIMULATE_METHODS,
    trials: int = 100,
    seed: int = 0,
    rotation_noise: float = 0.5,
    translation_noise: float = 1.0,
    progress: bool = True,
) -> list[dict]:
    """The ``jaxcal simulate`` study, run by :func:`jaxcal.run_study` in float64: one row per
    (condition, n, method) with the median errors over the trials.

    **Arguments:**

    - ``conditions``: which poses get noise, of ``"A"``, ``"B"``, ``"AB"``.
    - ``ns``: numbers of pose pairs.
    - ``methods``: of :data:`SIMULATE_METHODS` (``"calibrate"``: Kronecker + refinement).
    - ``trials``: problems per cell; ``seed``: the random seed.
    - ``rotation_noise``: half-width of the uniform noise on each Z-Y-Z Euler angle, deg.
    - ``translation_noise``: half-width of the uniform noise on each coordinate, mm.
    - ``progress``: show :func:`jaxcal.run_study`'s progress bar.

    **Returns:** a list of rows ``{column: value}`` with the :data:`COLUMNS`; ``failures``
    counts the trials with a non-finite error, left out of the medians.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..geometry._host import float64
    from ..studies import NoiseModel, run_study

    with float64():
        noise = NoiseModel(
            kind="uniform_euler",
            rotation=jnp.asarray(rotation_noise, jnp.float64),
            translation=jnp.asarray(translation_noise, jnp.float64),
        )
        study = run_study(
            jax.random.key(seed),
            conditions=tuple(conditions),
            n_poses=tuple(int(n) for n in ns),
            methods=tuple(STUDY_NAMES.get(m, m) for m in methods),
            trials=int(trials),
            noise=noise,
            progress=progress,
        )
    rows: list[dict] = []
    for c, condition in enumerate(study.conditions):
        for j, n in enumerate(study.n_poses):
            for m, method in enumerate(methods):
                errors = {k: study[k][c, j, m] for k, _ in _MEDIANS}
                finite = np.all([np.isfinite(v) for v in errors.values()], axis=0)
                row = {"condition": condition, "n": int(n), "method": method}
                row["trials"] = int(study.trials)
                for k, column in _MEDIANS:
                    v = errors[k][finite]
                    row[column] = float(np.median(v)) if v.size else float("nan")
                row["failures"] = int(np.sum(~finite))
                rows.append(row)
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

    from ..io._write import atomic_write

    buf = stdio.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write(Path(path), buf.getvalue().encode("utf-8"))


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


def run(args) -> int:
    """Run ``jaxcal simulate`` with the parsed ``args``; return the exit code."""
    try:
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {args.trials}")
        if any(n < 3 for n in args.n):
            raise ValueError(f"every --n must be >= 3 pose pairs, got {args.n}")
        if args.rotation_noise < 0 or args.translation_noise < 0:
            raise ValueError("--rotation-noise and --translation-noise must be >= 0")
        if args.output and Path(args.output).suffix.lower() not in (".csv", ".tsv", ".txt"):
            raise ValueError(f"--output writes CSV: use a .csv name, got {args.output!r}")
        if args.figure and Path(args.figure).suffix.lower() not in FIGURE_SUFFIXES:
            raise ValueError(
                f"--figure: use a name ending in {', '.join(FIGURE_SUFFIXES)}, got {args.figure!r}"
            )
        for f in (args.output, args.figure):
            if f and not Path(f).resolve().parent.is_dir():
                flag = "--output" if f == args.output else "--figure"
                raise ValueError(f"{flag}: the folder of {f!r} does not exist")
    except ValueError as e:
        return fail("simulate", one_line(e), EXIT_USAGE)
    rows = simulate_table(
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
        try:
            _write_csv(args.output, rows)
        except OSError as e:
            return fail("simulate", f"--output: cannot write {args.output!r}: {one_line(e)}")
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
            try:
                _write_figure(args.figure, rows)
            except (OSError, ValueError) as e:
                return fail("simulate", f"--figure: cannot write {args.figure!r}: {one_line(e)}")
            print(f"wrote {args.figure}")
    return EXIT_OK
