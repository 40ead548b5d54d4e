"""The default's noise-frame choice against a choice by likelihood (a measurement, not a feature).

    python benchmarks/bench_frame_choice.py [--trials 250] [--seed 0] [--ns 10,20]

Noise on ``A`` or on ``B`` right-multiplied (``X.target``, ``X.source`` are then the true
frames), Gaussian on the tangent space with the paper's per-coordinate variances, and the
paper's Euler-angle noise (on ``A``, ``B``, both). Each problem is fitted by
``refine(noise_frame=f)`` in each of the four frames from the Kronecker solution (squared
loss, estimated scales), and by ``calibrate`` (the default: the frame by leave-one-out
rotation error) and ``calibrate(weighting="paper")``. The *likelihood* choice keeps the frame
whose fit has the smallest ``log(s_t) + log(s_r)`` (``noise_std``): the Gaussian model's
maximised log-likelihood is ``-3 n (log s_t + log s_r) + const`` in every frame (``det Ad = 1``).
Printed: how often each choice takes the true frame, and the medians of ``sigma_1 =
||X_est - X||_F``, ``sigma_2 = ||Z_est - Z||_F``.

With ``../shared/datasets`` (``$JAXCAL_DATASETS``), the real sets in 8 folds: per fixed frame
(``calibrate(noise_frame=f)``, the default's trimmed loss) the medians of the held-out loop
residuals (as ``bench_crossval.py``), the held-out poses' mean negative log predictive density
``|r_G|^2 / 2`` in the fit's scales ``+ 3 (log s_t + log s_r)`` (``r_G`` the log loop error
in the frame, a proper score of the noise model), and the training folds' mean
``log s_t + log s_r`` (the likelihood choice's score); where the set has a published
reference ``X``, ``Z`` (tabb_ds1), the fit on all poses against it.
"""

import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import jaxcal  # noqa: E402
from _tables import table_arguments, write_table  # noqa: E402
from bench_crossval import fold_masks  # noqa: E402
from jaxcal.refinement._loop import adjoint, loop_errors, noise_frame_poses  # noqa: E402
from jaxcal.studies import NoiseModel  # noqa: E402

#: (label, noise kind, side, true frame or None); Gaussian amplitudes are the uniform
#: noise's standard deviations (amplitude / sqrt 3).
CONDITIONS = (
    ("gaussian", "gaussian_tangent", "A", "X.target"),
    ("gaussian", "gaussian_tangent", "B", "X.source"),
    ("paper", "uniform_euler", "A", None),
    ("paper", "uniform_euler", "B", None),
    ("paper", "uniform_euler", "AB", None),
)


def _sigmas(X, Z, p):
    """Medians of sigma_1 and sigma_2 (:func:`jaxcal.pose_errors`), printed."""
    s1, s2 = np.median(np.asarray(jaxcal.pose_errors(X, Z, p.X, p.Z))[:, :2], axis=0)
    return f"{s1:.4g} / {s2:.4g}"


def measure(key, trials: int, n: int, kind: str, side: str, truth):
    scale = 1.0 if kind == "uniform_euler" else 1.0 / np.sqrt(3.0)
    noise = NoiseModel(kind=kind, rotation=0.5 * scale, translation=scale, condition=side)
    p = jaxcal.simulate_batch(key, trials, n, noise=noise)
    X0, Z0 = jaxcal.kronecker(p.A, p.B)
    fits = [jaxcal.refine(p.A, p.B, X0, Z0, noise_frame=f) for f in jaxcal.NOISE_FRAMES]
    score = np.stack([np.sum(np.log(np.asarray(f.noise_std)), axis=-1) for f in fits])
    pick = np.argmin(score, axis=0)
    rows = np.arange(trials)
    X = np.stack([np.asarray(f.X) for f in fits])[pick, rows]
    Z = np.stack([np.asarray(f.Z) for f in fits])[pick, rows]
    default = jaxcal.calibrate(p.A, p.B, check=False, warn=False)
    paper = jaxcal.calibrate(p.A, p.B, check=False, warn=False, weighting="paper")
    chosen = np.asarray(default.noise_frame)
    if truth is None:
        right = "-", "-"
    else:
        k = jaxcal.NOISE_FRAMES.index(truth)
        right = f"{np.mean(chosen == k):.1%}", f"{np.mean(pick == k):.1%}"
    fixed = ", ".join(_sigmas(f.X, f.Z, p) for f in fits)
    counts = lambda c: "/".join(str(int(v)) for v in np.bincount(c, minlength=4))  # noqa: E731
    return (
        f"{right[0]} | {right[1]} | {counts(chosen)} | {counts(pick)} | "
        f"{_sigmas(default.X, default.Z, p)} | {_sigmas(X, Z, p)} | "
        f"{_sigmas(paper.X, paper.Z, p)} | {fixed} |"
    )


