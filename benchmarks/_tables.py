"""Shared ending of the benchmarks that print a Markdown table into ``benchmarks/results/``."""

import argparse
import time
from pathlib import Path


def write_table(lines: list[str], output: str, started: float) -> None:
    """Append the total run time since ``started`` (``time.perf_counter()``) to ``lines``
    and write them to ``output``."""
    lines += ["", f"Total {time.perf_counter() - started:.0f} s."]
    Path(output).write_text("\n".join(lines) + "\n")
    print(f"wrote {output}")


def table_arguments(doc: str, output_name: str, trials: int, ns) -> tuple[argparse.Namespace, list]:
    """Parse the flags the table benchmarks share: ``--trials``, ``--seed``, ``--ns``
    (comma-separated pose counts, default ``ns``) and ``--output`` (default
    ``results/<output_name>``). Returns the arguments and the pose counts as ints."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--trials", type=int, default=trials)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ns", default=",".join(map(str, ns)))
    parser.add_argument("--output", default=str(Path(__file__).parent / "results" / output_name))
    args = parser.parse_args()
    return args, [int(v) for v in args.ns.split(",")]
