"""One call: linear initialisation, LM refinement, residuals, uncertainty and a status."""

import warnings
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..geometry._validate import (
    POSES_NONFINITE,
    POSES_NOT_RIGID,
    drop_unused_poses,
    is_traced,
    pose_pairs_status,
)
from ..linear._consensus import consensus_single
from ..linear._solution import prepare_pose_pairs, translation_scale
from ..refinement._noise import MIN_ROBUST_POSES, NOISE_FRAMES
from ..refinement._refine import (
    over_batch,
    pad_poses,
    pose_bucket,
    primal_barrier,
    refine,
    shared_weights,
)
from ..refinement._residuals import pose_residuals
from ..refinement._sensor import sensor_frames
from ._status import RESULTS
from ._verdict import (
    MAX_RELATIVE_TRANSLATION_STD,
    MAX_ROTATION_STD_DEG,
    determination,
    weak_coordinate_names,
)

#: An information eigenvalue below this fraction of the largest marks an unobservable
#: direction (translations normalised by the data's RMS translation, rotations in radians).
DEGENERACY_THRESHOLD = 1e-9


class Calibration(eqx.Module):
    """Result of :func:`calibrate`. Leading batch dimensions, if any, lead every field.

    Poses: ``X``, ``Z`` (4 x 4). Fit: ``E`` (the paper's ``sum_i ||A_i X - Z B_i||_F^2``),
    ``rotation_residuals_deg`` / ``translation_residuals`` per pose, ``weights`` per pose
    (robust loss; < 0.5 means down-weighted). Uncertainty: ``covariance`` 12 x 12 over the
    tangent ``(rho_X, omega_X, rho_Z, omega_Z)`` with ``X_true = X exp(dx)`` (input length
    units, radians), ``X_rotation_std_deg`` / ``Z_rotation_std_deg`` (body-frame axes) and
    ``X_translation_std`` / ``Z_translation_std`` (components of ``t``, input units).
    Conditioning: ``information_eigenvalues`` (ascending, of the information matrix in
    normalised units) and ``unobservable`` (12 bools: the coordinates that dominate the
    unobservable directions); ``poorly_determined_directions`` (12 bools: the coordinates
    of the directions whose one-sigma error exceeds the bounds of :func:`calibrate`, see
    :func:`jaxcal.determination`) and ``translation_scale`` (the RMS pose translation the
    relative bound uses). Solver: ``num_steps`` and ``status`` (a :class:`RESULTS`).
    Noise model: ``noise_std`` (translation in input units, rotation in radians, per
    coordinate), ``noise_frame`` (index into :data:`jaxcal.NOISE_FRAMES`, ``-1`` for the
    paper's weighting) and ``frame_held_out`` (per frame, the leave-one-out rotation (deg) and
    translation error that chose it; zeros when the frame was not chosen), see
    :class:`jaxcal.Refinement`.
    """

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]
    E: Float[Array, "*batch"]
    rotation_residuals_deg: Float[Array, "*batch n"]
    translation_residuals: Float[Array, "*batch n"]
    weights: Float[Array, "*batch n"]
    covariance: Float[Array, "*batch 12 12"]
    X_rotation_std_deg: Float[Array, "*batch 3"]
    X_translation_std: Float[Array, "*batch 3"]
    Z_rotation_std_deg: Float[Array, "*batch 3"]
    Z_translation_std: Float[Array, "*batch 3"]
    noise_std: Float[Array, "*batch 2"]
    noise_frame: Int[Array, "*batch"]
    frame_held_out: Float[Array, "*batch 4 2"]
    sensor_std: Float[Array, "*batch 6"]
    information_eigenvalues: Float[Array, "*batch 12"]
    unobservable: Bool[Array, "*batch 12"]
    poorly_determined_directions: Bool[Array, "*batch 12"]
    translation_scale: Float[Array, "*batch"]
    num_steps: Int[Array, "*batch"]
    status: RESULTS
    method: str = eqx.field(static=True)

    def unobservable_names(self) -> list[str]:
        """Names of the unobservable tangent coordinates (unbatched results only)."""
        if np.ndim(self.unobservable) != 1:
            raise ValueError("unobservable_names() needs an unbatched Calibration")
        return weak_coordinate_names(self.unobservable)

    def noise_frame_name(self) -> str | None:
        """The :data:`jaxcal.NOISE_FRAMES` entry used (``None`` for the paper's weighting;
        unbatched results only)."""
        k = np.asarray(self.noise_frame)
        if k.ndim != 0:
            raise ValueError("noise_frame_name() needs an unbatched Calibration")
        return None if int(k) < 0 else NOISE_FRAMES[int(k)]

    def downweighted_poses(self, threshold: float = 0.5) -> list[int]:
        """Indices of poses whose robust weight is below ``threshold`` (unbatched only)."""
        w = np.asarray(self.weights)
        if w.ndim != 1:
            raise ValueError("downweighted_poses() needs an unbatched Calibration")
        return [int(i) for i in np.flatnonzero(w < threshold)]


