"""The status of a calibration: ``RESULTS``."""

import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    """Status of :func:`calibrate` (extends optimistix's ``RESULTS``)."""

    degenerate = (
        "The poses do not determine X and Z: some degrees of freedom are unobservable "
        "(too few poses, or rotations about a single axis, or pure translations)."
    )
    nonfinite_poses = "Some pose contains a non-finite value (nan or inf)."
    not_rigid_poses = "Some pose is not a rigid transform (rotation block not orthonormal)."
