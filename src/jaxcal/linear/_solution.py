"""The result of a linear solver, and the plumbing shared by all of them."""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry._linalg import pairwise_sum
from ..geometry._validate import as_pose_array, as_pose_weights, check_pose_pairs, drop_unused_poses
from ._batching import vectorize_pose_problems


class LinearSolution(eqx.Module):
    """``X`` and ``Z`` of ``A_i X = Z B_i``; unpacks as ``X, Z = solution``."""

    X: Float[Array, "*batch 4 4"]
    Z: Float[Array, "*batch 4 4"]

    def __iter__(self):
        yield self.X
        yield self.Z


def prepare_pose_pairs(
    A, B, check: bool, weights=None, min_poses: int = 3, **weight_message
) -> tuple[Array, Array, Array]:
    """``(A, B, w)``: arrays of one floating dtype and the pose weights (ones if ``None``);
    validated (raising ``ValueError``) when ``check``, with at least ``min_poses`` poses and
    as many positive weights (``weight_message``: ``needed_for`` and ``noun``, the wording of
    the too-few messages of :func:`jaxcal.check_pose_pairs` and
    :func:`jaxcal.geometry._validate.as_pose_weights`). Poses of weight 0 are not checked
    (they may hold anything, e.g. nan for a missing detection)."""
    A = as_pose_array(A, "A")
    B = as_pose_array(B, "B")
    if A.shape != B.shape:
        check_pose_pairs(A, B)  # names the shape mismatch
        raise ValueError(f"A and B must have the same shape, got {A.shape} and {B.shape}")
    dtype = jnp.promote_types(A.dtype, B.dtype)
    A, B = A.astype(dtype), B.astype(dtype)
    w = as_pose_weights(weights, A, check, min_poses, **weight_message)
    if check:
        used = None if weights is None else w > 0
        check_pose_pairs(A, B, min_poses=min_poses, used=used, **weight_message)
    return A, B, w


def solve_batched(
    single: Callable, A, B, check: bool, weights=None, chunked: bool = True
) -> LinearSolution:
    """Apply a single-problem solver ``(n,4,4),(n,4,4),(n) -> (4,4),(4,4)`` over batch dims
    (the last argument: per-pose weights, see :func:`jaxcal.geometry._validate.as_pose_weights`).

    Validation (``check``) runs outside, the solve as one jitted program (cached per solver,
    shape and dtype; inside a caller's ``jit`` it is inlined). ``chunked``: large batches in
    chunks (:func:`jaxcal.linear._batching.vectorize_pose_problems`)."""
    A, B, w = prepare_pose_pairs(A, B, check, weights)
    return _solve_jitted(single, A, B, w, weights is not None, chunked)


@eqx.filter_jit
def _solve_jitted(single: Callable, A, B, w, weighted: bool, chunked: bool) -> LinearSolution:
    if weighted:
        A, B = drop_unused_poses(A, B, w)
    X, Z = vectorize_pose_problems(single, A, B, w, chunked)
    return LinearSolution(X, Z)


def translation_scale(
    A: Float[Array, "n 4 4"], B: Float[Array, "n 4 4"], w: Float[Array, " n"]
) -> Float[Array, ""]:
    """Weighted RMS length of all translations of ``A`` and ``B`` (1 if they are all zero).

    Dividing every translation by it makes a solver's output independent of the length
    unit: scaling all translations by ``s`` scales this by ``s`` and leaves the normalised
    problem unchanged. Poses of weight ``w_i = 0`` do not count.
    """
    sq = pairwise_sum(A[:, :3, 3] ** 2) + pairwise_sum(B[:, :3, 3] ** 2)
    total = pairwise_sum(w)
    ms = 0.5 * pairwise_sum(w * sq) / jnp.where(total > 0, total, 1.0)
    positive = ms > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, ms, 1.0)), 1.0)
