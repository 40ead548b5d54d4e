"""Levenberg--Marquardt refinement of ``A_i X = Z B_i`` on SE(3): :func:`refine`.

Iterates are ``X = X_c exp(dx)``, ``Z = Z_c exp(dz)`` (right-multiplied tangent increments
``(rho, omega)``), so every iterate is a rigid transform. The residual of pose ``i`` is the
loop error ``E_i = (Z B_i)^-1 A_i X``; ``||A_i X - Z B_i||_F = ||E_i - I||_F`` exactly
(``Z B_i`` is rigid), block by block.

- ``weighting="paper"``: the 12 entries of the top of ``E_i - I``: minimises the paper's
  ``E = sum_i w_i ||A_i X - Z B_i||_F^2``.
- ``weighting="given"``: ``log(E_i)``, whitened by ``diag(sigma)^-1 Ad(G_i)`` for Gaussian
  noise ``xi`` of ``rotation_sigma`` (rad) and ``translation_sigma`` per coordinate in the
  frame ``G_i`` of :data:`NOISE_FRAMES` (``log(E_i) = Ad(G_i^-1) xi`` to first order).
- ``weighting="auto"``: the same whitening with the two scales estimated from the residuals,
  re-estimated for ``rounds`` rounds; with ``noise_frame=None`` the frame whose first-round
  fit has the smallest leave-one-out rotation error (ties within :data:`FRAME_TIE`: the
  smallest translation error) is kept. With the squared and trimmed losses the first
  rounds start at the Kronecker solution of the poses they fit, not at ``(X0, Z0)``, and
  the chosen frame's second round takes its scales and weights from its first round's
  fit and solves from ``(X0, Z0)``: frame, scales and optimum are the same from every start
  that reaches the basin.

Robust losses reweight poses each round by ``w_i = psi(u_i) / u_i`` (``u_i`` the whitened
residual norm; Huber or Cauchy), with the noise scales from the median residual of the poses
``inliers`` marks (default all; :func:`jaxcal.calibrate` passes :func:`jaxcal.consensus`'s
inliers). The covariance is ``H^-1`` of the whitened problem (``"given"``, ``"auto"``;
with the squared and trimmed losses, ``"auto"`` whitens it by the Student-t scales
``RSS_g / (nu_g - 2)``, ``nu_g`` the degrees of freedom of each scale's residuals after the
hat matrix's share) or the sandwich ``H^-1 M H^-1`` (``"paper"``). Design reasons:
``docs/design-refinement.md``.
"""

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..geometry._validate import drop_unused_poses
from ..linear._solution import prepare_pose_pairs
from ._noise import LOSS_SCALES, NOISE_FRAMES
from ._rounds import FRAME_TIE, refine_single
from ._sensor import sensor_frames

__all__ = ["FRAME_TIE", "NOISE_FRAMES", "POSE_BUCKETS", "Refinement", "pose_bucket", "refine"]

#: Pose counts the pose axis is padded to (then multiples of :data:`BUCKET_STEP`): a loop
#: over many ``n`` compiles one program per bucket, not one per ``n``.
POSE_BUCKETS = (8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256)
#: Above the last bucket, pose counts are padded to a multiple of this.
BUCKET_STEP = 128


def pose_bucket(n: int) -> int:
    """The padded pose count for ``n`` poses: the smallest of :data:`POSE_BUCKETS` that holds
    ``n``, else the next multiple of :data:`BUCKET_STEP`.

    **Arguments:**

    - `n`: the number of poses.

    **Returns:**

    The bucket size, ``>= n``.
    """
    for size in POSE_BUCKETS:
        if n <= size:
            return size
    return -(-n // BUCKET_STEP) * BUCKET_STEP


def pad_poses(A, B, w, size: int):
    """``A``, ``B`` (``(..., n, 4, 4)``) and the weights ``w`` (``(..., n)``) padded along
    the pose axis to ``size`` poses with identity poses of weight 0 (which every part of
    the fit leaves out)."""
    pad = size - A.shape[-3]
    if pad == 0:
        return A, B, w
    eye = jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), (*A.shape[:-3], pad, 4, 4))
    cat = lambda a, b: jnp.concatenate([a, b], axis=-3)  # noqa: E731
    return cat(A, eye), cat(B, eye), pad_weights(w, size)


