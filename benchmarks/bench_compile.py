"""Compile cost as a user meets it, current tree against a baseline commit (printed table).

    python benchmarks/bench_compile.py [--baseline 5dcc38c] [--n 20] [--batch 1000] [--repeat 1]

Each measurement runs in a fresh Python process (``PYTHONPATH=<tree>/src``, see
``_baseline.py``), on the same simulated float64 problems for both trees:

* (a) ``jaxcal.calibrate(A, B)``, one problem of ``n`` poses: ``import jaxcal``, the first
  call (tracing, compiling and running), the same call again, and a call on new data.
* (b) ``jax.jit(jax.grad(lambda A: jnp.sum(jaxcal.calibrate(A, B).X ** 2)))``: first call
  (compile included), then a second call.
* (c) ``jax.jit(jax.vmap(jaxcal.calibrate))`` over ``batch`` problems: first call (compile
  included), then the warm call per problem (best of 3).
* (d) ``python -m jaxcal --help`` in a fresh process: wall time, and whether ``jax`` was
  imported (``-X importtime``); ``--repeat`` takes the median of that many runs, after one
  discarded run that writes the bytecode caches.

The issue's targets are printed beside the measurements: (a) < 2 s, (b) and (c) < 10 s,
(d) < 0.5 s. ``ratio`` is current / baseline (a time ratio: below 1 the current tree is
faster).
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _baseline as bl

TARGETS = {"cold": 2.0, "grad": 10.0, "vmap": 10.0, "help": 0.5}


# ----------------------------------------------------------------------------- children


def _load(path):
    import numpy as np

    with np.load(path) as f:
        return f["A"], f["B"]


def _now():
    return time.perf_counter()


def child(spec):
    t0 = _now()
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxcal

    import_s = _now() - t0
    A, B = _load(spec["problems"])
    out = {"import_s": import_s}
    kind = spec["kind"]
    if kind == "cold":  # a user's first call on numpy arrays, then again, then new data
        times = []
        for k in (0, 0, 1):
            t = _now()
            cal = jaxcal.calibrate(A[k], B[k])
            jax.block_until_ready((cal.X, cal.Z))
            times.append(_now() - t)
        out.update(first_s=times[0], again_s=times[1], new_data_s=times[2])
    elif kind == "grad":
        A0, B0 = jnp.asarray(A[0]), jnp.asarray(B[0])
        g = jax.jit(jax.grad(lambda a: jnp.sum(jaxcal.calibrate(a, B0).X ** 2)))
        t = _now()
        jax.block_until_ready(g(A0))
        out["first_s"] = _now() - t
        t = _now()
        grad = jax.block_until_ready(g(A0))
        out["again_s"] = _now() - t
        out["finite"] = bool(jnp.all(jnp.isfinite(grad)))
    elif kind == "vmap":
        A, B = jnp.asarray(A), jnp.asarray(B)
        f = jax.jit(jax.vmap(jaxcal.calibrate))
        t = _now()
        cal = f(A, B)
        jax.block_until_ready((cal.X, cal.Z))
        out["first_s"] = _now() - t
        best = float("inf")
        for _ in range(3):
            t = _now()
            cal = f(A, B)
            jax.block_until_ready((cal.X, cal.Z))
            best = min(best, _now() - t)
        out["per_problem_ms"] = 1e3 * best / A.shape[0]
        out["finite"] = bool(jnp.all(jnp.isfinite(cal.X)))
    bl.report(**out)


# ----------------------------------------------------------------------------- parent


def _help(tree, repeat):
    """Wall time of ``python -m jaxcal --help`` (fresh process) and whether jax got imported."""
    bl.check_import(tree)
    env = bl.child_env(tree, {"JAXCAL_COMPILE_CACHE": "0"})
    cmd = [sys.executable, "-m", "jaxcal", "--help"]
    cwd = tempfile.gettempdir()

    def once(extra=()):
        t = time.perf_counter()
        proc = subprocess.run(
            [*cmd[:1], *extra, *cmd[1:]], env=env, cwd=cwd, capture_output=True, text=True
        )
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            raise RuntimeError(f"jaxcal --help failed in {tree}:\n{proc.stderr[-2000:]}")
        return wall, proc

    once()  # writes the bytecode caches of a fresh checkout
    walls = [once()[0] for _ in range(repeat)]
    _, proc = once(("-X", "importtime"))
    mods = {
        ln.rsplit("|", 1)[-1].strip()
        for ln in proc.stderr.splitlines()
        if ln.startswith("import time:")
    }
    return {
        "first_s": statistics.median(walls),
        "jax_imported": "jax" in mods,
        "modules": len(mods),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20, help="poses per problem")
    p.add_argument("--batch", type=int, default=1000, help="problems for jit(vmap(calibrate))")
    p.add_argument("--repeat", type=int, default=1, help="runs of each fresh process (median)")
    p.add_argument("--only", default="cold,grad,vmap,help", help="comma-separated measurements")
    bl.add_arguments(p)
    a = p.parse_args()
    if a.child:
        return child(bl.json.loads(a.child))
    tree_list = bl.trees(a.baseline)
    only = a.only.split(",")
    one = bl.problems(2, a.n, seed=20) if {"cold", "grad"} & set(only) else None
    many = bl.problems(a.batch, a.n, seed=21) if "vmap" in only else None
    res, reports = {}, {}
    for kind in ("cold", "grad", "vmap"):
        if kind not in only:
            continue
        for label, tree in tree_list:  # alternate the trees: drift hits both alike
            runs = []
            for _ in range(a.repeat):
                spec = {"kind": kind, "problems": str(many if kind == "vmap" else one)}
                print(f"[{label}] {kind} ...", file=sys.stderr, flush=True)
                runs.append(bl.run_child(tree, Path(__file__), spec, timeout=a.timeout))
            reports.setdefault(label, runs[0])
            res[kind, label] = {
                k: statistics.median(x[k] for x in runs)
                if isinstance(runs[0][k], float)
                else runs[0][k]
                for k in runs[0]
                if k not in ("jaxcal_file", "jax", "jaxlib", "xla_flags")
            } | {"all": runs}
    if "help" in only:
        for label, tree in tree_list:
            print(f"[{label}] help ...", file=sys.stderr, flush=True)
            res["help", label] = _help(tree, a.repeat)
    labels = [lab for lab, _ in tree_list]
    rows = []

    def row(what, kind, key, target=None, met=None):
        vals = [res.get((kind, lab), {}).get(key) for lab in labels]
        if all(v is None for v in vals):
            return
        r = [what, *(bl.fmt(v, ".3f") for v in vals)]
        if len(labels) > 1:
            numeric = all(isinstance(v, float) for v in vals)
            r.append(bl.fmt(bl.ratio(*vals) if numeric else None, ".2f"))
        if target is not None:
            met = met or (lambda v: v is not None and v < target)
            r += [f"< {target:g}" if isinstance(target, float) else target, bl.fmt(met(vals[0]))]
        else:
            r += ["", ""]
        rows.append(r)

    n, b = a.n, a.batch
    row("import jax, jaxcal (s)", "cold", "import_s")
    row(f"(a) calibrate(A, B), n = {n}: first call (s)", "cold", "first_s", TARGETS["cold"])
    row("(a) the same call again (s)", "cold", "again_s")
    row("(a) a call on new data of the same shape (s)", "cold", "new_data_s")
    row("(b) jit(grad(calibrate ... X)): first call (s)", "grad", "first_s", TARGETS["grad"])
    row("(b) second call (s)", "grad", "again_s")
    row(
        f"(c) jit(vmap(calibrate)), {b} problems: first call (s)",
        "vmap",
        "first_s",
        TARGETS["vmap"],
    )
    row("(c) warm call per problem (ms)", "vmap", "per_problem_ms")
    row("(d) python -m jaxcal --help, fresh process (s)", "help", "first_s", TARGETS["help"])
    row("(d) --help imports jax", "help", "jax_imported", "no", lambda v: v is False)
    headers = ["measurement", *labels]
    if len(labels) > 1:
        headers.append("ratio")
    headers += ["target", "met"]
    body = bl.md_table(headers, rows)
    finite = [
        f"{k} {lab}: {bl.fmt(res[(k, lab)].get('finite'))}"
        for k in ("grad", "vmap")
        for lab in labels
        if (k, lab) in res
    ]
    body += f"\n\nFresh process per measurement, float64, CPU; median of {a.repeat} run(s)."
    body += " ratio = current / baseline time." if len(labels) > 1 else ""
    if finite:
        body += " Gradients (b) and solutions (c) finite: " + ", ".join(finite) + "."
    bl.write_results("compile", "Compile cost as a user meets it", tree_list, body, reports)


if __name__ == "__main__":
    main()
