"""A readable text report of a :class:`jaxcal.Calibration`."""

from __future__ import annotations

import functools

import jax
import numpy as np

from ..geometry import quaternion_from_matrix
from ..geometry._host import float64
from ._status import status_message as status_message
from ._status import status_name as status_name
from ._verdict import TANGENT_NAMES, verdict

__all__ = ["format_report", "outliers", "status_message", "status_name"]

#: A pose is flagged when its rotation or translation residual exceeds this multiple of
#: the median residual.
OUTLIER_FACTOR = 3.0
#: ... or when its robust weight is below this.
WEIGHT_THRESHOLD = 0.5
#: A coordinate is "weakly determined" when its standard deviation exceeds this multiple of
#: the median standard deviation of the coordinates of its kind (translation or rotation).
WEAK_FACTOR = 10.0


@functools.cache
def _quaternion_of():
    return jax.jit(quaternion_from_matrix)


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a 3 x 3 rotation, in float64."""
    with float64():
        return np.asarray(_quaternion_of()(np.asarray(R, dtype=np.float64)), dtype=np.float64)


def outliers(
    rotation_deg,
    translation,
    weights=None,
    factor: float = OUTLIER_FACTOR,
    weight_threshold: float = WEIGHT_THRESHOLD,
) -> dict[int, str]:
    """``{pose index: reason}`` of the poses whose residual is ``> factor x`` the median or
    whose robust weight is ``< weight_threshold``."""
    rot = np.asarray(rotation_deg, dtype=np.float64)
    tr = np.asarray(translation, dtype=np.float64)
    med_r, med_t = float(np.median(rot)), float(np.median(tr))
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    out: dict[int, str] = {}
    for i in range(rot.shape[0]):
        why = []
        if med_r > 0 and rot[i] > factor * med_r:
            why.append(f"rotation {rot[i] / med_r:.1f}x median")
        if med_t > 0 and tr[i] > factor * med_t:
            why.append(f"translation {tr[i] / med_t:.1f}x median")
        if w is not None and w[i] < weight_threshold:
            why.append(f"weight {w[i]:.2f}")
        if why:
            out[i] = ", ".join(why)
    return out


def _matrix_lines(T, indent: str) -> list[str]:
    rows = []
    for r in range(4):
        cells = []
        for c in range(4):
            v = T[r, c]
            cells.append(f"{v:>12.6f}" if c < 3 else f"{v:>14.6f}")
        rows.append(indent + "[" + " ".join(cells) + " ]")
    return rows


def _pose_block(name, frame, meaning, T, t_std, r_std, units: str) -> list[str]:
    q = _quaternion(T[:3, :3])
    head = f"{name} = {frame}" if frame else name
    lines = [head + (f"  ({meaning})" if meaning else "")]
    lines += _matrix_lines(T, "  ")
    t = T[:3, 3]
    if t_std is not None:
        tt = "  ".join(f"{v:.6g} ± {s:.2g}" for v, s in zip(t, t_std, strict=True))
    else:
        tt = "  ".join(f"{v:.6g}" for v in t)
    lines.append(f"  translation ({units}):      {tt}")
    lines.append("  quaternion (w, x, y, z):   " + "  ".join(f"{v:.8f}" for v in q))
    if r_std is not None:
        lines.append(
            "  rotation std (deg, about the body x, y, z axes): "
            + "  ".join(f"{v:.2g}" for v in r_std)
        )
    return lines


#: Where each of :data:`jaxcal.NOISE_FRAMES` puts the noise.
_FRAME_MEANING = {
    "X.source": "right-multiplied on B_i",
    "X.target": "right-multiplied on A_i",
    "Z.target": "left-multiplied on A_i",
    "Z.source": "left-multiplied on B_i",
}


def _sensor_lines(cal, units: str, scales: str) -> list[str]:
    """The sensor noise model's lines: the estimated scales per sensor (1 sigma)."""
    std = _get(cal, "sensor_std")
    lines = [f"Noise:    sensor model, estimated; loop error RMS per coordinate {scales}"]
    if std is not None:
        deg = np.degrees
        lines.append(
            f"          robot (flange frame): rotation {deg(std[0]):.3g} deg, translation "
            f"{std[1]:.3g} {units}; camera (camera frame): rotation {deg(std[2]):.3g} deg, "
            f"translation {std[3]:.3g} {units} lateral, {std[4]:.3g} {units} along the "
            f"optical axis; board (board frame): rotation {deg(std[5]):.3g} deg"
        )
    return lines