def _std_from_cov(cov, X, Z):
    def block(i):
        return cov[..., i : i + 3, i : i + 3]

    def rot_std(i):
        return jnp.degrees(jnp.sqrt(jnp.maximum(jnp.diagonal(block(i), axis1=-2, axis2=-1), 0.0)))

    def trans_std(i, T):
        R = T[..., :3, :3]
        C = R @ block(i) @ jnp.swapaxes(R, -1, -2)
        return jnp.sqrt(jnp.maximum(jnp.diagonal(C, axis1=-2, axis2=-1), 0.0))

    return rot_std(3), trans_std(0, X), rot_std(9), trans_std(6, Z)


def null_directions(Hn):
    """Eigen-analysis of an information matrix ``Hn`` in normalised units (translations over
    the data's RMS translation, rotations in radians): ``(lam, V, rel, mask, degenerate)``,
    its ascending eigenvalues and eigenvectors (columns), the eigenvalues over the largest,
    the coordinates that carry a large share (> 0.3) of a direction whose eigenvalue is below
    :data:`DEGENERACY_THRESHOLD` of the largest, and whether there is such a direction."""
    lam, V = jnp.linalg.eigh(0.5 * (Hn + jnp.swapaxes(Hn, -1, -2)))
    lam_max = jnp.max(lam, axis=-1, keepdims=True)
    null = lam < DEGENERACY_THRESHOLD * lam_max
    # A coordinate is unobservable if it carries a large share of some null direction.
    share = jnp.abs(V) * null[..., None, :].astype(V.dtype)
    mask = jnp.max(share, axis=-1) > 0.3
    rel = lam / jnp.where(lam_max > 0, lam_max, 1.0)
    return lam, V, rel, mask, jnp.any(null, axis=-1)


def _unobservable(information, s):
    """:func:`null_directions` of the 12 x 12 information matrix in normalised units."""
    ones = jnp.ones((*s.shape, 3), information.dtype)
    D = jnp.concatenate([s[..., None] * ones, ones, s[..., None] * ones, ones], axis=-1)
    _, _, rel, mask, degenerate = null_directions(information * D[..., :, None] * D[..., None, :])
    return rel, mask, degenerate


def _combine_status(result, degenerate, pstatus, poor):
    status = RESULTS.promote(result)
    # An answer the covariance cannot pin down is the verdict, also where the LM ran out of
    # steps in its flat directions.
    stopped = (
        (status == RESULTS.successful)
        | (status == RESULTS.max_steps_reached)
        | (status == RESULTS.nonlinear_max_steps_reached)
    )
    status = RESULTS.where(poor & stopped, RESULTS.poorly_determined, status)
    status = RESULTS.where(degenerate, RESULTS.degenerate, status)
    status = RESULTS.where(pstatus == POSES_NOT_RIGID, RESULTS.not_rigid_poses, status)
    return RESULTS.where(pstatus == POSES_NONFINITE, RESULTS.nonfinite_poses, status)


