"""Refinement: accuracy against the linear methods and speed against SciPy (printed tables).

    python benchmarks/bench_refine.py [--trials 1000] [--n 5 10 20 50] [--speed-batch 1000]

Accuracy: medians over trials of the paper's setting (uniform noise on Z-Y-Z Euler angles
+-0.5 deg and positions +-1 mm, noise on A and B), for each linear method and for
``refine(weighting="paper")`` from Kronecker (the paper's unweighted E) and for
``calibrate`` (Kronecker + LM, auto weighting): rotation error of X (deg) and translation
error of X and Z (mm). Convergence: the fraction of problems on which the paper's ``E``
refined from each linear start reaches the minimum refined from the truth (1e-9 relative),
and the fraction on which it ends in a lower minimum than the truth's (a better fit, counted
apart).
Speed: ``refine(weighting="paper")`` of a batch under jit+vmap, jit+lax.map and jit (on CPU
refine solves a batch one problem at a time itself) against
``scipy.optimize.least_squares(method="lm")`` problem by problem, given both the 12n
residuals of ``A_i X - Z B_i`` and the 25-residual form jaxcal solves (same ``E``). With
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (one CPU "device" per core) the batch
is also split over the devices, one piece each, run concurrently (lax.map inside: the
vmapped LM hung when two such devices ran it at once). Then plain calls outside ``jit``
(first and later calls) and the compile time of each jitted entry point.
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from jaxcal.linear._jit_options import FAST_COMPILE  # noqa: E402


def _err(T, T0):
    T, T0 = np.asarray(T), np.asarray(T0)
    dR = np.linalg.norm(T[..., :3, :3] - T0[..., :3, :3], axis=(-2, -1))
    ang = np.degrees(2 * np.arcsin(np.clip(dR / (2 * np.sqrt(2)), 0, 1)))
    return ang, np.linalg.norm(T[..., :3, 3] - T0[..., :3, 3], axis=-1)


def accuracy(trials, ns):
    print(f"\nMedian errors over {trials} trials, paper's noise on A and B")
    print(
        f"{'n':>3} {'method':>16} {'R_X deg':>9} {'t_X mm':>8} {'t_Z mm':>8} {'E reached':>10}"
        f" {'E lower':>8}"
    )
    cal_fn = jax.jit(lambda A, B: jaxcal.calibrate(A, B, check=False, warn=False))
    ref_fn = jax.jit(lambda A, B, X, Z: jaxcal.refine(A, B, X, Z, weighting="paper", check=False))
    for n in ns:
        p = jaxcal.simulate_batch(jax.random.key(n), trials, n)
        E_truth = np.asarray(ref_fn(p.A, p.B, p.X, p.Z).E)
        for m, f in jaxcal.LINEAR_METHODS.items():
            X, Z = f(p.A, p.B, check=False)
            E = np.asarray(ref_fn(p.A, p.B, X, Z).E)
            reached = np.mean(np.abs(E / E_truth - 1) < 1e-9)
            lower = np.mean(E < E_truth * (1 - 1e-9))  # a lower minimum than the truth's
            rx, tx = _err(X, p.X)
            _, tz = _err(Z, p.Z)
            print(
                f"{n:>3} {m:>16} {np.median(rx):>9.4f} {np.median(tx):>8.3f}"
                f" {np.median(tz):>8.3f} {reached:>10.4f} {lower:>8.4f}"
            )
        X0, Z0 = jaxcal.kronecker(p.A, p.B, check=False)
        refined = {"refine (paper E)": ref_fn(p.A, p.B, X0, Z0), "calibrate": cal_fn(p.A, p.B)}
        for name, c in refined.items():
            rx, tx = _err(c.X, p.X)
            _, tz = _err(c.Z, p.Z)
            print(
                f"{n:>3} {name:>16} {np.median(rx):>9.4f} {np.median(tx):>8.3f}"
                f" {np.median(tz):>8.3f} {'':>10}"
            )


def _se3_exp_np(xi):
    """NumPy SE(3) exp of (rho, omega): SciPy's residual must not call into JAX."""
    rho, w = xi[:3], xi[3:]
    th = np.sqrt(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        a, b, c = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * K + b * K @ K
    T[:3, 3] = (np.eye(3) + b * K + c * K @ K) @ rho
    return T


def _increment(y, X0, Z0):
    """``X = X0 exp(y[:6])``, ``Z = Z0 exp(y[6:])`` (as jaxcal's refinement)."""
    return X0 @ _se3_exp_np(y[:6]), Z0 @ _se3_exp_np(y[6:])


def _residual_full(y, A, B, X0, Z0):
    """The 12 n entries of the top of ``A_i X - Z B_i``."""
    X, Z = _increment(y, X0, Z0)
    return (A @ X - Z @ B)[:, :3, :].ravel()


def _residual_25(y, R, X0, Z0):
    """``R [x; z; 1]``: the 25 residuals whose squares sum to the same E (as jaxcal's)."""
    X, Z = _increment(y, X0, Z0)
    return R @ np.concatenate([X[:3].ravel(), Z[:3].ravel(), [1.0]])


def _system_25(A, B):
    """NumPy twin of ``jaxcal.refinement._refine.paper_system`` (unit weights): SciPy must not call JAX."""
    n = len(A)
    MX = np.einsum("nrk,cd->nrckd", A[:, :3, :3], np.eye(4)).reshape(n, 12, 12)
    MZ = np.einsum("rs,nkc->nrcsk", np.eye(3), B).reshape(n, 12, 12)
    const = np.zeros((n, 3, 4))
    const[:, :, 3] = A[:, :3, 3]
    M = np.concatenate([MX, -MZ, const.reshape(n, 12, 1)], axis=-1).reshape(12 * n, 25)
    return np.linalg.qr(M, mode="r")


def _dispatch(f, devices):
    """Run ``f`` on equal pieces of the batch, one per device, asynchronously; gather."""

    def run(*arrays):
        pieces = [np.array_split(np.asarray(a), len(devices)) for a in arrays]
        outs = [f(*(jax.device_put(p[k], d) for p in pieces)) for k, d in enumerate(devices)]
        jax.block_until_ready(outs)
        return jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(v) for v in x]), *outs)

    return run


