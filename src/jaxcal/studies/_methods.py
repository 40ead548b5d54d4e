"""The methods of a study: a solver per name and its batched error function.

Every method maps one problem ``(A, B, w)`` (poses ``(n, 4, 4)``, pose weights ``(n,)``) to
an estimate ``(X, Z)`` of ``A_i X = Z B_i`` through jaxcal's public solvers: the four linear
solvers of :mod:`jaxcal.linear` and :func:`jaxcal.calibrate` (Kronecker, then LM refinement).
"""

from collections.abc import Mapping
from functools import partial

import jax

from ..calibration import calibrate
from ..linear import LINEAR_METHODS
from ._errors import pose_errors

#: The linear solvers a study can run, by name.
STUDY_LINEAR_METHODS = dict(LINEAR_METHODS)
#: The refined methods: ``calibrate`` after Kronecker, with this ``weighting``.
STUDY_REFINED_METHODS = {"refined": "auto", "refined_paper": "paper"}
#: Every method name :func:`run_study` understands.
STUDY_METHODS = (*STUDY_LINEAR_METHODS, *STUDY_REFINED_METHODS)
#: How each method's problems are batched when ``run_study(map_mode="auto")``: every method
#: vmapped (one batched program; the refinement's batched LM loop runs until the batch's
#: slowest problem has converged, and is still faster on CPU than one problem at a time).
AUTO_MAP_MODES = {m: "vmap" for m in STUDY_METHODS}


def check_method(method: str) -> None:
    """Raise ``ValueError`` unless ``method`` is one of :data:`STUDY_METHODS`."""
    if method not in STUDY_METHODS:
        raise ValueError(f"methods must be among {STUDY_METHODS}, got {method!r}")


def resolve_map_mode(map_mode: str | Mapping[str, str], method: str) -> str:
    """``"vmap"`` or ``"map"``: ``map_mode`` (``"auto"``, ``"vmap"``, ``"map"``, or
    ``{method: one of them}``, the methods not named ``"auto"``) for ``method``."""
    if isinstance(map_mode, Mapping):
        unknown = sorted(set(map_mode) - set(STUDY_METHODS))
        if unknown:
            raise ValueError(
                f"map_mode names methods that are not study methods: {unknown} "
                f"(study methods: {STUDY_METHODS})"
            )
        return resolve_map_mode(map_mode.get(method, "auto"), method)
    if map_mode == "auto":
        return AUTO_MAP_MODES[method]
    if map_mode not in ("vmap", "map"):
        raise ValueError(f"map_mode must be 'auto', 'vmap' or 'map', got {map_mode!r}")
    return map_mode


def solve(method: str, A, B, w):
    """``(X, Z)`` of ``A_i X = Z B_i`` for one problem by ``method`` (pose weights ``w``)."""
    if method in STUDY_REFINED_METHODS:
        cal = calibrate(
            A,
            B,
            method="kronecker",
            weighting=STUDY_REFINED_METHODS[method],
            loss="squared",
            weights=w,
            check=False,
            warn=False,
        )
        return cal.X, cal.Z
    solution = STUDY_LINEAR_METHODS[method](A, B, weights=w, check=False)
    return solution.X, solution.Z


def _single_errors(method: str, solve_dtype, A, B, X_true, Z_true, w):
    if solve_dtype is not None:
        A, B, w = A.astype(solve_dtype), B.astype(solve_dtype), w.astype(solve_dtype)
    X, Z = solve(method, A, B, w)
    return pose_errors(X.astype(X_true.dtype), Z.astype(Z_true.dtype), X_true, Z_true)


def study_function(
    method: str,
    map_mode: str = "vmap",
    map_batch_size: int = 1,
    groups: int = 1,
    solve_dtype=None,
):
    """The (un-jitted) batched error function of ``method``: ``(A, B, X, Z, w) -> (L, 6)``.

    Each problem ``l`` is solved for ``(X_l, Z_l)`` in ``A_li X_l = Z_l B_li`` and compared
    with the truth by :func:`pose_errors`.

    **Arguments:**

    - `method`: one of :data:`STUDY_METHODS`.
    - `map_mode`: ``"vmap"`` (one batched program) or ``"map"`` (:func:`jax.lax.map` over
      the problems, in vmapped groups of ``map_batch_size``; ``L`` must be a multiple of it).
    - `map_batch_size`: the group size of ``"map"``; 1 is a plain ``lax.map`` of one
      problem at a time.
    - `groups`: ``L`` is reshaped to ``(groups, L / groups)`` and the ``groups`` axis vmapped
      around the ``lax.map`` (one loop per device of a sharded batch).
    - `solve_dtype`: cast ``A``, ``B`` and ``w`` to it before solving (``None``: keep).

    **Returns:**

    A function of ``A``, ``B`` (``(L, n, 4, 4)``), the truth ``X``, ``Z`` (``(L, 4, 4)``)
    and the pose weights ``w`` (``(L, n)``, 0 for padding poses) returning the ``(L, 6)``
    errors of :func:`pose_errors`, in the truth's dtype.
    """
    check_method(method)
    single = partial(_single_errors, method, solve_dtype)
    if map_mode == "vmap":
        return jax.vmap(single)
    if map_mode != "map":
        raise ValueError(f"map_mode must be 'vmap' or 'map' here, got {map_mode!r}")
    # batch_size=None: one problem per step, unbatched (batch_size=1 would vmap each step).
    batch_size = None if map_batch_size == 1 else map_batch_size

    def mapped(*args):
        return jax.lax.map(lambda a: single(*a), args, batch_size=batch_size)

    if groups == 1:
        return mapped

    def grouped(*args):
        split = [x.reshape(groups, x.shape[0] // groups, *x.shape[1:]) for x in args]
        out = jax.vmap(mapped)(*split)
        return out.reshape(-1, out.shape[-1])

    return grouped