def real_set(ds, folds: int = 8):
    """Markdown rows per fixed frame on a real set (module docstring)."""
    A, B = jnp.asarray(ds.A), jnp.asarray(ds.B)
    masks = fold_masks(A.shape[0], folds)
    held = masks == 0
    rows = []
    for index, frame in enumerate(jaxcal.NOISE_FRAMES):

        def one(w, frame=frame):
            cal = jaxcal.calibrate(A, B, weights=w, check=False, warn=False, noise_frame=frame)
            return (
                cal.X,
                cal.Z,
                cal.noise_std,
                cal.rotation_residuals_deg,
                cal.translation_residuals,
            )

        X, Z, std, rot, trans = jax.jit(lambda W, one=one: jax.lax.map(one, W))(jnp.asarray(masks))
        onehot = jax.nn.one_hot(index, 4, dtype=A.dtype)
        nll = []
        for k in range(folds):
            test = held[k]
            At, Bt = A[test], B[test]
            r = jaxcal.se3_log(loop_errors(At, Bt, X[k], Z[k]))
            r_G = jnp.einsum(
                "nab,nb->na", adjoint(noise_frame_poses(At, Bt, X[k], Z[k], onehot)), r
            )
            s_t, s_r = std[k]
            u2 = jnp.sum(r_G[:, :3] ** 2, -1) / s_t**2 + jnp.sum(r_G[:, 3:] ** 2, -1) / s_r**2
            nll.append(np.asarray(0.5 * u2 + 3.0 * (jnp.log(s_t) + jnp.log(s_r))))
        score = np.mean(np.sum(np.log(np.asarray(std)), axis=-1))
        rot, trans = np.asarray(rot)[held], np.asarray(trans)[held]
        reference = "-"
        if ds.X is not None:
            full = jaxcal.calibrate(A, B, warn=False, noise_frame=frame)
            t_X, t_Z = np.asarray(jaxcal.pose_errors(full.X, full.Z, ds.X, ds.Z))[4:]
            reference = f"{t_X:.4g} / {t_Z:.4g}"
        rows.append(
            f"| {ds.name} | {frame} | {np.median(rot):.5f} | {np.median(trans):.5g} | "
            f"{np.mean(np.concatenate(nll)):.3f} | {score:.3f} | {reference} |"
        )
    return rows


def main():
    args, ns = table_arguments(__doc__, "frame_choice.md", 250, (10, 20))
    lines = [
        "# The noise-frame choice: leave-one-out rotation error (the default) against likelihood",
        "",
        f"`python benchmarks/bench_frame_choice.py --trials {args.trials} --seed {args.seed}"
        f" --ns {args.ns}` (jax {jax.__version__}, {jax.devices()[0].platform}). Frames counted "
        "in the order X.source / X.target / Z.target / Z.source; sigma_1 / sigma_2 medians.",
        "",
        "| noise | on | n | true frame: default | likelihood | frames: default | likelihood "
        "| sigma: default | likelihood | paper E | fixed frame (X.source, X.target, Z.target, "
        "Z.source) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    t0 = time.perf_counter()
    key = jax.random.key(args.seed)
    for c, (label, kind, side, truth) in enumerate(CONDITIONS):
        for n in ns:
            cell_key = jax.random.fold_in(jax.random.fold_in(key, c), n)
            row = measure(cell_key, args.trials, n, kind, side, truth)
            lines.append(f"| {label} | {side} | {n} | {row}")
            print(lines[-1], flush=True)
    data = jaxcal.find_datasets_dir()
    if data is not None:
        lines += [
            "",
            "Real sets, 8 folds, each frame fixed: held-out loop residuals (medians, rotation deg, "
            "translation in the set's unit), held-out mean negative log predictive density (lower "
            "is better) and the training folds' mean log(s_t) + log(s_r) (the likelihood "
            "choice's score, lower is likelier); the fit on all poses against the published "
            "reference (t_X / t_Z distance).",
            "",
            "| set | frame | rot | trans | held-out NLL | log s_t + log s_r "
            "| reference t_X / t_Z |",
            "|---|---|---|---|---|---|---|",
        ]
        for ds in (jaxcal.load_tabb_ds1(data), jaxcal.load_ali2019_kuka(data)):
            lines += real_set(ds)
            print("\n".join(lines[-4:]), flush=True)
    write_table(lines, args.output, t0)


if __name__ == "__main__":
    main()
