"""Linear solvers: throughput against OpenCV and against a baseline commit (printed table).

    python benchmarks/bench_linear.py [--baseline 5dcc38c] [--batches 1 100 10000] [--n 10 20 50]

Throughput: each jaxcal solver (``jaxcal.LINEAR_METHODS``) under ``jax.jit`` on a batch of
simulated float64 problems (leading batch axis), best of 3 warm calls, per problem; the
current tree and the baseline each in a fresh process on the same arrays. OpenCV's
``calibrateRobotWorldHandEye`` is called in a Python loop on (at most ``--cv-problems`` of)
the same problems: LI beside Kronecker (the issue's target: Kronecker at least 150x faster
than LI at n = 20, batch 10 000), SHAH beside the other solvers. Accuracy: each method on
Tabb's DS1 when the data set is found (``$JAXCAL_DATASETS`` or ``../shared/datasets``),
distance to Tabb's published solution, for both trees.
"""

import argparse
import os
import sys
import time
from pathlib import Path

import _baseline as bl

KRONECKER_TARGET = 150.0  # x OpenCV LI, n = 20, batch 10 000


def _best(fn, repeat=3):
    import jax

    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _tabb(root):
    import jax.numpy as jnp
    import numpy as np

    import jaxcal

    ds = jaxcal.load_tabb_ds1(root)
    A, B = jnp.asarray(ds.A), jnp.asarray(ds.B)

    def dist(T, ref):
        d = np.asarray(jaxcal.se3_inverse(jnp.asarray(ref)) @ T)
        ang = float(np.degrees(jaxcal.rotation_angle(jnp.asarray(d[:3, :3]))))
        return ang, float(np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(ref)[:3, 3]))

    sols = {m: tuple(f(A, B)) for m, f in jaxcal.LINEAR_METHODS.items()}
    cal = jaxcal.calibrate(A, B)
    sols["calibrate"] = (cal.X, cal.Z)
    rows = {}
    for m, (X, Z) in sols.items():
        res = jaxcal.pose_residuals(A, B, X, Z)
        rows[m] = [
            *dist(X, ds.X),
            *dist(Z, ds.Z),
            float(jnp.mean(res.rotation_deg)),
            float(jnp.mean(res.translation)),
        ]
    return rows


def child(spec):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxcal

    out = {}
    for key, path in spec["problems"].items():
        with np.load(path) as f:
            A, B = jnp.asarray(f["A"]), jnp.asarray(f["B"])
        row = {}
        for name, solver in jaxcal.LINEAR_METHODS.items():
            kw = bl.kwargs_for(solver, check=False)
            f = jax.jit(lambda a, b, s=solver, kw=kw: tuple(s(a, b, **kw)))
            jax.block_until_ready(f(A, B))
            row[name] = _best(lambda f=f, A=A, B=B: f(A, B)) / A.shape[0]
        out[key] = row
    tabb = _tabb(spec["datasets"]) if spec.get("datasets") else None
    bl.report(throughput=out, tabb=tabb)


def opencv_times(path, m):
    """Seconds per problem of OpenCV's LI and SHAH on the first ``m`` problems of ``path``."""
    try:
        import cv2
    except ImportError:
        return {}
    import numpy as np

    with np.load(path) as f:
        A, B = f["A"][:m], f["B"][:m]
    args = [
        (list(A[k, :, :3, :3]), list(A[k, :, :3, 3:]), list(B[k, :, :3, :3]), list(B[k, :, :3, 3:]))
        for k in range(len(A))
    ]
    out = {}
    for label, method in (
        ("LI", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI),
        ("SHAH", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH),
    ):
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for x in args:
                cv2.calibrateRobotWorldHandEye(*x, method=method)
            best = min(best, (time.perf_counter() - t) / len(args))
        out[label] = best
    return out


def datasets_dir():
    for c in (
        os.environ.get("JAXCAL_DATASETS"),
        bl.REPO.parent / "shared" / "datasets",
        Path(bl._git("rev-parse", "--path-format=absolute", "--git-common-dir")).parent.parent
        / "shared"
        / "datasets",
    ):
        if c and Path(c).is_dir():
            return str(Path(c).resolve())
    return None


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 100, 10000])
    p.add_argument("--n", type=int, nargs="+", default=[10, 20, 50])
    p.add_argument("--cv-problems", type=int, default=200, help="problems OpenCV solves")
    p.add_argument("--quick", action="store_true", help="n = 20, batches 1 and 1000 only")
    bl.add_arguments(p)
    a = p.parse_args()
    if a.child:
        return child(bl.json.loads(a.child))
    if a.quick:
        a.batches, a.n = [1, 1000], [20]
    tree_list = bl.trees(a.baseline)
    labels = [lab for lab, _ in tree_list]
    paths = {f"{n}/{b}": str(bl.problems(b, n, seed=7 * n + b)) for n in a.n for b in a.batches}
    spec = {"problems": paths, "datasets": datasets_dir()}
    reports = {}
    for label, tree in tree_list:
        print(f"[{label}] linear solvers ...", file=sys.stderr, flush=True)
        reports[label] = bl.run_child(tree, Path(__file__), spec, timeout=a.timeout)
    cv = {key: opencv_times(path, a.cv_problems) for key, path in paths.items()}
    methods = list(reports["current"]["throughput"][next(iter(paths))])
    rows = []
    for key in paths:
        n, b = key.split("/")
        for m in methods:
            us = [reports[lab]["throughput"][key].get(m) for lab in labels]
            ref = "LI" if m == "kronecker" else "SHAH"
            cv_s = cv[key].get(ref)
            r = [n, b, m, *(bl.fmt(1e6 * v if v else None, ".2f") for v in us)]
            if len(labels) > 1:
                r.append(bl.fmt(bl.ratio(*us), ".2f"))
            r += [ref, bl.fmt(1e6 * cv_s if cv_s else None, ".1f")]
            r += [bl.fmt(cv_s / v if cv_s and v else None, ".1f") + "x" for v in us]
            target = m == "kronecker" and n == "20" and b == "10000"
            r.append(
                f">= {KRONECKER_TARGET:g}x: {bl.fmt(cv_s / us[0] >= KRONECKER_TARGET)}"
                if target and cv_s
                else ""
            )
            rows.append(r)
    headers = ["n", "batch", "method", *(f"{lab} us" for lab in labels)]
    if len(labels) > 1:
        headers.append("current/baseline")
    headers += ["OpenCV", "OpenCV us", *(f"{lab} speed-up" for lab in labels), "target"]
    body = "### Throughput, microseconds per problem (float64, CPU, best of 3)\n\n"
    body += bl.md_table(headers, rows)
    body += (
        "\n\nspeed-up = OpenCV's time per problem / jaxcal's (OpenCV in a Python loop on "
        f"at most {a.cv_problems} of the same problems). current/baseline is a time ratio: "
        "the issue's no-regression target is at most 1.2 (lose no more than 20%)."
    )
    if reports["current"].get("tabb"):
        body += "\n\n### Tabb DS1 (88 poses, mm): distance to Tabb's AA_RPI solution"
        body += ", mean loop residuals\n\n"
        trows = []
        for lab in labels:
            for m, v in (reports[lab].get("tabb") or {}).items():
                trows.append([lab, m, *(bl.fmt(x, ".3f") for x in v)])
        body += bl.md_table(
            ["tree", "method", "dR_X deg", "dt_X mm", "dR_Z deg", "dt_Z mm", "rot deg", "trans mm"],
            trows,
        )
    bl.write_results("linear", "Linear solvers: throughput", tree_list, body, reports)


if __name__ == "__main__":
    main()
