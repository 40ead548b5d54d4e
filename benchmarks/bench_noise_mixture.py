"""Noise in two frames at once, on held-out poses of the real data sets (printed tables).

    python benchmarks/bench_noise_mixture.py [--sections oracle,select]

An experiment for the refinement's open target "never less accurate than its linear
initialiser on held-out poses" (ali2019_kuka_1 fails it in translation with the default,
which whitens by noise in one of the four :data:`jaxcal.NOISE_FRAMES`). Here the loop error
``log(E_i)`` gets the covariance of noise in two frames ``f, g`` mixed by ``alpha``:

    Sigma_i = sum_{k in (f, g)} c_k Ad(G_k,i^-1) diag(v_t I_3, v_r I_3) Ad(G_k,i^-1)^T,
    c_f = 1 - alpha, c_g = alpha,

with the two scales ``v_t, v_r`` estimated by maximum likelihood (fixed point
``v <- v mean(a^T S_v a) / mean(tr(Sigma^-1 S_v))``, ``a = Sigma^-1 log(E_i)``) in each of
four rounds of LM (``jaxcal.refinement._solve.solve_round`` with the per-pose whitening
``chol(Sigma_i)^-1``). (Scales per frame by EM instead, in any set of frames, were measured
as not helping: the translation scales of different frames are not identifiable, isotropic
translation noise being invariant under rotation, and the likelihood favours the frames that
are worst in rotation on ali2019_kuka_1.)

* ``oracle``: the held-out (K-fold, as ``bench_crossval.py``) medians for each pair of
  frames and each ``alpha`` on a grid, as ratios to Kronecker.
* ``select``: ``alpha`` and the pair chosen inside each training fold, by the smallest
  ``max(rot / rot_kron, trans / trans_kron)`` of the leave-one-out errors (first order for
  the refinement, exact refits for Kronecker), RMS or median over the training poses; and
  the same falling back to Kronecker where no candidate is below 1.

Every candidate is one jitted fit per fold (~2 min in all on 2 cores).
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from jaxcal.geometry._se3 import se3_inverse, se3_log  # noqa: E402
from jaxcal.linear._solution import translation_scale  # noqa: E402
from jaxcal.refinement._loop import (  # noqa: E402
    adjoint,
    loop_errors,
    noise_frame_poses,
    orthonormal_rotations,
)
from jaxcal.refinement._solve import solve_round as _solve_round  # noqa: E402
from jaxcal.refinement._statistics import linearised_statistics  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_crossval import _residuals, fold_masks  # noqa: E402

ALPHAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0)
#: (f, g) indices into NOISE_FRAMES: alpha = 0 is frame f alone, alpha = 1 frame g alone.
PAIRS = ((3, 0), (3, 1), (2, 0), (2, 1))


def _frame_covariances(An, Bn, X, Z, frames, alpha):
    """``(S_t, S_r)``: per-pose covariances of ``log(E_i)`` for unit translation and unit
    rotation variance per coordinate, mixed over the two frames."""
    d_t = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    S_t, S_r = 0.0, 0.0
    for c, f in zip((1.0 - alpha, alpha), frames, strict=True):
        C = adjoint(se3_inverse(noise_frame_poses(An, Bn, X, Z, jax.nn.one_hot(f, 4))))
        S_t = S_t + c * jnp.einsum("nij,j,nkj->nik", C, d_t, C)
        S_r = S_r + c * jnp.einsum("nij,j,nkj->nik", C, 1.0 - d_t, C)
    return S_t, S_r


def _whitening(An, Bn, X, Z, frames, alpha, iterations=20):
    """Per-pose whitening ``chol(Sigma_i)^-1`` with the two scales by maximum likelihood."""
    xi = se3_log(loop_errors(An, Bn, X, Z))
    S_t, S_r = _frame_covariances(An, Bn, X, Z, frames, alpha)
    v = jnp.stack([jnp.mean(xi[:, :3] ** 2), jnp.mean(xi[:, 3:] ** 2)])

    def update(_, v):
        Si = jnp.linalg.inv(v[0] * S_t + v[1] * S_r)
        a = jnp.einsum("nij,nj->ni", Si, xi)

        def ratio(S):
            return jnp.mean(jnp.einsum("ni,nij,nj->n", a, S, a)) / jnp.mean(
                jnp.einsum("nij,nji->n", Si, S)
            )

        return v * jnp.stack([ratio(S_t), ratio(S_r)])

    v = jax.lax.fori_loop(0, iterations, update, v)
    return jnp.linalg.inv(jnp.linalg.cholesky(v[0] * S_t + v[1] * S_r))


def fit_mixture(A, B, X0, Z0, alpha, frames, rounds=4):
    """Refined ``X, Z`` and the first-order leave-one-out rotation (rad) and translation
    (input units) loop errors of each pose."""
    n = A.shape[0]
    s = translation_scale(A, B, jnp.ones(n))
    An = orthonormal_rotations(A.at[:, :3, 3].divide(s))
    Bn = orthonormal_rotations(B.at[:, :3, 3].divide(s))
    X = orthonormal_rotations(X0.at[:3, 3].divide(s))
    Z = orthonormal_rotations(Z0.at[:3, 3].divide(s))
    for _ in range(rounds):
        W = _whitening(An, Bn, X, Z, frames, alpha)
        X, Z, _, _ = _solve_round(An, Bn, X, Z, W, jnp.ones(n), 100)
    W = _whitening(An, Bn, X, Z, frames, alpha)
    *_, loo = linearised_statistics(An, Bn, X, Z, W, jnp.ones(n), True, leave_one_out=True)
    held_out = jnp.linalg.solve(W, loo[..., None])[..., 0]
    rot, trans = (
        jnp.linalg.norm(held_out[:, 3:], axis=-1),
        jnp.linalg.norm(held_out[:, :3], axis=-1),
    )
    return X.at[:3, 3].multiply(s), Z.at[:3, 3].multiply(s), rot, trans * s


@jax.jit
def kronecker_leave_one_out(A, B):
    """Exact leave-one-out loop errors of Kronecker (rotation rad, translation)."""
    n = A.shape[0]
    X, Z = jax.vmap(lambda w: jaxcal.kronecker(A, B, weights=w, check=False))(1.0 - jnp.eye(n))
    res = jaxcal.pose_residuals(
        jnp.broadcast_to(A, (n, *A.shape)), jnp.broadcast_to(B, (n, *B.shape)), X, Z
    )
    i = jnp.arange(n)
    return jnp.radians(res.rotation_deg[i, i]), res.translation[i, i]


def _summaries(rot, trans):
    rot, trans = np.asarray(rot), np.asarray(trans)
    return {
        "rms": (np.sqrt(np.mean(rot**2)), np.sqrt(np.mean(trans**2))),
        "median": (np.median(rot), np.median(trans)),
    }


def run(name, ds, k, sections):
    A, B = np.asarray(ds.A), np.asarray(ds.B)
    n = A.shape[0]
    masks = fold_masks(n, k)
    held_out = masks == 0

    def pooled(Xs, Zs):
        reps = (k, 1, 1, 1)
        rot, tr = _residuals(np.tile(A, reps), np.tile(B, reps), np.stack(Xs), np.stack(Zs))
        return np.median(rot[held_out]), np.median(tr[held_out])

    train = [(jnp.asarray(A[m > 0]), jnp.asarray(B[m > 0])) for m in masks]
    kron = [jaxcal.kronecker(At, Bt) for At, Bt in train]
    r0, t0 = pooled([x for x, _ in kron], [z for _, z in kron])
    print(f"== {name}: {k}-fold, {n} poses; Kronecker held-out medians {r0:.5f} deg, {t0:.4g}")
    fits = {}  # (pair, alpha) -> per fold (X, Z, loo rot, loo trans)
    for pair in PAIRS:
        fn = jax.jit(lambda At, Bt, X0, Z0, a, pair=pair: fit_mixture(At, Bt, X0, Z0, a, pair))
        for a in ALPHAS:
            fits[pair, a] = [fn(At, Bt, *kron[j], a) for j, (At, Bt) in enumerate(train)]
    if "oracle" in sections:
        names = jaxcal.NOISE_FRAMES
        print("held-out medians / Kronecker's (rot / trans), frames (f, g), alpha = weight of g")
        print(f"{'f + g':<22}" + "".join(f"{a:>14.1f}" for a in ALPHAS))
        for pair in PAIRS:
            cells = []
            for a in ALPHAS:
                r, t = pooled([f[0] for f in fits[pair, a]], [f[1] for f in fits[pair, a]])
                cells.append(f"{r / r0:.3f}/{t / t0:.3f}")
            print(
                f"{names[pair[0]] + ' + ' + names[pair[1]]:<22}"
                + "".join(f"{c:>14}" for c in cells)
            )
    if "select" in sections:
        print(
            "chosen in each training fold by min max(rot/rot_kron, trans/trans_kron) of LOO errors"
        )
        print("  (label fg@alpha: f, g index NOISE_FRAMES; the score in brackets)")
        for stat in ("rms", "median"):
            for fall_back in (False, True):
                Xs, Zs, labels = [], [], []
                for j, (At, Bt) in enumerate(train):
                    ref = _summaries(*kronecker_leave_one_out(At, Bt))[stat]
                    scores = {
                        key: max(
                            s / r for s, r in zip(_summaries(*f[j][2:])[stat], ref, strict=True)
                        )
                        for key, f in fits.items()
                    }
                    best = min(scores, key=scores.get)
                    if fall_back and scores[best] >= 1.0:
                        X, Z, label = *kron[j], "kron"
                    else:
                        X, Z, label = *fits[best][j][:2], f"{best[0][0]}{best[0][1]}@{best[1]}"
                    Xs.append(X)
                    Zs.append(Z)
                    labels.append(f"{label}({scores[best]:.3f})")
                r, t = pooled(Xs, Zs)
                rule = f"{stat}{', fall back' if fall_back else ''}"
                print(f"  {rule:<18} {r / r0:.3f} / {t / t0:.3f}   {' '.join(labels)}")
    print()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sections", default="oracle,select")
    args = p.parse_args(argv)
    data = jaxcal.find_datasets_dir()
    if data is None:
        print("no ../shared/datasets folder (set $JAXCAL_DATASETS): nothing to run")
        return
    sections = set(args.sections.split(","))
    t = time.perf_counter()
    run("tabb_ds1", jaxcal.load_tabb_ds1(data), 8, sections)
    run("ali2019_kuka_1", jaxcal.load_ali2019_kuka(data), 5, sections)
    print(f"({time.perf_counter() - t:.0f} s)")


if __name__ == "__main__":
    main()
