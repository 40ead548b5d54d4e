"""Cross-validation on the real data sets in ``../shared/datasets`` (printed tables).

    python benchmarks/bench_crossval.py [--folds 8 5] [--loo]

For each data set and method: fit on all poses but one fold, measure the loop residuals
``A_i X = Z B_i`` (rotation in degrees, translation in the data set's unit) of the held-out
poses, pool them over the folds and print the medians (and the ratio to the linear
initialiser of ``calibrate``, Kronecker). The folds are pose weights: every fold is the
same problem with its test poses weighted 0 (``weights=``), so each method compiles once per
data set and the folds run as one ``lax.map`` (``calibrate`` returns the residuals of
every pose, the held-out ones included). ``--loo``: leave-one-out as well (one fold per
pose). OpenCV's ``calibrateRobotWorldHandEye`` (SHAH, LI) is added when ``cv2`` imports.
Where a data set has a published reference solution (tabb_ds1), each method's fit on all
poses is also compared with it.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402
from jaxcal.io._opencv import opencv_solve  # noqa: E402

LINEAR = ("kronecker", "dual_quaternion", "zhuang", "shah")
REFINED = {
    "calibrate (default)": dict(),
    "calibrate (paper E)": dict(weighting="paper"),
    "calibrate (cauchy)": dict(loss="cauchy"),
    "calibrate (squared)": dict(loss="squared"),
    "calibrate (sensor)": dict(weighting="sensor"),
}
INITIALISER = "kronecker"


def _options(kw, setup):
    """``calibrate``'s keywords of a :data:`REFINED` row, the sensor model given `setup`."""
    return {**kw, "setup": setup} if kw.get("weighting") == "sensor" else kw


def _residuals(A, B, X, Z):
    """Per-pose (rotation deg, translation) of ``A_i X = Z B_i`` by ``jaxcal.pose_residuals``
    (the rotation angle from atan2: an ``arccos`` of the trace reads the data's rounding,
    1e-6 off orthonormal, as ~0.01 deg at these residuals of ~0.3 deg)."""
    res = jaxcal.pose_residuals(jnp.asarray(A), jnp.asarray(B), jnp.asarray(X), jnp.asarray(Z))
    return np.asarray(res.rotation_deg), np.asarray(res.translation)


def fold_masks(n: int, k: int, seed: int = 0) -> np.ndarray:
    """``(k, n)`` training weights: fold ``j``'s test poses 0, the others 1."""
    order = np.random.default_rng(seed).permutation(n)
    masks = np.ones((k, n))
    for j, test in enumerate(np.array_split(order, k)):
        masks[j, test] = 0.0
    return masks


def cross_validate(name, A, B, masks, setup="eye-in-hand"):
    """``{method: (median rot, median trans, seconds)}`` over the held-out poses (`setup`:
    the data set's, for the sensor model)."""
    Aj, Bj, W = jnp.asarray(A), jnp.asarray(B), jnp.asarray(masks)
    held_out = masks == 0
    table = {}

    def pooled(X, Z):  # X, Z: (k, 4, 4) per fold
        k = X.shape[0]
        rot, tr = _residuals(
            np.broadcast_to(A, (k, *A.shape)), np.broadcast_to(B, (k, *B.shape)), X, Z
        )
        return float(np.median(rot[held_out])), float(np.median(tr[held_out]))

    for method in LINEAR:
        solve = jaxcal.LINEAR_METHODS[method]
        t0 = time.perf_counter()
        fn = jax.jit(lambda w, solve=solve: solve(Aj, Bj, weights=w, check=False))
        X, Z = jax.vmap(fn)(W)
        X = jax.block_until_ready(X)
        table[method] = (*pooled(X, Z), time.perf_counter() - t0)
    for label, kw in REFINED.items():
        t0 = time.perf_counter()
        kw = _options(kw, setup)

        def one(w, kw=kw):
            cal = jaxcal.calibrate(Aj, Bj, weights=w, check=False, warn=False, **kw)
            residuals = (cal.rotation_residuals_deg, cal.translation_residuals)
            return cal.X, cal.Z, *residuals, cal.noise_frame

        X, Z, rot, tr, frames = jax.block_until_ready(jax.jit(lambda W: jax.lax.map(one, W))(W))
        chosen = [jaxcal.NOISE_FRAMES[k] if k >= 0 else "-" for k in np.asarray(frames)]
        if "weighting" not in kw:
            counts = {f: chosen.count(f) for f in dict.fromkeys(chosen)}
            print(f"  {name}, {label}: noise frame per fold {counts}")
        medians = pooled(X, Z)
        # calibrate's own residuals of the held-out poses agree with the NumPy ones
        rot, tr = np.asarray(rot)[held_out], np.asarray(tr)[held_out]
        assert np.allclose(medians, (np.median(rot), np.median(tr)), rtol=1e-9)
        table[label] = (*medians, time.perf_counter() - t0)
    try:
        import cv2  # noqa: F401

        # OpenCV in its own convention: ali2019's A are robot poses T_base<-tcp
        invert = name == "ali2019_kuka_1"
        for label, method in [("OpenCV SHAH", "shah"), ("OpenCV LI", "li")]:
            t0 = time.perf_counter()
            fits = [opencv_solve(A[m > 0], B[m > 0], method, invert=invert) for m in masks]
            X, Z = np.stack([f[0] for f in fits]), np.stack([f[1] for f in fits])
            table[label] = (*pooled(X, Z), time.perf_counter() - t0)
    except ImportError:
        print("(cv2 not installed: no OpenCV rows)")
    return table