def _noise_lines(cal, units: str, weighting: str | None = None) -> list[str]:
    """The noise model: scales per coordinate, frame, and the held-out errors that chose it."""
    from ..refinement._refine import NOISE_FRAMES

    std, k = _get(cal, "noise_std"), getattr(cal, "noise_frame", None)
    if std is None or k is None:
        return []
    k = int(np.asarray(k))
    scales = f"rotation {np.degrees(std[1]):.3g} deg, translation {std[0]:.3g} {units}"
    if k == -2:
        return _sensor_lines(cal, units, scales)
    if k < 0:
        return [f"Noise:    unweighted E (the paper's); residual RMS per coordinate {scales}"]
    name = NOISE_FRAMES[k]
    how = {"auto": "estimated, ", "given": "given, "}.get(weighting or "", "")
    lines = [f"Noise:    {how}per coordinate {scales}, in frame {name} ({_FRAME_MEANING[name]})"]
    held = _get(cal, "frame_held_out")
    if held is not None and np.any(held > 0):
        cells = [
            f"{f} {r:.4g} / {t:.4g}" + (" *" if i == k else "")
            for i, (f, (r, t)) in enumerate(zip(NOISE_FRAMES, held, strict=True))
        ]
        head = f"leave-one-out loop error (rotation deg / {units}) per frame, * chosen:"
        lines.append("          " + head)
        lines.append("            " + ",   ".join(cells))
    return lines


def _get(cal, name):
    v = getattr(cal, name, None)
    return None if v is None else np.asarray(v, dtype=np.float64)


