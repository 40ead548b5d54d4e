"""Monte Carlo study benchmarks (jaxcal.run_study).

Sections (``--sections``, comma-separated; default all):

* ``figure1``: the whole Figure 1 study (3 conditions x n x all methods x trials) with
  its wall time split into compile, solve and simulate; with ``--quick`` (or a reduced
  ``--trials`` / ``--n-poses``) it also extrapolates to the full size
  (n = 3..30, 1000 trials) from the measured per-(n, method) compile times and
  per-problem solve times.
* ``modes``: vmap vs lax.map (groups of 1, 8, 32) for the refinement.
* ``scaling``: run time and XLA memory (``Compiled.memory_analysis``) against the batch
  size and n, for two linear solvers and the refinement.
* ``precision``: float32 vs float64 on the same simulated problems (paper's noise), per
  method: the ratio of the median errors.

Everything runs in float64 (x64 enabled) on the default devices unless stated. Sizes:
``--quick`` shrinks every section to a few minutes on a small CPU. Compile settings are this
script's choice, passed to :func:`jaxcal.run_study` as opt-ins: ``--options default``
(XLA's defaults) or ``--options tuned`` (:data:`TUNED`: per-program XLA:CPU options, and
one-kernel LM loops with the refinements solved one problem at a time:
:data:`TUNED_MAP_MODE`), and
``--compile-threads`` (default 2). The printed tables are also written to
``benchmarks/results/montecarlo.md`` (``--out``). Examples::

    python benchmarks/bench_montecarlo.py --quick
    python benchmarks/bench_montecarlo.py --sections figure1 --trials 1000
    python benchmarks/bench_montecarlo.py --sections figure1 --trials 1000 --options tuned
    python benchmarks/bench_montecarlo.py --sections modes --n-poses 5,30 --trials 300
"""

import argparse
import contextlib
import datetime
import io
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxcal import enable_loop_kernels  # noqa: E402
from jaxcal.studies import (  # noqa: E402
    STUDY_METHODS,
    run_study,
    study_function,
    study_problems,
)

FULL_N = tuple(range(3, 31))
FULL_TRIALS = 1000
CONDITIONS = ("A", "B", "AB")
REFINED = ("refined", "refined_paper")
RESULTS = Path(__file__).resolve().parent / "results" / "montecarlo.md"

#: XLA:CPU options per program for ``--options tuned``: the older fusion code generator for
#: every program, optimisation level 1 for the cheap-to-run linear solvers, level 0 for the
#: simulation (its compile dominates its run).
_OLD_FUSION = {"xla_cpu_use_fusion_emitters": False}
TUNED = {
    **{m: {**_OLD_FUSION, "xla_backend_optimization_level": 1}
       for m in ("dual_quaternion", "kronecker", "zhuang")},
    **{m: dict(_OLD_FUSION) for m in ("shah", "refined", "refined_paper")},
    "simulate": {**_OLD_FUSION, "xla_backend_optimization_level": 0},
}  # fmt: skip
#: ``--options tuned`` also opts this process in to one-kernel LM loops
#: (:func:`jaxcal.enable_loop_kernels`, before its first computation) and then solves the
#: refinements one problem at a time, which those loops make the faster mode.
TUNED_MAP_MODE = {"refined": "map", "refined_paper": "map"}
#: The settings of this run (set by :func:`main`): keywords for ``run_study``.
SETTINGS: dict = {"method_compiler_options": None, "compile_threads": 2, "map_mode": "auto"}


def _table(headers, rows, fmts=None):
    fmts = fmts or ["{}"] * len(headers)
    cells = [[f.format(v) for f, v in zip(fmts, row, strict=True)] for row in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))
    print(line)
    print("-" * len(line))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths, strict=True)))
    print()


def _timed_compile(fn, args, method):
    options = (SETTINGS["method_compiler_options"] or {}).get(method)
    t0 = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile(options)
    return exe, time.perf_counter() - t0


