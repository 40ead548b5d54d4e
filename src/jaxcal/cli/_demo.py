"""The embedded example: a realistic calibration scene, generated here, and ``jaxcal demo``.

:func:`demo_scene` builds what a real calibration session records, without any file or
network: a camera looking at a chessboard from ``n`` stations spread over a spherical cap,
robot poses ``T_base<-flange`` as a controller reports them and camera poses ``T_cam<-board``
as ``solvePnP`` returns them (board in front of the camera), in millimetres, with the
noise of Li, Wang & Wu (2010) (:data:`jaxcal.PAPER_NOISE`: ``U(-0.5, 0.5)`` deg on each
Z-Y-Z Euler angle, ``U(-1, 1)`` mm on each coordinate) on both lists. Eye-in-hand (camera on
the flange) and eye-to-hand (camera fixed, board on the flange) are both available.

:func:`run_demo` calibrates such a scene with every linear method and with
:func:`jaxcal.calibrate` (Kronecker + Levenberg--Marquardt refinement) and prints each
estimate's error against the truth.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time

import numpy as np

from ..geometry._host import float64, rigid_inverse
from ._messages import fail
from ._parser import EXIT_OK, EXIT_USAGE
from ._solve import calibrate_with_settings

__all__ = ["DemoScene", "demo_scene", "linear_fit", "run", "run_demo", "solution_errors"]


@dataclasses.dataclass(frozen=True)
class DemoScene:
    """A synthetic calibration session (NumPy ``float64``, millimetres).

    ``robot_poses``: ``T_base<-flange_i`` (noisy), ``camera_poses``: ``T_cam<-board_i``
    (noisy); ``X``, ``Z``: the truth in the set-up's convention (see
    :data:`jaxcal.FRAMES`); ``robot_poses_true``, ``camera_poses_true``: the
    poses without noise.
    """

    setup: str
    robot_poses: np.ndarray
    camera_poses: np.ndarray
    X: np.ndarray
    Z: np.ndarray
    robot_poses_true: np.ndarray
    camera_poses_true: np.ndarray
    units: str = "mm"


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def _look_at(centre, target, roll_deg) -> np.ndarray:
    """Rotation whose z axis points from ``centre`` to ``target``, rolled about it."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    return R @ _rot([0, 0, 1], roll_deg)