def calibrate(
    A: Float[ArrayLike, "..."],
    B: Float[ArrayLike, "..."],
    method: str = "kronecker",
    refine_solution: bool = True,
    *,
    weighting: str = "auto",
    rotation_sigma: float | None = None,
    translation_sigma: float | None = None,
    loss: str = "trimmed",
    loss_scale: float | None = None,
    rounds: int = 4,
    max_steps: int = 100,
    noise_frame: str | None = None,
    setup: str | tuple[str, ...] = "eye-in-hand",
    weights: Float[ArrayLike, "..."] | None = None,
    check: bool = True,
    warn: bool = True,
    max_rotation_std_deg: float = MAX_ROTATION_STD_DEG,
    max_translation_std: float | None = None,
    max_relative_translation_std: float = MAX_RELATIVE_TRANSLATION_STD,
) -> Calibration:
    """Solve ``A_i X = Z B_i``: a linear ``method``, then (by default) LM refinement.

    **Arguments:**

    - `A`, `B`: ``(..., n, 4, 4)`` poses ``A_i``, ``B_i`` of ``A_i X = Z B_i`` (frames: see
      the README); leading axes are a batch.
    - `method`: ``"kronecker"``, ``"dual_quaternion"``, ``"zhuang"`` or ``"shah"``: the
      solution without `refine_solution`, and the start of the refinement with
      ``loss="squared"``.
    - `refine_solution`: run :func:`jaxcal.refine` (with `weighting`, `loss` and the other
      keywords, see there); without it the covariance is that of the problem linearised at
      the linear solution.
    - `loss`: ``"trimmed"`` (default): start from :func:`jaxcal.consensus`, then each
      round fit the poses whose whitened loop error is within `loss_scale` (default 5.75,
      the 99.999% quantile of ``chi_6``) by the squared loss and drop the others (weight
      0); ``"huber"``, ``"cauchy"``: the same start, noise scales from the consensus
      inliers' median residual, reweighted poses. Below
      :data:`jaxcal.refinement.MIN_ROBUST_POSES` (14) poses the robust losses start from
      `method`'s solution and ``"trimmed"`` is the squared loss; ``"squared"``: every pose,
      from `method`'s solution (``docs/robustness.md``).
    - `weighting`, `setup`: the refinement's noise model (:func:`jaxcal.refine`): ``"auto"``
      (default), ``"sensor"`` (robot and camera noise; `setup` says where their frames are
      in ``A_i`` and ``B_i``), ``"given"``, ``"paper"``.
    - `weights`: ``(..., n)`` relative pose weights for the linear solver and the
      refinement; a pose of weight 0 is left out of the fit but still gets its residuals.
    - `check`: validate the poses outside ``jit`` (``ValueError`` naming the pose).
    - `warn`: warn (:class:`DegenerateCalibrationWarning`, naming the unobservable
      coordinates) when the poses do not determine ``X`` and ``Z``; inside ``jit`` read
      ``status``.
    - `max_rotation_std_deg`, `max_translation_std`, `max_relative_translation_std`: the
      bounds of :func:`jaxcal.determination` on the one-sigma errors of ``X`` and ``Z``
      (rotation in degrees; translation in input units, default a fraction of the data's
      translation scale); a fit beyond them has status ``poorly_determined`` and
      ``poorly_determined_directions`` says which coordinates (see ``docs/verdict.md``).

    **Returns:**

    A :class:`Calibration`, batch axes leading every field.

    The pose axis is padded to :func:`jaxcal.refinement.pose_bucket` ``(n)`` poses (8, 12,
    16, 24, 32, 48, 64, 96, 128, 192, 256, then multiples of 128) with identity poses of
    weight 0, which change no result; per-pose outputs are cut back to ``n``. The solve is
    one jitted program per bucket, dtype, method and options (inlined into a caller's
    ``jit``); a leading batch runs the program a caller's ``vmap`` runs.
    """
    from ..linear import LINEAR_METHODS

    if method not in LINEAR_METHODS:
        raise ValueError(f"method must be one of {sorted(LINEAR_METHODS)}, got {method!r}")
    sensor_frames(setup)  # a bad setup is a ValueError here
    A, B, pose_weights = prepare_pose_pairs(A, B, check, weights)
    options = dict(
        weighting=weighting,
        rotation_sigma=None if rotation_sigma is None else float(rotation_sigma),
        translation_sigma=None if translation_sigma is None else float(translation_sigma),
        loss=loss,
        loss_scale=None if loss_scale is None else float(loss_scale),
        rounds=int(rounds) if refine_solution else 0,
        max_steps=int(max_steps) if refine_solution else 0,
        noise_frame=noise_frame,
        setup=setup,
    )
    n, batch = A.shape[-3], A.shape[:-3]
    pose_weights = shared_weights(pose_weights, weights, batch)
    A, B, pose_weights = pad_poses(A, B, pose_weights, pose_bucket(n))
    solve = partial(_calibrate_jitted, method=method, **options)
    bounds = dict(
        max_rotation_std_deg=jnp.asarray(max_rotation_std_deg, A.dtype),
        max_translation_std=None
        if max_translation_std is None
        else jnp.asarray(max_translation_std, A.dtype),
        max_relative_translation_std=jnp.asarray(max_relative_translation_std, A.dtype),
    )
    in_axes = (0, 0, None if pose_weights.ndim == 1 else 0, None)
    cal = over_batch(solve, len(batch), in_axes)(A, B, pose_weights, bounds)
    per_pose = lambda c: (c.rotation_residuals_deg, c.translation_residuals, c.weights)  # noqa: E731
    cal = eqx.tree_at(per_pose, cal, tuple(x[..., :n] for x in per_pose(cal)))
    if warn and not is_traced(A, B, cal.X) and bool(jnp.any(cal.status == RESULTS.degenerate)):
        names = (
            cal.unobservable_names()
            if cal.X.ndim == 2
            else "see Calibration.unobservable per problem"
        )
        warnings.warn(
            f"AX = ZB is degenerate for these poses: unobservable coordinates {names}. "
            "Collect poses with rotations about at least two non-parallel axes.",
            DegenerateCalibrationWarning,
            stacklevel=2,
        )
    return cal