def pad_weights(w, size: int):
    """Per-pose values ``w`` (``(..., n)``) padded with zeros to ``size`` poses."""
    zeros = jnp.zeros((*w.shape[:-1], size - w.shape[-1]), w.dtype)
    return jnp.concatenate([w, zeros], axis=-1)


@jax.custom_jvp
def primal_barrier(x):
    """``jax.lax.optimization_barrier(x)`` on the values only: tangents pass through
    unbarriered, so that a caller's derivative of some outputs drops the others' tangents.

    **Arguments:** `x`: a pytree of arrays.

    **Returns:** `x`.
    """
    return jax.lax.optimization_barrier(x)


@primal_barrier.defjvp
def _primal_barrier_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return primal_barrier(x), dx


def over_batch(fn, batch_ndim: int, in_axes=0):
    """``fn`` of one problem ``jax.vmap``-ed over ``batch_ndim`` leading axes (``in_axes``
    as for ``jax.vmap``): a leading batch runs exactly what a caller's ``vmap`` runs (and
    shares its compiled program)."""
    for _ in range(batch_ndim):
        fn = jax.vmap(fn, in_axes=in_axes)
    return fn


def shared_or_batched(x, core_ndim: int, batch: tuple[int, ...]):
    """``(x, None)`` when ``x`` has no batch axes (one value for every problem, as a
    caller's ``vmap`` sees an unmapped argument), else ``(x broadcast to batch, 0)``."""
    if x.ndim == core_ndim:
        return x, None
    return jnp.broadcast_to(x, (*batch, *x.shape[x.ndim - core_ndim :])), 0


def shared_weights(pose_weights, weights, batch: tuple[int, ...]):
    """The pose weights as the caller gave them: ``(n,)`` when they are the same for every
    problem of the batch (``weights`` ``None`` or ``(n,)``), else ``(*batch, n)``."""
    if batch and (weights is None or jnp.ndim(weights) == 1):
        return pose_weights[(0,) * len(batch)]
    return pose_weights


class Refinement(eqx.Module):
    """Result of :func:`refine` (batch dimensions lead every field).

    ``X``, ``Z``: refined transforms. ``E``: the paper's ``sum_i w_i ||A_i X - Z B_i||_F^2``
    at them (``w_i`` the pose weights given to :func:`refine`, default 1). ``objective``: the
    minimised weighted sum of squares. ``weights``: final robust weight of each pose (1 for
    the squared loss; computed for poses of pose weight 0 too, which the fit ignores).
    ``noise_std``: (translation, rotation) noise scales of the loop error per coordinate
    (input length units, radians): estimated (``"auto"``; ``sqrt(RSS_g / nu_g)`` for the
    squared and trimmed losses), given (``"given"``), or the RMS of the residuals
    (``"paper"``). ``information``: ``J^T J`` of the whitened problem,
    12 x 12 over ``(dx, dz)`` with translations in input units. ``num_steps``: LM steps over
    all rounds. ``result``: optimistix status of the last solve. ``noise_frame``: index into
    :data:`NOISE_FRAMES` of the frame whose whitening was used (``-1`` for ``"paper"``).
    ``frame_held_out``: ``(4, 2)``, per frame, the leave-one-out loop error that chose it
    (rotation in degrees, translation in input units; RMS over the poses after the first
    round for the squared loss and for the trimmed one below ``MIN_ROBUST_POSES`` poses,
    trimmed mean after all rounds for the robust ones); zeros unless
    the frame was chosen (``"auto"`` with ``noise_frame=None``).
    """

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]
    E: Float[Array, "*batch"]
    objective: Float[Array, "*batch"]
    weights: Float[Array, "*batch n"]
    noise_std: Float[Array, "*batch 2"]
    information: Float[Array, "*batch 12 12"]
    covariance: Float[Array, "*batch 12 12"]
    num_steps: Int[Array, "*batch"]
    result: optx.RESULTS
    noise_frame: Int[Array, "*batch"]
    frame_held_out: Float[Array, "*batch 4 2"]
    sensor_std: Float[Array, "*batch 6"]


