"""The verdict on simulated degenerate and well-posed pose sets (tables in results/verdict.md).

    python benchmarks/bench_verdict.py [--trials 200] [--seed 0] [--output PATH] [--quick]

Every problem: ground truth as in :func:`jaxcal.simulate_problem` (``X`` 100 mm, ``Z``
1000 mm from the origin, random rotations), robot stations ``A_i`` of one kind, ``B_i =
Z^-1 A_i X``, then the paper's noise (:data:`jaxcal.studies.PAPER_NOISE`: ``U(-0.5, 0.5)``
deg on each Z-Y-Z Euler angle, ``U(-1, 1)`` mm on each coordinate) on both ``A`` and ``B``.
Kinds of stations (positions in a cube of half-width 300 mm centred 600 mm from the base,
rotation angles ``U(-90, 90)`` deg):

* ``one_axis``: the flange turns about its own z axis only (``A_i = A_0 Rz(theta_i)``):
  the rotation about that axis and the translation along it are unobservable.
* ``parallel_axes``: rotations about the flange z axis at different positions: the
  translation along the axis is unobservable.
* ``pure_translation``: one orientation, different positions: ``t_X`` is unobservable.
* ``near_planar_<d>``: rotation axes within ``d`` degrees of one axis (a SCARA that tilts
  by a few degrees), different positions.
* ``two_orientations``: fewer than three distinct rotation axes: the stations take two
  orientations (30 to 60 deg apart about a random axis), different positions; the
  translation along the one relative rotation axis is unobservable.
* ``few_small_<n>``: few stations (``n`` = 3, 4, 5) with rotations within 5 deg of a mean
  orientation (``simulate_problem(..., rotation_spread=5)``).

Well-posed: the paper's protocol (``simulate_problem``, rotations within 60 deg of a mean
orientation) at ``n`` = 3 to 30, and ``n`` = 20 with Haar-uniform rotations.

Each set is calibrated by ``jaxcal.calibrate`` (defaults) and judged by
:func:`jaxcal.calibration.determination` on its covariance with the default bounds; a set is
*flagged* when it is poorly determined or its status is ``degenerate``. Printed per kind:
the fraction flagged, the median and maximum errors of ``t_X`` (mm) and ``R_X`` (deg), and
the smallest / median / largest of the two ratios the bounds act on, ``r_t`` (the largest
one-sigma translation error over ``scale``, the RMS length of the pose translations) and
``r_R`` (the largest one-sigma rotation error, deg).
"""

import argparse
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from jaxcal.calibration._verdict import (  # noqa: E402
    MAX_RELATIVE_TRANSLATION_STD,
    MAX_ROTATION_STD_DEG,
    determination,
    pose_translation_scale,
)
from jaxcal.studies import perturb_poses  # noqa: E402

DEG = np.pi / 180.0


def _unit(v):
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _stations(key, kind: str, n: int):
    """``n`` robot poses ``A_i`` (mm) of one degenerate ``kind``."""
    k0, k1, k2, k3, k4 = jax.random.split(key, 5)
    R0 = jaxcal.random_rotation(k0)
    centre = 600.0 * _unit(jax.random.normal(k1, (3,)))
    p = centre + 300.0 * jax.random.uniform(k2, (n, 3), minval=-1.0, maxval=1.0)
    theta = jax.random.uniform(k3, (n,), minval=-90.0, maxval=90.0) * DEG
    z = jnp.asarray([0.0, 0.0, 1.0])
    if kind == "one_axis":
        R = R0 @ jaxcal.so3_exp(theta[:, None] * z)
        p = jnp.broadcast_to(centre, (n, 3))
    elif kind == "parallel_axes":
        R = R0 @ jaxcal.so3_exp(theta[:, None] * z)
    elif kind == "pure_translation":
        R = jnp.broadcast_to(R0, (n, 3, 3))
    elif kind.startswith("near_planar_"):
        tilt = float(kind.rsplit("_", 1)[1]) * DEG
        ka, kb = jax.random.split(k4)
        phi = jax.random.uniform(ka, (n,), maxval=2 * np.pi)
        lean = tilt * jnp.sqrt(jax.random.uniform(kb, (n,)))  # uniform in the cone
        axis = jnp.stack(
            [jnp.sin(lean) * jnp.cos(phi), jnp.sin(lean) * jnp.sin(phi), jnp.cos(lean)], -1
        )
        R = R0 @ jaxcal.so3_exp(theta[:, None] * axis)
    elif kind == "two_orientations":
        ka, kb = jax.random.split(k4)
        u = _unit(jax.random.normal(ka, (3,)))
        angle = jax.random.uniform(kb, (), minval=30.0, maxval=60.0) * DEG
        second = (jnp.arange(n) % 2 == 1).astype(jnp.float64)
        R = R0 @ jaxcal.so3_exp(second[:, None] * angle * u)
    else:
        raise ValueError(kind)
    return jaxcal.make_pose(R, p)


@partial(jax.jit, static_argnums=(1, 2, 3))
def problems(key, kind: str, n: int, trials: int):
    """``trials`` noisy problems ``(A, B, X, Z)`` of ``kind`` with ``n`` stations."""
    keys = jax.random.split(key, trials)
    if kind.startswith(("paper_", "few_small_", "haar_")):
        spread = {"paper": 60.0, "few": 5.0, "haar": None}[kind.split("_")[0]]
        prob = jax.vmap(lambda k: jaxcal.simulate_problem(k, n, rotation_spread=spread))(keys)
        return prob.A, prob.B, prob.X, prob.Z

    def one(k):
        truth = jaxcal.simulate_problem(k, 1)  # X, Z as in the paper's protocol
        ks, ka, kb = jax.random.split(k, 3)
        A_true = _stations(ks, kind, n)
        B_true = jaxcal.se3_inverse(truth.Z) @ A_true @ truth.X
        return perturb_poses(ka, A_true), perturb_poses(kb, B_true), truth.X, truth.Z

    return jax.vmap(one)(keys)


