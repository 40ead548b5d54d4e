"""Large batches of problems on CPU, solved a chunk of a few hundred at a time.

A solver ``vmap``-ed over ten thousand problems runs each of its small operations over
arrays of ten thousand matrices, which spill out of the CPU's caches. On a 2-core CPU
(jax 0.10.2, float64, 10 000 problems, best of 7 interleaved, two runs) the Kronecker
solver took 9.3-10.0 / 10.3-11.2 / 14.5-17.0 us per problem at n = 10 / 20 / 50
``vmap``-ed over the whole batch, and 5.1-7.1 / 7.4-7.6 / 13.5-15.8 us as a ``lax.map``
over chunks of 512 problems, each chunk ``vmap``-ed (chunks of 256: 6.5-7.9 / 8.5 /
13.1-15.2 us, of 1024: 7.6-8.2 / 8.1-9.0 / 14.5-16.5 us). The chunks run one after the
other (no two batched LAPACK kernels at once: see :mod:`jaxcal._xla_workaround`), so the
batch is padded to equal chunks with copies of its last problem instead of leaving a
remainder (which ``lax.map(batch_size=...)`` solves beside the loop).
"""

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

#: Most problems per chunk.
MAX_CHUNK = 512
#: Poses per chunk (``n`` x problems) above ``n = 20``: chunks of ~200 problems at n = 50.
CHUNK_POSES = 10240
#: Fewest problems per chunk (many tiny chunks pay the loop's per-step dispatch).
MIN_CHUNK = 64


def chunk_size(n: int) -> int:
    """Problems per chunk for problems of ``n`` poses."""
    return min(MAX_CHUNK, max(MIN_CHUNK, CHUNK_POSES // max(n, 1)))


def map_in_chunks(fn: Callable, batch: tuple[int, ...], *args, chunk: int):
    """``fn`` applied to ``args`` flattened over their common leading ``batch`` axes, as a
    ``lax.map`` over equal chunks of at most ``chunk`` problems (``fn`` takes and returns
    arrays with a leading chunk axis); outputs reshaped back to ``batch``. One chunk: ``fn``
    on the whole batch, on any backend."""
    size = math.prod(batch)
    count = -(-size // chunk)
    if count <= 1:
        return fn(*args)
    per = -(-size // count)
    pad = count * per - size

    def split(x):
        x = x.reshape(size, *x.shape[len(batch) :])
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
        return x.reshape(count, per, *x.shape[1:])

    def join(y):
        return y.reshape(count * per, *y.shape[2:])[:size].reshape(*batch, *y.shape[2:])

    return jax.tree_util.tree_map(join, map_each(fn, (count,), *(split(x) for x in args)))


def map_each(fn: Callable, batch: tuple[int, ...], *args):
    """``fn`` on one problem at a time: a ``lax.map`` over ``args`` flattened over their
    common leading ``batch`` axes, outputs reshaped back to ``batch``."""
    size = math.prod(batch)
    flat = tuple(x.reshape(size, *x.shape[len(batch) :]) for x in args)
    out = jax.lax.map(lambda xs: fn(*xs), flat)
    return jax.tree_util.tree_map(lambda y: y.reshape(*batch, *y.shape[1:]), out)


def vectorize_pose_problems(single: Callable, A, B, w, chunked: bool = True):
    """``single((n,4,4), (n,4,4), (n,)) -> ((4,4), (4,4))`` over the batch axes of ``A``,
    ``B`` (``(*batch, n, 4, 4)``) and ``w`` (``(*batch, n)``): ``jnp.vectorize``, with
    ``chunked`` in chunks of :func:`chunk_size` problems on CPU."""
    vec = jnp.vectorize(single, signature="(n,4,4),(n,4,4),(n)->(4,4),(4,4)")
    batch = A.shape[:-3]
    if not chunked or jax.default_backend() != "cpu" or not batch:
        return vec(A, B, w)
    return map_in_chunks(vec, batch, A, B, w, chunk=chunk_size(A.shape[-3]))
