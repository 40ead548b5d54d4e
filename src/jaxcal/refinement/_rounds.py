"""The refinement of one problem: rounds of noise-scale estimation and LM solves, the
choice of the noise frame, and the fit's statistics in input units."""

from functools import partial

import jax
import jax.numpy as jnp

from ..geometry._linalg import matmul, matvec, pairwise_sum
from ..geometry._se3 import se3_inverse, se3_log
from ..linear._kronecker import kronecker_single
from ..linear._solution import translation_scale
from ._loop import (
    TRANSLATION_ENTRY,
    adjoint,
    block_squares,
    broadcast_pose,
    entries,
    loop_errors,
    noise_frame_poses,
    orthonormal_rotations,
)
from ._noise import (
    CHI2_3_MEDIAN,
    MIN_ROBUST_POSES,
    Loss,
    Weighting,
    robust_weights,
    trimmed_mean,
    weighted_median,
)
from ._sensor import (
    ROTATION_SCALE,
    initial_variances,
    sensor_components,
    sensor_covariance,
    sensor_variances,
    sensor_whitening,
)
from ._solve import no_solve, select, solve_round
from ._statistics import linearised_statistics

#: Held-out rotation errors within this fraction of the best tie in the frame choice.
FRAME_TIE = 0.01

#: LM steps (the first evaluation and two trial steps) of the default refinement's first
#: round in each noise frame before the frame is chosen, when more rounds follow.
FRAME_CHOICE_STEPS = 3


