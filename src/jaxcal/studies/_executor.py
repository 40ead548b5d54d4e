"""Where and how a study's programs run: devices, the compiled programs and their options.

A chunk of ``L`` problems of one ``(n, method)`` runs as one XLA program per device:

* ``"dispatch"``: the chunk is cut into one equal piece per device (of this process), each
  piece placed on its device and the program, compiled for that device, launched there
  asynchronously; the pieces are gathered at the end. No collective: every device runs the
  single-device program, so in ``"map"`` mode the results equal a one-device run bit for bit.
* ``"spmd"``: the problems are sharded over a one-axis :class:`jax.sharding.Mesh` with
  ``NamedSharding(mesh, PartitionSpec(axis))`` and one program is compiled for the mesh
  (XLA's SPMD partitioner splits the batch).

Programs are traced and lowered in the calling thread and compiled with the caller's XLA
options (``Lowered.compile(compiler_options)``); with ``compile_threads > 1`` the compiles
run in that many worker threads, so that XLA compiles one program while the next is traced.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from ._methods import study_function

SHARD_MODES = ("dispatch", "spmd")


@cache
def _jitted(method: str, map_mode: str, map_batch_size: int, groups: int, solve_dtype):
    return jax.jit(study_function(method, map_mode, map_batch_size, groups, solve_dtype))


def _pad_rows(x, length: int):
    """``x`` with its last row repeated up to ``length`` rows."""
    extra = length - x.shape[0]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (extra, *x.shape[1:]))])


def _gather(out) -> np.ndarray:
    """A (possibly multi-process) array as one NumPy array on every process."""
    if getattr(out, "is_fully_addressable", True):
        return np.asarray(out)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(out, tiled=True))


class Executor:
    """Runs the study functions on chunks of problems, on one device or split over several.

    **Arguments:**

    - `devices`: the devices to use (``None``: ``jax.local_devices()``, or ``jax.devices()``
      for ``"spmd"`` over several processes); ignored when `mesh` is given.
    - `mesh`: a one-axis mesh for ``"spmd"`` (``None``: one over `devices`).
    - `shard_mode`: ``"dispatch"`` or ``"spmd"``.
    - `compiler_options`: ``{method: frozen XLA options}`` (see ``freeze_options``).
    - `compile_threads`: threads compiling at once (1: each program compiled in the calling
      thread when it is first needed).
    - `solve_dtype`: passed to :func:`study_function`.
    """

    def __init__(
        self,
        devices: Sequence | None,
        mesh: Mesh | None,
        shard_mode: str,
        compiler_options: dict,
        compile_threads: int = 1,
        solve_dtype=None,
    ):
        if shard_mode not in SHARD_MODES:
            raise ValueError(f"shard_mode must be 'dispatch' or 'spmd', got {shard_mode!r}")
        if int(compile_threads) < 1:
            raise ValueError(f"compile_threads must be >= 1, got {compile_threads}")
        self.multiprocess = jax.process_count() > 1
        if mesh is not None:
            devices = list(mesh.devices.flat)
        elif devices is None:
            spmd_all = self.multiprocess and shard_mode == "spmd"
            devices = jax.devices() if spmd_all else jax.local_devices()
        devices = list(devices)
        if not devices:
            raise ValueError("no devices given")
        self.mode = shard_mode
        self.mesh = None
        if shard_mode == "spmd":
            self.mesh = mesh or Mesh(np.array(devices), ("trials",), axis_types=(AxisType.Auto,))
            self.devices = list(self.mesh.devices.flat)
        else:  # this process's own devices
            self.devices = [d for d in devices if d.process_index == jax.process_index()]
        self.single = len(self.devices) == 1 and not self.multiprocess
        self.options = compiler_options
        self.threads = int(compile_threads)
        self.solve_dtype = solve_dtype
        self._pool: ThreadPoolExecutor | None = None
        self._compiled: dict = {}
        self._pending: dict = {}  # key -> (tag, fn, specs, options, future or None)
        self.compile_seconds: dict[str, float] = {}  # per tag: tracing + XLA compile
        self.compile_wall = 0.0  # time spent tracing or waiting for a compile

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    def describe(self) -> dict:
        """The placement, for :attr:`StudyResult.info`."""
        return {
            "shard_mode": "single" if self.single else self.mode,
            "platform": self.devices[0].platform,
            "devices": [str(d) for d in self.devices],
            "process_count": jax.process_count(),
            "compile_threads": self.threads,
        }

    def close(self) -> None:
        """Stop the compile threads (compiles still running finish on their own)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    # ------------------------------------------------------------------------- the plan

    def _plan(self, method, map_mode, map_batch_size, shape, dtype):
        """``(padded length, jitted fn, [(key, sharding, piece length)])`` of a chunk whose
        ``A`` has ``shape`` (problems first): one entry per program the chunk runs."""
        per = map_batch_size if map_mode == "map" else 1
        share = self.n_devices * (jax.process_count() if self.mode == "dispatch" else 1)
        q = per * share
        Lp = math.ceil(shape[0] / q) * q
        sig = (method, map_mode, map_batch_size, Lp, tuple(shape[1:]), str(dtype))
        if self.mode == "spmd":
            groups = self.n_devices if map_mode == "map" else 1
            sharding = NamedSharding(self.mesh, PartitionSpec(self.mesh.axis_names[0]))
            fn = _jitted(method, map_mode, map_batch_size, groups, self.solve_dtype)
            return Lp, fn, [((*sig, "spmd", id(self.mesh)), sharding, Lp)]
        fn = _jitted(method, map_mode, map_batch_size, 1, self.solve_dtype)
        piece = Lp // share
        plan = [((*sig, d.id), SingleDeviceSharding(d), piece) for d in self.devices]
        return Lp, fn, plan

    # ---------------------------------------------------------------------- compiling

    def prepare(self, method, map_mode, map_batch_size, args, tag) -> None:
        """Ask for the programs :meth:`run` needs for ``args`` (their shapes and dtypes only);
        with worker threads their compiles start now."""
        _, fn, plan = self._plan(method, map_mode, map_batch_size, args[0].shape, args[0].dtype)
        options = self.options.get(method, ())
        for key, sharding, length in plan:
            if key in self._compiled or key in self._pending:
                continue
            specs = [
                jax.ShapeDtypeStruct((length, *x.shape[1:]), x.dtype, sharding=sharding)
                for x in args
            ]
            future = None
            if self.threads > 1:
                t0 = time.perf_counter()
                lowered = fn.lower(*specs)  # tracing holds the GIL; XLA's compile does not
                self._add(tag, time.perf_counter() - t0)
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="jaxcal")
                future = self._pool.submit(self._compile, lowered, options)
            self._pending[key] = (tag, fn, specs, options, future)

    @staticmethod
    def _compile(lowered, options):
        t0 = time.perf_counter()
        compiled = lowered.compile(dict(options) or None)
        return compiled, time.perf_counter() - t0

    def _add(self, tag, seconds):
        self.compile_seconds[tag] = self.compile_seconds.get(tag, 0.0) + seconds
        self.compile_wall += seconds

    def _executable(self, key):
        """The compiled program of ``key``, compiling it or waiting for its compile."""
        if key in self._compiled:
            return self._compiled[key]
        tag, fn, specs, options, future = self._pending.pop(key)
        t0 = time.perf_counter()
        if future is None:
            compiled = fn.lower(*specs).compile(dict(options) or None)
            seconds = time.perf_counter() - t0
        else:
            compiled, seconds = future.result()
        self.compile_seconds[tag] = self.compile_seconds.get(tag, 0.0) + seconds
        self.compile_wall += time.perf_counter() - t0
        self._compiled[key] = compiled
        return compiled

    # ------------------------------------------------------------------------ running

    def run(self, method, map_mode, map_batch_size, args, tag) -> np.ndarray:
        """Errors ``(L, 6)`` (NumPy) of ``method`` on the problems ``args = (A, B, X, Z, w)``."""
        L = args[0].shape[0]
        Lp, _, plan = self._plan(method, map_mode, map_batch_size, args[0].shape, args[0].dtype)
        self.prepare(method, map_mode, map_batch_size, args, tag)
        if self.mode == "spmd":
            ((key, sharding, _),) = plan
            if self.multiprocess:  # every process holds the same chunk: take its shards
                host = [np.asarray(_pad_rows(x, Lp)) for x in args]
                placed = [
                    jax.make_array_from_callback(h.shape, sharding, lambda i, h=h: h[i])
                    for h in host
                ]
            else:
                placed = [jax.device_put(_pad_rows(x, Lp), sharding) for x in args]
            return _gather(self._executable(key)(*placed))[:L]

        padded = [_pad_rows(x, Lp) for x in args]
        first = jax.process_index() * len(plan)
        outs = []
        for i, (key, sharding, piece) in enumerate(plan):
            start = (first + i) * piece
            rows = padded if piece == Lp else [x[start : start + piece] for x in padded]
            placed = [jax.device_put(x, sharding) for x in rows]
            outs.append(self._executable(key)(*placed))  # asynchronous: the next one starts
        local = np.concatenate([np.asarray(o) for o in outs])
        if self.multiprocess:
            from jax.experimental import multihost_utils

            local = np.asarray(multihost_utils.process_allgather(local, tiled=True))
        return local[:L]
