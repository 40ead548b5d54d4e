"""Whether the covariance of a calibration says that ``X`` and ``Z`` are well determined.

:func:`determination` reads the 12 x 12 covariance of :class:`jaxcal.Calibration` block by
block (the marginal covariances of ``t_X``, ``R_X``, ``t_Z``, ``R_Z``), finds each block's
principal axes and standard deviations, and marks as weak every principal direction whose
one standard deviation exceeds a bound. :func:`weak_directions` and
:func:`weak_coordinate_names` put the result into words. The choice of the default bounds
is measured in ``benchmarks/bench_verdict.py`` and explained in ``docs/verdict.md``.
"""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ..linear._solution import translation_scale
from ._status import status_name

#: The four blocks of the tangent ``(rho_X, omega_X, rho_Z, omega_Z)``, in order.
BLOCK_NAMES = ("t_X", "R_X", "t_Z", "R_Z")
#: Names of the 12 tangent coordinates of ``(X, Z)``: ``X_true = X exp(dx)``, body frame.
TANGENT_NAMES = tuple(f"{b}.{c}" for b in BLOCK_NAMES for c in "xyz")

#: Default bound on the one-sigma rotation error of ``X`` and ``Z``, about any axis (degrees).
MAX_ROTATION_STD_DEG = 1.0
#: Default bound on the one-sigma translation error of ``X`` and ``Z``, along any direction,
#: as a fraction of the data's translation scale (the RMS length of the pose translations).
MAX_RELATIVE_TRANSLATION_STD = 0.01
#: A coordinate is weak when it carries at least this share (absolute component of the
#: unit axis) of a weak principal direction.
COORDINATE_SHARE = 0.3


class Determination(eqx.Module):
    """Result of :func:`determination`; leading batch axes, if any, lead every field.

    ``poorly_determined``: some principal direction of ``t_X``, ``R_X``, ``t_Z`` or ``R_Z``
    has a one-sigma error above its bound. ``weak``: 12 bools over
    :data:`jaxcal.TANGENT_NAMES`, the coordinates that carry a weak direction.
    ``principal_std`` ``(4, 3)``: per block (:data:`BLOCK_NAMES`) the one-sigma error along
    its principal axes, largest first (translations in input units, rotations in degrees).
    ``principal_axes`` ``(4, 3, 3)``: ``[k, j]`` is the unit axis of ``principal_std[k, j]``
    (translations in the parent frame of ``X`` / ``Z``, as the components of ``t``;
    rotations about body-frame axes, as ``X_rotation_std_deg``), its largest component
    positive. ``principal_weak`` ``(4, 3)``: which of them exceed the bound. ``bound`` ``(4,)``:
    the bound used per block (input units, degrees).
    """

    poorly_determined: Bool[Array, "*batch"]
    weak: Bool[Array, "*batch 12"]
    principal_std: Float[Array, "*batch 4 3"]
    principal_axes: Float[Array, "*batch 4 3 3"]
    principal_weak: Bool[Array, "*batch 4 3"]
    bound: Float[Array, "*batch 4"]


def _block_eigen(C):
    """Eigenvalues (descending, >= 0) and unit eigenvectors (rows) of symmetric 3 x 3 ``C``,
    computed on ``C`` divided by its largest entry, so that huge or tiny values stay finite."""
    m = jnp.max(jnp.abs(C), axis=(-2, -1), keepdims=True)
    m = jnp.where(m > 0, m, 1.0)
    Cn = C / m
    lam, V = jnp.linalg.eigh(0.5 * (Cn + jnp.swapaxes(Cn, -1, -2)))
    lam = jnp.maximum(lam[..., ::-1], 0.0) * m[..., 0]
    axes = jnp.swapaxes(V, -1, -2)[..., ::-1, :]  # rows, largest eigenvalue first
    # Sign: largest component positive (a deterministic name for the same line).
    big = jnp.take_along_axis(axes, jnp.argmax(jnp.abs(axes), axis=-1)[..., None], axis=-1)
    return lam, axes * jnp.where(big < 0, -1.0, 1.0)


