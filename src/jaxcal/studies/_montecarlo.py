"""Monte Carlo accuracy studies: Li, Wang & Wu (2010), Figure 1, for every solver.

:func:`run_study` draws ``trials`` synthetic problems per number of poses ``n`` with
:func:`jaxcal.simulate_problem`, solves each with every method and records the errors of
``X`` and ``Z`` against the truth. The result is a :class:`StudyResult` of NumPy arrays
shaped ``(condition, n, method, trial)``.

Common random numbers
    Trial ``i`` uses the key ``fold_in(key, i)`` for every condition, every ``n`` and every
    method: all methods solve the very same problems; the noise conditions share the truth
    (and ``"A"``/``"AB"`` share the noise on ``A``, see :func:`jaxcal.simulate_problem`);
    every ``n`` shares the ground truth ``X``, ``Z`` of a trial; a study with fewer trials is
    a prefix of one with more, whatever the chunking.

Compilation and batching
    One XLA program per ``(n, method)`` (and chunk shape), mapped over the trials of a chunk
    and of all conditions at once (the conditions only change the simulation). On CPU it is
    compiled with :data:`jaxcal._jit_options.BATCH` (XLA:CPU's older fusion code generator):
    the padded Figure-1 study of all six methods, 1000 trials, 2 CPU devices, two runs each:
    wall 106.4 / 105.8 s with XLA's defaults, 95.8 / 95.7 s with it (compile 22.1 -> 16.9 s,
    solve 78.2 -> 74.2 s in the second pair). Nothing loops over trials or poses in Python.
    Before the first chunk of an ``n`` runs, every method's program is traced and its XLA
    compile started in a thread (:data:`COMPILE_THREADS`): the compiles overlap the tracing
    of the next programs and the runs. The dual-quaternion, Kronecker and Zhuang programs
    compile with :data:`STUDY_COMPILE_OPTIONS`, the simulation with XLA:CPU's fast-compile
    options (:func:`_simulate_chunk`). The padded Figure-1 study (all six methods, 1000
    trials, 2 CPU devices), before and after, alternating: compile 16.6 / 17.0 -> 12.4 /
    11.8 s, simulation 4.3 / 4.2 -> 1.3 / 1.2 s, wall 66.2 / 67.3 -> 59.4 / 59.1 s.
    ``map_mode``:

    * ``"vmap"``: one batched program. Under ``vmap`` the Levenberg--Marquardt while-loop of
      the refinement runs every problem of the batch until the slowest one has converged.
    * ``"map"``: :func:`jax.lax.map` with ``batch_size=map_batch_size`` (a sequential loop
      over small vmapped groups), so each group stops when its own problems have converged.
    * ``"auto"`` (default): ``"map"`` for the refinements (``"refined"``, ``"refined_paper"``)
      on CPU, ``"vmap"`` otherwise (the linear solvers have no loop; accelerators want wide
      batches). Measured on the 2-core development machine (CPU,
      float64, shared with other jobs, so +-30%), refinement at ``n = 10``, 96 problems:
      ``vmap`` 97 ms per problem, ``map`` in groups of 1, 8 and 32: 68, 65 and 65 ms (1.5x
      faster); with an earlier, lighter refinement at ``n = 30``, 3000 problems: 58-98 s under
      ``vmap``, 40-45 s in groups of 1, 38-40 s in groups of 8.
      ``benchmarks/bench_montecarlo.py`` re-measures it. With the current refinement (four noise
      frames, leave-one-out frame choice), ``n = 10``, 128 problems: ``vmap`` 33.7 ms per
      problem, groups of 8: 38.1 ms, groups of 1: 23.9 ms, so ``map_batch_size`` defaults to 1.
      Groups of 1 are now a plain ``lax.map`` (``batch_size=1`` vmapped each group, turning the
      LM's ``cond`` into ``select``); with the LM that stops at round-off (``jaxcal._lm``) and
      the frames fitted in turn, ``n = 20``, 64 problems: 8.5 ms per problem, against 21.5 in
      groups of 8; ``refined_paper`` 0.25 ms. Since the paper system's LM got its dense
      linearisation, ``refined_paper`` is faster vmapped: padded study, n = 3..30, 30,000
      problems, one process: ``vmap`` 5.5 s, ``map`` 10.0 s (2-core CPU), so ``"auto"`` vmaps it
      on a single CPU device (and maps it on several: the vmapped LM on two fake CPU devices at
      once has hung). With the closed-form Jacobian of the log residuals, ``"refined"``,
      300 problems per n: ``vmap`` 5.5 / 11.1 ms per problem at n = 5 / 30, ``map`` 1.9 /
      4.5 ms, so it stays mapped. (Not measured on a GPU: ``vmap`` there is a guess.)
      Since the LM also accepts round-off steps of whitened residuals (``jaxcal._lm``),
      ``"refined"``, 3 x 256 problems per n, one CPU device: ``vmap`` 2.44 / 8.00 ms per
      problem at n = 5 / 30, groups of 1: 3.31 / 5.91, groups of 8: 1.51 / 4.09, groups of
      32: 1.57 / 5.92. On one CPU device ``map_batch_size=8`` is thus 1.4-2.2x faster; the
      default stays 1, with which a study gives the same results on any number of devices
      bit for bit (groups of 8 moved an error by 1.5e-7 relative against groups of 1, the
      LM's tolerance) and the devices of one process can run at once (groups of 8 are
      vmapped: batched LAPACK kernels, see below). With the one-kernel LM loops of one problem
      (``jaxcal._lm.FusedNormalCholesky``), ``refined_paper``, the padded study, n = 3..30,
      3 x 1000 problems per n, fresh processes: one CPU device ``vmap`` wall 22.5 s (compile
      8.0 s, solve 8.7 s), ``map`` 18.4 s (4.8 s, 7.4 s); two CPU devices ``vmap`` 26.1 s
      (12.4 s, 7.7 s), ``map`` 18.8 s (8.8 s, 4.2 s); so ``"auto"`` maps it on CPU too.

    In ``"map"`` mode a problem's result does not depend on how the trials are chunked or
    split across devices (the groups of ``map_batch_size`` always start at multiples of it):
    bit for bit. In ``"vmap"`` mode the refinement's result depends on the batch it was
    solved in at the level of the solver's tolerance (batches of different sizes differ in
    the last bits, which can move the LM's stopping step; we saw up to ~1e-6 relative).

Devices and sharding
    The trials of a chunk are split over ``devices`` (default: all devices of this process,
    ``jax.local_devices()``), in one of two ways (``shard_mode``):

    * ``"dispatch"`` (the default on CPU): the chunk is cut into one equal piece per device,
      each piece is ``device_put`` on its device and the program launched there
      asynchronously; the pieces are gathered at the end. Every device runs exactly the
      single-device program: no collective anywhere, and in ``"map"`` mode results equal a
      single-device run bit for bit. The executable is bound to its device: it is compiled
      once and loaded on the other devices (:func:`jaxcal._executables.copy_to_device`),
      or, where that fails, compiled once per device, the compiles at once in threads. On
      CPU, ``"vmap"``-mode programs run one device after the other (measured: a vmapped
      Kronecker or dual-quaternion study of 3000 problems per ``n`` on 2 fake CPU devices
      hung on its first chunk when both devices ran at once, two batched LAPACK kernels
      waiting on one thread pool, see ``_xla_workaround.py``); ``"map"``-mode programs
      (unbatched kernels) run at once, so on CPU the devices pay off for the map-mode
      refinement only.
    * ``"spmd"`` (the default on GPU/TPU): the problems are placed with
      ``NamedSharding(mesh, PartitionSpec("trials"))`` on
      ``Mesh(np.array(devices), ("trials",), axis_types=(AxisType.Auto,))`` and one program
      is compiled for the whole mesh; XLA's SPMD partitioner splits the batch. (Not
      ``jax.make_mesh``, whose default Explicit axis types break the vmapped optimistix
      solve inside lineax.) In ``"map"`` mode the trials are reshaped to
      ``(devices, trials/devices)`` and the device axis vmapped, so each device runs its own
      ``lax.map`` loop. The price is a collective: the batched while-loop's "any problem
      not converged?" predicate is reduced over the sharded axis, i.e. an all-reduce per LM
      iteration. Results agree with a single-device run to the LM's tolerance (we saw up
      to 4e-7 relative), not bit for bit. One compile for the mesh (34 s for the
      refinement on 2 fake CPU devices, against 2 x 25 s for dispatch).

    Why dispatch on CPU: with ``--xla_force_host_platform_device_count`` the "devices" share
    one process and one thread pool. With jax 0.10.2 the vmapped LM with a QR or SVD linear
    solver was reported to hang there (every XLA thread idle) when two such devices ran it
    at once, while per-device dispatch with ``lineax.Normal(lineax.Cholesky())`` ran. Our
    guess at the mechanism (not reproduced): a device blocked in the per-iteration
    all-reduce while the other cannot be scheduled. Dispatch has no collective to block in.
    (The refinement now uses ``lineax.Normal(lineax.Cholesky())``, and with it SPMD also
    ran for us on 2 fake CPU devices, in both map modes, on small batches. But a vmapped
    Kronecker study of 3000 problems per ``n`` hung under SPMD on 2 fake CPU devices (the
    batched-LAPACK wedge above), so :func:`run_study` warns when SPMD is asked for on
    several CPU devices; dispatch needs no such luck, and it is the one that reproduces a
    single-device run exactly.)
    ``jax.shard_map`` (and ``jax.pmap``, which is built on it in this JAX) would be the
    natural single-compile, collective-free choice, but it fails inside optimistix/lineax:
    with ``check_vma=True`` JAX rejects the solve's mix of varying and non-varying operands,
    with ``check_vma=False`` lineax reports "Incompatible linear operator structures", and a
    varying initial point only moves the error into the implicit JVP.

    Several processes (``jax.distributed``): with ``"dispatch"`` each process takes its
    ``1/process_count`` share of every chunk on its local devices and the results are
    gathered with ``jax.experimental.multihost_utils.process_allgather``; with ``"spmd"``
    the mesh spans ``jax.devices()`` (all processes), inputs are built with
    ``jax.make_array_from_callback`` (every process simulates the same chunk, which is
    cheap and deterministic) and outputs are all-gathered the same way. Every process must
    call :func:`run_study` with the same arguments. (Written to the JAX multi-controller
    API; only the single-process paths are tested.)

Long studies
    Trials run in chunks of ``chunk_size`` (all chunks padded to one shape, so nothing is
    recompiled), with a progress bar (``tqdm``, if installed). ``callback(partial_result)``
    and ``checkpoint`` (a path for :meth:`StudyResult.save`) run after every chunk. A
    ``KeyboardInterrupt`` (Ctrl-C, or raised by the callback) stops the study and returns
    the chunks finished so far as a :class:`StudyResult` with ``complete=False``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import cache, partial
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..calibration._calibrate import calibrate
from ..geometry._so3 import rotation_angle
from ..linear._dual_quaternion import dual_quaternion
from ..linear._jit_options import BATCH, FAST_COMPILE
from ..linear._kronecker import kronecker
from ..linear._shah import shah
from ..linear._zhuang import zhuang
from ._executables import copy_to_device
from ._simulate import NOISE_CONDITIONS, PAPER_NOISE, NoiseModel, simulate_problem

MapMode = Literal["auto", "vmap", "map"]
ShardMode = Literal["auto", "dispatch", "spmd"]

#: The linear solvers a study can run, by name.
STUDY_LINEAR_METHODS = {
    "dual_quaternion": dual_quaternion,
    "kronecker": kronecker,
    "zhuang": zhuang,
    "shah": shah,
}
#: The refined methods: ``calibrate`` after Kronecker, with this ``weighting``.
STUDY_REFINED_METHODS = {"refined": "auto", "refined_paper": "paper"}
#: Every method name :func:`run_study` understands.
STUDY_METHODS = (*STUDY_LINEAR_METHODS, *STUDY_REFINED_METHODS)

#: The recorded error measures, in the order of the arrays of :class:`StudyResult`.
#: ``sigma_1 = ||X_est - X||_F``, ``sigma_2 = ||Z_est - Z||_F`` (4 x 4 Frobenius, as in the
#: paper), ``sigma_sum`` their sum; rotation errors are geodesic angles in degrees, the
#: translation errors ``|t_est - t|`` in the simulation's length unit (mm by default).
STUDY_METRICS = (
    "sigma_1",
    "sigma_2",
    "sigma_sum",
    "rotation_X_deg",
    "rotation_Z_deg",
    "translation_X",
    "translation_Z",
)
_COMPUTED = ("sigma_1", "sigma_2", "rotation_X_deg", "rotation_Z_deg", "translation_X",
             "translation_Z")  # fmt: skip

#: Default numbers of poses (the paper's Figure 1 spans 3 to 30).
DEFAULT_N_POSES = (3, 5, 10, 15, 20, 25, 30)
#: Default trials per chunk.
DEFAULT_CHUNK_SIZE = 256
#: Threads that run XLA compiles while :func:`run_study` traces the next program.
COMPILE_THREADS = 2
#: XLA:CPU options per study method (others: :data:`jaxcal._jit_options.BATCH`). Measured
#: (2-core CPU, n = 30, 375 problems per program, trace + compile CPU seconds, run):
#: ``xla_backend_optimization_level=1`` compiles the dual-quaternion solver in 2.0 instead of
#: 3.8 s, Kronecker's 2.2 / 3.1, Zhuang's 2.0 / 3.0, each running as fast (16.4 / 17.2,
#: 2.6 / 2.3, 6.8 / 6.8 ms); Shah's (4.5 / 3.0 ms) and the refinements' (``refined``
#: 318 / 296 ms) run slower with it.
STUDY_COMPILE_OPTIONS = {
    m: (*BATCH, ("xla_backend_optimization_level", 1))
    for m in ("dual_quaternion", "kronecker", "zhuang")
}
_HIGHEST = jax.lax.Precision.HIGHEST


# ----------------------------------------------------------------------------- the result


@dataclasses.dataclass(frozen=True, eq=False)
class StudyResult:
    """Errors of every method on every trial: arrays ``(condition, n, method, trial)``.

    ``sigma_1``, ``sigma_2``, ``sigma_sum`` (the paper's errors), ``rotation_X_deg``,
    ``rotation_Z_deg`` and ``translation_X``, ``translation_Z`` (see :data:`STUDY_METRICS`), all
    ``float64``. ``complete`` is ``False`` when the study was interrupted; then ``trials``
    (the last axis) holds only the chunks that finished, out of ``trials_requested``.
    ``seconds``: wall time. ``info``: the configuration (noise, dtype, devices, the map and
    shard modes chosen) and ``timings`` (compile and run seconds per ``(n, method)``: a
    program's tracing and XLA compile, which overlap other programs' (the compiles run in a
    thread); ``compile_wall``: the study's seconds spent tracing or waiting for a compile;
    simulation seconds per ``n``, and ``copied_executables``: programs loaded on another
    device instead of compiled there, see :func:`jaxcal._executables.copy_to_device`).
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
        import csv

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


# ----------------------------------------------------------------------------- per problem


def _solve(method: str, A, B, w):
    if method in STUDY_REFINED_METHODS:
        weighting = STUDY_REFINED_METHODS[method]
        cal = calibrate(
            A, B, method="kronecker", weighting=weighting, weights=w, check=False, warn=False
        )
        return cal.X, cal.Z
    X, Z = STUDY_LINEAR_METHODS[method](A, B, weights=w, check=False)
    return X, Z


def pose_errors(X, Z, X_true, Z_true):
    """``(sigma_1, sigma_2, rot_X_deg, rot_Z_deg, trans_X, trans_Z)`` stacked on the last axis.

    ``sigma = ||T - T_true||_F`` over the 4 x 4 matrix; rotation errors are the geodesic
    angle of ``R_true^T R`` in degrees; translation errors ``|t - t_true|``. Batched over
    leading axes.
    """

    def one(T, T_true):
        D = T - T_true
        sigma = jnp.sqrt(jnp.sum(D * D, axis=(-2, -1)))
        R_rel = jnp.einsum(
            "...ji,...jk->...ik", T_true[..., :3, :3], T[..., :3, :3], precision=_HIGHEST
        )
        rot = jnp.degrees(rotation_angle(R_rel))
        dt = D[..., :3, 3]
        trans = jnp.sqrt(jnp.sum(dt * dt, axis=-1))
        return sigma, rot, trans

    s1, r1, t1 = one(X, X_true)
    s2, r2, t2 = one(Z, Z_true)
    return jnp.stack([s1, s2, r1, r2, t1, t2], axis=-1)


def _single_errors(method: str, solve_dtype, A, B, X_true, Z_true, w):
    if solve_dtype is not None:
        A, B, w = A.astype(solve_dtype), B.astype(solve_dtype), w.astype(solve_dtype)
    X, Z = _solve(method, A, B, w)
    return pose_errors(X.astype(X_true.dtype), Z.astype(Z_true.dtype), X_true, Z_true)


def study_function(
    method: str,
    map_mode: str = "vmap",
    map_batch_size: int = 8,
    groups: int = 1,
    solve_dtype=None,
):
    """The (un-jitted) batched error function of ``method``: ``(A, B, X, Z, w) -> (L, 6)``.

    ``A``, ``B``: ``(L, n, 4, 4)``; ``X``, ``Z``: the truth ``(L, 4, 4)``; ``w``: pose
    weights ``(L, n)`` (0 for the padding of a padded study); the 6 columns are those of
    :func:`pose_errors`. ``map_mode="vmap"`` or ``"map"`` (``lax.map`` in groups of
    ``map_batch_size``; ``L`` must be a multiple of it). ``groups > 1`` (SPMD map mode):
    ``L`` is reshaped to ``(groups, L / groups)`` and the ``groups`` axis vmapped.
    ``solve_dtype``: cast ``A``, ``B`` to it before solving (errors in the truth's dtype).
    """
    if method not in STUDY_METHODS:
        raise ValueError(f"method must be one of {STUDY_METHODS}, got {method!r}")
    single = partial(_single_errors, method, solve_dtype)
    if map_mode == "vmap":
        return jax.vmap(single)
    if map_mode != "map":
        raise ValueError(f"map_mode must be 'vmap' or 'map' here, got {map_mode!r}")

    # Groups of 1 as a plain lax.map: lax.map(batch_size=1) vmaps each (size-1) group, and
    # under vmap the LM's lax.cond become selects that evaluate both branches (measured:
    # the default refinement at n = 20, 8 ms per problem unbatched against 20 in groups of 1).
    batch_size = None if map_batch_size == 1 else map_batch_size

    def mapped(*args):
        return jax.lax.map(lambda a: single(*a), args, batch_size=batch_size)

    if groups == 1:
        return mapped

    def grouped(*args):
        split = [x.reshape(groups, x.shape[0] // groups, *x.shape[1:]) for x in args]
        out = jax.vmap(mapped)(*split)
        return out.reshape(-1, out.shape[-1])

    return grouped


@cache
def _jitted(method: str, map_mode: str, map_batch_size: int, groups: int, solve_dtype=None):
    return jax.jit(study_function(method, map_mode, map_batch_size, groups, solve_dtype))


# ----------------------------------------------------------------------------- simulation


def trial_keys(key, start: int, stop: int):
    """Keys of trials ``start .. stop-1``: ``fold_in(key, i)`` (independent of the total)."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, stop, dtype=jnp.uint32))


def _simulate_chunk_impl(keys, noise, *, n, conditions, options):
    """``(A, B, X, Z)`` of every trial of every condition, condition-major on axis 0.

    One simulation with noise on both sides gives all three conditions: the truth and each
    side's noise come from their own sub-keys, and an unperturbed side is its truth bit for
    bit, so condition ``"A"`` is ``(A, B_true)`` and ``"B"`` is ``(A_true, B)`` exactly as
    :func:`simulate_problem` would return them (one trace instead of three: faster compiles).
    """
    kwargs = dict(options)
    p = jax.vmap(lambda k: simulate_problem(k, n, noise=noise, condition="AB", **kwargs))(keys)
    sides = {"A": (p.A, p.B_true), "B": (p.A_true, p.B), "AB": (p.A, p.B)}
    A = jnp.concatenate([sides[c][0] for c in conditions])
    B = jnp.concatenate([sides[c][1] for c in conditions])
    X = jnp.concatenate([p.X] * len(conditions))
    Z = jnp.concatenate([p.Z] * len(conditions))
    return A, B, X, Z


_SIMULATE_STATIC = ("n", "conditions", "options")
_simulate_chunk_default = jax.jit(_simulate_chunk_impl, static_argnames=_SIMULATE_STATIC)
_simulate_chunk_fast = jax.jit(
    _simulate_chunk_impl, static_argnames=_SIMULATE_STATIC, compiler_options=dict(FAST_COMPILE)
)


def _simulate_chunk(keys, noise, *, n, conditions, options):
    """The jitted simulation; on CPU compiled with :data:`jaxcal._jit_options.FAST_COMPILE`.

    Measured (2-core CPU, n = 30, chunks of 3 x 250 problems): compile 3.97 -> 0.98 s, each
    chunk 18.8 -> 41.5 ms (~1 us more per simulated pose, a few percent of what solving
    them costs). The poses differ from XLA's default options' by round-off (~1e-13 mm); every
    study on one backend uses the same program, so studies stay prefixes of each other.
    """
    fast = jax.default_backend() == "cpu"
    sim = _simulate_chunk_fast if fast else _simulate_chunk_default
    return sim(keys, noise, n=n, conditions=conditions, options=options)


def study_problems(
    key,
    n: int,
    *,
    trials: int,
    conditions: Sequence[str] = NOISE_CONDITIONS,
    noise: NoiseModel = PAPER_NOISE,
    start: int = 0,
    **sim_kwargs,
):
    """The problems :func:`run_study` solves for ``n`` poses: ``SimulatedProblem``-like tuple.

    Returns ``(A, B, X, Z)`` with leading axes ``(len(conditions), trials)``; trial ``i``
    (``start + i``) of condition ``c`` is ``simulate_problem(fold_in(key, i), n,
    noise=noise, condition=c, **sim_kwargs)``.
    """
    keys = trial_keys(key, start, start + trials)
    out = _simulate_chunk(
        keys, noise, n=int(n), conditions=tuple(conditions), options=_options(sim_kwargs)
    )
    C = len(conditions)
    return tuple(x.reshape(C, trials, *x.shape[1:]) for x in out)


def _options(sim_kwargs) -> tuple:
    allowed = {
        "rotation_spread",
        "translation_scale",
        "hand_eye_translation",
        "robot_world_translation",
        "dtype",
    }
    unknown = set(sim_kwargs) - allowed
    if unknown:
        raise TypeError(
            f"unknown simulation keyword(s) {sorted(unknown)}; allowed: {sorted(allowed)}"
        )
    items = []
    for k, v in sorted(sim_kwargs.items()):
        if k == "dtype" and v is not None:
            v = jnp.dtype(v)
        items.append((k, v))
    return tuple(items)


# ----------------------------------------------------------------------------- execution


def _pad_rows(x, length: int):
    """``x`` with its last row repeated up to ``length`` rows."""
    extra = length - x.shape[0]
    if extra == 0:
        return x
    if isinstance(x, np.ndarray):
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (extra, *x.shape[1:]))])


class _Executor:
    """Runs a study function on a chunk of problems, on one device or split over several."""

    def __init__(self, devices, mesh, shard_mode: str, solve_dtype=None):
        self.solve_dtype = solve_dtype
        multiprocess = jax.process_count() > 1
        if mesh is not None:
            devices = list(mesh.devices.flat)
        elif devices is None:
            devices = (
                jax.devices() if (multiprocess and shard_mode == "spmd") else jax.local_devices()
            )
        devices = list(devices)
        if not devices:
            raise ValueError("no devices given")
        platform = devices[0].platform
        if shard_mode == "auto":
            shard_mode = "dispatch" if platform == "cpu" else "spmd"
        if shard_mode not in ("dispatch", "spmd"):
            raise ValueError(f"shard_mode must be 'auto', 'dispatch' or 'spmd', got {shard_mode!r}")
        self.platform = platform
        self.multiprocess = multiprocess
        if len(devices) == 1 and not multiprocess:
            shard_mode = "single"
        elif shard_mode == "spmd" and platform == "cpu":
            warnings.warn(
                "shard_mode='spmd' on several CPU devices: large vmapped batches of the "
                "LAPACK-using solvers have deadlocked XLA:CPU this way (jax 0.10.2); "
                "shard_mode='dispatch' (the CPU default) avoids it",
                RuntimeWarning,
                stacklevel=3,
            )
        self.mode = shard_mode
        self.mesh = None
        if shard_mode == "spmd":
            from jax.sharding import AxisType, Mesh

            self.mesh = (
                mesh
                if mesh is not None
                else Mesh(np.array(devices), ("trials",), axis_types=(AxisType.Auto,))
            )
            self.axis = self.mesh.axis_names[0]
            self.devices = list(self.mesh.devices.flat)
        else:
            # dispatch: this process's own devices only
            self.devices = [d for d in devices if d.process_index == jax.process_index()]
        self._compiled: dict = {}
        self._pending: dict = {}  # key -> (tag, future, index into its programs, fn, args)
        self._pool: ThreadPoolExecutor | None = None
        self.compile_seconds: dict = {}  # per tag: tracing + XLA compile (may overlap)
        self.compile_wall = 0.0  # seconds the study spent tracing or waiting for compiles
        self.copied_executables = 0  # dispatch: programs loaded, not compiled, per device

    def compiler_options(self, method: str) -> dict | None:
        """XLA options for ``method``'s programs: on CPU :data:`STUDY_COMPILE_OPTIONS`."""
        if self.platform != "cpu":
            return None
        return dict(STUDY_COMPILE_OPTIONS.get(method, BATCH))

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    def describe(self) -> dict:
        return {
            "shard_mode": self.mode,
            "platform": self.platform,
            "devices": [str(d) for d in self.devices],
            "process_count": jax.process_count(),
        }

    def quantum(self, map_mode: str, map_batch_size: int) -> int:
        """Problem counts are padded to a multiple of this."""
        per = map_batch_size if map_mode == "map" else 1
        share = self.n_devices * (jax.process_count() if self.mode == "dispatch" else 1)
        return per * share

    def close(self) -> None:
        """Stop the compile threads (compiles still running finish on their own)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def _add(self, tag, seconds):
        self.compile_seconds[tag] = self.compile_seconds.get(tag, 0.0) + seconds

    def _request(self, tag, method, fn, keyed_args, devices=None):
        """Start compiling ``fn`` for each ``(key, args)`` not compiled or started yet.

        ``args`` may be arrays or ``jax.ShapeDtypeStruct``s with shardings. The program is
        traced and lowered here (tracing holds the GIL); XLA compiles it in a worker thread
        (XLA's compiler runs outside the GIL), so that the next program is traced while this
        one compiles: the padded Figure-1 study traces its six programs in ~4.7 s and
        compiles them in ~11 s, one after the other before. ``devices`` (one per
        ``(key, args)``: the same program on each): compile it once and load copies on the
        other devices (:func:`jaxcal._executables.copy_to_device`), compiling for a device
        only where the copy fails (traced in this thread, when the program is needed)."""
        devices = devices or [None] * len(keyed_args)
        missing = [
            (key, args, device)
            for (key, args), device in zip(keyed_args, devices, strict=True)
            if key not in self._compiled and key not in self._pending
        ]
        if not missing:
            return
        t0 = time.perf_counter()
        copies = missing[0][2] is not None and len(missing) > 1
        groups = [missing] if copies else [[m] for m in missing]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(COMPILE_THREADS, thread_name_prefix="jaxcal-compile")
        options = self.compiler_options(method)
        for group in groups:
            lowered = fn.lower(*group[0][1])
            rest = [device for _, _, device in group[1:]]
            future = self._pool.submit(self._compile_group, lowered, rest, options)
            for i, (key, args, _) in enumerate(group):
                self._pending[key] = (tag, future, i, fn, args, options)
        elapsed = time.perf_counter() - t0
        self._add(tag, elapsed)
        self.compile_wall += elapsed

    @staticmethod
    def _compile_group(lowered, devices, options):
        """(In a worker thread.) ``lowered`` compiled, then loaded on ``devices``;
        ``(programs, seconds)``, ``None`` for a device where the copy failed."""
        t0 = time.perf_counter()
        first = lowered.compile(options)
        programs = [first, *(copy_to_device(first, device) for device in devices)]
        return programs, time.perf_counter() - t0

    def _executable(self, key):
        """The compiled program of ``key``, waiting for its compile if it is still running."""
        if key in self._compiled:
            return self._compiled[key]
        tag, future = self._pending[key][:2]
        t0 = time.perf_counter()
        programs, seconds = future.result()
        self._add(tag, seconds)
        for k, (_, f, i, fn, args, options) in list(self._pending.items()):
            if f is not future:
                continue
            if programs[i] is None:  # the copy failed: this device's own compile
                t1 = time.perf_counter()
                programs[i] = fn.lower(*args).compile(options)
                self._add(tag, time.perf_counter() - t1)
            elif i > 0:
                self.copied_executables += 1
            self._compiled[k] = programs[i]
            del self._pending[k]
        elapsed = time.perf_counter() - t0
        self.compile_wall += elapsed
        return self._compiled[key]

    def _plan(self, method, map_mode, map_batch_size, shape, dtype):
        """``(padded length, fn, keys, devices, piece length)`` of a chunk of problems whose
        ``A`` has ``shape`` (problems first) and ``dtype``: one key per program the chunk
        runs (one per device in ``"dispatch"`` mode)."""
        L = shape[0]
        q = self.quantum(map_mode, map_batch_size)
        Lp = math.ceil(L / q) * q
        sig = (method, map_mode, map_batch_size, Lp, tuple(shape[1:]), str(dtype))
        jitted = partial(_jitted, method, map_mode, map_batch_size, solve_dtype=self.solve_dtype)
        if self.mode == "single":
            return Lp, jitted(1), [(*sig, "single")], [self.devices[0]], Lp
        if self.mode == "spmd":
            groups = self.n_devices if map_mode == "map" else 1
            return Lp, jitted(groups), [(*sig, "spmd", id(self.mesh))], [None], Lp
        per_device = Lp // jax.process_count() // self.n_devices
        keys = [(*sig, "dispatch", device.id) for device in self.devices]
        return Lp, jitted(1), keys, list(self.devices), per_device

    def _spmd_sharding(self):
        from jax.sharding import NamedSharding, PartitionSpec

        return NamedSharding(self.mesh, PartitionSpec(self.axis))

    def prepare(self, method, map_mode, map_batch_size, args, tag) -> None:
        """Start compiling what :meth:`run` will need for ``args`` (only their shapes and
        dtypes are read), without running anything."""
        Lp, fn, keys, devices, length = self._plan(
            method, map_mode, map_batch_size, args[0].shape, args[0].dtype
        )

        def spec(x, sharding):
            return jax.ShapeDtypeStruct((length, *x.shape[1:]), x.dtype, sharding=sharding)

        if self.mode == "spmd":
            sharding = self._spmd_sharding()
            keyed = [(keys[0], [spec(x, sharding) for x in args])]
            self._request(tag, method, fn, keyed)
            return
        keyed = [
            (key, [spec(x, jax.sharding.SingleDeviceSharding(device)) for x in args])
            for key, device in zip(keys, devices, strict=True)
        ]
        self._request(tag, method, fn, keyed, devices=devices if self.mode == "dispatch" else None)

    def run(self, method, map_mode, map_batch_size, args, tag) -> np.ndarray:
        """Errors ``(L, 6)`` (NumPy) of ``method`` on problems ``args = (A, B, X, Z, w)``."""
        L = args[0].shape[0]
        Lp, fn, keys, devices, per_device = self._plan(
            method, map_mode, map_batch_size, args[0].shape, args[0].dtype
        )
        if self.mode == "single":
            args = [jax.device_put(_pad_rows(x, Lp), self.devices[0]) for x in args]
            self._request(tag, method, fn, [(keys[0], args)])
            return np.asarray(self._executable(keys[0])(*args))[:L]

        if self.mode == "spmd":
            sharding = self._spmd_sharding()
            host = [_pad_rows(np.asarray(x), Lp) for x in args]
            if self.multiprocess:
                args = [
                    jax.make_array_from_callback(h.shape, sharding, lambda idx, h=h: h[idx])
                    for h in host
                ]
            else:
                args = [jax.device_put(h, sharding) for h in host]
            self._request(tag, method, fn, [(keys[0], args)])
            out = self._executable(keys[0])(*args)
            if out.is_fully_addressable:
                return np.asarray(out)[:L]
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(out, tiled=True))[:L]

        # dispatch: one piece per local device (per process, its share of the chunk)
        host = [_pad_rows(np.asarray(x), Lp) for x in args]
        P, p = jax.process_count(), jax.process_index()
        per_process = Lp // P
        mine = [h[p * per_process : (p + 1) * per_process] for h in host]
        # Vmapped programs on CPU run one device after the other: two batched LAPACK kernels
        # running at once on two CPU devices of one process deadlock XLA:CPU (jax 0.10.2:
        # a vmapped Kronecker study of 3000 problems on 2 fake devices hung on its first
        # chunk; see _xla_workaround.py). lax.map programs (unbatched kernels) run at once.
        serial = self.platform == "cpu" and map_mode == "vmap"
        pieces = [
            [jax.device_put(h[i * per_device : (i + 1) * per_device], device) for h in mine]
            for i, device in enumerate(devices)
        ]
        self._request(tag, method, fn, list(zip(keys, pieces, strict=True)), devices=devices)
        outs = []
        for key, piece in zip(keys, pieces, strict=True):
            out = self._executable(key)(*piece)  # asynchronous: the next device starts
            outs.append(jax.block_until_ready(out) if serial else out)
        local = np.concatenate([np.asarray(o) for o in outs])
        if P > 1:
            from jax.experimental import multihost_utils

            local = np.asarray(multihost_utils.process_allgather(local, tiled=True))
        return local[:L]


def _resolve_map_mode(map_mode: str, method: str, platform: str) -> str:
    if map_mode == "auto":
        if platform != "cpu" or method not in STUDY_REFINED_METHODS:
            return "vmap"
        return "map"  # faster with the one-kernel LM loops (see the module docstring)
    if map_mode not in ("vmap", "map"):
        raise ValueError(f"map_mode must be 'auto', 'vmap' or 'map', got {map_mode!r}")
    return map_mode


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        with warnings.catch_warnings():  # tqdm.auto warns when ipywidgets is missing
            warnings.simplefilter("ignore")
            from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is optional
        return None
    return tqdm(total=total, desc="run_study", unit="solve", leave=True)


# ----------------------------------------------------------------------------- the study


def run_study(
    key,
    *,
    conditions: Sequence[str] = NOISE_CONDITIONS,
    n_poses: Sequence[int] = DEFAULT_N_POSES,
    methods: Sequence[str] = STUDY_METHODS,
    trials: int = 300,
    noise: NoiseModel = PAPER_NOISE,
    chunk_size: int | None = None,
    progress: bool = True,
    devices: Sequence[jax.Device] | None = None,
    mesh: jax.sharding.Mesh | None = None,
    shard_mode: ShardMode = "auto",
    map_mode: MapMode = "auto",
    map_batch_size: int = 1,
    callback: Callable[[StudyResult], None] | None = None,
    checkpoint: str | Path | None = None,
    solve_dtype=None,
    pad_poses: bool = False,
    **sim_kwargs,
) -> StudyResult:
    """Monte Carlo study of ``methods`` over ``conditions`` x ``n_poses`` x ``trials``.

    ``key``: a JAX PRNG key; trial ``i`` uses ``fold_in(key, i)`` for every condition,
    ``n`` and method (common random numbers, see the module docstring).
    ``conditions``: noise on ``"A"``, ``"B"`` or ``"AB"`` (both), with the amplitudes of
    ``noise`` (default: the paper's, :data:`jaxcal.PAPER_NOISE`; ``noise.condition`` is not
    used). ``methods``: names from :data:`STUDY_METHODS`: the four linear solvers and
    ``"refined"`` (:func:`jaxcal.calibrate` with ``method="kronecker"``: Kronecker, then
    LM refinement) and ``"refined_paper"`` (the same minimising the paper's unweighted
    ``E``, ``weighting="paper"``: on the paper's noise the more accurate of the two, and
    ~40x cheaper). ``sim_kwargs`` go to :func:`jaxcal.simulate_problem`
    (``rotation_spread``, ``translation_scale``, ``hand_eye_translation``,
    ``robot_world_translation``, ``dtype``). ``solve_dtype`` (e.g. ``jnp.float32``): solve the
    same simulated problems in this precision (the errors are measured in the simulation's).
    ``pad_poses``: simulate every trial once with ``max(n_poses)`` poses and solve the
    problem with ``n`` poses as its first ``n`` poses, the others given pose weight 0
    (``weights=`` of the solvers): one compiled program per method instead of one per
    ``(n, method)``, at the price of solving every ``n`` at the cost of the largest. With
    JAX's default (partitionable) threefry the first ``n`` poses drawn for ``max(n_poses)``
    are the poses drawn for ``n``, so the problems are those of the unpadded study (tested:
    same errors to round-off).

    Execution: ``chunk_size`` trials at a time (default ``min(trials, 256)``), ``progress``
    bar, ``map_mode`` (``"auto"``, ``"vmap"``, ``"map"`` with ``map_batch_size``),
    ``devices`` / ``mesh`` / ``shard_mode`` (``"auto"``, ``"dispatch"``, ``"spmd"``); see the
    module docstring. ``callback(result_so_far)`` and ``checkpoint`` (path to
    :meth:`StudyResult.save`) run after every chunk; a ``KeyboardInterrupt`` returns the
    finished chunks with ``complete=False``.
    """
    conditions = tuple(conditions)
    for c in conditions:
        if c not in NOISE_CONDITIONS:
            raise ValueError(f"conditions must be among {NOISE_CONDITIONS}, got {c!r}")
    n_poses = tuple(int(n) for n in n_poses)
    if any(n < 3 for n in n_poses):
        raise ValueError(f"every n must be >= 3 (the solvers need 3 pose pairs), got {n_poses}")
    methods = tuple(methods)
    for m in methods:
        if m not in STUDY_METHODS:
            raise ValueError(f"methods must be among {STUDY_METHODS}, got {m!r}")
    trials = int(trials)
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not conditions or not n_poses or not methods:
        raise ValueError("conditions, n_poses and methods must not be empty")
    map_batch_size = int(map_batch_size)
    if map_batch_size < 1:
        raise ValueError(f"map_batch_size must be >= 1, got {map_batch_size}")
    options = _options(sim_kwargs)
    n_max = max(n_poses)

    chunk_size = min(trials, DEFAULT_CHUNK_SIZE) if chunk_size is None else int(chunk_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    n_chunks = math.ceil(trials / chunk_size)
    chunk_len = math.ceil(trials / n_chunks)  # equal chunks: one compiled shape

    solve_dtype = None if solve_dtype is None else jnp.dtype(solve_dtype)
    executor = _Executor(devices, mesh, shard_mode, solve_dtype)
    modes = {m: _resolve_map_mode(map_mode, m, executor.platform) for m in methods}
    C, N, M = len(conditions), len(n_poses), len(methods)
    buffer = np.full((C, N, M, trials, len(_COMPUTED)), np.nan)
    run_seconds: dict[str, float] = {}
    sim_seconds: dict[str, float] = {}
    info = {
        "noise": {
            "kind": noise.kind,
            "rotation": float(noise.rotation),
            "translation": float(noise.translation),
        },
        "sim_kwargs": {k: str(v) for k, v in options},
        "solve_dtype": None if solve_dtype is None else str(solve_dtype),
        "chunk_size": chunk_len,
        "map_mode": modes,
        "map_batch_size": map_batch_size,
        "pad_poses": n_max if pad_poses else None,
        **executor.describe(),
    }

    def result(done: int, complete: bool, t0: float) -> StudyResult:
        data = buffer[:, :, :, :done]
        arrays = {name: data[..., i].copy() for i, name in enumerate(_COMPUTED)}
        arrays["sigma_sum"] = arrays["sigma_1"] + arrays["sigma_2"]
        timings = {
            "compile": {str(k): v for k, v in executor.compile_seconds.items()},
            "compile_wall": executor.compile_wall,
            "run": dict(run_seconds),
            "simulate": dict(sim_seconds),
            "copied_executables": executor.copied_executables,
        }
        return StudyResult(
            conditions=conditions,
            n_poses=n_poses,
            methods=methods,
            trials_requested=trials,
            complete=complete,
            seconds=time.perf_counter() - t0,
            info={**info, "timings": timings},
            **arrays,
        )

    bar = _progress_bar(n_chunks * N * M, progress)
    t0 = time.perf_counter()
    done = 0
    try:
        for chunk in range(n_chunks):
            start = chunk * chunk_len
            stop = min(start + chunk_len, trials)
            keys = trial_keys(key, start, start + chunk_len)  # padded with extra trials

            def simulate(n, tag, keys=keys):
                ts = time.perf_counter()
                out = _simulate_chunk(keys, noise, n=n, conditions=conditions, options=options)
                out = jax.block_until_ready(out)
                sim_seconds[tag] = sim_seconds.get(tag, 0.0) + time.perf_counter() - ts
                return out

            if pad_poses:
                padded = simulate(n_max, f"n={n_max} (padded)")
            for j, n in enumerate(n_poses):
                if pad_poses:
                    A = padded[0]
                    used = (jnp.arange(n_max) < n).astype(A.dtype)
                    problems = (*padded, jnp.broadcast_to(used, A.shape[:2]))
                else:
                    A, B, X, Z = simulate(n, f"n={n}")
                    problems = (A, B, X, Z, jnp.ones(A.shape[:2], A.dtype))
                # Every method's program traced and its compile started before the first
                # runs: the compiles overlap the tracing of the next programs and the runs.
                if bar is not None:
                    bar.set_postfix_str(f"chunk {chunk + 1}/{n_chunks} n={n}: compiling")
                for method in methods:
                    tag = f"n={n}/{method}"
                    executor.prepare(method, modes[method], map_batch_size, problems, tag)
                for m, method in enumerate(methods):
                    tag = f"n={n}/{method}"
                    if bar is not None:
                        bar.set_postfix_str(f"chunk {chunk + 1}/{n_chunks} {tag}", refresh=True)
                    tr = time.perf_counter()
                    compile_before = executor.compile_wall
                    errors = executor.run(method, modes[method], map_batch_size, problems, tag)
                    elapsed = time.perf_counter() - tr
                    elapsed -= executor.compile_wall - compile_before
                    run_seconds[tag] = run_seconds.get(tag, 0.0) + elapsed
                    errors = errors.reshape(C, chunk_len, len(_COMPUTED))[:, : stop - start]
                    buffer[:, j, m, start:stop] = errors.astype(np.float64)
                    if bar is not None:
                        bar.update(1)
            done = stop
            if checkpoint is not None or callback is not None:
                partial_result = result(done, done == trials, t0)
                if checkpoint is not None:
                    partial_result.save(checkpoint)
                if callback is not None:
                    callback(partial_result)
    except KeyboardInterrupt:
        warnings.warn(
            f"run_study interrupted: returning the {done} of {trials} trials finished "
            "(StudyResult.complete is False)",
            RuntimeWarning,
            stacklevel=2,
        )
        return result(done, done == trials, t0)
    finally:
        executor.close()
        if bar is not None:
            bar.close()
    return result(done, True, t0)
