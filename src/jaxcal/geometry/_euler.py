"""Z-Y-Z Euler angles (the convention of Li, Wang & Wu's noise model).

Convention: ``angles = (a, b, c)`` in radians and

    ``R = Rz(a) Ry(b) Rz(c)``

i.e. *intrinsic* z-y'-z'' rotations (rotate by ``a`` about z, then by ``b`` about the new y,
then by ``c`` about the newest z), which is the same matrix as *extrinsic* z-y-z rotations
applied in the order ``c, b, a``. ``Rz``/``Ry`` are the usual active right-handed rotations,
``Rz(t) = [[cos t, -sin t, 0], [sin t, cos t, 0], [0, 0, 1]]``. This matches SciPy's
``Rotation.from_euler("ZYZ", [a, b, c])`` (upper case = intrinsic).

:func:`matrix_to_euler_zyz` returns ``b`` in ``[0, pi]`` and ``a, c`` in ``[-pi, pi]``. At the
gimbal-lock configurations ``b = 0`` (only ``a + c`` is defined) and ``b = pi`` (only
``a - c`` is defined) it returns the canonical choice ``c = 0``. Both functions broadcast over
leading batch dimensions and are jit/vmap/grad safe: values and gradients are finite
everywhere, the singular configurations included.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._shapes import trailing


def euler_zyz_to_matrix(angles: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix ``R = Rz(a) Ry(b) Rz(c)`` of Z-Y-Z Euler angles (intrinsic z-y'-z'').

    **Arguments:** ``angles``, ``(..., 3)``: ``(a, b, c)`` in radians.

    **Returns:** rotation matrices ``(..., 3, 3)``.
    """
    angles = trailing(angles, (3,), "euler_zyz_to_matrix", "angles")
    angles = jnp.asarray(angles)
    a, b, c = angles[..., 0], angles[..., 1], angles[..., 2]
    ca, sa = jnp.cos(a), jnp.sin(a)
    cb, sb = jnp.cos(b), jnp.sin(b)
    cc, sc = jnp.cos(c), jnp.sin(c)
    rows = [
        [ca * cb * cc - sa * sc, -ca * cb * sc - sa * cc, ca * sb],
        [sa * cb * cc + ca * sc, -sa * cb * sc + ca * cc, sa * sb],
        [-sb * cc, sb * sc, cb],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _wrap(angle):
    """``angle`` mapped to ``(-pi, pi]`` (gradient 1)."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def matrix_to_euler_zyz(R: Float[ArrayLike, "..."]) -> Float[Array, "*batch 3"]:
    """Z-Y-Z Euler angles ``(a, b, c)`` with ``R = Rz(a) Ry(b) Rz(c)``, ``b`` in ``[0, pi]``.

    Method (no ``arccos``/``arcsin``; every ``atan2`` is well conditioned where it is used):

    * ``b = atan2(sqrt(R02^2 + R12^2), R22)`` (safe square root: gradient 0 instead of
      ``nan`` at ``sin b = 0``).
    * The well-defined combination from the upper-left 2 x 2 block:
      ``a + c = atan2(R10 - R01, R00 + R11)`` (both scaled by ``1 + cos b >= 1``) when
      ``R22 >= 0``, else ``a - c = atan2(-(R10 + R01), R11 - R00)`` (scaled by
      ``1 - cos b >= 1``).
    * ``a = atan2(R12, R02)`` and ``c`` from the combination above. Near gimbal lock ``a`` is
      poorly determined, but it then only enters ``R`` multiplied by ``sin b``, while ``a + c``
      (resp. ``a - c``) is exact, so ``euler_zyz_to_matrix(matrix_to_euler_zyz(R))``
      reproduces ``R`` to round-off for every ``b``, ``1e-9`` and ``pi - 1e-9`` included.
    * When ``sin b <= eps`` (the dtype's machine epsilon) the configuration is treated as
      singular: ``c = 0`` and ``a`` is the combination (``a + c`` or ``a - c``). The
      reconstruction error of that choice is ``<= 2 sin b``, i.e. round-off.

    The gradient is finite everywhere (it grows like ``1 / sin b`` near gimbal lock, as the
    true derivative does, and is capped at ``~1 / eps``).

    **Arguments:** ``R``, rotation matrices ``(..., 3, 3)``.

    **Returns:** angles ``(..., 3)``: ``(a, b, c)``, ``b`` in ``[0, pi]``, ``a`` and ``c`` in
    ``[-pi, pi]``.
    """
    R = trailing(R, (3, 3), "matrix_to_euler_zyz", "R")
    R = jnp.asarray(R)
    eps = jnp.finfo(R.dtype).eps
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r22 = R[..., 2, 2]

    n2 = r02 * r02 + r12 * r12
    positive = n2 > 0
    sin_b = jnp.where(positive, jnp.sqrt(jnp.where(positive, n2, 1.0)), 0.0)
    b = jnp.arctan2(sin_b, r22)

    # a + c (cos b >= 0) or a - c (cos b < 0); the selected pair has norm >= 1 for a rotation.
    upper = r22 >= 0
    y = jnp.where(upper, r10 - r01, -(r10 + r01))
    x = jnp.where(upper, r00 + r11, r11 - r00)
    nonzero = (x * x + y * y) > 0  # only false for a non-rotation input; keeps grads finite
    phi = jnp.arctan2(jnp.where(nonzero, y, 0.0), jnp.where(nonzero, x, 1.0))

    regular = n2 > eps * eps
    a_regular = jnp.arctan2(jnp.where(regular, r12, 0.0), jnp.where(regular, r02, 1.0))
    a = jnp.where(regular, a_regular, phi)  # singular: c = 0, a = a + c (or a - c)
    c = _wrap(jnp.where(upper, phi - a, a - phi))
    return jnp.stack([a, b, c], axis=-1)