def determination(
    covariance: Float[ArrayLike, "*batch 12 12"],
    X: Float[ArrayLike, "*batch 4 4"],
    Z: Float[ArrayLike, "*batch 4 4"],
    scale: Float[ArrayLike, "*batch"] | None = None,
    *,
    max_rotation_std_deg: float | Float[ArrayLike, "*batch"] = MAX_ROTATION_STD_DEG,
    max_translation_std: float | Float[ArrayLike, "*batch"] | None = None,
    max_relative_translation_std: float | Float[ArrayLike, "*batch"] = (
        MAX_RELATIVE_TRANSLATION_STD
    ),
) -> Determination:
    """Whether ``X`` and ``Z`` are well determined, from their covariance.

    The marginal covariance of each of ``t_X``, ``R_X``, ``t_Z``, ``R_Z`` (a 3 x 3 block of
    `covariance`; the translation blocks turned into the parent frame, ``R C R^T``) is split
    into principal axes. A principal direction is *weak* when its one-sigma error exceeds
    the bound: `max_rotation_std_deg` for rotations, for translations `max_translation_std`
    or, when that is ``None``, ``max_relative_translation_std * scale``. The calibration is
    *poorly determined* when any direction is weak. A zero covariance (noise-free data) is
    never poorly determined: exact degeneracy is what ``Calibration.unobservable`` reports.
    A covariance with a non-finite entry is poorly determined in every direction.

    **Arguments:**

    - `covariance`: ``(..., 12, 12)`` over the tangent ``(rho_X, omega_X, rho_Z, omega_Z)``
      with ``X_true = X exp(dx)`` (input length units, radians): ``Calibration.covariance``.
    - `X`, `Z`: ``(..., 4, 4)`` the estimates (their rotations turn the translation blocks).
    - `scale`: ``(...)`` the data's translation scale, the RMS length of the translations of
      all ``A_i`` and ``B_i`` (:func:`pose_translation_scale`); needed unless
      `max_translation_std` is given.
    - `max_rotation_std_deg`: bound on the one-sigma rotation error about any axis, degrees.
    - `max_translation_std`: bound on the one-sigma translation error along any direction,
      input length units; ``None`` (default): relative to `scale`.
    - `max_relative_translation_std`: that bound as a fraction of `scale`.

    **Returns:**

    A :class:`Determination`. Pure: jittable and vmappable (the bounds may be traced).
    """
    C = jnp.asarray(covariance)
    dtype = C.dtype if jnp.issubdtype(C.dtype, jnp.floating) else jnp.zeros(()).dtype
    C = C.astype(dtype)
    X, Z = jnp.asarray(X, dtype), jnp.asarray(Z, dtype)
    if max_translation_std is None:
        if scale is None:
            raise ValueError("determination needs `scale` unless `max_translation_std` is given")
        t_bound = jnp.asarray(max_relative_translation_std, dtype) * jnp.asarray(scale, dtype)
    else:
        t_bound = jnp.asarray(max_translation_std, dtype)
    r_bound = jnp.asarray(max_rotation_std_deg, dtype)
    batch = C.shape[:-2]
    t_bound = jnp.broadcast_to(t_bound, batch)
    r_bound = jnp.broadcast_to(r_bound, batch)

    finite = jnp.all(jnp.isfinite(C), axis=(-2, -1))
    C = jnp.where(finite[..., None, None], C, 0.0)

    def block(i):
        return C[..., i : i + 3, i : i + 3]

    def turned(i, T):
        R = T[..., :3, :3]
        return R @ block(i) @ jnp.swapaxes(R, -1, -2)

    blocks = jnp.stack([turned(0, X), block(3), turned(6, Z), block(9)], axis=-3)
    lam, axes = _block_eigen(blocks)
    rot = jnp.broadcast_to(jnp.asarray([False, True, False, True]), (*batch, 4))
    std = jnp.sqrt(lam)
    std = jnp.where(rot[..., None], jnp.degrees(std), std)
    std = jnp.where(finite[..., None, None], std, jnp.inf)
    bound = jnp.where(rot, r_bound[..., None], t_bound[..., None])
    principal_weak = std > bound[..., None]
    share = jnp.abs(axes) >= COORDINATE_SHARE  # (..., 4, 3 directions, 3 coordinates)
    weak = jnp.any(share & principal_weak[..., None], axis=-2).reshape(*batch, 12)
    return Determination(
        poorly_determined=jnp.any(principal_weak, axis=(-2, -1)),
        weak=weak,
        principal_std=std,
        principal_axes=axes,
        principal_weak=principal_weak,
        bound=bound,
    )


