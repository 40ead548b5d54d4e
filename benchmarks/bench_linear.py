"""Linear solvers: throughput against OpenCV, and accuracy on Tabb's DS1 (printed tables).

    python benchmarks/bench_linear.py [--batches 1 100 10000] [--n 10 20 50] [--quick]

Throughput: each jaxcal solver jitted and vmapped over a batch of noisy problems
(float64), against OpenCV's ``calibrateRobotWorldHandEye`` (SHAH and LI) called in a Python
loop on the same problems, per problem, in one run on the same CPU. Accuracy: each method on
Tabb's DS1 (``../shared/datasets``), distance to Tabb's published solution and mean loop
residuals.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcal  # noqa: E402


def _time(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return best


def throughput(batches, ns):
    try:
        import cv2
    except ImportError:  # pragma: no cover
        cv2 = None
    print("\nThroughput, microseconds per problem (float64, CPU; best of 3)")
    header = f"{'n':>4} {'batch':>6} " + " ".join(f"{m:>16}" for m in jaxcal.LINEAR_METHODS)
    header += f" {'OpenCV LI':>10} {'OpenCV SHAH':>12} {'LI/kron':>8} {'SHAH/shah':>10}"
    print(header)
    for n in ns:
        for batch in batches:
            prob = jaxcal.simulate_batch(jax.random.key(n * 7 + batch), batch, n)
            A, B = prob.A, prob.B
            row = {}
            for name, solver in jaxcal.LINEAR_METHODS.items():
                f = jax.jit(lambda a, b, s=solver: tuple(s(a, b, check=False)))
                jax.block_until_ready(f(A, B))
                row[name] = _time(lambda f=f, A=A, B=B: f(A, B)) / batch * 1e6
            cv_times = {}
            if cv2 is not None:
                An, Bn = np.asarray(A), np.asarray(B)
                m = min(batch, 200)
                for label, method in (
                    ("LI", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI),
                    ("SHAH", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH),
                ):
                    args = [
                        (
                            list(An[k, :, :3, :3]),
                            list(An[k, :, :3, 3:]),
                            list(Bn[k, :, :3, :3]),
                            list(Bn[k, :, :3, 3:]),
                        )
                        for k in range(m)
                    ]
                    t = time.perf_counter()
                    for a in args:
                        cv2.calibrateRobotWorldHandEye(*a, method=method)
                    cv_times[label] = (time.perf_counter() - t) / m * 1e6
            li, sh = cv_times.get("LI", np.nan), cv_times.get("SHAH", np.nan)
            print(
                f"{n:>4} {batch:>6} "
                + " ".join(f"{row[m]:>16.2f}" for m in jaxcal.LINEAR_METHODS)
                + f" {li:>10.1f} {sh:>12.1f} {li / row['kronecker']:>8.1f}"
                f" {sh / row['shah']:>10.1f}"
            )


def tabb():
    root = jaxcal.find_datasets_dir()
    if root is None:
        print("\nTabb DS1: ../shared/datasets not found, skipped")
        return
    ds = jaxcal.load_tabb_ds1(root)
    A, B = jnp.asarray(ds.A), jnp.asarray(ds.B)
    print("\nTabb DS1 (88 poses, mm): distance to Tabb's AA_RPI solution and mean loop residuals")
    print(
        f"{'method':>16} {'dR_X deg':>9} {'dt_X mm':>8} {'dR_Z deg':>9} {'dt_Z mm':>8}"
        f" {'rot deg':>8} {'trans mm':>9}"
    )

    def dist(T, ref):
        d = np.asarray(jaxcal.se3_inverse(jnp.asarray(ref)) @ T)
        return float(np.degrees(jaxcal.rotation_angle(jnp.asarray(d[:3, :3])))), float(
            np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(ref)[:3, 3])
        )

    sols = {m: tuple(f(A, B)) for m, f in jaxcal.LINEAR_METHODS.items()}
    cal = jaxcal.calibrate(A, B)
    sols["calibrate"] = (cal.X, cal.Z)
    sols["Tabb AA_RPI"] = (jnp.asarray(ds.X), jnp.asarray(ds.Z))
    for m, (X, Z) in sols.items():
        rx, tx = dist(X, ds.X)
        rz, tz = dist(Z, ds.Z)
        res = jaxcal.pose_residuals(A, B, X, Z)
        print(
            f"{m:>16} {rx:>9.3f} {tx:>8.2f} {rz:>9.3f} {tz:>8.2f}"
            f" {float(jnp.mean(res.rotation_deg)):>8.3f} {float(jnp.mean(res.translation)):>9.2f}"
        )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 100, 10000])
    p.add_argument("--n", type=int, nargs="+", default=[10, 20, 50])
    p.add_argument("--quick", action="store_true", help="n=20, batches 1 and 1000 only")
    a = p.parse_args()
    if a.quick:
        a.batches, a.n = [1, 1000], [20]
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}")
    throughput(a.batches, a.n)
    tabb()


if __name__ == "__main__":
    main()
