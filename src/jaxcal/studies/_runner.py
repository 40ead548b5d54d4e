"""Monte Carlo accuracy studies: Li, Wang & Wu (2010), Figure 1, for every solver.

:func:`run_study` draws ``trials`` synthetic problems ``A_i X = Z B_i`` per number of poses
``n`` with :func:`jaxcal.simulate_problem`, solves each with every method and records the
errors of ``X`` and ``Z`` against the truth in a :class:`StudyResult`. The design (common
random numbers, batching, devices, compile options) is explained in ``docs/design-studies.md``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._errors import COMPUTED
from ._executor import Executor
from ._methods import STUDY_METHODS, check_method, resolve_map_mode
from ._problems import freeze_options, sim_options, simulate_chunk, trial_keys
from ._result import StudyResult
from ._simulate import NOISE_CONDITIONS, PAPER_NOISE, NoiseModel

#: Default numbers of poses (the paper's Figure 1 spans 3 to 30).
DEFAULT_N_POSES = (3, 5, 10, 15, 20, 25, 30)
#: Default trials per chunk.
DEFAULT_CHUNK_SIZE = 256
#: The program name of the simulation in ``method_compiler_options``.
SIMULATE = "simulate"


def _progress_bar(total: int, enabled: bool):
    """A ``tqdm`` bar over ``total`` solves, or ``None`` (disabled, or tqdm not installed)."""
    if not enabled:
        return None
    try:
        with warnings.catch_warnings():  # tqdm.auto warns when ipywidgets is missing
            warnings.simplefilter("ignore")
            from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is optional
        return None
    return tqdm(total=total, desc="run_study", unit="solve", leave=True)


def _program_options(methods, compiler_options, method_compiler_options) -> dict:
    """``{program: frozen options}``: ``compiler_options`` updated by the per-program ones."""
    per = dict(method_compiler_options or {})
    for name in per:
        if name != SIMULATE and name not in STUDY_METHODS:
            raise ValueError(
                f"method_compiler_options: unknown program {name!r}; "
                f"one of {(*STUDY_METHODS, SIMULATE)}"
            )
    base = dict(compiler_options or {})
    return {
        name: freeze_options({**base, **dict(per.get(name, {}))}) for name in (*methods, SIMULATE)
    }


def _validated(conditions, n_poses, methods, trials, map_batch_size):
    conditions = tuple(conditions)
    for c in conditions:
        if c not in NOISE_CONDITIONS:
            raise ValueError(f"conditions must be among {NOISE_CONDITIONS}, got {c!r}")
    n_poses = tuple(int(n) for n in n_poses)
    if any(n < 3 for n in n_poses):
        raise ValueError(f"every n must be >= 3 (the solvers need 3 pose pairs), got {n_poses}")
    methods = tuple(methods)
    for m in methods:
        check_method(m)
    if int(trials) < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not conditions or not n_poses or not methods:
        raise ValueError("conditions, n_poses and methods must not be empty")
    if int(map_batch_size) < 1:
        raise ValueError(f"map_batch_size must be >= 1, got {map_batch_size}")
    return conditions, n_poses, methods, int(trials), int(map_batch_size)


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
    shard_mode: str = "dispatch",
    map_mode: str | Mapping[str, str] = "auto",
    map_batch_size: int = 1,
    callback: Callable[[StudyResult], None] | None = None,
    checkpoint: str | Path | None = None,
    solve_dtype=None,
    pad_poses: bool = False,
    compiler_options: Mapping[str, Any] | None = None,
    method_compiler_options: Mapping[str, Mapping[str, Any]] | None = None,
    compile_threads: int = 1,
    **sim_kwargs,
) -> StudyResult:
    """Monte Carlo study of ``methods`` over ``conditions`` x ``n_poses`` x ``trials``.

    Each trial is a synthetic problem ``A_i X = Z B_i`` (``X`` hand-eye, ``Z`` robot-world,
    ``i = 1..n``) drawn by :func:`jaxcal.simulate_problem`; every method estimates ``X``,
    ``Z`` and :func:`jaxcal.studies.pose_errors` compares them with the truth. Trial ``i``
    uses the key ``fold_in(key, i)`` for every condition, ``n`` and method (common random
    numbers: the methods solve the very same problems, and a study with fewer trials is a
    prefix of one with more, whatever the chunking). ``notebooks/reproduce_li2010.py``
    reproduces the paper's Figure 1 with it (:func:`jaxcal.plot_figure1`).

    **Arguments:**

    - `key`: a JAX PRNG key.
    - `conditions`: noise on ``"A"``, ``"B"`` or ``"AB"`` (both).
    - `n_poses`: the numbers of poses, each ``>= 3``.
    - `methods`: names from :data:`STUDY_METHODS`: the four linear solvers, ``"refined"``
      (:func:`jaxcal.calibrate` with ``method="kronecker"``: Kronecker, then LM refinement)
      and ``"refined_paper"`` (the same minimising the paper's ``E``, ``weighting="paper"``).
    - `trials`: problems per ``(condition, n)``.
    - `noise`: the amplitudes (default :data:`jaxcal.PAPER_NOISE`; ``noise.condition`` is
      not used).
    - `chunk_size`: trials solved at a time (default ``min(trials, 256)``; the chunks are
      equal, so nothing is recompiled).
    - `progress`: show a ``tqdm`` progress bar (if tqdm is installed).
    - `devices`, `mesh`, `shard_mode`: where the trials of a chunk run: ``"dispatch"`` (one
      piece per device, each device running the one-device program) or ``"spmd"`` (sharded
      over `mesh`, one program); default all local devices.
    - `map_mode`: ``"vmap"`` (one batched program), ``"map"`` (:func:`jax.lax.map` in
      groups of `map_batch_size`, each group stopping when its problems converge) or
      ``"auto"`` (``"vmap"`` for every method); or ``{method: mode}``, ``"auto"`` for the
      methods not named. ``"map"`` with ``map_batch_size=1`` makes each problem's result
      independent of the chunking and the devices, bit for bit; after
      :func:`jaxcal.enable_loop_kernels` it is also the faster mode for ``"refined"`` on
      CPU (``docs/design-studies.md``).
    - `callback`: called with the result so far after every chunk.
    - `checkpoint`: a path the result so far is saved to after every chunk
      (:meth:`StudyResult.save`).
    - `solve_dtype`: solve the simulated problems in this precision (e.g. ``jnp.float32``);
      the errors are computed in the simulation's dtype.
    - `pad_poses`: simulate every trial once with ``max(n_poses)`` poses and solve the
      problem with ``n`` poses as its first ``n`` poses, the others of weight 0: one program
      per method instead of one per ``(n, method)``; the same problems as without padding.
    - `compiler_options`: XLA options for every program of the study (``None``: XLA's
      defaults), e.g. ``{"xla_cpu_use_fusion_emitters": False}``.
    - `method_compiler_options`: ``{method or "simulate": options}`` added to
      `compiler_options` for that program.
    - `compile_threads`: how many programs XLA compiles at once in worker threads while the
      next ones are traced (1: each compiled in the calling thread when first needed).
    - `sim_kwargs`: more keywords of :func:`jaxcal.simulate_problem` (``rotation_spread``,
      ``translation_scale``, ``hand_eye_translation``, ``robot_world_translation``,
      ``dtype``).

    **Returns:**

    A :class:`StudyResult` with arrays ``(condition, n, method, trial)``. A
    ``KeyboardInterrupt`` (Ctrl-C, or raised by `callback`) stops the study and returns the
    finished chunks with ``complete=False`` (and a ``RuntimeWarning``).
    """
    conditions, n_poses, methods, trials, map_batch_size = _validated(
        conditions, n_poses, methods, trials, map_batch_size
    )
    options = sim_options(sim_kwargs)
    programs = _program_options(methods, compiler_options, method_compiler_options)
    modes = {m: resolve_map_mode(map_mode, m) for m in methods}
    n_max = max(n_poses)
    chunk_size = min(trials, DEFAULT_CHUNK_SIZE) if chunk_size is None else int(chunk_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    n_chunks = math.ceil(trials / chunk_size)
    chunk_len = math.ceil(trials / n_chunks)  # equal chunks: one compiled shape
    solve_dtype = None if solve_dtype is None else jnp.dtype(solve_dtype)
    executor = Executor(devices, mesh, shard_mode, programs, compile_threads, solve_dtype)

    C, N, M = len(conditions), len(n_poses), len(methods)
    buffer = np.full((C, N, M, trials, len(COMPUTED)), np.nan)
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
        "compiler_options": {k: dict(v) for k, v in programs.items() if v},
        **executor.describe(),
    }

    def result(done: int, complete: bool, t0: float) -> StudyResult:
        data = buffer[:, :, :, :done]
        arrays = {name: data[..., i].copy() for i, name in enumerate(COMPUTED)}
        arrays["sigma_sum"] = arrays["sigma_1"] + arrays["sigma_2"]
        timings = {
            "compile": dict(executor.compile_seconds),
            "compile_wall": executor.compile_wall,
            "run": dict(run_seconds),
            "simulate": dict(sim_seconds),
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

    def simulate(keys, n, tag):
        ts = time.perf_counter()
        sim = programs[SIMULATE]
        out = simulate_chunk(
            keys, noise, n=n, conditions=conditions, options=options, compiler_options=sim
        )
        out = jax.block_until_ready(out)
        sim_seconds[tag] = sim_seconds.get(tag, 0.0) + time.perf_counter() - ts
        return out

    bar = _progress_bar(n_chunks * N * M, progress)
    t0 = time.perf_counter()
    done = 0
    try:
        for chunk in range(n_chunks):
            start = chunk * chunk_len
            stop = min(start + chunk_len, trials)
            keys = trial_keys(key, start, start + chunk_len)  # padded with extra trials
            if pad_poses:
                padded = simulate(keys, n_max, f"n={n_max} (padded)")
            for j, n in enumerate(n_poses):
                if pad_poses:
                    used = (jnp.arange(n_max) < n).astype(padded[0].dtype)
                    problems = (*padded, jnp.broadcast_to(used, padded[0].shape[:2]))
                else:
                    A, B, X, Z = simulate(keys, n, f"n={n}")
                    problems = (A, B, X, Z, jnp.ones(A.shape[:2], A.dtype))
                for method in methods:  # with compile threads: every compile starts now
                    executor.prepare(
                        method, modes[method], map_batch_size, problems, f"n={n}/{method}"
                    )
                for m, method in enumerate(methods):
                    tag = f"n={n}/{method}"
                    if bar is not None:
                        bar.set_postfix_str(f"chunk {chunk + 1}/{n_chunks} {tag}", refresh=True)
                    tr = time.perf_counter()
                    compile_before = executor.compile_wall
                    errors = executor.run(method, modes[method], map_batch_size, problems, tag)
                    elapsed = time.perf_counter() - tr - (executor.compile_wall - compile_before)
                    run_seconds[tag] = run_seconds.get(tag, 0.0) + elapsed
                    errors = errors.reshape(C, chunk_len, len(COMPUTED))[:, : stop - start]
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