def format_report(
    cal,
    *,
    A=None,
    B=None,
    units: str | None = None,
    setup: str | None = None,
    convention=None,
    refined: bool | None = None,
    loss: str | None = None,
    weighting: str | None = None,
    pose_labels=None,
    outlier_factor: float = OUTLIER_FACTOR,
    weight_threshold: float = WEIGHT_THRESHOLD,
    max_rows: int | None = None,
    excluded=(),
    **bounds,
) -> str:
    """The text report of an (unbatched) :class:`jaxcal.Calibration`.

    The first line is the verdict (:func:`jaxcal.calibration.verdict`): ``Verdict: good``,
    ``poorly determined (<weak directions>)``, ``outliers (<poses>)`` or ``degenerate
    (<unobservable coordinates>)``; ``bounds`` (``max_rotation_std_deg``,
    ``max_translation_std``, ``max_relative_translation_std``) are passed to
    :func:`jaxcal.calibration.determination`. Sections: set-up, method and noise model
    (scales, frame), ``X`` and ``Z`` (matrix, translation with its standard deviation,
    quaternion ``wxyz``, rotation standard deviation), the fit (``E``, residual summary,
    per-pose table with outliers flagged: residual above ``outlier_factor`` times the
    median, or robust weight below ``weight_threshold``), the status, the degeneracy
    verdict (unobservable coordinates), and the convention check (``convention``, a
    :class:`jaxcal.ConventionReport`) when given. ``units`` labels lengths;
    ``setup`` names the frames of ``X`` and ``Z``; ``pose_labels`` names the rows (default
    the pose index); ``max_rows`` shortens the table to the flagged and the worst poses.
    ``weighting`` (``"auto"``, ``"given"``, ``"paper"``) labels the noise line (estimated or
    given scales); the noise frame and the held-out errors that chose it come from ``cal``.
    ``A``, ``B`` are only used for the pose count when given. ``excluded``: indices of poses
    left out of the fit (pose weight 0): marked ``EXCLUDED``, their residuals are held-out
    ones, and the summary, the medians and the outlier test cover the fitted poses only.
    """
    from ._setups import FRAMES

    X, Z = np.asarray(cal.X, dtype=np.float64), np.asarray(cal.Z, dtype=np.float64)
    if X.shape != (4, 4):
        raise ValueError(f"format_report needs an unbatched Calibration, got X of shape {X.shape}")
    u = units or "input units"
    frames = FRAMES.get(setup or "", {})
    rot = _get(cal, "rotation_residuals_deg")
    tr = _get(cal, "translation_residuals")
    w = _get(cal, "weights")
    n = rot.shape[0] if rot is not None else (None if A is None else np.shape(A)[0])
    method = getattr(cal, "method", "?")
    steps = getattr(cal, "num_steps", None)
    if refined is None:
        refined = steps is not None and int(np.asarray(steps)) > 0
    status = getattr(cal, "status", None)

    verdict_text = verdict(
        cal,
        A=A,
        B=B,
        units=units,
        weight_threshold=weight_threshold,
        pose_labels=pose_labels,
        excluded=excluded,
        **bounds,
    )
    L: list[str] = [f"Verdict: {verdict_text}", "", "jaxcal calibration report", "=" * 25]
    if setup:
        L.append(f"Set-up:   {setup}  (A_i = {frames['A']}, B_i = {frames['B']}; A_i X = Z B_i)")
    how = f"{method} (linear)"
    if refined:
        how = f"{method} + Levenberg-Marquardt refinement"
        if loss:
            how += f", {loss} loss"
        if steps is not None:
            how += f", {int(np.asarray(steps))} steps"
    L.append(f"Method:   {how}")
    L += _noise_lines(cal, u, weighting)
    excluded = sorted(int(i) for i in excluded)
    if excluded and n is not None:
        L.append(f"Poses:    {n - len(excluded)} fitted + {len(excluded)} excluded    Units: {u}")
    else:
        L.append(f"Poses:    {n}    Units: {u}")
    if status is not None:
        L.append(f"Status:   {status_message(status)}")
    L.append("")

    L += _pose_block(
        "X",
        frames.get("X"),
        frames.get("X_meaning"),
        X,
        _get(cal, "X_translation_std"),
        _get(cal, "X_rotation_std_deg"),
        u,
    )
    L.append("")
    L += _pose_block(
        "Z",
        frames.get("Z"),
        frames.get("Z_meaning"),
        Z,
        _get(cal, "Z_translation_std"),
        _get(cal, "Z_rotation_std_deg"),
        u,
    )
    L.append("  (± values: one standard deviation, from the linearised fit)")
    L.append("")

    E = _get(cal, "E")
    if E is not None:
        L.append(
            f"Fit: E = sum_i ||A_i X - Z B_i||_F^2 = {float(E):.6g}  "
            f"(rotation part unitless, translation part in {u}^2)"
        )
    flagged: dict[int, str] = {}
    if rot is not None and tr is not None:
        used = np.setdiff1d(np.arange(rot.shape[0]), excluded)
        ru, tu = rot[used], tr[used]
        L.append(
            f"Loop residuals{' (fitted poses)' if excluded else ''}: rotation median "
            f"{np.median(ru):.4g} deg, RMS {np.sqrt(np.mean(ru**2)):.4g}, max {np.max(ru):.4g};"
            f"  translation median {np.median(tu):.4g} {u}, RMS {np.sqrt(np.mean(tu**2)):.4g}, "
            f"max {np.max(tu):.4g}"
        )
        if excluded:
            L.append(
                f"Held out (excluded): rotation median {np.median(rot[excluded]):.4g} deg, "
                f"translation median {np.median(tr[excluded]):.4g} {u}"
            )
        wu = None if w is None else np.asarray(w)[used]
        flagged = {
            int(used[i]): why
            for i, why in outliers(ru, tu, wu, outlier_factor, weight_threshold).items()
        }
        labels = (
            [str(i) for i in range(rot.shape[0])]
            if pose_labels is None
            else [str(v) for v in pose_labels]
        )
        width = max(4, *(len(s) for s in labels))
        L.append("")
        L.append(
            f"  {'pose':>{width}}  {'rot (deg)':>10}  {'trans (' + u + ')':>14}"
            f"  {'weight':>7}  flag"
        )
        rows = list(range(rot.shape[0]))
        if max_rows is not None and len(rows) > max_rows:
            worst = sorted(
                rows,
                key=lambda i: (
                    -(rot[i] / max(np.median(rot), 1e-300) + tr[i] / max(np.median(tr), 1e-300))
                ),
            )
            keep = set(flagged) | set(excluded) | set(worst[: max(max_rows - len(flagged), 0)])
            rows = sorted(keep)
        for i in rows:
            wi = f"{w[i]:>7.2f}" if w is not None else f"{'':>7}"
            flag = f"OUTLIER ({flagged[i]})" if i in flagged else ""
            if i in excluded:
                flag = "EXCLUDED (held out)"
            L.append(f"  {labels[i]:>{width}}  {rot[i]:>10.4f}  {tr[i]:>14.5g}  {wi}  {flag}")
        if len(rows) < rot.shape[0]:
            L.append(f"  ({rot.shape[0] - len(rows)} unremarkable poses not shown)")
        if flagged:
            L.append(
                f"Outliers: pose{'s' if len(flagged) > 1 else ''} "
                f"{', '.join(labels[i] for i in flagged)} (residual > {outlier_factor:g}x the "
                f"median, or robust weight < {weight_threshold:g}). Check those stations (board "
                "detection, robot pose recorded at the moment of the image), remove them, or "
                "fit with a robust loss (--loss trimmed, the default, leaves them out of the fit)."
            )
        else:
            L.append(
                f"No outliers (no residual above {outlier_factor:g}x the median"
                + (f", no weight below {weight_threshold:g})." if w is not None else ").")
            )
    L.append("")

    L.append(_degeneracy_line(cal))
    if convention is not None:
        L.append("")
        L.append(convention.format())
    return "\n".join(L)


