"""Input checks for pose pairs: Python errors outside ``jit``, a status code inside it."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._so3 import is_rotation_error

#: Default tolerance on ``max |R^T R - I|`` and ``|det R - 1|``. Poses printed with six
#: decimals (as most robot controllers and calibration tools write them) are orthonormal to
#: about 1e-6; a scaled, sheared or transposed-translation matrix is off by far more.
RIGID_TOLERANCE = 1e-4

#: Status codes of :func:`pose_pairs_status` (0 means the input is usable).
POSES_OK = 0
POSES_NONFINITE = 1
POSES_NOT_RIGID = 2


def is_traced(*xs) -> bool:
    """True if any argument is a JAX tracer (inside ``jit``, ``vmap`` or ``grad``)."""
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def as_pose_array(x, name: str) -> Array:
    """``x`` as a floating JAX array of shape ``(..., n, 4, 4)``, or a ``ValueError``."""
    arr = jnp.asarray(x)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.zeros(()).dtype)
    if arr.ndim < 3 or arr.shape[-2:] != (4, 4):
        raise ValueError(
            f"{name} must be an array of 4x4 homogeneous transforms with shape (..., n, 4, 4); "
            f"got shape {tuple(arr.shape)}"
        )
    return arr


def _where(name: str, index: tuple[int, ...]) -> str:
    *batch, pose = index
    if batch:
        return f"{name}[{', '.join(map(str, index))}] (pose {pose} of problem {tuple(batch)})"
    return f"{name}[{pose}] (pose {pose})"


def check_poses(T, name: str = "A", atol: float = RIGID_TOLERANCE, used=None) -> None:
    """Raise ``ValueError`` naming the first pose of ``T`` that is not a rigid transform.

    Checks: all entries finite; last row ``[0, 0, 0, 1]`` (within ``atol``); rotation block
    orthonormal (``max |R^T R - I| <= atol``) with ``det R = +1`` (within ``atol``).
    Does nothing for traced values (inside ``jit``), where values are unknown. ``used``
    (bools, ``T.shape[:-2]``): check only those poses (the others have weight 0).
    """
    if is_traced(T) or is_traced(used):
        return
    T = np.asarray(T, dtype=np.float64)
    if used is not None:
        T = np.where(np.asarray(used)[..., None, None], T, np.eye(4))
    finite = np.isfinite(T).all(axis=(-2, -1))
    if not finite.all():
        idx = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{_where(name, idx)} contains non-finite values (nan or inf)")
    last = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    if (last > atol).any():
        idx = tuple(int(i) for i in np.argwhere(last > atol)[0])
        raise ValueError(
            f"{_where(name, idx)}: last row must be [0, 0, 0, 1], got {T[idx][3].tolist()}"
        )
    R = T[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    if (ortho > atol).any():
        idx = tuple(int(i) for i in np.argwhere(ortho > atol)[0])
        raise ValueError(
            f"{_where(name, idx)}: rotation block is not orthonormal "
            f"(max |R^T R - I| = {ortho[idx]:.3g} > tolerance {atol:g}); "
            "is it a rigid transform, in the right layout "
            "(row-major, translation in the last column)?"
        )
    det = np.linalg.det(R)
    if (np.abs(det - 1.0) > atol).any():
        idx = tuple(int(i) for i in np.argwhere(np.abs(det - 1.0) > atol)[0])
        raise ValueError(
            f"{_where(name, idx)}: rotation block has determinant {det[idx]:.6g}, expected +1 "
            "(a reflection, not a rotation)"
        )


def check_pose_pairs(
    A,
    B,
    atol: float = RIGID_TOLERANCE,
    min_poses: int = 3,
    used=None,
    needed_for: str = "to solve A_i X = Z B_i",
    noun: str = "pose pairs",
) -> None:
    """Validate the pose pairs of ``A_i X = Z B_i``; raise ``ValueError`` naming the problem.

    Checks that ``A`` and ``B`` have the shape ``(..., n, 4, 4)``, the same shape, and
    ``n >= min_poses``; and that every pose is a rigid transform: finite, last row
    ``[0, 0, 0, 1]``, rotation block orthonormal (``max |R^T R - I| <= atol``) with
    ``det R = +1`` (within ``atol``). Shapes are always checked (they are static under
    ``jit``); values only for concrete arrays (outside ``jit``; traced values are unknown,
    see :func:`pose_pairs_status` for a check inside ``jit``).

    **Arguments:**

    - ``A``, ``B``: the pose pairs, ``(..., n, 4, 4)``.
    - ``atol``: tolerance of the rigidity checks (default :data:`RIGID_TOLERANCE`).
    - ``min_poses``: fewest pose pairs accepted.
    - ``used``: optional booleans ``(..., n)``; only the poses it marks are checked (the
      others have weight 0 and may hold anything).
    - ``needed_for``, ``noun``: the wording of the too-few message (``"at least 3 pose pairs
      are needed to solve A_i X = Z B_i"``).

    **Returns:** ``None``; raises ``ValueError`` naming the first bad pose, e.g.
    ``"A[2] (pose 2) contains non-finite values (nan or inf)"``.
    """
    A = as_pose_array(A, "A")
    B = as_pose_array(B, "B")
    if A.shape != B.shape:
        if A.shape[-3] != B.shape[-3]:
            raise ValueError(
                f"A and B must hold the same number of poses: A has {A.shape[-3]}, "
                f"B has {B.shape[-3]}"
            )
        raise ValueError(
            f"A and B must have the same batch shape: got {tuple(A.shape)} and {tuple(B.shape)}"
        )
    if A.shape[-3] < min_poses:
        raise ValueError(f"at least {min_poses} {noun} are needed {needed_for}, got {A.shape[-3]}")
    check_poses(A, "A", atol, used)
    check_poses(B, "B", atol, used)


def as_pose_weights(
    weights,
    A: Array,
    check: bool = True,
    min_positive: int = 3,
    needed_for: str = "to solve A_i X = Z B_i",
    noun: str = "poses",
) -> Array:
    """Per-pose weights of shape ``A.shape[:-2]`` (``(..., n)``), ones when ``weights`` is None.

    Weights are relative (scaling them all changes no estimate); a weight of 0 drops the
    pose from the fit. Outside ``jit`` (with ``check``) a ``ValueError`` names the first
    weight that is negative or non-finite and any problem with fewer than ``min_positive``
    positive weights (the message counts ``noun`` and says they are ``needed_for``).
    """
    shape = A.shape[:-2]
    if weights is None:
        return jnp.ones(shape, A.dtype)
    w = jnp.asarray(weights)
    if w.ndim == 0 or w.shape[-1] != shape[-1]:
        raise ValueError(
            f"weights must have one entry per pose, shape (..., {shape[-1]}) broadcastable to "
            f"{shape}; got shape {tuple(w.shape)}"
        )
    try:
        w = jnp.broadcast_to(w, shape).astype(A.dtype)
    except ValueError:
        raise ValueError(
            f"weights of shape {tuple(w.shape)} do not broadcast to the poses' {shape}"
        ) from None
    if check and not is_traced(w):
        wn = np.asarray(w, dtype=np.float64)
        bad = ~np.isfinite(wn) | (wn < 0)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{_where('weights', idx)} is {wn[idx]!r}; pose weights must be finite and >= 0"
            )
        positive = (wn > 0).sum(axis=-1)
        if (positive < min_positive).any():
            idx = tuple(int(i) for i in np.argwhere(positive < min_positive)[0])
            where = f" of problem {idx}" if idx else ""
            raise ValueError(
                f"only {int(positive[idx])} {noun}{where} have a positive weight; "
                f"at least {min_positive} are needed {needed_for}"
            )
    return w


def drop_unused_poses(A, B, w) -> tuple[Array, Array]:
    """``A``, ``B`` with every pose of weight 0 replaced by the identity, so that whatever it
    held (nan, garbage) cannot reach a weighted sum (``0 * nan`` is nan) or its gradient."""
    keep = (jnp.asarray(w) > 0)[..., None, None]
    return jnp.where(keep, A, jnp.eye(4, dtype=A.dtype)), jnp.where(
        keep, B, jnp.eye(4, dtype=B.dtype)
    )


def pose_pairs_status(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    atol: float = RIGID_TOLERANCE,
    weights: Float[ArrayLike, "..."] | None = None,
) -> Int[Array, "*batch"]:
    """The checks of :func:`check_pose_pairs` on values, as a status code per problem
    (jittable: for use inside ``jit``, where nothing can be raised).

    **Arguments:**

    - ``A``, ``B``: the pose pairs, ``(..., n, 4, 4)``.
    - ``atol``: tolerance on ``max |R^T R - I|``, ``|det R - 1|`` and the last row.
    - ``weights``: optional per-pose weights ``(..., n)``; poses of weight 0 are not checked.

    **Returns:** integers ``(...,)``: ``POSES_OK`` (0), ``POSES_NONFINITE`` (1, some pose has
    a nan or inf; takes precedence) or ``POSES_NOT_RIGID`` (2).
    """
    if weights is not None:
        A, B = drop_unused_poses(A, B, weights)

    def bad_rigid(T):
        rotation = is_rotation_error(T[..., :3, :3])
        last = jnp.broadcast_to(
            jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=T.dtype), T[..., 3, :].shape
        )
        row = jnp.max(jnp.abs(T[..., 3, :] - last), axis=-1)
        return jnp.any((rotation > atol) | (row > atol), axis=-1)

    nonfinite = ~(
        jnp.all(jnp.isfinite(A), axis=(-3, -2, -1)) & jnp.all(jnp.isfinite(B), axis=(-3, -2, -1))
    )
    not_rigid = bad_rigid(A) | bad_rigid(B)
    return jnp.where(nonfinite, POSES_NONFINITE, jnp.where(not_rigid, POSES_NOT_RIGID, POSES_OK))
