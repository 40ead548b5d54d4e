"""Refinement and batched ``calibrate``: speed against SciPy and a baseline commit, accuracy.

    python benchmarks/bench_refine.py [--baseline 5dcc38c] [--speed-batch 1000]
        [--calibrate-batch 1000] [--calibrate-n 20 30] [--trials 1000] [--n 3 5 10 20 50]

Every jaxcal measurement runs in a fresh process per tree (``_baseline.py``) on the same
simulated float64 problems (the paper's noise on A and B).

Speed (n = 20): ``refine(weighting="paper")`` from the Kronecker solution, per problem, warm
(best of 3), under ``jit(vmap)``, ``jit(lax.map)`` and ``jit`` on the batch, against
``scipy.optimize.least_squares(method="lm")`` problem by problem (NumPy residuals: the 12n
entries of ``A_i X - Z B_i`` and the 25-residual form jaxcal solves, same ``E``).
Batched ``calibrate`` (default options) per problem, warm: a plain call on the batch and
``jit(vmap(calibrate))``; the issue's target: lose no more than 20% against the baseline.
Accuracy: medians over trials for each linear method, ``refine(weighting="paper")`` from
Kronecker and ``calibrate``: rotation error of X (deg), translation errors of X and Z (mm).
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import _baseline as bl

NO_REGRESSION = 1.2  # current / baseline time


def _err(T, T0):
    T, T0 = np.asarray(T), np.asarray(T0)
    dR = np.linalg.norm(T[..., :3, :3] - T0[..., :3, :3], axis=(-2, -1))
    ang = np.degrees(2 * np.arcsin(np.clip(dR / (2 * np.sqrt(2)), 0, 1)))
    return ang, np.linalg.norm(T[..., :3, 3] - T0[..., :3, 3], axis=-1)


# ----------------------------------------------------------------------------- SciPy (NumPy)


def _se3_exp_np(xi):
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


def _residual_full(y, A, B, X0, Z0):
    """The 12 n entries of the top of ``A_i X - Z B_i``, ``X = X0 exp(y[:6])`` (Z alike)."""
    X, Z = X0 @ _se3_exp_np(y[:6]), Z0 @ _se3_exp_np(y[6:])
    return (A @ X - Z @ B)[:, :3, :].ravel()


def _residual_25(y, R, X0, Z0):
    """``R [x; z; 1]``: the 25 residuals whose squares sum to the same E (as jaxcal's)."""
    X, Z = X0 @ _se3_exp_np(y[:6]), Z0 @ _se3_exp_np(y[6:])
    return R @ np.concatenate([X[:3].ravel(), Z[:3].ravel(), [1.0]])


def _system_25(A, B):
    """R of the QR of the 12n x 25 system of the paper's E (unit weights)."""
    n = len(A)
    MX = np.einsum("nrk,cd->nrckd", A[:, :3, :3], np.eye(4)).reshape(n, 12, 12)
    MZ = np.einsum("rs,nkc->nrcsk", np.eye(3), B).reshape(n, 12, 12)
    const = np.zeros((n, 3, 4))
    const[:, :, 3] = A[:, :3, 3]
    M = np.concatenate([MX, -MZ, const.reshape(n, 12, 1)], axis=-1).reshape(12 * n, 25)
    return np.linalg.qr(M, mode="r")


def scipy_times(A, B, X0, Z0, E_jax, m):
    from scipy.optimize import least_squares

    out = {}
    for label, make_args, fn in (
        ("12n residuals", lambda k: (A[k], B[k]), _residual_full),
        ("25 residuals (QR)", lambda k: (_system_25(A[k], B[k]),), _residual_25),
    ):
        E = np.empty(m)
        t = time.perf_counter()
        for k in range(m):
            sol = least_squares(fn, np.zeros(12), method="lm", args=(*make_args(k), X0[k], Z0[k]))
            E[k] = 2 * sol.cost
        out[label] = (
            (time.perf_counter() - t) / m,
            float(np.mean(np.abs(E_jax[:m] / E - 1) < 1e-6)),
        )
    return out


# ----------------------------------------------------------------------------- children


def _timed(f, *args):
    import jax

    t = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return first, best, out


def child(spec):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxcal

    def load(path):
        with np.load(path) as f:
            return {k: jax.numpy.asarray(f[k]) for k in ("A", "B", "X", "Z")}

    def ref(A, B, X, Z):
        kw = bl.kwargs_for(jaxcal.refine, check=False)
        return jaxcal.refine(A, B, X, Z, weighting="paper", **kw)

    out = {"refine": {}, "calibrate": {}, "accuracy": {}}
    if spec.get("speed"):
        p = load(spec["speed"])
        X0, Z0 = jaxcal.kronecker(p["A"], p["B"], **bl.kwargs_for(jaxcal.kronecker, check=False))
        args = (p["A"], p["B"], X0, Z0)
        modes = {
            "jit(vmap(refine))": jax.jit(jax.vmap(ref)),
            "jit(lax.map(refine))": jax.jit(lambda *a: jax.lax.map(lambda x: ref(*x), a)),
            "jit(refine) on the batch": jax.jit(ref),
        }
        batch = p["A"].shape[0]
        for mode, f in modes.items():
            first, best, _ = _timed(lambda *a, f=f: f(*a).X, *args)
            out["refine"][mode] = {"first_s": first, "per_problem_s": best / batch}
        E = np.asarray(modes["jit(vmap(refine))"](*args).E)
        if spec.get("scipy"):
            An, Bn, X0n, Z0n = (np.asarray(v) for v in args)
            out["scipy"] = scipy_times(An, Bn, X0n, Z0n, E, min(spec["scipy"], batch))
    for key, path in spec.get("calibrate", {}).items():
        p = load(path)
        batch = p["A"].shape[0]
        for mode, f in (
            ("calibrate(A, B) on the batch", lambda A, B: jaxcal.calibrate(A, B).X),
            ("jit(vmap(calibrate))", jax.jit(lambda A, B: jax.vmap(jaxcal.calibrate)(A, B).X)),
        ):
            first, best, _ = _timed(f, p["A"], p["B"])
            out["calibrate"][f"{key}/{mode}"] = {"first_s": first, "per_problem_s": best / batch}
    if spec.get("accuracy"):
        kw = bl.kwargs_for(jaxcal.calibrate, check=False, warn=False)
        cal_fn = jax.jit(lambda A, B: jaxcal.calibrate(A, B, **kw))
        ref_fn = jax.jit(ref)
        for n, path in spec["accuracy"].items():
            p = load(path)
            sols = {m: f(p["A"], p["B"]) for m, f in jaxcal.LINEAR_METHODS.items()}
            sols["refine (paper E)"] = ref_fn(p["A"], p["B"], *sols["kronecker"])
            sols["calibrate"] = cal_fn(p["A"], p["B"])
            E_truth = np.asarray(ref_fn(p["A"], p["B"], p["X"], p["Z"]).E)
            out["accuracy"][n] = {}
            for m, s in sols.items():
                X, Z = tuple(s) if m in jaxcal.LINEAR_METHODS else (s.X, s.Z)
                rx, tx = _err(X, p["X"])
                _, tz = _err(Z, p["Z"])
                row = [float(np.median(v)) for v in (rx, tx, tz)]
                if m in jaxcal.LINEAR_METHODS:  # paper's E refined from this start vs truth's
                    E = np.asarray(ref_fn(p["A"], p["B"], X, Z).E)
                    row.append(float(np.mean(np.abs(E / E_truth - 1) < 1e-9)))
                    row.append(float(np.mean(E < E_truth * (1 - 1e-9))))
                out["accuracy"][n][m] = row
    bl.report(**out)


# ----------------------------------------------------------------------------- parent


def _speed_rows(reports, labels, section, target):
    rows = []
    for key in reports["current"][section]:
        v = [reports[lab][section].get(key, {}) for lab in labels]
        per = [x.get("per_problem_s") for x in v]
        r = [key.replace("/", ", ", 1) if section == "calibrate" else key]
        r += [bl.fmt(1e3 * x if x else None, ".4f") for x in per]
        r += [bl.fmt(x.get("first_s"), ".1f") for x in v]
        if len(labels) > 1:
            rat = bl.ratio(*per)
            r.append(bl.fmt(rat, ".2f"))
            if target:
                r.append(bl.fmt(rat <= target) if rat else "-")
        rows.append(r)
    heads = [*(f"{lab} ms/problem" for lab in labels), *(f"{lab} first call s" for lab in labels)]
    if len(labels) > 1:
        heads += ["current/baseline"] + ([f"<= {target}"] if target else [])
    return heads, rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speed-batch", type=int, default=1000, help="problems for the refine speed")
    p.add_argument("--scipy-problems", type=int, default=200, help="problems SciPy solves")
    p.add_argument("--calibrate-batch", type=int, default=1000, help="problems for calibrate")
    p.add_argument("--calibrate-n", type=int, nargs="+", default=[20, 30])
    p.add_argument("--trials", type=int, default=1000, help="problems per n (accuracy)")
    p.add_argument("--n", type=int, nargs="+", default=[3, 5, 10, 20, 50], help="accuracy n")
    p.add_argument("--quick", action="store_true", help="100 problems everywhere, n = 10 / 20")
    bl.add_arguments(p)
    a = p.parse_args()
    if a.child:
        return child(bl.json.loads(a.child))
    if a.quick:
        a.speed_batch = a.calibrate_batch = a.trials = a.scipy_problems = 100
        a.n, a.calibrate_n = [10], [20]
    tree_list = bl.trees(a.baseline)
    labels = [lab for lab, _ in tree_list]
    spec = {
        "speed": str(bl.problems(a.speed_batch, 20, seed=99)) if a.speed_batch else None,
        "calibrate": {
            f"n = {n}, {a.calibrate_batch} problems": str(
                bl.problems(a.calibrate_batch, n, seed=300 + n)
            )
            for n in a.calibrate_n
            if a.calibrate_batch
        },
        "accuracy": {str(n): str(bl.problems(a.trials, n, seed=n)) for n in a.n if a.trials},
    }
    reports = {}
    for label, tree in tree_list:
        print(f"[{label}] refine and calibrate ...", file=sys.stderr, flush=True)
        s = dict(spec, scipy=a.scipy_problems if label == "current" else 0)
        reports[label] = bl.run_child(tree, Path(__file__), s, timeout=a.timeout)
    cur = reports["current"]
    body = ""
    if cur["refine"]:
        heads, rows = _speed_rows(reports, labels, "refine", None)
        sp = cur.get("scipy", {})
        best = min((v[0] for v in sp.values()), default=None)
        for r, key in zip(rows, cur["refine"], strict=True):
            r.append(
                bl.fmt(best / cur["refine"][key]["per_problem_s"] if best else None, ".1f") + "x"
            )
        body += f"### refine(weighting='paper'), n = 20, batch {a.speed_batch}\n\n"
        body += bl.md_table(["mode", *heads, "x SciPy"], rows)
        body += "\n\nSciPy `least_squares(method='lm')`, NumPy, one problem at a time "
        body += f"({min(a.scipy_problems, a.speed_batch)} problems): " + "; ".join(
            f"{k}: {1e3 * t:.2f} ms/problem, same E as jaxcal (1e-6 relative) on {agree:.1%}"
            for k, (t, agree) in sp.items()
        )
        body += ". x SciPy = the faster SciPy form's time / the current tree's.\n\n"
    if cur["calibrate"]:
        heads, rows = _speed_rows(reports, labels, "calibrate", NO_REGRESSION)
        body += "### Batched calibrate (default options), warm, per problem\n\n"
        body += bl.md_table(["problems, call", *heads], rows) + "\n\n"
    if cur["accuracy"]:
        rows = []
        for n, by_method in cur["accuracy"].items():
            for m, v in by_method.items():
                v = v + [None] * (5 - len(v))
                base = reports.get("baseline", {}).get("accuracy", {}).get(n, {}).get(m, [])
                rows.append([n, m, *(bl.fmt(x, ".4f") for x in v)])
                if len(labels) > 1:
                    rows[-1] += [bl.fmt(x, ".4f") for x in (base + [None] * 4)[:4]]
        heads = ["n", "method", "R_X deg", "t_X mm", "t_Z mm", "E reached", "E lower"]
        if len(labels) > 1:
            heads += ["baseline R_X", "baseline t_X", "baseline t_Z", "baseline E reached"]
        body += f"### Median errors over {a.trials} problems (paper's noise on A and B)\n\n"
        body += bl.md_table(heads, rows)
        body += (
            "\n\nE reached: the fraction of problems on which the paper's E refined from this "
            "linear start reaches the minimum refined from the truth (1e-9 relative); E lower: "
            "the fraction on which it ends lower than the truth's (a better fit)."
        )
    bl.write_results("refine", "Refinement and batched calibrate", tree_list, body, reports)


if __name__ == "__main__":
    main()