def refine(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    X0: Float[ArrayLike, "..."],
    Z0: Float[ArrayLike, "..."],
    *,
    weighting: str = "auto",
    rotation_sigma: float | None = None,
    translation_sigma: float | None = None,
    noise_frame: str | None = None,
    loss: str = "squared",
    loss_scale: float | None = None,
    rounds: int = 4,
    max_steps: int = 100,
    weights: Float[ArrayLike, "..."] | None = None,
    inliers: Bool[ArrayLike, "..."] | None = None,
    frame_start: tuple | None = None,
    setup: str | tuple[str, ...] = "eye-in-hand",
    check: bool = True,
) -> Refinement:
    """Refine ``(X0, Z0)`` by Levenberg--Marquardt on SE(3) (see the module docstring).

    **Arguments:**

    - `A`, `B`: ``(..., n, 4, 4)`` poses ``A_i``, ``B_i`` of ``A_i X = Z B_i``; leading
      axes are a batch.
    - `X0`, `Z0`: ``(..., 4, 4)`` start (e.g. a linear solution), broadcast over the batch.
    - `weighting`: ``"auto"`` (default) whitens ``log((Z B_i)^-1 A_i X)`` by a rotation and a
      translation noise scale estimated from the residuals, ``rounds`` times, in
      `noise_frame` (``None``: chosen, see the module docstring); ``"given"`` uses
      `rotation_sigma` (radians) and `translation_sigma` (input length units) per
      coordinate in `noise_frame` (default ``"X.source"``); ``"paper"`` minimises
      ``E = sum_i w_i ||A_i X - Z B_i||_F^2``; ``"sensor"`` whitens each pose by the
      loop-error covariance of robot noise in the flange frame and camera noise in the
      camera frame (six variances estimated by restricted maximum likelihood each round,
      :mod:`jaxcal.refinement._sensor`; ``Refinement.sensor_std``).
    - `setup`: where the sensors' frames are in ``A_i`` and ``B_i`` (``"sensor"`` only):
      ``"eye-in-hand"`` or ``"eye-to-hand"`` for the pairs of :func:`jaxcal.pose_pairs`,
      or a pair ``(camera frame, flange frame)`` of :data:`NOISE_FRAMES` names, e.g.
      ``("Z.target", "Z.source")`` for OpenCV's ``A_i = T_cam<-board``,
      ``B_i = T_flange<-base``. A bad value is a ``ValueError``.
    - `loss`: ``"squared"``, ``"huber"`` or ``"cauchy"`` (iteratively reweighted per pose,
      threshold `loss_scale` on the whitened residual norm, default :data:`LOSS_SCALES`).
    - `rounds`, `max_steps`: reweighting rounds, LM steps per solve.
    - `weights`: ``(..., n)`` relative pose weights (default all 1); weight 0 leaves a pose
      out of the fit (the noise scales, covariance and leave-one-out count the poses of
      positive weight).
    - `inliers`: ``(..., n)`` bools, the poses whose median residual gives a robust loss's
      noise scales (default all; e.g. :func:`jaxcal.consensus`'s ``inliers``).
    - `frame_start`: ``(X, Z)``, each ``(..., 4, 4)``: where the first rounds of the frame
      choice start (``weighting="auto"``, ``noise_frame=None``, the squared and trimmed
      losses; ignored otherwise). Default ``None``: the Kronecker solution
      (:func:`jaxcal.kronecker`) of the poses of the first round (for the trimmed loss from
      ``MIN_ROBUST_POSES`` poses on, the `inliers`), solved here. A caller that has
      that solution already (:func:`jaxcal.calibrate`) passes it.
    - `check`: validate the poses and weights (``ValueError`` naming the pose; skipped for
      traced values).

    **Returns:**

    A :class:`Refinement`, batch axes leading every field.

    The pose axis is padded to :func:`pose_bucket` ``(n)`` poses (8, 12, 16, 24, 32, 48,
    64, 96, 128, 192, 256, then multiples of 128) with identity poses of weight 0, which
    change no result; per-pose outputs are cut back to ``n``. So one program is compiled per
    bucket, dtype and options. A leading batch runs as ``jax.vmap`` over the single-problem
    refinement: the program a caller's ``vmap`` runs. Differentiable in ``A``, ``B``, ``X0``,
    ``Z0`` (each LM solve by the implicit function theorem; the rounds and noise scales by
    the chain rule).
    """
    A, B, pose_weights = prepare_pose_pairs(A, B, check, weights)
    X0 = jnp.asarray(X0, A.dtype)
    Z0 = jnp.asarray(Z0, A.dtype)
    if weighting not in ("auto", "given", "paper", "sensor"):
        raise ValueError(
            f"weighting must be 'auto', 'given', 'paper' or 'sensor', got {weighting!r}"
        )
    frames = sensor_frames(setup)
    if weighting == "given" and noise_frame is None:
        noise_frame = "X.source"
    if noise_frame is not None and noise_frame not in NOISE_FRAMES:
        raise ValueError(f"noise_frame must be one of {NOISE_FRAMES}, got {noise_frame!r}")
    if loss not in LOSS_SCALES:
        raise ValueError(f"loss must be one of {sorted(LOSS_SCALES)}, got {loss!r}")
    if weighting == "given":
        if rotation_sigma is None or translation_sigma is None:
            raise ValueError("weighting='given' needs rotation_sigma and translation_sigma")
        if not (rotation_sigma > 0 and translation_sigma > 0):
            raise ValueError(
                f"noise scales must be positive, got rotation_sigma={rotation_sigma}, "
                f"translation_sigma={translation_sigma}"
            )
    sigmas = jnp.asarray([translation_sigma or 1.0, rotation_sigma or 1.0], dtype=A.dtype)
    n, batch = A.shape[-3], A.shape[:-3]
    pose_weights = shared_weights(pose_weights, weights, batch)
    inlier_weights = shared_weights(inlier_mask(inliers, A, check), inliers, batch)
    A, B, pose_weights = pad_poses(A, B, pose_weights, pose_bucket(n))
    inlier_weights = pad_weights(inlier_weights, pose_bucket(n))
    if frame_start is not None:
        frame_start = tuple(jnp.asarray(T, A.dtype) for T in frame_start)
        if check and (len(frame_start) != 2 or any(T.shape[-2:] != (4, 4) for T in frame_start)):
            raise ValueError("frame_start must be a pair (X, Z) of (..., 4, 4) transforms")
        (Xf, xf_axis), (Zf, zf_axis) = (shared_or_batched(T, 2, batch) for T in frame_start)
        frame_start, f_axes = (Xf, Zf), (xf_axis, zf_axis)
    else:
        f_axes = None
    (X0, x_axis), (Z0, z_axis), w_axis = (
        shared_or_batched(X0, 2, batch),
        shared_or_batched(Z0, 2, batch),
        None if pose_weights.ndim == 1 else 0,
    )
    solve = partial(
        _refine_jitted,
        weighting=weighting,
        loss=loss,
        loss_scale=LOSS_SCALES[loss] if loss_scale is None else float(loss_scale),
        rounds=int(rounds),
        max_steps=int(max_steps),
        frame=None if noise_frame is None else NOISE_FRAMES.index(noise_frame),
        sensor_frames=frames,
    )
    i_axis = None if inlier_weights.ndim == 1 else 0
    in_axes = (0, 0, x_axis, z_axis, w_axis, i_axis, None, f_axes)
    args = (A, B, X0, Z0, pose_weights, inlier_weights, sigmas, frame_start)
    out = over_batch(solve, len(batch), in_axes)(*args)
    return eqx.tree_at(lambda r: r.weights, out, out.weights[..., :n])


