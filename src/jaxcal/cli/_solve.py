"""The solver call shared by the ``calibrate``, ``simulate`` and ``demo`` commands."""

from __future__ import annotations

import functools


@functools.cache
def calibrate_with_settings(
    method: str,
    refine_solution: bool,
    loss: str,
    weighting: str = "auto",
    noise_frame: str | None = None,
    sigmas: tuple[float, float] | None = None,
    setup: str = "eye-in-hand",
):
    """:func:`jaxcal.calibrate` with these settings, as a function of ``(A, B, weights)``.

    One function per combination of settings (cached), so that each command reuses the
    programs ``calibrate`` compiled for it.

    **Arguments:**

    - ``method``: the linear initialiser (a name of ``jaxcal.LINEAR_METHODS``).
    - ``refine_solution``: run the Levenberg--Marquardt refinement.
    - ``loss``, ``weighting``, ``noise_frame``, ``setup``: as for :func:`jaxcal.calibrate`.
    - ``sigmas``: ``(rotation_sigma in rad, translation_sigma)`` for ``weighting="given"``.

    **Returns:** ``run(A, B, weights=None) -> jaxcal.Calibration``. Inputs must already be
    validated (``check=False``, ``warn=False`` inside): read the returned ``status`` and
    ``unobservable`` instead of warnings.
    """
    from ..calibration._calibrate import calibrate

    rotation_sigma, translation_sigma = sigmas or (None, None)

    def run(A, B, weights=None):
        return calibrate(
            A,
            B,
            method,
            refine_solution,
            loss=loss,  # type: ignore[arg-type]
            weighting=weighting,  # type: ignore[arg-type]
            noise_frame=noise_frame,
            setup=setup,
            rotation_sigma=rotation_sigma,
            translation_sigma=translation_sigma,
            weights=weights,
            check=False,
            warn=False,
        )

    return run


def to_numpy(tree):
    """``tree`` (e.g. a :class:`jaxcal.Calibration`) with NumPy leaves instead of JAX arrays,
    cheap to format and to write."""
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda v: np.asarray(v) if isinstance(v, jax.Array) else v, tree)