def _weak_coordinates(cal, factor: float = WEAK_FACTOR) -> list[str]:
    """Coordinates whose standard deviation is ``> factor x`` the median of their kind."""
    parts = [
        _get(cal, f)
        for f in (
            "X_translation_std",
            "X_rotation_std_deg",
            "Z_translation_std",
            "Z_rotation_std_deg",
        )
    ]
    arrays = [p for p in parts if p is not None and p.shape == (3,)]
    if len(arrays) != len(parts):
        return []
    out = []
    for kind in (0, 1):  # translations, rotations
        std = np.concatenate([arrays[kind], arrays[kind + 2]])
        names = [TANGENT_NAMES[i] for i in (range(0, 3) if kind == 0 else range(3, 6))]
        names += [TANGENT_NAMES[i] for i in (range(6, 9) if kind == 0 else range(9, 12))]
        med = float(np.median(std))
        for name, v in zip(names, std, strict=True):
            if np.isfinite(v) and med > 0 and v > factor * med:
                out.append(name)
    return out


def _degeneracy_line(cal) -> str:
    X = np.asarray(cal.X, dtype=np.float64)
    Z = np.asarray(cal.Z, dtype=np.float64)
    if not (np.isfinite(X).all() and np.isfinite(Z).all()):
        return (
            "Observability: unknown - the solution is not finite. The poses are probably "
            "degenerate (all rotations about one axis, or all equal): collect stations with "
            "rotations about at least two non-parallel axes."
        )
    unobs = getattr(cal, "unobservable", None)
    names: list[str] = []
    if unobs is not None and hasattr(cal, "unobservable_names"):
        try:
            names = cal.unobservable_names()
        except ValueError:
            names = []
    status = getattr(cal, "status", None)
    degenerate = bool(names) or (status is not None and status_name(status) == "degenerate")
    if degenerate:
        return (
            "Observability: DEGENERATE - the poses do not determine "
            + (", ".join(names) if names else "all of X and Z")
            + ". Collect stations with rotations about at least two non-parallel axes "
            "(tilt the flange in different directions, not only about one axis or only "
            "translating); values and standard deviations of those coordinates are meaningless."
        )
    ev = getattr(cal, "information_eigenvalues", None)
    extra = ""
    if ev is not None:
        ev = np.asarray(ev, dtype=np.float64)
        if ev.ndim == 1 and ev.size:
            extra = f" (weakest direction: information eigenvalue {ev[0]:.2g} of the largest)"
    weak = _weak_coordinates(cal)
    line = "Observability: all 12 degrees of freedom of X and Z are determined" + extra + "."
    if weak:
        line += (
            f" But WEAKLY for {', '.join(weak)}: standard deviations over {WEAK_FACTOR:g}x those "
            "of the other coordinates. Typical cause: rotations (nearly) about a single axis; "
            "add stations tilted about other axes."
        )
    return line