def _views(rng, n: int, distance=(450.0, 700.0), cone_deg=35.0, jitter=60.0, roll=60.0):
    """``n`` viewpoints on a cap of half-angle ``cone_deg`` around +z: (centres, targets, rolls)."""
    # Spread the viewing directions: uniform on the cap (area-uniform in cos).
    cos_min = np.cos(np.radians(cone_deg))
    cz = rng.uniform(cos_min, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    sz = np.sqrt(1 - cz**2)
    dirs = np.stack([sz * np.cos(phi), sz * np.sin(phi), cz], axis=1)
    d = rng.uniform(*distance, n)
    targets = rng.uniform(-jitter, jitter, (n, 3)) * np.array([1.0, 1.0, 0.2])
    rolls = rng.uniform(-roll, roll, n)
    return dirs * d[:, None], targets, rolls


@functools.cache
def _perturb_fn():
    import jax

    from ..studies._simulate import perturb_poses

    return jax.jit(perturb_poses)


def _noisy(seed: int, T: np.ndarray, noise) -> np.ndarray:
    import jax
    import jax.numpy as jnp

    with float64():
        out = _perturb_fn()(jax.random.key(seed), jnp.asarray(T, jnp.float64), noise)
        return np.asarray(out, dtype=np.float64)


def demo_scene(
    n: int = 20, *, seed: int = 0, setup: str = "eye-in-hand", noise="paper"
) -> DemoScene:
    """A realistic ``n``-station session (see the module docstring), reproducible by ``seed``.

    ``noise``: ``"paper"`` (:data:`jaxcal.PAPER_NOISE` on both lists), ``None`` (exact
    poses) or a :class:`jaxcal.NoiseModel` (applied to both lists).
    """
    from ..calibration._conventions import SETUPS

    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {list(SETUPS)}, got {setup!r}")
    n = int(n)
    if n < 3:
        raise ValueError(f"n must be at least 3 stations, got {n}")
    rng = np.random.default_rng(seed)
    # A chessboard of 9 x 6 squares of 25 mm: its origin is a corner, its centre offset.
    board_centre = np.array([112.5, 75.0, 0.0])
    if setup == "eye-in-hand":
        # Board on the table in front of the robot, its z axis into the table (OpenCV).
        Z = _pose(_rot([0, 0, 1], 20.0) @ _rot([1, 0, 0], 180.0), [620.0, -150.0, 15.0])
        # Camera on the flange: 60 mm out, 45 mm up, looking along the flange's z.
        X = _pose(_rot([0, 0, 1], 90.0) @ _rot([1, 0, 0], 4.0), [60.0, -45.0, 85.0])
        offsets, targets, rolls = _views(rng, n)
        centre_base = Z[:3, :3] @ board_centre + Z[:3, 3]
        cams = []
        for off, tgt, roll in zip(offsets, targets, rolls, strict=True):
            c = centre_base + off  # above the table
            cams.append(_pose(_look_at(c, centre_base + tgt, roll), c))
        base_cam = np.stack(cams)
        robot = base_cam @ rigid_inverse(X)  # T_base<-flange = T_base<-cam T_cam<-flange
        camera = rigid_inverse(base_cam) @ Z  # T_cam<-board = T_cam<-base T_base<-board
    else:
        # Camera fixed on a stand, board held by the flange.
        X = _pose(
            _look_at(np.array([900.0, 400.0, 700.0]), np.array([550.0, 0.0, 350.0]), 10.0),
            [900.0, 400.0, 700.0],
        )
        Z = _pose(_rot([0, 1, 0], 180.0) @ _rot([0, 0, 1], 30.0), [-40.0, 25.0, 30.0])
        offsets, targets, rolls = _views(rng, n)
        cam_board = []
        for off, tgt, roll in zip(offsets, targets, rolls, strict=True):
            # The camera seen from the board: camera at `off` above the board's centre, in a
            # board-centred frame whose z points at the camera; board z points away.
            c = off
            R = _look_at(c, tgt, roll)  # T_boardc<-cam rotation (boardc: z towards camera)
            board_cam = _pose(R, c)
            flip = _pose(_rot([1, 0, 0], 180.0), board_centre)  # T_board<-boardc
            cam_board.append(rigid_inverse(flip @ board_cam))
        camera = np.stack(cam_board)  # T_cam<-board
        # T_base<-flange = T_base<-cam T_cam<-board T_board<-flange
        robot = X @ camera @ rigid_inverse(Z)
    if isinstance(noise, str):
        if noise != "paper":
            raise ValueError(f"noise must be 'paper', None or a NoiseModel, got {noise!r}")
        from ..studies._simulate import PAPER_NOISE

        noise = PAPER_NOISE
    if noise is None:
        robot_noisy, camera_noisy = robot.copy(), camera.copy()
    else:
        robot_noisy = _noisy(2 * seed + 1, robot, noise)
        camera_noisy = _noisy(2 * seed + 2, camera, noise)
    return DemoScene(
        setup=setup,
        robot_poses=robot_noisy,
        camera_poses=camera_noisy,
        X=X,
        Z=Z,
        robot_poses_true=robot,
        camera_poses_true=camera,
    )


def _rotation_error_deg(T, T_true) -> np.ndarray | np.floating:
    dR = np.swapaxes(np.asarray(T)[..., :3, :3], -1, -2) @ np.asarray(T_true)[..., :3, :3]
    c = np.clip((np.trace(dR, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(c))


def solution_errors(X, Z, X_true, Z_true) -> dict[str, np.ndarray | np.floating]:
    """Rotation errors (degrees) and translation errors (length units) of ``X`` and ``Z``."""
    X, Z = np.asarray(X, np.float64), np.asarray(Z, np.float64)
    return {
        "rot_X_deg": _rotation_error_deg(X, X_true),
        "trans_X": np.linalg.norm(X[..., :3, 3] - np.asarray(X_true)[..., :3, 3], axis=-1),
        "rot_Z_deg": _rotation_error_deg(Z, Z_true),
        "trans_Z": np.linalg.norm(Z[..., :3, 3] - np.asarray(Z_true)[..., :3, 3], axis=-1),
    }


@functools.cache
def linear_fit(method: str):
    """``fit(A, B) -> (X, Z, E)``: the linear solver ``method`` (jitted, without input checks)
    and its ``E = sum_i ||A_i X - Z B_i||_F^2``."""
    import jax

    from ..linear import LINEAR_METHODS
    from ..refinement._residuals import total_error

    solver = LINEAR_METHODS[method]

    @jax.jit
    def fit(A, B):
        X, Z = solver(A, B, check=False)
        return X, Z, total_error(A, B, X, Z)

    return fit


def run_demo(n: int = 20, seed: int = 0, *, report: bool = False, out=None) -> dict:
    """Calibrate :func:`demo_scene` with every method, print the error table; return it.

    Returns ``{label: {"rot_X_deg", "trans_X", "rot_Z_deg", "trans_Z", "E"}}``.
    """
    import jax.numpy as jnp

    from ..calibration._conventions import FRAMES, convention_check, pose_pairs
    from ..linear import LINEAR_METHODS

    out = sys.stdout if out is None else out
    scene = demo_scene(n, seed=seed)
    frames = FRAMES[scene.setup]
    print(
        f"jaxcal demo: a simulated eye-in-hand session, {n} stations (seed {seed}), "
        "paper noise (U(+-0.5) deg per Z-Y-Z Euler angle, U(+-1) mm per coordinate) on the "
        "robot and the camera poses.",
        file=out,
    )
    print(
        f"  A_i = {frames['A']} (robot), B_i = {frames['B']} (inverse PnP pose); "
        f"X = {frames['X']}, Z = {frames['Z']}.",
        file=out,
    )
    check = convention_check(scene.robot_poses, scene.camera_poses, units="mm")
    print(
        f"  Convention check: {check.best_row.robot_direction} / "
        f"{check.best_row.camera_direction} closes the loop "
        f"({'as given' if check.ok else 'NOT as given'}, margin {check.margin:.0f}x).",
        file=out,
    )
    A, B = pose_pairs(scene.robot_poses, scene.camera_poses, scene.setup)
    results: dict[str, dict[str, float]] = {}
    timings: dict[str, float] = {}
    cal = None
    with float64():
        Aj, Bj = jnp.asarray(A, jnp.float64), jnp.asarray(B, jnp.float64)
        for method in LINEAR_METHODS:
            t0 = time.perf_counter()
            X, Z, E = linear_fit(method)(Aj, Bj)
            X, Z, E = np.asarray(X), np.asarray(Z), float(E)
            timings[method] = time.perf_counter() - t0
            errs = solution_errors(X, Z, scene.X, scene.Z)
            results[method] = {k: float(v) for k, v in errs.items()} | {"E": E}
        t0 = time.perf_counter()
        cal = calibrate_with_settings("kronecker", True, "squared")(Aj, Bj)
        X, Z = np.asarray(cal.X), np.asarray(cal.Z)
        timings["calibrate"] = time.perf_counter() - t0
        errs = solution_errors(X, Z, scene.X, scene.Z)
        label = "calibrate (kronecker + LM)"
        results[label] = {k: float(v) for k, v in errs.items()} | {"E": float(cal.E)}

    header = (
        f"{'method':<28}{'rot X (deg)':>12}{'trans X (mm)':>14}{'rot Z (deg)':>12}"
        f"{'trans Z (mm)':>14}{'E':>12}{'time (s)':>10}"
    )
    print("", file=out)
    print(header, file=out)
    print("-" * len(header), file=out)
    for label, r in results.items():
        key = "calibrate" if label.startswith("calibrate") else label
        print(
            f"{label:<28}{r['rot_X_deg']:>12.4f}{r['trans_X']:>14.3f}{r['rot_Z_deg']:>12.4f}"
            f"{r['trans_Z']:>14.3f}{r['E']:>12.4g}{timings[key]:>10.2f}",
            file=out,
        )
    print(
        "\nErrors are against the simulated truth; E = sum_i ||A_i X - Z B_i||_F^2 (mm^2 + "
        "unitless rotation part). Times include JIT compilation (or loading it from the "
        "compilation cache) on first use.",
        file=out,
    )
    angle_Z = float(_rotation_error_deg(scene.Z, np.eye(4)))
    if angle_Z > 170.0:
        print(
            f"zhuang: R_Z here is a rotation by {angle_Z:.1f} deg (the board's z axis points "
            "into the table), next to its documented degenerate case (R_Z by 180 deg).",
            file=out,
        )
    if report:
        from ..calibration._report import format_report

        print("", file=out)
        print(
            format_report(
                cal, A=A, B=B, units="mm", setup=scene.setup, convention=check, weighting="auto"
            ),
            file=out,
        )
    return results


def run(args) -> int:
    """Run ``jaxcal demo`` with the parsed ``args``; return the exit code."""
    if args.n < 5:
        return fail("demo", f"--n must be at least 5 stations, got {args.n}", EXIT_USAGE)
    run_demo(args.n, args.seed, report=args.report)
    return EXIT_OK
