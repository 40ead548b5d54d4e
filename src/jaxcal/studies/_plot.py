"""Plots of Monte Carlo studies (:func:`jaxcal.run_study`): Li, Wang & Wu (2010), Figure 1.

matplotlib is optional (``pip install jaxcal[plot]``) and imported only when a plot is made.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Legend labels of the study's methods.
METHOD_LABELS = {
    "dual_quaternion": "Dual quaternion (Li et al.)",
    "kronecker": "Kronecker (Li et al.)",
    "zhuang": "Quaternion (Zhuang et al.)",
    "shah": "Kronecker (Shah)",
    "refined": "Kronecker + LM refinement",
    "refined_paper": "Kronecker + LM on the paper's E",
}
#: Axis labels of the study's metrics.
METRIC_LABELS = {
    "sigma_1": r"$\sigma_1 = \|X_{est} - X\|_F$",
    "sigma_2": r"$\sigma_2 = \|Z_{est} - Z\|_F$",
    "sigma_sum": r"$\sigma_1 + \sigma_2$",
    "rotation_X_deg": "rotation error of X (deg)",
    "rotation_Z_deg": "rotation error of Z (deg)",
    "translation_X": "translation error of X",
    "translation_Z": "translation error of Z",
}
CONDITION_TITLES = {"A": "noise on A", "B": "noise on B", "AB": "noise on A and B"}
_STYLES = {
    "dual_quaternion": ("tab:blue", "o", "-"),
    "kronecker": ("tab:orange", "s", "-"),
    "zhuang": ("tab:green", "^", "-"),
    "shah": ("tab:purple", "v", ":"),
    "refined": ("tab:red", "D", "--"),
    "refined_paper": ("tab:brown", "P", "--"),
}


def _pyplot():
    try:
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "jaxcal's plots need matplotlib: pip install jaxcal[plot] (or pip install matplotlib)"
        ) from e
    return plt


def plot_figure1(
    result,
    statistic: str = "sigma_sum",
    *,
    methods: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
    bands: tuple[float, float] | None = (25, 75),
    ax=None,
    fig=None,
    logy: bool = True,
    sharey: bool = True,
):
    """Median error against the number of poses, one panel per noise condition.

    Li, Wang & Wu (2010), Figure 1: for each method the median over the trials of an error
    of the estimated ``X`` (hand-eye) or ``Z`` (robot-world) of ``A_i X = Z B_i``, against
    the number of poses ``n``, with a shaded band between two percentiles.

    **Arguments:**

    - `result`: a :class:`jaxcal.StudyResult`.
    - `statistic`: one of its metrics (default ``"sigma_sum"``, the paper's
      ``sigma_1 + sigma_2``; or ``"sigma_1"``, ``"sigma_2"``, ``"rotation_X_deg"``, ...).
    - `methods`, `conditions`: subsets to draw (default: all of the result's).
    - `bands`: the percentiles of the band (``None``: no band).
    - `ax`: a sequence of one Axes per condition to draw into; or `fig`: a Figure to add
      the panels to; neither: a new ``pyplot`` figure.
    - `logy`: log-scaled y axis; `sharey`: the panels share it (new panels only).

    **Returns:**

    The matplotlib Figure. ``ImportError`` naming ``jaxcal[plot]`` without matplotlib,
    ``ValueError`` for a method or condition not in the result, ``KeyError`` for an unknown
    statistic.
    """
    conditions = tuple(result.conditions if conditions is None else conditions)
    methods = tuple(result.methods if methods is None else methods)
    for m in methods:
        if m not in result.methods:
            raise ValueError(f"method {m!r} is not in the result ({result.methods})")
    for c in conditions:
        if c not in result.conditions:
            raise ValueError(f"condition {c!r} is not in the result ({result.conditions})")
    values = result[statistic]  # KeyError for an unknown statistic

    if ax is not None:
        axes = list(np.atleast_1d(np.asarray(ax, dtype=object)).ravel())
        if len(axes) != len(conditions):
            raise ValueError(f"need one Axes per condition ({len(conditions)}), got {len(axes)}")
        fig = axes[0].figure
    else:
        if fig is None:
            plt = _pyplot()
            fig = plt.figure(figsize=(4.2 * len(conditions), 3.8), layout="constrained")
        else:
            _pyplot()  # the clear ImportError, should a Figure come without matplotlib
        axes = list(np.atleast_1d(fig.subplots(1, len(conditions), sharey=sharey)).ravel())

    lo, hi = bands if bands is not None else (50, 50)
    q = result.quantiles(statistic, (lo, 50, hi))
    x = np.asarray(result.n_poses)
    for axis, cond in zip(axes, conditions, strict=True):
        c = result.conditions.index(cond)
        for method in methods:
            m = result.methods.index(method)
            color, marker, style = _STYLES.get(method, (None, "o", "-"))
            axis.plot(
                x,
                q[1, c, :, m],
                marker=marker,
                linestyle=style,
                color=color,
                markersize=4,
                label=METHOD_LABELS.get(method, method),
            )
            if bands is not None:
                axis.fill_between(x, q[0, c, :, m], q[2, c, :, m], color=color, alpha=0.15, lw=0)
        if logy and np.any(np.isfinite(values) & (values > 0)):
            axis.set_yscale("log")
        axis.set_title(CONDITION_TITLES.get(cond, cond))
        axis.set_xlabel("number of poses n")
        axis.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(METRIC_LABELS.get(statistic, statistic))
    band_text = "" if bands is None else f" (band: {lo:g}-{hi:g} percentiles)"
    axes[0].legend(fontsize="small", title=f"median{band_text}", title_fontsize="small")
    return fig