def speed(batch, n):
    from scipy.optimize import least_squares

    p = jaxcal.simulate_batch(jax.random.key(99), batch, n)
    X0, Z0 = jaxcal.kronecker(p.A, p.B)

    def one(A, B, X, Z):
        return jaxcal.refine(A, B, X, Z, weighting="paper", check=False)

    mapped = jax.jit(lambda *a: jax.lax.map(lambda x: one(*x), a))
    # refine on a batch inside jit runs on CPU one problem at a time (its own lax.map), the
    # explicit vmap as one vmapped program.
    modes = {
        "jit+vmap": jax.jit(jax.vmap(one)),
        "jit+lax.map": mapped,
        "jit on the batch": jax.jit(one),
    }
    devices = jax.local_devices()
    if len(devices) > 1:
        # lax.map only: the vmapped LM, launched on two fake CPU devices at once, hung on
        # its second call here (every thread idle), as reported for this XLA:CPU.
        modes[f"jit+lax.map on {len(devices)} devices"] = _dispatch(mapped, devices)
    timings = {}
    for mode, f in modes.items():
        t = time.perf_counter()
        jax.block_until_ready(f(p.A, p.B, X0, Z0).X)
        compile_s = time.perf_counter() - t
        best = np.inf
        for _ in range(3):  # best of three: this machine's timings vary by ~15%
            t = time.perf_counter()
            out = f(p.A, p.B, X0, Z0)
            jax.block_until_ready(out.X)
            best = min(best, time.perf_counter() - t)
        timings[mode] = (best / batch, compile_s, np.asarray(out.E))

    A, B, X0n, Z0n = (np.asarray(v) for v in (p.A, p.B, X0, Z0))
    m = min(batch, 200)
    scipy = {}
    for label, make_args, fn in (
        ("12n residuals of A_i X - Z B_i", lambda k: (A[k], B[k]), _residual_full),
        (
            "25 residuals (QR of the 12n x 25 system)",
            lambda k: (_system_25(A[k], B[k]),),
            _residual_25,
        ),
    ):
        E_scipy = np.empty(m)
        t = time.perf_counter()
        for k in range(m):
            args = (*make_args(k), X0n[k], Z0n[k])
            sol = least_squares(fn, np.zeros(12), method="lm", args=args)
            E_scipy[k] = 2 * sol.cost
        scipy[label] = ((time.perf_counter() - t) / m, E_scipy)
    print(f"\nRefinement speed, n = {n}, weighting='paper' (both minimise the paper's E)")
    backend = jax.default_backend()
    print(f"  jaxcal solves the 25-residual form; devices here: {len(devices)} ({backend})")
    for label, (scipy_s, E_scipy) in scipy.items():
        agree = np.mean(np.abs(timings["jit+vmap"][2][:m] / E_scipy - 1) < 1e-6)
        print(
            f"  scipy least_squares(method='lm'), NumPy, {label}, one by one ({m} problems):"
            f" {scipy_s * 1e3:.2f} ms/problem; same E as jaxcal (1e-6 relative) on {agree:.1%}"
        )
    scipy_best = min(v[0] for v in scipy.values())
    for mode, (jax_s, compile_s, _) in timings.items():
        print(
            f"  jaxcal refine, {mode}, batch {batch}: {jax_s * 1e3:.3f} ms/problem "
            f"(compile {compile_s:.1f} s); faster scipy / jaxcal = {scipy_best / jax_s:.1f}x"
        )


