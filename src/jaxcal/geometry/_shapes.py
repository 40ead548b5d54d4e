"""Trailing-shape checks of the geometry functions' arguments.

JAX clamps out-of-bounds static indices instead of raising, so ``hat`` of a 2-vector would
silently read its last entry twice. Shapes are static, so these checks raise the same
``ValueError`` in plain calls and while tracing under ``jit``/``vmap``/``grad``, and never
change what is computed.
"""

import jax.numpy as jnp
from jaxtyping import Array


def trailing(x, shape: tuple[int, ...], function: str, argument: str) -> Array:
    """``x`` as a JAX array, or a ``ValueError`` if its last axes are not ``shape``.

    **Arguments:** ``x``, an array; ``shape``, the required trailing shape; ``function``,
    ``argument``: names for the message.

    **Returns:** ``jnp.asarray(x)``.
    """
    x = jnp.asarray(x)
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape) :]) != tuple(shape):
        want = ", ".join(["..."] + [str(d) for d in shape])
        raise ValueError(f"{function}: {argument} must have shape ({want}), got {tuple(x.shape)}")
    return x