def reference_distances(ds):
    """``{method: (R_X deg, t_X, R_Z deg, t_Z)}``: each method's fit on all poses against the
    data set's published reference ``X``, ``Z`` (tabb_ds1: Tabb's AA_RPI, which minimises
    the reprojection error of the board's corners, an independent estimate)."""
    A, B = jnp.asarray(ds.A), jnp.asarray(ds.B)
    fits = {m: jaxcal.LINEAR_METHODS[m](A, B) for m in LINEAR}
    for label, kw in REFINED.items():
        cal = jaxcal.calibrate(A, B, warn=False, **_options(kw, ds.setup))
        fits[label] = (cal.X, cal.Z)
    try:
        import cv2  # noqa: F401

        for label, method in [("OpenCV SHAH", "shah"), ("OpenCV LI", "li")]:
            fits[label] = opencv_solve(np.asarray(A), np.asarray(B), method, invert=False)
    except ImportError:
        pass

    def distances(X, Z):  # pose_errors: (sigma_1, sigma_2, R_X, R_Z, t_X, t_Z)
        e = np.asarray(jaxcal.pose_errors(jnp.asarray(X), jnp.asarray(Z), ds.X, ds.Z))
        return tuple(float(e[k]) for k in (2, 4, 3, 5))

    return {m: distances(X, Z) for m, (X, Z) in fits.items()}


def print_distances(name, units, table):
    print(f"== {name}: fit on all poses against the published reference X, Z")
    header = f"{'method':<24}{'R_X (deg)':>11}{'t_X (' + units + ')':>11}"
    header += f"{'R_Z (deg)':>11}{'t_Z (' + units + ')':>11}"
    print(header)
    print("-" * len(header))
    for m, (rx, tx, rz, tz) in table.items():
        print(f"{m:<24}{rx:>11.4f}{tx:>11.4g}{rz:>11.4f}{tz:>11.4g}")
    print()


def print_table(name, units, k, n, table):
    print(f"== {name}: {k}-fold cross-validation ({n} poses), median held-out loop residuals")
    r0, t0, _ = table[INITIALISER]
    header = (
        f"{'method':<24}{'rot (deg)':>11}{'trans (' + units + ')':>12}"
        f"{'rot / kron':>11}{'trans / kron':>13}{'s':>7}"
    )
    print(header)
    print("-" * len(header))
    for m, (r, t, s) in table.items():
        print(f"{m:<24}{r:>11.5f}{t:>12.5g}{r / r0:>11.3f}{t / t0:>13.3f}{s:>7.1f}")
    print()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--folds", type=int, nargs=2, default=(8, 5), help="K for tabb_ds1, ali2019")
    p.add_argument("--loo", action="store_true", help="leave-one-out as well")
    args = p.parse_args(argv)
    data = jaxcal.find_datasets_dir()
    if data is None:
        print("no ../shared/datasets folder (set $JAXCAL_DATASETS): nothing to cross-validate")
        return
    sets = {
        "tabb_ds1": (jaxcal.load_tabb_ds1(data), args.folds[0]),
        "ali2019_kuka_1": (jaxcal.load_ali2019_kuka(data), args.folds[1]),
    }
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64\n")
    for name, (ds, k) in sets.items():
        A, B = np.asarray(ds.A), np.asarray(ds.B)
        n = A.shape[0]
        for kk in (k, n) if args.loo else (k,):
            table = cross_validate(name, A, B, fold_masks(n, kk), ds.setup)
            print_table(name, ds.units, kk, n, table)
        if ds.X is not None:
            print_distances(name, ds.units, reference_distances(ds))


if __name__ == "__main__":
    main()