def refine_single(
    A,
    B,
    X0,
    Z0,
    pose_weights,
    inliers,
    sigmas,
    frame_start=None,
    *,
    weighting: Weighting,
    loss: Loss,
    loss_scale: float,
    rounds: int,
    max_steps: int,
    frame: int | None,
    sensor_frames: tuple[int, int, int] = (0, 1, 3),
):
    """The refinement of one problem (:func:`jaxcal.refine` after validation and padding).

    **Arguments:**

    - `A`, `B`: ``(n, 4, 4)`` poses; `X0`, `Z0`: the start; `pose_weights`: ``(n,)``, 0
      for a pose left out; `inliers`: ``(n,)`` 0/1, the poses whose residuals give a robust
      loss's noise scales (all 0: the poses in use); `sigmas`: ``(translation, rotation)``
      noise scales for ``weighting="given"``; `frame_start`: ``(X, Z)``, the start of the
      frame choice's first rounds (squared and trimmed losses), or ``None`` for the
      Kronecker solution of the poses of the first round, solved here.
    - the keywords: :func:`jaxcal.refine`'s options (``frame`` an index into
      :data:`jaxcal.NOISE_FRAMES` or ``None`` to choose it; ``rounds``, ``max_steps``
      ints, ``loss_scale`` a float, ``sensor_frames`` the set-up's
      :func:`._sensor.sensor_frames`).

    **Returns:**

    The fields of :class:`jaxcal.Refinement`, in order, as a tuple.
    """
    dtype = A.dtype
    # Relative pose weights, scaled to mean 1 over the poses in use: the noise scales'
    # degrees of freedom count poses (0/1 weights fit exactly the selected subset).
    used = pose_weights > 0
    n_eff = jnp.sum(used.astype(dtype))
    total = jnp.sum(pose_weights)
    p = pose_weights * (n_eff / jnp.where(total > 0, total, 1.0))
    q = p * inliers  # the poses of a robust loss's noise scales
    q = jnp.where(jnp.sum(q) > 0, q, p)
    in_scales = (q > 0).astype(dtype)
    # The trimmed loss drops poses only from MIN_ROBUST_POSES poses on; below, it is the
    # squared loss (start weights, robust weights, frame choice and its report).
    trims = (loss == "trimmed") & (n_eff >= MIN_ROBUST_POSES)
    s = translation_scale(A, B, p)
    An, Bn = A.at[:, :3, 3].divide(s), B.at[:, :3, 3].divide(s)
    if weighting != "paper":  # log(E_i) and its closed-form Jacobian need rigid E_i
        An, Bn = orthonormal_rotations(An), orthonormal_rotations(Bn)
    # Rigid starts: every iterate X0 exp(dx) is then exactly a rigid transform.
    X0n = orthonormal_rotations(X0.at[:3, 3].divide(s))
    Z0n = orthonormal_rotations(Z0.at[:3, 3].divide(s))
    n = A.shape[0]
    floor = 1e-20 if dtype == jnp.float64 else 1e-10  # variance floor, normalised units
    is_t = TRANSLATION_ENTRY
    # "paper": translation entries weighted by the data scale, so that the objective is E in
    # input units although the data are normalised.
    paper_weights = jnp.where(is_t, s, 1.0).astype(dtype)
    adaptive = weighting in ("auto", "sensor") or loss != "squared"
    choose_frame = weighting == "auto" and frame is None
    n_rounds = (rounds if adaptive else 1) if max_steps > 0 else 0

    def variance(sq, w):
        """Per-coordinate variance from the squared norms ``sq`` (n,) of 3-vectors.

        Squared loss: ``sum_i w_i sq_i / (3 (sum_i w_i - 2))`` (the 12 parameters take 2 of
        the degrees of freedom of each coordinate). Robust losses: ``median(sq) / 2.366``
        (the median of chi^2_3) over the poses `inliers` marks, which gross outliers among
        them cannot inflate. The trimmed loss: the squared loss's over the poses it keeps
        (at the first round, those `inliers` marks).
        """
        if loss in ("squared", "trimmed"):
            return pairwise_sum(w * sq) / (3.0 * jnp.maximum(pairwise_sum(w) - 2.0, 1.0)) + floor
        return weighted_median(sq, q) / CHI2_3_MEDIAN + floor

    def paper_whitening(X, Z, w):
        """Entry weights of ``E_i - I``; robust norms from the pooled per-coordinate scales
        (``||[omega]x||_F^2 = 2 ||omega||^2``: the rotation block carries 6 variances)."""
        e = entries(loop_errors(An, Bn, X, Z))
        rot_sq, trans_sq = block_squares(e)
        vt, vr = variance(trans_sq, w), variance(rot_sq / 2.0, w)
        scaled = e * jnp.where(is_t, jax.lax.rsqrt(vt), jax.lax.rsqrt(2.0 * vr))[None, :]
        u = jnp.sqrt(jnp.sum(scaled**2, axis=-1) + floor)
        return paper_weights, u, (vt, vr, jnp.zeros(6, dtype))

    def sensor_model(X, Z, w):
        """(whitening, whitened norm per pose, (mean translation and rotation variance per
        coordinate, the sensor variances theta)) of the sensor noise model (``_sensor``)."""
        M = sensor_components(An, Bn, X, Z, sensor_frames)
        r = se3_log(loop_errors(An, Bn, X, Z))
        theta = initial_variances(r, w)
        theta = sensor_variances(An, Bn, X, Z, M, w, theta, floor)
        W, Sigma = sensor_whitening(M, theta, floor)
        u = jnp.sqrt(pairwise_sum(matvec(W, r) ** 2) + floor)
        share = w / jnp.maximum(pairwise_sum(w), jnp.finfo(dtype).tiny)
        diag = jnp.diagonal(Sigma, axis1=-2, axis2=-1)  # (n, 6)
        vt = pairwise_sum(share * pairwise_sum(diag[:, :3])) / 3.0
        vr = pairwise_sum(share * pairwise_sum(diag[:, 3:])) / 3.0
        return W, u, (vt, vr, theta)

    def whitening(onehot, X, Z, w):
        """(whitening for :func:`residuals`, whitened norm per pose, variances), with the
        noise in the frame ``onehot`` selects (see :func:`refine`)."""
        if weighting == "paper":
            return paper_whitening(X, Z, w)
        if weighting == "sensor":
            return sensor_model(X, Z, w)
        AdG = adjoint(noise_frame_poses(An, Bn, X, Z, onehot))
        r = matvec(AdG, se3_log(loop_errors(An, Bn, X, Z)))
        if weighting == "given":
            vt, vr = (sigmas[0] / s) ** 2, sigmas[1] ** 2
        else:
            vt = variance(pairwise_sum(r[:, :3] ** 2), w)
            vr = variance(pairwise_sum(r[:, 3:] ** 2), w)
        block = jnp.concatenate([jnp.full(3, vt), jnp.full(3, vr)])
        u = jnp.sqrt(pairwise_sum(r**2 / block[None, :]) + floor)
        return jax.lax.rsqrt(block)[None, :, None] * AdG, u, (vt, vr, jnp.zeros(6, dtype))

    def one_round(onehot, carry, limit=None, start=None):
        """Scales (and robust weights) re-estimated at ``carry``, then one LM solve from
        ``start`` (``(X, Z)``, default ``carry``'s; ``limit``: a traced step limit below
        ``max_steps``, see :func:`solve_round`)."""
        X, Z, robust, steps = carry  # robust: the robust loss's weights (1: squared)
        W, u, _ = whitening(onehot, X, Z, p * robust)
        if loss != "squared":
            if loss == "trimmed":
                # At least half of the poses stay: a bound below the median norm says that the
                # scales (e.g. given ones) are too small, not that most poses are outliers.
                bound = jnp.maximum(loss_scale, weighted_median(u, p))
                robust = robust_weights(u, loss, bound)
                robust = jnp.where(trims, robust, jnp.ones_like(robust))
            else:
                robust = robust_weights(u, loss, loss_scale)
        w = p * robust
        X, Z = (X, Z) if start is None else start
        X, Z, num, result = solve_round(An, Bn, X, Z, W, jnp.sqrt(w), max_steps, limit)
        return (X, Z, robust, steps + num), result

    def run_rounds(onehot, carry, count: int):
        """``count`` rounds from ``carry`` in the frame ``onehot``."""
        if count == 0:  # no refinement: statistics at the initial estimate
            return carry, no_solve()
        carry, results = jax.lax.scan(lambda c, _: one_round(onehot, c), carry, None, count)
        return carry, jax.tree_util.tree_map(lambda x: x[-1], results)

    def statistics(onehot, carry, result, leave_one_out):
        """The fit's outputs at ``carry`` and (``leave_one_out``: ``True`` or a traced flag)
        its held-out errors (zeros where the flag is false)."""
        X, Z, robust, steps = carry
        W, _, (vt, vr, theta) = whitening(onehot, X, Z, p * robust)
        *stats, loo, ratios = linearised_statistics(
            An,
            Bn,
            X,
            Z,
            W,
            p * robust,
            model_is_exact=weighting != "paper",
            leave_one_out=leave_one_out,
            n_eff=n_eff,
            estimated_scales=weighting == "auto" and loss in ("squared", "trimmed"),
        )
        if weighting == "sensor":
            M = sensor_components(An, Bn, X, Z, sensor_frames)
            cov, _ = sensor_covariance(An, Bn, X, Z, M, p * robust, theta, floor)
            stats = [stats[0], 0.5 * (cov + cov.T), *stats[2:]]
        held_out_errors = None
        if leave_one_out is not False:
            # Held-out loop errors log(E_i) (leave-one-out, first order), unwhitened: the
            # same quantity whichever frame whitened the fit.
            # W = diag(block)^-1/2 Ad(G_i), so W^-1 = Ad(G_i^-1) diag(block)^1/2.
            G_inv = se3_inverse(noise_frame_poses(An, Bn, X, Z, onehot))
            block_std = jnp.sqrt(jnp.concatenate([jnp.full(3, vt), jnp.full(3, vr)]))
            held_out = matvec(adjoint(G_inv), loo * block_std[None, :])
            omega_sq = pairwise_sum(held_out[:, 3:] ** 2)
            rho_sq = pairwise_sum(held_out[:, :3] ** 2)
            sums = jnp.stack([pairwise_sum(omega_sq), pairwise_sum(rho_sq)])
            if loss == "squared":  # loo is 0 for poses of weight 0
                held_out_errors = sums
            elif loss == "trimmed":
                # Over the same poses in every frame, the `inliers`: a pose the fit dropped
                # is held out already, its error is its loop error.
                plain = se3_log(loop_errors(An, Bn, X, Z))
                kept = (p * robust > 0)[:, None]
                held_out = jnp.where(kept, held_out, plain)
                pooled = [
                    trimmed_mean(pairwise_sum(held_out[:, block] ** 2), in_scales)
                    for block in (slice(3, 6), slice(0, 3))
                ]
                held_out_errors = jnp.where(trims, jnp.stack(pooled), sums)
            else:
                pooled = [trimmed_mean(e, used.astype(dtype)) for e in (omega_sq, rho_sq)]
                held_out_errors = jnp.stack(pooled)
        variances = jnp.stack([vt, vr]) * ratios
        return (X, Z, robust, steps, result, *stats, variances, theta), held_out_errors

    def kronecker_start():
        """The Kronecker solution of the poses of the first round (`frame_start` when
        given), normalised; no derivative (it only chooses a frame or a first whitening)."""
        if frame_start is None:
            # After the start exists (a barrier): the linear solvers' LAPACK kernels run
            # one after the other (docs/design-refinement.md).
            Ac, Bc, _ = jax.lax.optimization_barrier((An, Bn, (X0n, Z0n)))
            Xc, Zc = kronecker_single(*jax.lax.stop_gradient((Ac, Bc, p * start_weights)))
        else:
            Xc, Zc = (T.at[:3, 3].divide(s) for T in jax.lax.stop_gradient(frame_start))
        return orthonormal_rotations(Xc), orthonormal_rotations(Zc)

    # The trimmed loss starts from the poses `inliers` marks; the others from all poses.
    start_weights = jnp.ones(n, dtype)
    if loss == "trimmed":
        start_weights = jnp.where(trims, in_scales, start_weights)
    init = (X0n, Z0n, start_weights, jnp.zeros((), jnp.int32))
    if choose_frame:
        # The first round in all four frames, one after the other, cut to
        # FRAME_CHOICE_STEPS LM steps when more rounds follow; keep the frame whose fit
        # predicts held-out rotations best (leave-one-out rotation loop errors, the same
        # quantity in every frame); among fits within FRAME_TIE of the best, the one with the
        # smallest held-out translation error. With the squared and trimmed losses the first
        # rounds start at the Kronecker solution of the poses of the first round, not at
        # (X0, Z0), and the other rounds run in the chosen frame only, the first of them with
        # the scales and weights of the chosen frame's first fit, solved from (X0, Z0):
        # every start then meets the same sequence of whitenings, and the same optimum. A
        # robust loss runs all rounds in every frame from (X0, Z0) before choosing.
        # All of it is one scan over stages (one compiled LM loop; the step limit is traced,
        # StepLimit): stages 0 .. 4 per_frame - 1 run the first rounds frame after frame,
        # the stages after them the chosen frame's other rounds. See
        # docs/design-refinement.md.
        canonical = loss in ("squared", "trimmed") and n_rounds > 0
        first = min(n_rounds, 1) if loss in ("squared", "trimmed") else n_rounds
        after = max(n_rounds - 1, 1) if canonical else n_rounds - first  # rounds=1: one
        per_frame = max(first, 1)  # no refinement (n_rounds = 0): one stage per frame, no LM
        n_stages = 4 * per_frame + after
        # A first round followed by others need not converge: FRAME_CHOICE_STEPS LM steps.
        choice_steps = min(max_steps, FRAME_CHOICE_STEPS) if after > 0 else max_steps
        eye = jnp.eye(4, dtype=dtype)
        choice_start = init[:3]
        if canonical:
            choice_start = (*kronecker_start(), start_weights)

        def choose(held_out_errors):  # frames not fitted yet hold inf
            rot, trans = held_out_errors[:, 0], held_out_errors[:, 1]
            tied = rot <= (1.0 + FRAME_TIE) * jnp.min(rot)
            return jnp.argmin(jnp.where(tied, trans, jnp.inf))

        def stage(state, i):
            current, fits, held_out_errors = state
            choosing = i < 4 * per_frame
            f = jnp.where(choosing, i // per_frame, choose(held_out_errors))
            fresh = choosing & (i % per_frame == 0)  # a frame's first round
            start = select(fresh, choice_start, current[:3])
            carry, result = (*start, current[3]), no_solve()  # steps: summed over stages
            if n_rounds > 0:
                limit = jnp.where(choosing, choice_steps, max_steps)
                # The chosen frame's first round: scales and weights of its first round's
                # fit, the solve from (X0, Z0).
                start = select(i == 4 * per_frame, init[:2], carry[:2]) if canonical else None
                carry, result = one_round(eye[f], carry, limit, start)
            # The fit's outputs after a frame's first rounds (slot f) and after the last
            # stage (slot 4); the held-out errors of the former choose the frame.
            ends_frame = choosing & (i % per_frame == per_frame - 1)

            def record(fits, held_out_errors):
                # The last stage's held-out errors are not used: computed only while choosing.
                out, errors = statistics(eye[f], carry, result, leave_one_out=choosing)
                slot = jnp.where(choosing, f, 4)
                fits = jax.tree_util.tree_map(lambda a, b: a.at[slot].set(b), fits, out)
                errors = jnp.where(choosing, errors, held_out_errors[f])
                return fits, held_out_errors.at[f].set(errors)

            fits, held_out_errors = jax.lax.cond(
                ends_frame | (i == n_stages - 1),
                record,
                lambda *state: state,
                fits,
                held_out_errors,
            )
            # The chosen frame's other rounds continue from its first round's fit.
            chosen = tuple(x[choose(held_out_errors)] for x in fits[:3])
            current = select(i == 4 * per_frame - 1, chosen, carry[:3])
            return ((*current, carry[3]), fits, held_out_errors), None

        # statistics()'s outputs, zeros (written by hand: an eval_shape would trace it once
        # more; a mismatch fails the scan's carry check).
        zeros = partial(jnp.zeros, dtype=dtype)
        empty = (*init, no_solve(), zeros((12, 12)), zeros((12, 12)), zeros(()), zeros(2))
        empty = (*empty, zeros(6))
        fits = jax.tree_util.tree_map(lambda x: jnp.zeros((5, *x.shape), x.dtype), empty)
        held_out_errors = jnp.full((4, 2), jnp.inf, dtype)
        state = (init, fits, held_out_errors)
        (carry, fits, held_out_errors), _ = jax.lax.scan(stage, state, jnp.arange(n_stages))
        k = choose(held_out_errors)
        outs = jax.tree_util.tree_map(lambda x: x[4 if after > 0 else k], fits)
        outs = (*outs[:3], carry[3], *outs[4:])
        frame_index = k.astype(jnp.int32)
        # Reported as RMS (squared loss, and trimmed below MIN_ROBUST_POSES: sums over the
        # poses in use; robust: trimmed means), in degrees and input length units: the order
        # of the statistics that chose it.
        summed = (loss == "squared") | ((loss == "trimmed") & ~trims)
        mean = held_out_errors / jnp.where(summed, jnp.maximum(n_eff, 1.0), 1.0)
        to_user = jnp.stack([jnp.degrees(jnp.ones((), dtype)), s])
        frame_held_out = jnp.sqrt(jnp.maximum(mean, jnp.finfo(dtype).tiny)) * to_user[None, :]
    elif weighting == "sensor" and loss in ("squared", "trimmed") and n_rounds > 0:
        # The first round's scales (and trimmed weights) at the Kronecker solution, its solve
        # from (X0, Z0): every start meets the same first whitening, so the same optimum.
        # One scan over the rounds (one compiled LM loop): the first solves from (X0, Z0).
        onehot = jnp.zeros(4, dtype)
        kron = (*kronecker_start(), start_weights, init[3])

        def sensor_round(carry, i):
            return one_round(onehot, carry, start=select(i == 0, init[:2], carry[:2]))

        carry, results = jax.lax.scan(sensor_round, kron, jnp.arange(n_rounds))
        result = jax.tree_util.tree_map(lambda x: x[-1], results)
        outs, _ = statistics(onehot, carry, result, leave_one_out=False)
        frame_index = jnp.asarray(-2, jnp.int32)
        frame_held_out = jnp.zeros((4, 2), dtype)
    else:
        onehot = jax.nn.one_hot(frame or 0, 4, dtype=dtype)
        outs, _ = statistics(onehot, *run_rounds(onehot, init, n_rounds), leave_one_out=False)
        index = {"paper": -1, "sensor": -2}.get(weighting, frame or 0)
        frame_index = jnp.asarray(index, jnp.int32)
        frame_held_out = jnp.zeros((4, 2), dtype)
    X, Z, w, steps, result, info, cov, objective, variances, theta = outs
    # Back to input length units: tangent order (rho_X, omega_X, rho_Z, omega_Z).
    Ds = jnp.concatenate([jnp.full(3, s), jnp.ones(3, dtype)])
    D = jnp.concatenate([Ds, Ds])
    info_user = info / D[:, None] / D[None, :]
    cov_user = cov * D[:, None] * D[None, :]
    noise_std = jnp.sqrt(variances) * jnp.stack([s, jnp.ones((), dtype)])
    to_input = jnp.where(jnp.asarray(ROTATION_SCALE), 1.0, s).astype(dtype)
    sensor_std = jnp.sqrt(theta) * to_input
    Xu, Zu = X.at[:3, 3].multiply(s), Z.at[:3, 3].multiply(s)
    D_loop = matmul(A, broadcast_pose(Xu, A)) - matmul(broadcast_pose(Zu, B), B)
    E = jnp.sum(pose_weights * jnp.sum(D_loop * D_loop, axis=(-2, -1)))
    return (
        *(Xu, Zu, E, objective, w, noise_std, info_user, cov_user, steps, result),
        *(frame_index, frame_held_out, sensor_std),
    )
