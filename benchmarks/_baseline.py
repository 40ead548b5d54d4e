"""Side-by-side runs of the current tree and a baseline commit, and the results tables.

Every measurement runs in a fresh subprocess whose ``PYTHONPATH`` is ``<tree>/src``, for the
current tree as for the baseline, so both pay the same process costs. The baseline is a
detached ``git worktree`` of the given ref, made once under ``$JAXCAL_BENCH_CACHE`` (default
``~/.cache/jaxcal-bench``) and reused. The child checks which ``jaxcal`` it imported and the
parent refuses a result that came from another tree (an editable install, say).

Two ways to run a child:

* :func:`run_child`: the *current* tree's copy of a benchmark script, started with
  ``--child SPEC`` (a JSON string), measures with the library of the given tree and prints
  one ``@@jaxcal-bench {json}`` line (:func:`report`). The same measurement code runs
  against both libraries.
* :func:`run_script`: a tree's *own* copy of a script with its own ``src`` (for scripts whose
  flags or internals differ between the trees); a wall time is parsed from its output.

The parent processes import neither JAX nor jaxcal.
"""

import datetime
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_BASELINE = "5dcc38c"
REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
MARK = "@@jaxcal-bench "


def _git(*args, cwd=REPO):
    out = subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True)
    return out.stdout.strip()


def tree_commit(tree):
    """``<sha>`` of a tree's HEAD, ``+dirty`` when it has uncommitted changes."""
    sha = _git("rev-parse", "--short=12", "HEAD", cwd=tree)
    dirty = _git("status", "--porcelain", "--untracked-files=no", cwd=tree)
    return sha + ("+dirty" if dirty else "")


def baseline_tree(ref):
    """A detached checkout of ``ref`` outside the repository (made once, then reused)."""
    sha = _git("rev-parse", "--verify", f"{ref}^{{commit}}")
    cache = Path(os.environ.get("JAXCAL_BENCH_CACHE", Path.home() / ".cache" / "jaxcal-bench"))
    path = cache / f"jaxcal-{sha[:12]}"
    if not (path / "src" / "jaxcal" / "__init__.py").exists():
        cache.mkdir(parents=True, exist_ok=True)
        _git("worktree", "prune")
        _git("worktree", "add", "--detach", str(path), sha)
    if _git("rev-parse", "HEAD", cwd=path) != sha:
        raise RuntimeError(f"{path} is not at {sha}; remove it and rerun")
    return path


def add_arguments(parser):
    """``--baseline REF`` (``none`` to skip) and ``--child`` (internal) for a benchmark."""
    parser.add_argument(
        "--baseline",
        default=DEFAULT_BASELINE,
        help=f"git ref measured side by side (default {DEFAULT_BASELINE}); 'none' to skip",
    )
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per child run")
    parser.add_argument("--child", default=None, help="internal: run one measurement (JSON spec)")


def trees(baseline):
    """``[("current", path), ("baseline", path)]``; the second only when asked for."""
    out = [("current", REPO)]
    if baseline and baseline.lower() != "none":
        path = baseline_tree(baseline)
        _REFS[path] = baseline
        out.append(("baseline", path))
    return out


_REFS = {}  # baseline tree -> the ref it was asked for


def child_env(tree, extra=None):
    """The parent's environment with ``PYTHONPATH=<tree>/src`` (and nothing else on it),
    without JAX's persistent compilation cache."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(tree) / "src")
    for var in ("PYTHONSTARTUP", "JAX_COMPILATION_CACHE_DIR"):  # every compile is cold
        env.pop(var, None)
    env.update(extra or {})
    return env


def _expect_tree(tree, jaxcal_file):
    src = (Path(tree) / "src").resolve()
    if not Path(jaxcal_file).resolve().is_relative_to(src):
        raise RuntimeError(f"child imported {jaxcal_file}, not the jaxcal of {src}")


def check_import(tree):
    """``jaxcal.__file__`` as a fresh process with the tree's ``PYTHONPATH`` sees it."""
    code = "import jaxcal; print(jaxcal.__file__)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=child_env(tree),
        cwd=tempfile.gettempdir(),
        check=True,
        capture_output=True,
        text=True,
    )
    path = out.stdout.strip().splitlines()[-1]
    _expect_tree(tree, path)
    return path


def run_child(tree, script, spec, timeout=3600, env=None):
    """Run ``script --child SPEC`` against the library of ``tree``; return its report (a dict,
    with ``"process_s"``, the child's wall time from start to exit, added)."""
    cmd = [sys.executable, str(script), "--child", json.dumps(spec)]
    t = time.perf_counter()
    proc = subprocess.run(
        cmd,
        env=child_env(tree, env),
        cwd=tempfile.gettempdir(),
        stdout=subprocess.PIPE,
        text=True,
        timeout=timeout,
    )
    wall = time.perf_counter() - t
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(MARK)]
    other = [ln for ln in proc.stdout.splitlines() if not ln.startswith(MARK)]
    if other:
        print("\n".join(other), file=sys.stderr)
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"child failed (exit {proc.returncode}): {shlex.join(cmd)}")
    out = json.loads(lines[-1][len(MARK) :])
    _expect_tree(tree, out["jaxcal_file"])
    out["process_s"] = wall
    return out