def pose_translation_scale(
    A: Float[ArrayLike, "*batch n 4 4"],
    B: Float[ArrayLike, "*batch n 4 4"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> Float[Array, "*batch"]:
    """The data's translation scale: the weighted RMS length of the translations of all
    ``A_i`` and ``B_i`` (1 if they are all zero), as ``calibrate`` normalises them.

    **Arguments:** `A`, `B` ``(..., n, 4, 4)`` poses; `weights` ``(..., n)`` pose weights
    (default 1; poses of weight 0 do not count).

    **Returns:** ``(...)``, in input length units.
    """
    A, B = jnp.asarray(A), jnp.asarray(B)
    w = jnp.ones(A.shape[:-2], A.dtype) if weights is None else jnp.asarray(weights, A.dtype)
    scale = jnp.vectorize(translation_scale, signature="(n,i,j),(n,i,j),(n)->()")
    return scale(A, B, jnp.broadcast_to(w, A.shape[:-2]))


def weak_coordinate_names(weak: ArrayLike | Sequence[bool]) -> list[str]:
    """The names (:data:`jaxcal.TANGENT_NAMES`) of the coordinates marked in `weak`.

    **Arguments:** `weak`, 12 bools (``Determination.weak``, ``Calibration.unobservable``),
    unbatched.

    **Returns:** a list such as ``["t_X.z", "t_Z.z"]``.
    """
    mask = np.asarray(weak, dtype=bool)
    if mask.shape != (12,):
        raise ValueError(f"weak_coordinate_names takes 12 bools, got shape {mask.shape}")
    return [name for name, bad in zip(TANGENT_NAMES, mask, strict=True) if bad]


def weak_directions(det: Determination, units: str | None = None) -> str:
    """The weak directions of an unbatched :class:`Determination` in words.

    **Arguments:**

    - `det`: the result of :func:`determination` for one problem.
    - `units`: the name of the length unit (default ``"input units"``).

    **Returns:**

    A string such as ``"t_X along (0.00, 0.00, 1.00) 1σ 120 mm; R_X about (0.00, 0.00,
    1.00) 1σ 12 deg"`` (a block weak in all three directions reads ``"t_X in every
    direction, 1σ 80 to 300 mm"``), or ``""`` when nothing is weak.
    """
    std = np.asarray(det.principal_std, dtype=np.float64)
    axes = np.asarray(det.principal_axes, dtype=np.float64)
    bad = np.asarray(det.principal_weak, dtype=bool)
    if std.shape != (4, 3):
        raise ValueError(f"weak_directions needs an unbatched Determination, got {std.shape}")
    u = units or "input units"
    parts = []
    for k, name in enumerate(BLOCK_NAMES):
        unit = "deg" if name.startswith("R") else u
        word = "about" if name.startswith("R") else "along"
        if bad[k].any() and not np.isfinite(std[k]).all():
            parts.append(f"{name} (covariance not finite)")
            continue
        if bad[k].all():
            parts.append(f"{name} in every direction, 1σ {std[k, 2]:.3g} to {std[k, 0]:.3g} {unit}")
            continue
        for j in np.flatnonzero(bad[k]):
            axis = ", ".join(f"{v:.2f}" for v in np.round(axes[k, j], 2) + 0.0)
            parts.append(f"{name} {word} ({axis}) 1σ {std[k, j]:.3g} {unit}")
    return "; ".join(parts)


def _status_name(cal) -> str | None:
    """The status name of an unbatched calibration, ``None`` without a status or batched."""
    status = getattr(cal, "status", None)
    if status is None:
        return None
    try:
        return status_name(status)
    except ValueError:  # a batch of statuses
        return None


def _determination_of(cal, A, B, bounds) -> Determination | None:
    """:func:`determination` of an unbatched calibration on the host, or ``None`` without a
    covariance. The translation scale comes from ``cal.translation_scale``, else from ``A``,
    ``B``; without either (and without ``max_translation_std``) rotations alone are judged."""
    from ..geometry._host import float64

    cov = getattr(cal, "covariance", None)
    if cov is None or np.shape(cov) != (12, 12):
        return None
    bounds = dict(bounds)
    scale = getattr(cal, "translation_scale", None)
    with float64():
        if scale is None and A is not None and B is not None:
            scale = pose_translation_scale(np.asarray(A, np.float64), np.asarray(B, np.float64))
        if scale is None and bounds.get("max_translation_std") is None:
            bounds["max_translation_std"] = np.inf
        args = [np.asarray(v, np.float64) for v in (cov, cal.X, cal.Z)]
        return determination(*args, None if scale is None else np.float64(scale), **bounds)


def verdict(
    cal,
    *,
    A=None,
    B=None,
    units: str | None = None,
    weight_threshold: float = 0.5,
    pose_labels=None,
    excluded=(),
    **bounds,
) -> str:
    """The verdict on an unbatched :class:`jaxcal.Calibration`, in a few words.

    One of ``"good"``, ``"degenerate (<unobservable coordinates>)"``, ``"poorly determined
    (<weak directions>)"`` (:func:`determination` with `bounds`, or the status
    ``poorly_determined``), ``"outliers (<poses of robust weight below weight_threshold>)"``
    (after a poorly determined verdict when both hold), or ``"failed (<status>)"`` for
    a solve that did not succeed.

    **Arguments:**

    - `cal`: the calibration (or any object with its fields).
    - `A`, `B`: the poses, for the translation scale when `cal` does not hold one.
    - `units`: the name of the length unit; `pose_labels`: names of the poses (default the
      index); `excluded`: poses left out of the fit (never outliers).
    - `bounds`: keywords of :func:`determination` (``max_rotation_std_deg``, ...).

    **Returns:** the verdict as a ``str``.
    """
    name = _status_name(cal)
    X, Z = np.asarray(cal.X, np.float64), np.asarray(cal.Z, np.float64)
    unobs = getattr(cal, "unobservable", None)
    if name == "degenerate" or (unobs is not None and np.any(unobs)):
        names = weak_coordinate_names(unobs) if unobs is not None and np.any(unobs) else []
        return f"degenerate ({', '.join(names) or 'X and Z are not determined'})"
    if not (np.isfinite(X).all() and np.isfinite(Z).all()):
        return f"failed ({name or 'the solution is not finite'})"
    parts = []
    det = _determination_of(cal, A, B, bounds)
    poor = det is not None and bool(det.poorly_determined)
    if poor:
        parts.append(f"poorly determined ({weak_directions(det, units)})")
    elif det is None and name == "poorly_determined":
        mask = getattr(cal, "poorly_determined_directions", None)
        names = [] if mask is None else weak_coordinate_names(mask)
        parts.append(f"poorly determined ({', '.join(names) or 'see the standard deviations'})")
    w = getattr(cal, "weights", None)
    if w is not None:
        w = np.asarray(w, np.float64)
        skip = {int(i) for i in excluded}
        low = [int(i) for i in np.flatnonzero(w < weight_threshold) if int(i) not in skip]
        if low:
            labels = [str(i if pose_labels is None else pose_labels[i]) for i in low]
            parts.append(f"outliers (pose{'s' if len(low) > 1 else ''} {', '.join(labels)})")
    if not parts and name not in (None, "successful", "poorly_determined"):
        return f"failed ({name})"
    return "; ".join(parts) or "good"