def call_times(n=20):
    """Wall time of plain calls outside ``jit`` (validation, then the solver's own cached
    jitted program): the first call compiles it, later ones (also on new data of the same
    shape) reuse it."""
    print(f"\nCalls outside jit, one problem, n = {n} (first call compiles)")
    problems = [jaxcal.simulate_problem(jax.random.key(k), n) for k in (11, 12)]
    entry = {
        "kronecker": jaxcal.kronecker,
        "dual_quaternion": jaxcal.dual_quaternion,
        "calibrate (default)": lambda A, B: jaxcal.calibrate(A, B, warn=False),
    }
    print(f"  {'function':<22}{'first s':>9}{'again ms':>10}{'new data ms':>13}")
    for name, f in entry.items():
        times = []
        for p in (problems[0], problems[0], problems[1]):
            t = time.perf_counter()
            jax.block_until_ready(f(p.A, p.B))
            times.append(time.perf_counter() - t)
        print(f"  {name:<22}{times[0]:>9.2f}{1e3 * times[1]:>10.1f}{1e3 * times[2]:>13.1f}")


def compile_times(n=20):
    """Cold compile time of each jitted entry point on one problem, with XLA's default
    options and with those jaxcal's plain calls use for one problem on CPU
    (``jaxcal.linear._jit_options.FAST_COMPILE``), then ``calibrate`` again from JAX's persistent
    compilation cache (a fresh process that finds it warm)."""
    import tempfile

    p = jaxcal.simulate_problem(jax.random.key(5), n)
    entry = dict(jaxcal.LINEAR_METHODS)
    X0, Z0 = jaxcal.kronecker(p.A, p.B)
    entry["refine (paper)"] = lambda A, B: jaxcal.refine(A, B, X0, Z0, weighting="paper")
    entry["refine (auto, one frame)"] = lambda A, B: jaxcal.refine(
        A, B, X0, Z0, noise_frame="X.source"
    )
    entry["calibrate (default)"] = lambda A, B: jaxcal.calibrate(A, B, warn=False)
    print(f"\nCompile time, one problem, n = {n} (jax.jit(f).lower(A, B).compile(options)):")
    print("XLA's default options (inside your jit) / the options of jaxcal's plain calls")
    fast = dict(FAST_COMPILE) if jax.default_backend() == "cpu" else None
    for name, f in entry.items():
        times = []
        for options in (None, fast):
            jax.clear_caches()  # cold: the inner jits' traces too (a user's first call)
            t = time.perf_counter()
            jax.jit(lambda A, B, f=f: f(A, B)).lower(p.A, p.B).compile(options)
            times.append(time.perf_counter() - t)
        print(f"  {name:<26} {times[0]:6.2f} s {times[1]:6.2f} s")
    # Last in the run: JAX initialises the cache once per process and keeps the folder.
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxcal-bench-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    fn = entry["calibrate (default)"]
    for label in ("cold, writing the cache", "warm persistent cache"):
        jax.clear_caches()
        t = time.perf_counter()
        jax.jit(lambda A, B: fn(A, B)).lower(p.A, p.B).compile()
        print(f"  calibrate (default), {label}: {time.perf_counter() - t:6.2f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--n", type=int, nargs="+", default=[3, 5, 10, 20, 50])
    ap.add_argument("--speed-batch", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="100 trials, n = 10, batch 100")
    a = ap.parse_args()
    if a.quick:
        a.trials, a.n, a.speed_batch = 100, [10], 100
    print(f"jax {jax.__version__}, backend {jax.default_backend()}")
    speed(a.speed_batch, 20)
    accuracy(a.trials, a.n)
    call_times()
    compile_times()


if __name__ == "__main__":
    main()
