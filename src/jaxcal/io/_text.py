"""Reading poses from text files of matrices (``.txt``, ``.dat``).

One 4 x 4 matrix per block of 4 lines (blocks may be separated by blank lines), or one matrix
per line as 16 (4 x 4) or 12 (3 x 4) numbers, row-major; ``#`` starts a comment; an optional
first line holding a single integer is the pose count and is checked. A file whose first line
is a header of column names, or one read with ``columns``, is a table (:mod:`._table`).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ._common import Parsed, empty, parse_number, strip_comment
from ._errors import PYTHON, PoseFileError, Spelling
from ._numpy_files import pose_array
from ._table import read_table


def _numbers(path: Path, line_no: int, tokens: list[str]) -> list[float]:
    values = []
    for k, tok in enumerate(tokens, 1):
        v = parse_number(tok)
        if v is None:
            raise PoseFileError(path, f"value {k} is not a number: {tok!r}", f"line {line_no}")
        if not math.isfinite(v):
            raise PoseFileError(path, f"value {k} is not finite: {tok!r}", f"line {line_no}")
        values.append(v)
    return values


_SPLIT = re.compile(r"[\s,;]+")


def read_text_poses(path: Path, text: str, columns, order, spell: Spelling = PYTHON) -> Parsed:
    """The poses of a text file of matrices (or, with a header row or ``columns``, a table)."""
    # (line number, tokens); blank lines separate matrices, comment-only lines are dropped
    lines = [
        (i, [t for t in _SPLIT.split(strip_comment(raw)) if t])
        for i, raw in enumerate(text.splitlines(), 1)
        if not raw.lstrip().startswith("#")
    ]
    data = [(i, toks) for i, toks in lines if toks]
    if columns is not None:
        return read_table(path, text, columns, order, spell)
    if data and any(parse_number(t) is None for t in data[0][1]):
        if len(data[0][1]) >= 4:  # a header row: x y z qw qx qy qz ...
            return read_table(path, text, columns, order, spell)
        bad = next(t for t in data[0][1] if parse_number(t) is None)
        raise PoseFileError(
            path,
            f"expected numbers (or a header row of column names), got {bad!r}",
            f"line {data[0][0]}",
        )
    if not data:
        return empty()

    count = count_line = None
    if len(data[0][1]) == 1:
        count_line, (tok,) = data[0]
        value = parse_number(tok)
        if value is None or value != int(value) or value < 0 or not re.fullmatch(r"\+?\d+", tok):
            raise PoseFileError(
                path,
                "a line holding a single number must be the pose count (an integer >= 0), "
                f"got {tok!r}",
                f"line {count_line}",
            )
        count = int(value)
        lines = [(i, toks) for i, toks in lines if i > count_line]
        data = data[1:]
    if not data:
        if count:
            raise PoseFileError(
                path, f"the count says {count} poses but the file holds none", f"line {count_line}"
            )
        return empty()

    first_line, first = data[0]
    width = len(first)
    poses: list[list[float]] = []
    where: list[str] = []
    if width == 4:
        block: list[list[float]] = []
        block_lines: list[int] = []
        for i, toks in [*lines, (None, [])]:
            if not toks:
                if block:
                    span = (
                        block_lines[0] if len(block) == 1 else f"{block_lines[0]}-{block_lines[-1]}"
                    )
                    raise PoseFileError(
                        path,
                        f"incomplete matrix: {len(block)} row(s) of 4 numbers, expected 4 "
                        "(one 4x4 matrix per block of 4 lines)",
                        f"line{'s' if len(block) > 1 else ''} {span}",
                    )
                continue
            if len(toks) != 4:
                raise PoseFileError(
                    path, f"expected 4 numbers per matrix row, got {len(toks)}", f"line {i}"
                )
            block.append(_numbers(path, i, toks))
            block_lines.append(i)
            if len(block) == 4:
                poses.append([v for row in block for v in row])
                where.append(f"lines {block_lines[0]}-{block_lines[-1]}")
                block, block_lines = [], []
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    elif width in (12, 16):
        shape = "3x4" if width == 12 else "4x4"
        for i, toks in data:
            if len(toks) != width:
                raise PoseFileError(
                    path,
                    f"expected {width} numbers (one {shape} matrix per line, row-major, as on "
                    f"line {first_line}), got {len(toks)}",
                    f"line {i}",
                )
            poses.append(_numbers(path, i, toks))
            where.append(f"line {i}")
        M = np.asarray(poses, dtype=np.float64).reshape(-1, width // 4, 4)
        T = pose_array(M, path, "matrices")
    else:
        raise PoseFileError(
            path,
            f"expected 4 numbers per matrix row, or 16 (4x4) or 12 (3x4) numbers per line, got "
            f"{width}; for a table with other columns (an index, a timestamp) pass "
            f"{spell('columns', '[...]', literal=True)}",
            f"line {first_line}",
        )
    if count is not None and count != T.shape[0]:
        raise PoseFileError(
            path,
            f"the count says {count} poses but the file holds {T.shape[0]}",
            f"line {count_line}",
        )
    return Parsed(T, where)
