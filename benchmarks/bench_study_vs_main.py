"""The Figure-1 study, current tree against a baseline commit: wall times side by side.

    python benchmarks/bench_study_vs_main.py [--baseline 5dcc38c] [--trials 1000] [--repeat 1]

Runs each tree's *own* ``benchmarks/bench_montecarlo.py`` with its own ``src`` in a fresh
process (``_baseline.run_script``), alternating the trees ``--repeat`` times, and parses the
study's wall time from the line ``wall <seconds> s = compile ...`` that the script prints
(``--pattern`` to change). The commands are templates (``{trials}``, ``{n_poses}`` and
``{methods}`` are filled in; ``{n_poses_flag}`` becomes ``--n-poses <list>`` when
``--n-poses`` is given, ``{methods_flag}`` likewise):
``--current-cmd`` for the current tree, whose script's flags may change, ``--baseline-cmd``
for the baseline's. The issue's target: the study loses no more than 20% (current /
baseline wall time at most 1.2).
"""

import argparse
import shlex
import statistics
import sys

import _baseline as bl

DEFAULT_CMD = (
    "benchmarks/bench_montecarlo.py --sections figure1 --trials {trials} {n_poses_flag}"
    " {methods_flag}"
)
NO_REGRESSION = 1.2


def command(template, trials, n_poses, methods):
    fill = {
        "trials": trials,
        "n_poses": n_poses or "",
        "n_poses_flag": f"--n-poses {n_poses}" if n_poses else "",
        "methods": methods or "",
        "methods_flag": f"--methods {methods}" if methods else "",
    }
    return shlex.split(template.format(**fill))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=1000, help="trials per (condition, n)")
    p.add_argument("--n-poses", default=None, help="comma-separated n (default: the scripts')")
    p.add_argument("--methods", default=None, help="comma-separated (default: the scripts')")
    p.add_argument("--repeat", type=int, default=1, help="runs per tree, alternating")
    p.add_argument("--current-cmd", default=DEFAULT_CMD, help="the current tree's command")
    p.add_argument("--baseline-cmd", default=DEFAULT_CMD, help="the baseline tree's command")
    p.add_argument("--pattern", default=r"wall ([0-9.]+) s", help="regex of the wall time (s)")
    p.add_argument(
        "--name", default="study_vs_main", help="results file: benchmarks/results/NAME.md"
    )
    bl.add_arguments(p)
    a = p.parse_args()
    tree_list = bl.trees(a.baseline)
    labels = [lab for lab, _ in tree_list]
    cmds = {
        "current": command(a.current_cmd, a.trials, a.n_poses, a.methods),
        "baseline": command(a.baseline_cmd, a.trials, a.n_poses, a.methods),
    }
    walls = {lab: [] for lab in labels}
    procs = {lab: [] for lab in labels}
    reports = {}
    for k in range(a.repeat):
        for label, tree in tree_list:
            print(
                f"[{label}] run {k + 1}/{a.repeat}: {shlex.join(cmds[label])}",
                file=sys.stderr,
                flush=True,
            )
            wall, proc, out = bl.run_script(tree, cmds[label], a.pattern, timeout=a.timeout)
            if wall is None:
                print(out, file=sys.stderr)
                raise SystemExit(f"{label}: no match of {a.pattern!r} in the script's output")
            walls[label].append(wall)
            version = bl.re.search(r"jax ([0-9][0-9.]*)", out)
            reports.setdefault(label, {"jax": version.group(1) if version else "?"})
            procs[label].append(proc)
    med = {lab: statistics.median(walls[lab]) for lab in labels}
    pmed = {lab: statistics.median(procs[lab]) for lab in labels}
    rows = [
        [
            "study wall time (s), as the script prints it",
            *(bl.fmt(med[lab], ".1f") for lab in labels),
        ],
        ["process wall time (s), start to exit", *(bl.fmt(pmed[lab], ".1f") for lab in labels)],
        [
            "all runs, study wall (s)",
            *(", ".join(f"{w:.1f}" for w in walls[lab]) for lab in labels),
        ],
    ]
    headers = ["Figure-1 study", *labels]
    if len(labels) > 1:
        headers += ["current/baseline", f"<= {NO_REGRESSION}"]
        for r, key in zip(rows, (med, pmed, None), strict=True):
            rat = bl.ratio(key["current"], key["baseline"]) if key else None
            r += [bl.fmt(rat, ".2f"), bl.fmt(rat <= NO_REGRESSION) if rat else ""]
    body = bl.md_table(headers, rows)
    body += f"\n\n{a.trials} trials per (condition, n); median of {a.repeat} run(s) per tree, "
    body += "trees alternating. Commands (each tree's own script and src):\n\n"
    body += "\n".join(f"- {lab}: `python {shlex.join(cmds[lab])}`" for lab in labels)
    bl.write_results(a.name, "Figure-1 study against the baseline", tree_list, body, reports)


if __name__ == "__main__":
    main()
