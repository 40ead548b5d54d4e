"""Large batches of problems solved a chunk at a time: a ``lax.map`` over equal chunks, each
chunk ``vmap``-ed. Every problem gets the same computation as under a plain ``vmap``; the
chunks bound the size of the arrays each small operation runs over (see
``docs/design-refinement.md``).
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
    on the whole batch. The batch is padded to equal chunks with copies of its last problem
    (no remainder solved beside the loop)."""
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
    ``chunked`` in chunks of :func:`chunk_size` problems (the same per-problem result)."""
    vec = jnp.vectorize(single, signature="(n,4,4),(n,4,4),(n)->(4,4),(4,4)")
    batch = A.shape[:-3]
    if not chunked or not batch:
        return vec(A, B, w)
    return map_in_chunks(vec, batch, A, B, w, chunk=chunk_size(A.shape[-3]))