def _rotation_error_deg(R, R_true):
    c = (jnp.trace(jnp.swapaxes(R_true, -1, -2) @ R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return jnp.degrees(jnp.arccos(jnp.clip(c, -1.0, 1.0)))


_judge = jax.jit(
    lambda cal, A, B: (lambda s: (s, determination(cal.covariance, cal.X, cal.Z, s)))(
        pose_translation_scale(A, B)
    )
)


def evaluate(A, B, X_true, Z_true):
    cal = jaxcal.calibrate(A, B, warn=False)
    scale, det = _judge(cal, A, B)
    degenerate = np.asarray(cal.status == jaxcal.RESULTS.degenerate)
    poor = np.asarray(det.poorly_determined)
    std = np.asarray(det.principal_std)
    return dict(
        flagged=poor | degenerate,
        poor=poor,
        degenerate=degenerate,
        t_err=np.asarray(jnp.linalg.norm(cal.X[..., :3, 3] - X_true[..., :3, 3], axis=-1)),
        r_err=np.asarray(_rotation_error_deg(cal.X[..., :3, :3], X_true[..., :3, :3])),
        tz_err=np.asarray(jnp.linalg.norm(cal.Z[..., :3, 3] - Z_true[..., :3, 3], axis=-1)),
        r_t=np.max(std[..., [0, 2], :], axis=(-2, -1)) / np.asarray(scale),
        r_R=np.max(std[..., [1, 3], :], axis=(-2, -1)),
        weak=np.asarray(det.weak),
        scale=np.asarray(scale),
    )


def _fmt(v):
    return f"{v:.3g}" if np.isfinite(v) else str(v)


def row(kind, n, r):
    q = lambda x: "/".join(_fmt(v) for v in np.percentile(x, [0, 50, 100]))  # noqa: E731
    good = r["t_err"][~r["flagged"]]
    unflagged = f"{_fmt(np.median(good))} / {_fmt(good.max())}" if good.size else "-"
    return (
        f"| {kind} | {n} | {100 * r['flagged'].mean():.1f}% | {100 * r['degenerate'].mean():.0f}% "
        f"| {_fmt(np.median(r['t_err']))} / {_fmt(r['t_err'].max())} "
        f"| {_fmt(np.median(r['r_err']))} / {_fmt(r['r_err'].max())} "
        f"| {_fmt(np.median(r['tz_err']))} / {_fmt(r['tz_err'].max())} "
        f"| {q(r['r_t'])} | {q(r['r_R'])} | {unflagged} |"
    )


HEADER = (
    "| kind | n | flagged | degenerate | t_X err mm (median / max) | R_X err deg (median / max) "
    "| t_Z err mm (median / max) | r_t min/median/max | r_R deg min/median/max "
    "| t_X err mm of unflagged (median / max) |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)

DEGENERATE = [
    ("one_axis", (5, 20)),
    ("parallel_axes", (5, 20)),
    ("pure_translation", (5, 20)),
    ("near_planar_1", (5, 20)),
    ("near_planar_3", (5, 20)),
    ("two_orientations", (6, 20)),
    ("few_small", (3, 4, 5)),
]
WELL_POSED = [("paper", (3, 4, 5, 6, 8, 10, 15, 20, 30)), ("haar", (20,))]


def _group(kind: str, n: int) -> str:
    """The summary line a row counts towards."""
    if kind in ("near_planar_3", "few_small"):
        return "nearly degenerate (near_planar_3, few_small)"
    if kind in ("paper", "haar"):
        return "well-posed, n >= 8" if n >= 8 else "well-posed, n = 3 to 6"
    return "degenerate (one_axis, parallel_axes, pure_translation, two_orientations, near_planar_1)"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="20 trials, fewer n")
    parser.add_argument("--output", default=str(Path(__file__).parent / "results" / "verdict.md"))
    args = parser.parse_args()
    trials = 20 if args.quick else args.trials
    key = jax.random.key(args.seed)
    lines = [
        "# The verdict on simulated pose sets",
        "",
        f"`python benchmarks/bench_verdict.py --trials {trials} --seed {args.seed}`; default "
        f"bounds: 1σ rotation {MAX_ROTATION_STD_DEG:g} deg, 1σ translation "
        f"{MAX_RELATIVE_TRANSLATION_STD:g} x scale (the RMS length of the pose translations). "
        "Flagged: `poorly_determined` or `degenerate`. Errors of `X` against the truth.",
        "",
    ]
    t0 = time.perf_counter()
    summary = {}
    for title, groups in (("Degenerate kinds", DEGENERATE), ("Well-posed", WELL_POSED)):
        lines += [f"## {title}", "", HEADER]
        for kind, ns in groups:
            for n in ns[:1] if args.quick else ns:  # one n per kind for --quick
                key, sub = jax.random.split(key)
                full = kind if kind not in ("few_small", "paper", "haar") else f"{kind}_"
                r = evaluate(*problems(sub, full, n, trials))
                summary.setdefault(_group(kind, n), []).append(r["flagged"])
                lines.append(row(kind, n, r))
                print(lines[-1], flush=True)
        lines.append("")
    for group, flags in summary.items():
        f = np.concatenate(flags)
        lines.append(f"* {group}: {100 * f.mean():.2f}% of {f.size} sets flagged.")
    lines.append("")
    lines.append(f"({time.perf_counter() - t0:.0f} s on {jax.devices()[0].platform})")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.quick:
        Path(args.output).write_text(text)


if __name__ == "__main__":
    main()