def report(**data):
    """In a child: print the result line, with the jaxcal file and the versions added."""
    import jax

    import jaxcal

    data.update(jaxcal_file=jaxcal.__file__, jax=jax.__version__, jaxlib=_jaxlib_version())
    data.setdefault("xla_flags", os.environ.get("XLA_FLAGS"))
    print(MARK + json.dumps(data), flush=True)


def _jaxlib_version():
    import jaxlib

    return getattr(jaxlib, "__version__", "?")


def kwargs_for(fn, **kwargs):
    """The subset of ``kwargs`` that ``fn`` accepts (an option one tree lacks is dropped)."""
    import inspect

    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return {}
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return kwargs
    return {k: v for k, v in kwargs.items() if k in params}


def run_script(tree, argv, pattern=r"wall ([0-9.]+) s", timeout=3600, env=None):
    """Run a tree's own script (``argv[0]`` relative to the tree) with its own ``src``.

    Returns ``(parsed seconds or None, process wall seconds, stdout)``; the first match of
    ``pattern`` (one group, seconds) in stdout is the parsed time."""
    check_import(tree)
    cmd = [sys.executable, str(Path(tree) / argv[0]), *argv[1:]]
    t = time.perf_counter()
    proc = subprocess.run(
        cmd,
        env=child_env(tree, env),
        cwd=tree,
        stdout=subprocess.PIPE,
        text=True,
        timeout=timeout,
    )
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        print(proc.stdout, file=sys.stderr)
        raise RuntimeError(f"{shlex.join(cmd)} failed (exit {proc.returncode})")
    m = re.search(pattern, proc.stdout)
    return (float(m.group(1)) if m else None), wall, proc.stdout


_SIMULATE = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import jaxcal
import numpy as np
path, batch, n, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
p = jaxcal.simulate_batch(jax.random.key(seed), batch, n)
np.savez(path, **{k: np.asarray(getattr(p, k), np.float64) for k in ("A", "B", "X", "Z")})
"""


def problems(batch, n, seed=0):
    """An ``.npz`` of ``batch`` simulated float64 problems of ``n`` poses (``A``, ``B``, ``X``,
    ``Z``), made once by the current tree's ``simulate_batch`` (the paper's noise): both
    trees then solve the same arrays."""
    folder = Path(tempfile.gettempdir()) / "jaxcal-bench-problems"
    folder.mkdir(exist_ok=True)
    path = folder / f"{tree_commit(REPO)}-b{batch}-n{n}-s{seed}.npz"
    if not path.exists():
        tmp = path.with_suffix(".tmp.npz")
        subprocess.run(
            [sys.executable, "-c", _SIMULATE, str(tmp), str(batch), str(n), str(seed)],
            env=child_env(REPO),
            cwd=tempfile.gettempdir(),
            check=True,
        )
        tmp.rename(path)
    return path


def ratio(cur, base):
    """``current / baseline`` (a time ratio: below 1 the current tree is faster)."""
    if cur is None or base is None or not base or cur != cur or base != base:
        return None
    return cur / base


def fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, spec)


def md_table(headers, rows):
    """A markdown table, columns padded so that it also reads in a terminal."""
    cells = [[str(c) for c in r] for r in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)
    ]
    line = lambda r: "| " + " | ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"
    return "\n".join([line(headers), sep, *(line(r) for r in cells)])


def header(title, tree_list, reports=None):
    """The header of a results file: command, date, machine, versions, both commits."""
    reports = reports or {}
    first = next(iter(reports.values()), {})
    cmd = shlex.join(["python", os.path.relpath(sys.argv[0], REPO), *sys.argv[1:]])
    lines = [
        f"## {title}",
        "",
        f"- command: `{cmd}`",
        f"- date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"- machine: {platform.platform()}, os.cpu_count() = {os.cpu_count()}",
        f"- python {platform.python_version()}, jax {first.get('jax', '?')}"
        + (f", jaxlib {first['jaxlib']}" if first.get("jaxlib") else ""),
    ]
    for label, tree in tree_list:
        ref = f" (`--baseline {_REFS[tree]}`)" if tree in _REFS else ""
        lines.append(f"- {label} tree: commit `{tree_commit(tree)}`{ref}")
        flags = reports.get(label, {}).get("xla_flags")
        if flags:
            lines.append(f"  - XLA_FLAGS in the {label} process: `{flags}`")
    return "\n".join(lines)


def write_results(name, title, tree_list, body, reports=None):
    """Print ``body`` under its header and write both to ``benchmarks/results/<name>.md``."""
    text = header(title, tree_list, reports) + "\n\n" + body.strip() + "\n"
    print("\n" + text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.md").write_text(text)
    print(f"(written to {os.path.relpath(RESULTS / f'{name}.md', Path.cwd())})")
    return text
