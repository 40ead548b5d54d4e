"""The result of :func:`jaxcal.convention_check`: one row per reading of the pose lists."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._diagnosis import Finding

__all__ = ["ConventionReport", "ConventionRow"]


@dataclasses.dataclass(frozen=True)
class ConventionRow:
    """One interpretation of the two pose lists, fitted with a linear method.

    ``rotation_deg`` / ``translation``: median per-pose loop residuals (degrees; the robot
    poses' length unit). ``translation_relative``: ``translation`` over the RMS robot
    translation. ``score``: ``rotation (rad) + translation_relative`` (lower is better).
    ``board_in_front``: fraction of stations whose ``T_cam<-board`` (under this
    interpretation) has the board in front of the camera (``t_z > 0``). ``t_X``, ``t_Z``:
    lengths of the fitted translations. ``unit_factor``: the best factor on the camera
    translations (1 unless the units look mismatched) and ``unit_translation`` the median
    translation residual with it.
    """

    robot_direction: str
    camera_direction: str
    rotation_deg: float
    translation: float
    translation_relative: float
    score: float
    board_in_front: float
    t_X: float
    t_Z: float
    unit_factor: float = 1.0
    unit_translation: float = float("nan")


@dataclasses.dataclass(frozen=True)
class ConventionReport:
    """Result of :func:`convention_check`.

    ``rows``: the four direction combinations (the given one first). ``best``: index of the
    one that closes the loop (after the tie-break between the two equivalent ones).
    ``ok``: the given combination is the best. ``clear``: the best direction class beats the
    other by :data:`CLEAR_MARGIN` (``margin`` is the ratio of scores). ``tie_break``: how
    the choice between the two equivalent combinations was made. ``units_hint``: a sentence
    when the camera translations look like a different unit than the robot's, else
    ``None``. ``message``: what to do (empty when all is well). ``findings``: what
    :mod:`jaxcal.calibration._diagnosis` found before the judgement (no motion, the same
    list twice, the lists swapped, too few stations); ``ok`` is ``False`` with an error
    among them.
    """

    setup: str
    method: str
    robot_direction: str
    camera_direction: str
    rows: tuple[ConventionRow, ...]
    best: int
    ok: bool
    clear: bool
    margin: float
    tie_break: str
    units_hint: str | None
    message: str
    units: str | None = None
    findings: tuple[Finding, ...] = ()

    @property
    def errors(self) -> tuple[Finding, ...]:
        """The findings of severity ``"error"``."""
        return tuple(f for f in self.findings if f.severity == "error")

    @property
    def warnings(self) -> tuple[Finding, ...]:
        """The findings of severity ``"warning"``."""
        return tuple(f for f in self.findings if f.severity == "warning")

    @property
    def best_row(self) -> ConventionRow:
        return self.rows[self.best]

    @property
    def recommended(self) -> tuple[str, str]:
        """``(robot_direction, camera_direction)`` that close the loop."""
        r = self.best_row
        return r.robot_direction, r.camera_direction

    def format(self) -> str:
        """The table and the verdict as text."""
        u = self.units or "units"
        lines = [
            f"Convention check ({self.setup}, {self.method} fit of every interpretation):",
            f"  {'robot poses':<14}{'camera poses':<14}{'rot (deg)':>10}{'trans (' + u + ')':>14}"
            f"{'board in front':>16}  verdict",
        ]
        for i, r in enumerate(self.rows):
            tags = []
            if i == 0:
                tags.append("given")
            if i == self.best:
                tags.append("closes the loop" if self.clear else "best (not clear)")
            elif _same_class(r, self.best_row):
                tags.append("equivalent (X, Z swapped)")
            elif self.clear:
                tags.append("does not close")
            lines.append(
                f"  {r.robot_direction:<14}{r.camera_direction:<14}{r.rotation_deg:>10.3g}"
                f"{r.translation:>14.4g}{100 * r.board_in_front:>15.0f}%  {', '.join(tags)}"
            )
        if np.isfinite(self.margin):
            lines.append(f"  tie-break: {self.tie_break}")
        if self.units_hint and self.units_hint.lower() not in self.message.lower():
            lines.append(f"  units: {self.units_hint}")
        for f in self.findings:
            if f.message.lower() not in self.message.lower():
                lines.append(f"  {f.severity}: {f.message}")
        ok = "OK: the given directions close the loop."
        lines.append("  " + (self.message or ok))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rows"] = [dataclasses.asdict(r) for r in self.rows]
        d["findings"] = [dataclasses.asdict(f) for f in self.findings]
        d["recommended"] = list(self.recommended)
        return d


def _same_class(a: ConventionRow, b: ConventionRow) -> bool:
    """Same direction class: both flipped or both kept relative to each other."""
    return (a.robot_direction == b.robot_direction) == (a.camera_direction == b.camera_direction)
