"""The status of a calibration: ``RESULTS``, and :func:`status_names` to read it.

``RESULTS`` extends optimistix's ``RESULTS`` (so ``RESULTS.promote`` maps an optimistix
result onto it) with the statuses of ``calibrate``'s own checks. Every member's message
starts with its name, so that printing a status names it:
``print(RESULTS.successful)`` shows ``jaxcal.RESULTS<successful>``.
"""

import warnings

import jax
import numpy as np
import optimistix as optx


def _named(name: str) -> str:
    """``"name: message"`` for optimistix's member ``name`` (``"name"`` if it has none)."""
    message = optx.RESULTS[getattr(optx.RESULTS, name)]
    return f"{name}: {message}" if message else name


# Redefining an inherited member replaces its message in this subclass only (optimistix's
# own enumeration keeps its messages); equinox warns that the message changes, which is the
# point here, so that warning is silenced for this definition alone.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="Enumeration has duplicate incompatible values")

    class RESULTS(optx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
        """Status of :func:`jaxcal.calibrate` (extends optimistix's ``RESULTS``).

        Compare with ``==`` (``cal.status == RESULTS.successful``, elementwise for a batch),
        read names with :func:`status_names`, messages with ``RESULTS[status]``.
        """

        __module__ = "jaxcal"  # printed as ``jaxcal.RESULTS<name...>``

        successful = "successful"
        max_steps_reached = _named("max_steps_reached")
        singular = _named("singular")
        breakdown = _named("breakdown")
        stagnation = _named("stagnation")
        conlim = _named("conlim")
        nonfinite_input = _named("nonfinite_input")
        nonlinear_max_steps_reached = _named("nonlinear_max_steps_reached")
        nonlinear_divergence = _named("nonlinear_divergence")
        nonfinite = _named("nonfinite")
        degenerate = (
            "degenerate: The poses do not determine X and Z: some degrees of freedom are "
            "unobservable (too few poses, or rotations about a single axis, or pure "
            "translations)."
        )
        nonfinite_poses = "nonfinite_poses: Some pose contains a non-finite value (nan or inf)."
        not_rigid_poses = (
            "not_rigid_poses: Some pose is not a rigid transform (rotation block not orthonormal)."
        )
        poorly_determined = (
            "poorly_determined: The poses determine X and Z only poorly: the one-sigma error "
            "of some rotation or translation direction exceeds its bound (rotations nearly "
            "about one axis, small rotations or few poses); collect stations tilted about "
            "other axes."
        )


#: The names of the members of :class:`RESULTS`, in the order they are declared.
#: (equinox has no public way to list an enumeration's members; the tests check that this
#: tuple holds every one.)
STATUS_NAMES = (
    "successful",
    "max_steps_reached",
    "singular",
    "breakdown",
    "stagnation",
    "conlim",
    "nonfinite_input",
    "nonlinear_max_steps_reached",
    "nonlinear_divergence",
    "nonfinite",
    "degenerate",
    "nonfinite_poses",
    "not_rigid_poses",
    "poorly_determined",
)


def _as_results(status) -> RESULTS:
    if isinstance(status, RESULTS):
        return status
    try:
        return RESULTS.promote(status)  # an optimistix (or lineax) result
    except ValueError:
        raise TypeError(
            "status_names takes a status of jaxcal.RESULTS or optimistix.RESULTS (such as "
            f"Calibration.status), got {type(status).__name__}"
        ) from None


def status_names(status) -> np.ndarray:
    """The name of each status in ``status``, e.g. ``"successful"`` or ``"degenerate"``.

    **Arguments:**

    - ``status``: a :class:`RESULTS` value (``Calibration.status``; an optimistix
      ``RESULTS`` value such as ``Refinement.result`` is accepted too), of any batch shape.
      It must be concrete: call this outside ``jax.jit``.

    **Returns:**

    A NumPy array of ``str`` objects (dtype ``object``) with the batch shape of ``status``:
    for a batch of 3 problems, e.g. ``array(['successful', 'degenerate', 'successful'])``;
    for a single problem a 0-d array (``str(...)`` or ``.item()`` gives the name, and
    ``status_names(s) == "successful"`` compares as for a string).
    """
    status = _as_results(status)
    try:
        matches = [np.asarray(status == getattr(RESULTS, name)) for name in STATUS_NAMES]
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        raise TypeError(
            "status_names needs a concrete status: call it outside jax.jit / jax.vmap"
        ) from None
    names = np.full(matches[0].shape, "", dtype=object)
    for name, match in zip(STATUS_NAMES, matches, strict=True):
        names[match] = name
    return names


def status_name(status) -> str:
    """The name of a single (unbatched) status, e.g. ``"successful"`` or ``"degenerate"``
    (:func:`status_names` for a batch)."""
    names = status_names(status)
    if names.shape != ():
        raise ValueError(f"status_name takes one status, got a batch of shape {names.shape}")
    return str(names.item())


def status_message(status) -> str:
    """The message of a single (unbatched) status, which starts with its name:
    ``"successful"``, or ``"degenerate: the poses do not determine X and Z: ..."``.

    **Arguments:** ``status``, a scalar :class:`RESULTS` (or optimistix ``RESULTS``) value.

    **Returns:** the message as a ``str``.
    """
    status = _as_results(status)
    names = status_names(status)
    if names.shape != ():
        raise ValueError(f"status_message takes one status, got a batch of shape {names.shape}")
    return RESULTS[status]