@eqx.filter_jit
def _calibrate_jitted(A, B, pose_weights, bounds, method: str, **options) -> Calibration:
    """:func:`calibrate` of one problem after validation and padding (one jitted program
    per pose bucket, dtype, method and options)."""
    from ..linear import LINEAR_METHODS

    # Barriers: inlined into a caller's jit, the program is compiled as it is alone.
    A, B, pose_weights = primal_barrier((A, B, pose_weights))
    As, Bs = drop_unused_poses(A, B, pose_weights)
    X0, Z0 = LINEAR_METHODS[method](As, Bs, weights=pose_weights, check=False)
    # Each LAPACK solve after the one before (a barrier): no two batched LAPACK kernels run
    # at once (docs/design-refinement.md, "No two batched LAPACK kernels at once").
    frame_start = (X0, Z0)  # refine's frame choice starts at the Kronecker solution
    if method != "kronecker" and _chooses_frame(options):
        Ac, Bc, _ = jax.lax.optimization_barrier((As, Bs, (X0, Z0)))
        frame_start = LINEAR_METHODS["kronecker"](Ac, Bc, weights=pose_weights, check=False)
        frame_start = tuple(frame_start)
    inliers = None
    if options["loss"] != "squared" and options["max_steps"] > 0:
        Ac, Bc, _ = jax.lax.optimization_barrier((As, Bs, (X0, Z0, frame_start)))
        start = consensus_single(Ac, Bc, pose_weights)
        enough = jnp.sum(pose_weights > 0) >= MIN_ROBUST_POSES
        X0, Z0 = jnp.where(enough, start.X, X0), jnp.where(enough, start.Z, Z0)
        # From MIN_ROBUST_POSES poses on, the consensus's last refit is the Kronecker
        # solution of its inliers.
        frame_start = tuple(
            jnp.where(enough, a, b) for a, b in zip((X0, Z0), frame_start, strict=True)
        )
        inliers = start.inliers | ~enough
    ref = refine(
        As,
        Bs,
        X0,
        Z0,
        weights=pose_weights,
        inliers=inliers,
        frame_start=frame_start,
        check=False,
        **options,
    )
    res = pose_residuals(A, B, ref.X, ref.Z)
    s = translation_scale(As, Bs, pose_weights)
    rel, mask, degenerate = _unobservable(ref.information, s)
    rX, tX, rZ, tZ = _std_from_cov(ref.covariance, ref.X, ref.Z)
    pstatus = pose_pairs_status(A, B, weights=pose_weights)
    # The verdict's eigh after the information's (a barrier, as above).
    cov, _ = jax.lax.optimization_barrier((ref.covariance, rel))
    det = determination(cov, ref.X, ref.Z, s, **bounds)
    status = _combine_status(ref.result, degenerate, pstatus, det.poorly_determined)
    cal = Calibration(
        X=ref.X,
        Z=ref.Z,
        E=ref.E,
        rotation_residuals_deg=res.rotation_deg,
        translation_residuals=res.translation,
        weights=ref.weights,
        covariance=ref.covariance,
        X_rotation_std_deg=rX,
        X_translation_std=tX,
        Z_rotation_std_deg=rZ,
        Z_translation_std=tZ,
        noise_std=ref.noise_std,
        noise_frame=ref.noise_frame,
        frame_held_out=ref.frame_held_out,
        sensor_std=ref.sensor_std,
        information_eigenvalues=rel,
        unobservable=mask,
        poorly_determined_directions=det.weak,
        translation_scale=s,
        num_steps=ref.num_steps,
        status=status,
        method=method,
    )
    return primal_barrier(cal)


def _chooses_frame(options) -> bool:
    """Whether :func:`jaxcal.refine` with these options starts from the Kronecker solution
    (its ``frame_start``): the noise frame's choice, or the sensor model's first scales."""
    weighting = options["weighting"]
    return (
        (weighting == "sensor" or (weighting == "auto" and options["noise_frame"] is None))
        and options["loss"] in ("squared", "trimmed")
        and options["max_steps"] > 0
        and options["rounds"] > 0
    )


class DegenerateCalibrationWarning(UserWarning):
    """The poses do not determine all of X and Z."""