def _time_run(exe, args, repeat=2):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(exe(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _problems(n, trials, key=0):
    """``(A, B, X, Z, w)`` of all conditions, flattened, with all pose weights 1."""
    A, B, X, Z = study_problems(jax.random.key(key), n, trials=trials, conditions=CONDITIONS)
    A, B, X, Z = [x.reshape(-1, *x.shape[2:]) for x in (A, B, X, Z)]
    return [A, B, X, Z, jnp.ones(A.shape[:2], A.dtype)]


# ----------------------------------------------------------------------------- figure 1


def bench_figure1(n_poses, trials, methods, pad=True):
    print(
        f"== Figure 1 study: {len(CONDITIONS)} conditions x {len(n_poses)} n "
        f"({n_poses[0]}..{n_poses[-1]}) x {len(methods)} methods x {trials} trials, "
        + ("padded to n = max (one program per method)" if pad else "one program per (n, method)")
    )
    result = run_study(
        jax.random.key(2010),
        n_poses=n_poses,
        trials=trials,
        methods=methods,
        progress=False,
        pad_poses=pad,
        **SETTINGS,
    )
    timings = result.info["timings"]
    compile_s = timings["compile_wall"]  # tracing + waiting (compiles overlap the rest)
    run_s = sum(timings["run"].values())
    sim_s = sum(timings["simulate"].values())
    print(
        f"wall {result.seconds:.1f} s = compile {compile_s:.1f} s + solve {run_s:.1f} s "
        f"+ simulate (compile + run) {sim_s:.1f} s + overhead "
        f"{result.seconds - compile_s - run_s - sim_s:.1f} s"
    )
    problems = len(CONDITIONS) * trials
    rows = []
    per_problem = {}
    per_compile = {}
    for m in methods:
        c = [timings["compile"].get(f"n={n}/{m}", 0.0) for n in n_poses]
        r = [timings["run"][f"n={n}/{m}"] for n in n_poses]
        per_problem[m] = np.asarray(r) / problems
        per_compile[m] = float(np.mean(c))
        rows.append(
            (m, result.info["map_mode"][m], sum(c), np.mean(c), sum(r),
             1e3 * per_problem[m][0], 1e3 * per_problem[m][-1])
        )  # fmt: skip
    _table(
        ["method", "mode", "compile s", "per n", "solve s",
         f"ms/problem n={n_poses[0]}", f"ms/problem n={n_poses[-1]}"],
        rows,
        ["{}", "{}", "{:.1f}", "{:.1f}", "{:.2f}", "{:.3f}", "{:.3f}"],
    )  # fmt: skip
    full = (tuple(n_poses) == FULL_N) and trials >= FULL_TRIALS
    if not full:
        sim_per_n = sim_s / len(n_poses)
        if pad:  # one compile per method; every n costs what n_max costs (~linear in n)
            est_compile = compile_s
            grow = FULL_N[-1] / n_poses[-1]
            est_run = sum(
                grow * float(np.mean(per_problem[m])) * len(FULL_N) * len(CONDITIONS) * FULL_TRIALS
                for m in methods
            )
            # sim_s is mostly the simulation's compile at small trial counts: not scaled.
            est_compile += sim_s
            what = "compile (incl. simulation, not scaled by trials)", "solve"
        else:
            est_compile = sum(per_compile[m] for m in methods) * len(FULL_N)
            est_compile += sim_per_n * len(FULL_N)
            est_run = 0.0
            for m in methods:
                t = np.interp(FULL_N, n_poses, per_problem[m]) if len(n_poses) > 1 else (
                    np.full(len(FULL_N), per_problem[m][0])
                )  # fmt: skip
                est_run += float(np.sum(t)) * len(CONDITIONS) * FULL_TRIALS
            what = "compile (incl. simulation)", "solve"
        print(
            f"EXTRAPOLATED (not measured) full study, n = 3..30 x {FULL_TRIALS} trials: "
            f"{what[0]} ~{est_compile / 60:.1f} min, {what[1]} ~{est_run / 60:.1f} "
            f"min, total ~{(est_compile + est_run) / 60:.1f} min"
        )
        print()
    return result


# ----------------------------------------------------------------------------- modes


def bench_modes(n_poses, trials, groups=(1, 8, 32)):
    print(
        f"== vmap vs lax.map for the refinements ({len(CONDITIONS)} x {trials} problems per n, "
        "best of 3 runs)"
    )
    rows = []
    for method in REFINED:
        for n in n_poses:
            args = _problems(n, trials)
            L = args[0].shape[0]
            base = None
            for mode, b in [("vmap", None), *(("map", g) for g in groups)]:
                if mode == "map" and L % b:
                    continue
                fn = study_function(method, mode, b or 1)
                exe, compile_s = _timed_compile(fn, args, method)
                run_s = _time_run(exe, args, repeat=3)
                base = run_s if base is None else base
                label = "vmap" if mode == "vmap" else f"map, groups of {b}"
                rows.append((method, n, label, compile_s, run_s, 1e3 * run_s / L, base / run_s))
    _table(
        ["method", "n", "mode", "compile s", "run s", "ms/problem", "speed-up vs vmap"],
        rows,
        ["{}", "{}", "{}", "{:.1f}", "{:.2f}", "{:.2f}", "{:.2f}x"],
    )


# ----------------------------------------------------------------------------- scaling


def _memory(exe):
    try:
        m = exe.memory_analysis()
        return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20
    except Exception:  # pragma: no cover - backend without memory analysis
        return float("nan")


def bench_scaling(batches, ns, refined_batches, n_fixed=10, L_fixed=384):
    print("== time and memory against batch size L (problems) and n")
    rows = []
    for method in ("kronecker", "dual_quaternion"):
        cases = [(n_fixed, L) for L in batches] + [(n, L_fixed) for n in ns if n != n_fixed]
        for n, L in cases:
            args = _problems(n, L // len(CONDITIONS))
            exe, compile_s = _timed_compile(study_function(method, "vmap"), args, method)
            run_s = _time_run(exe, args, repeat=5)
            rows.append((method, "vmap", n, L, compile_s, 1e3 * run_s, 1e6 * run_s / L / n,
                         _memory(exe)))  # fmt: skip
    for L in refined_batches:
        args = _problems(n_fixed, L // len(CONDITIONS))
        exe, compile_s = _timed_compile(study_function("refined", "map", 8), args, "refined")
        run_s = _time_run(exe, args, repeat=1)
        rows.append(("refined", "map/8", n_fixed, L, compile_s, 1e3 * run_s,
                     1e6 * run_s / L / n_fixed, _memory(exe)))  # fmt: skip
    _table(
        ["method", "mode", "n", "L", "compile s", "run ms", "us/(problem*pose)", "XLA MiB"],
        rows,
        ["{}", "{}", "{}", "{}", "{:.1f}", "{:.2f}", "{:.3f}", "{:.2f}"],
    )


# ----------------------------------------------------------------------------- precision


def bench_precision(n_poses, trials, methods):
    print(f"== float32 vs float64 on the same problems ({trials} trials x 3 conditions per n)")
    kw = dict(n_poses=n_poses, trials=trials, progress=False, **SETTINGS)
    f64 = run_study(jax.random.key(7), methods=methods, **kw)
    rows = []
    for m, method in enumerate(methods):
        try:  # one method at a time: a float32 failure of one must not hide the others
            f32 = run_study(jax.random.key(7), methods=(method,), solve_dtype=jnp.float32, **kw)
        except Exception as err:  # noqa: BLE001 - reported in the table
            print(
                f"{method}: float32 FAILED: {type(err).__name__}: {str(err).splitlines()[0][:200]}"
            )
            continue
        for metric in ("sigma_sum", "rotation_X_deg"):
            a, b = f64[metric][:, :, m], f32[metric][:, :, 0]
            ok = np.isfinite(b)
            rows.append(
                (method, metric, float(np.median(a)), float(np.median(b[ok])),
                 float(np.median(b[ok]) / np.median(a)), float(np.median(b[ok] / a[ok])),
                 float(1.0 - ok.mean()))
            )  # fmt: skip
    _table(
        ["method", "metric", "median f64", "median f32", "ratio of medians",
         "median ratio", "f32 non-finite"],
        rows,
        ["{}", "{}", "{:.4g}", "{:.4g}", "{:.4f}", "{:.4f}", "{:.3f}"],
    )  # fmt: skip


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes (a few minutes per section)")
    p.add_argument("--trials", type=int, default=None, help="trials per (condition, n)")
    p.add_argument("--n-poses", type=str, default=None, help="comma-separated n (figure1, modes)")
    p.add_argument(
        "--sections", type=str, default="figure1,modes,scaling,precision", help="what to run"
    )
    p.add_argument("--methods", type=str, default=",".join(STUDY_METHODS))
    p.add_argument(
        "--no-pad",
        action="store_true",
        help="figure1: one program per (n, method) instead of padding every n to the largest",
    )
    p.add_argument(
        "--options",
        choices=("default", "tuned"),
        default="default",
        help="XLA compile options: XLA's defaults, or TUNED (per-program XLA:CPU options)",
    )
    p.add_argument("--compile-threads", type=int, default=2, help="run_study(compile_threads=)")
    p.add_argument("--out", type=Path, default=RESULTS, help="markdown file for the tables")
    args = p.parse_args(argv)
    SETTINGS["method_compiler_options"] = TUNED if args.options == "tuned" else None
    if args.options == "tuned":
        enable_loop_kernels()
        SETTINGS["map_mode"] = TUNED_MAP_MODE
    SETTINGS["compile_threads"] = args.compile_threads
    buffer = io.StringIO()
    with contextlib.redirect_stdout(_Tee(sys.stdout, buffer)):
        _run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/bench_montecarlo.py " + " ".join(argv or sys.argv[1:])
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    args.out.write_text(
        f"# Monte Carlo study benchmark\n\n`{command.strip()}` ({stamp})\n\n"
        f"```\n{buffer.getvalue().rstrip()}\n```\n"
    )
    print(f"tables written to {args.out}")


class _Tee(io.TextIOBase):
    """Writes to several streams (the terminal and the report)."""

    def __init__(self, *streams):
        self.streams = streams

    def write(self, text):
        for stream in self.streams:
            stream.write(text)
        return len(text)

    def flush(self):
        for stream in self.streams:
            stream.flush()


def _run(args):
    methods = tuple(args.methods.split(","))
    n_arg = tuple(int(v) for v in args.n_poses.split(",")) if args.n_poses else None
    sections = args.sections.split(",")
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64")
    print(f"compile options: {args.options}, compile threads: {args.compile_threads}")
    print(f"XLA_FLAGS: {os.environ.get('XLA_FLAGS', '') or '(none)'}")
    print()
    if "figure1" in sections:
        n = n_arg or ((5, 10, 30) if args.quick else FULL_N)
        bench_figure1(
            n, args.trials or (20 if args.quick else FULL_TRIALS), methods, pad=not args.no_pad
        )
    if "modes" in sections:
        bench_modes(
            n_arg or ((10,) if args.quick else (5, 30)), args.trials or (32 if args.quick else 200)
        )
    if "scaling" in sections:
        if args.quick:
            bench_scaling((96, 384, 1536), (5, 10, 20, 30), (48, 96))
        else:
            bench_scaling((96, 384, 1536, 6144), (3, 5, 10, 20, 30), (48, 96, 192, 384))
    if "precision" in sections:
        n = n_arg or ((10,) if args.quick else (5, 10, 30))
        bench_precision(n, args.trials or (32 if args.quick else 300), methods)


if __name__ == "__main__":
    main()
