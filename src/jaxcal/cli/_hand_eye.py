"""``jaxcal calibrate --hand-eye METHOD``: the hand-eye ``X`` alone, from the motions between
consecutive stations (:func:`jaxcal.hand_eye`)."""

from __future__ import annotations

from ._messages import fail
from ._parser import EXIT_NOT_CONVERGED, EXIT_OK, EXIT_USAGE


def run_hand_eye(args, A, B, excluded, units, note) -> int:
    """Solve ``A_k X = X B_k`` on the consecutive motions of the pose pairs ``A``, ``B`` and
    print ``X``, its one-sigma errors, the noise scales and the status; return the exit code
    (0 successful, 3 otherwise; 2 for options it does not take)."""
    import jax.numpy as jnp
    import numpy as np

    from ..axxb import hand_eye
    from ..calibration._status import status_name
    from ..geometry._host import float64
    from ..geometry._quaternion import quaternion_from_matrix

    for flag, given in (
        ("--exclude", bool(excluded)),
        ("--output", bool(args.output)),
        ("--weighting", getattr(args, "weighting", "auto") != "auto"),
    ):
        if given:
            return fail(
                "calibrate",
                f"{flag} is not available with --hand-eye yet; drop it, or calibrate X and Z "
                "without --hand-eye",
                EXIT_USAGE,
            )
    refine = not args.no_refine
    with float64():
        he = hand_eye(
            jnp.asarray(A, jnp.float64),
            jnp.asarray(B, jnp.float64),
            args.hand_eye,
            pairing="consecutive",
            refine=refine,
        )
    X = np.asarray(he.X)
    unit = units or "input units"
    q = np.asarray(quaternion_from_matrix(X[:3, :3]))
    t_std, r_std = np.asarray(he.translation_std), np.asarray(he.rotation_std_deg)
    name = status_name(he.status)
    lines = [note] if note else []
    lines += [
        f"Hand-eye X (A_k X = X B_k, {A.shape[0] - 1} consecutive motions, {args.hand_eye}"
        + (", refined)" if refine else ")"),
        f"  translation ({unit}): "
        + ", ".join(f"{v:.4f} ± {s:.2g}" for v, s in zip(X[:3, 3], t_std, strict=True)),
        "  quaternion (w, x, y, z): " + ", ".join(f"{v:.6f}" for v in q),
        "  rotation 1 sigma (deg, body axes): " + ", ".join(f"{s:.2g}" for s in r_std),
        f"  noise per station: {float(he.noise_std[0]):.3g} {unit}, "
        f"{np.degrees(float(he.noise_std[1])):.3g} deg",
        f"Status:   {name}",
    ]
    if not args.quiet:
        print("\n".join(lines))
    print(f"jaxcal calibrate --hand-eye: {name}; {A.shape[0]} stations")
    if not np.isfinite(X).all():
        return fail("calibrate", f"the solution is not finite ({name})", EXIT_NOT_CONVERGED)
    return EXIT_OK if name == "successful" else EXIT_NOT_CONVERGED
