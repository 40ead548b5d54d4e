"""A Monte Carlo study's result: errors per ``(condition, n, method, trial)``, tables, files."""

from __future__ import annotations

import csv
import dataclasses
import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._errors import STUDY_METRICS


@dataclasses.dataclass(frozen=True, eq=False)
class StudyResult:
    """Errors of every method on every trial: arrays ``(condition, n, method, trial)``.

    Entry ``[c, j, m, t]`` of a metric is the error of method ``m``'s estimate of ``X``
    (hand-eye) or ``Z`` (robot-world) in ``A_i X = Z B_i`` on trial ``t`` with ``n_poses[j]``
    poses and noise on ``conditions[c]`` (see :func:`jaxcal.studies.pose_errors`).

    **Fields:**

    - `conditions`, `n_poses`, `methods`: the labels of the first three axes.
    - `sigma_1`, `sigma_2`, `sigma_sum`: the paper's errors ``||X_est - X||_F``,
      ``||Z_est - Z||_F`` and their sum; `rotation_X_deg`, `rotation_Z_deg`: geodesic
      rotation errors (degrees); `translation_X`, `translation_Z`: ``|t_est - t|``
      (:data:`STUDY_METRICS`). All ``float64``.
    - `trials_requested`: the trials asked for; `complete`: ``False`` when the study was
      interrupted, and then the last axis holds only the chunks that finished.
    - `seconds`: wall time of the study.
    - `info`: the configuration (noise, dtypes, devices, the map and shard modes, compile
      options) and ``timings``: ``compile`` (tracing and XLA compile per ``(n, method)``;
      compiles in worker threads overlap other work), ``compile_wall`` (the study's time
      spent tracing or waiting for a compile), ``run`` per ``(n, method)`` and
      ``simulate`` per ``n``.
    """

    conditions: tuple[str, ...]
    n_poses: tuple[int, ...]
    methods: tuple[str, ...]
    sigma_1: np.ndarray
    sigma_2: np.ndarray
    sigma_sum: np.ndarray
    rotation_X_deg: np.ndarray
    rotation_Z_deg: np.ndarray
    translation_X: np.ndarray
    translation_Z: np.ndarray
    trials_requested: int
    complete: bool = True
    seconds: float = 0.0
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def trials(self) -> int:
        """Number of trials held (less than ``trials_requested`` if interrupted)."""
        return int(self.sigma_1.shape[-1])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.sigma_1.shape)  # type: ignore[return-value]

    def __getitem__(self, metric: str) -> np.ndarray:
        if metric not in STUDY_METRICS:
            raise KeyError(f"unknown metric {metric!r}; one of {STUDY_METRICS}")
        return getattr(self, metric)

    def get(self, metric: str, condition: str, n: int, method: str) -> np.ndarray:
        """The ``trials`` values of ``metric`` for one ``(condition, n, method)``."""
        return self[metric][
            self.conditions.index(condition), self.n_poses.index(int(n)), self.methods.index(method)
        ]

    def quantiles(self, metric: str = "sigma_sum", q: Sequence[float] = (25, 50, 75)) -> np.ndarray:
        """Percentiles ``q`` over the finite trials: shape ``(len(q), conditions, n, methods)``.

        Non-finite errors (a failed solve) are left out; :meth:`to_table` counts them.
        """
        values = self[metric]
        if values.shape[-1] == 0:
            return np.full((len(q), *values.shape[:-1]), np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-nan slices
            finite = np.where(np.isfinite(values), values, np.nan)
            return np.nanpercentile(finite, np.asarray(q, dtype=np.float64), axis=-1)

    def median(self, metric: str = "sigma_sum") -> np.ndarray:
        """Median over the finite trials, ``(conditions, n, methods)``."""
        return self.quantiles(metric, (50,))[0]

    def to_table(
        self, metrics: Sequence[str] | None = None, bands: tuple[float, float] = (25, 75)
    ) -> list[dict]:
        """Tidy rows, one per ``(condition, n, method, metric)``.

        Keys: ``condition, n, method, metric, median, q<lo>, q<hi>`` (the ``bands``
        percentiles, quartiles by default), ``mean``, ``finite`` (trials with a finite
        error) and ``trials``. Feed it to ``pandas.DataFrame`` if you like.
        """
        metrics = STUDY_METRICS if metrics is None else tuple(metrics)
        lo, hi = bands
        rows = []
        for metric in metrics:
            qs = self.quantiles(metric, (lo, 50, hi))
            values = self[metric]
            finite = np.isfinite(values)
            count = finite.sum(axis=-1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.where(
                    count > 0, np.where(finite, values, 0.0).sum(-1) / np.maximum(count, 1), np.nan
                )
            for c, cond in enumerate(self.conditions):
                for j, n in enumerate(self.n_poses):
                    for m, method in enumerate(self.methods):
                        rows.append(
                            {
                                "condition": cond,
                                "n": n,
                                "method": method,
                                "metric": metric,
                                "median": float(qs[1, c, j, m]),
                                f"q{lo:g}": float(qs[0, c, j, m]),
                                f"q{hi:g}": float(qs[2, c, j, m]),
                                "mean": float(mean[c, j, m]),
                                "finite": int(count[c, j, m]),
                                "trials": self.trials,
                            }
                        )
        return rows

    def summary(self, metric: str = "sigma_sum", bands: tuple[float, float] = (25, 75)) -> str:
        """A text table per condition: rows ``n``, columns methods, ``median [lo, hi]``."""
        qs = self.quantiles(metric, (bands[0], 50, bands[1]))
        width = 26
        lines = [
            f"{metric}: median [{bands[0]:g}%, {bands[1]:g}%] over {self.trials} trials"
            + ("" if self.complete else f" (INTERRUPTED: {self.trials}/{self.trials_requested})")
        ]
        for c, cond in enumerate(self.conditions):
            lines.append(f"noise on {cond}")
            lines.append(f"{'n':>4} " + "".join(f"{m:>{width}}" for m in self.methods))
            for j, n in enumerate(self.n_poses):
                cells = "".join(
                    f"{_cell(qs[:, c, j, m]):>{width}}" for m in range(len(self.methods))
                )
                lines.append(f"{n:>4} {cells}")
        return "\n".join(lines)

    def save(self, path, *, table: bool = False) -> Path:
        """Write to ``.npz`` (everything; :meth:`load` reads it back) or ``.csv``.

        A ``.csv`` holds one row per ``(condition, n, method, trial)`` with a column per
        metric, or with ``table=True`` the rows of :meth:`to_table`.
        """
        path = Path(path)
        if path.suffix == ".npz":
            meta = {
                "conditions": list(self.conditions),
                "n_poses": list(self.n_poses),
                "methods": list(self.methods),
                "trials_requested": self.trials_requested,
                "complete": self.complete,
                "seconds": self.seconds,
                "info": self.info,
            }
            arrays = {m: self[m] for m in STUDY_METRICS}
            with open(path, "wb") as f:
                np.savez_compressed(f, meta=np.asarray(json.dumps(meta, default=str)), **arrays)
            return path
        if path.suffix != ".csv":
            raise ValueError(f"save() writes .npz or .csv, got {path.name!r}")

        with open(path, "w", newline="") as f:
            if table:
                rows = self.to_table()
                writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["condition"])
                writer.writeheader()
                writer.writerows(rows)
                return path
            writer = csv.writer(f)
            writer.writerow(["condition", "n", "method", "trial", *STUDY_METRICS])
            stacked = np.stack([self[m] for m in STUDY_METRICS], axis=-1)
            for c, cond in enumerate(self.conditions):
                for j, n in enumerate(self.n_poses):
                    for m, method in enumerate(self.methods):
                        for t in range(self.trials):
                            writer.writerow(
                                [cond, n, method, t, *(repr(float(v)) for v in stacked[c, j, m, t])]
                            )
        return path

    @classmethod
    def load(cls, path) -> StudyResult:
        """Read a result written by :meth:`save` to ``.npz``."""
        with np.load(Path(path), allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {m: np.array(data[m]) for m in STUDY_METRICS}
        return cls(
            conditions=tuple(meta["conditions"]),
            n_poses=tuple(int(n) for n in meta["n_poses"]),
            methods=tuple(meta["methods"]),
            trials_requested=int(meta["trials_requested"]),
            complete=bool(meta["complete"]),
            seconds=float(meta["seconds"]),
            info=meta["info"],
            **arrays,
        )


def _cell(q) -> str:
    return f"{q[1]:.4g} [{q[0]:.3g}, {q[2]:.3g}]"