def inlier_mask(inliers, A, check: bool):
    """``inliers`` as 0/1 pose weights in ``A``'s dtype (all 1 when ``None``)."""
    if inliers is None:
        return jnp.ones(A.shape[:-2], A.dtype)
    inliers = jnp.asarray(inliers)
    if check and inliers.shape[-1:] != A.shape[-3:-2]:
        raise ValueError(f"inliers must have shape (..., {A.shape[-3]}), got {inliers.shape}")
    return jnp.broadcast_to(inliers, A.shape[:-2]).astype(A.dtype)


@eqx.filter_jit
def _refine_jitted(
    A, B, X0, Z0, pose_weights, inliers, sigmas, frame_start, **options
) -> Refinement:
    """:func:`refine` of one problem after validation and padding: one jitted program per
    pose bucket, dtype and set of ``options`` (static)."""
    # Barriers: inlined into a caller's jit, the program is compiled as it is alone (XLA
    # would otherwise fold the padding's constant poses into it and round differently).
    args = primal_barrier((A, B, X0, Z0, pose_weights, inliers, sigmas, frame_start))
    A, B, X0, Z0, pose_weights, inliers, sigmas, frame_start = args
    A, B = drop_unused_poses(A, B, pose_weights)
    args = (A, B, X0, Z0, pose_weights, inliers, sigmas, frame_start)
    out = Refinement(*refine_single(*args, **options))
    return primal_barrier(out)
