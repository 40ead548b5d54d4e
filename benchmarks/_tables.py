"""Shared ending of the benchmarks that print a Markdown table into ``benchmarks/results/``."""

import time
from pathlib import Path


def write_table(lines: list[str], output: str, started: float) -> None:
    """Append the total run time since ``started`` (``time.perf_counter()``) to ``lines``
    and write them to ``output``."""
    lines += ["", f"Total {time.perf_counter() - started:.0f} s."]
    Path(output).write_text("\n".join(lines) + "\n")
    print(f"wrote {output}")
