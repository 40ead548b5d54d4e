"""Monte Carlo studies (jaxcal.run_study) and the Figure 1 plot (jaxcal.plot_figure1).

Compiles dominate, so the default tier shares one small padded study (two methods, n = 3
and 5 as the first poses of 5, 8 trials in chunks of 4: one program per method) and reuses
its shapes, and compiles the simulation with XLA's fast-compile options (an opt-in of the
caller, ``method_compiler_options``). XLA's default options, the other methods, the
unpadded refinement, the refinement under ``vmap``, a second chunking of the refinement and
the two-device runs are in the slow tier.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax

# Same settings as tests/conftest.py (harmless duplicates if it already sets them).
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.studies import (  # noqa: E402
    STUDY_METHODS,
    STUDY_METRICS,
    StudyResult,
    plot_figure1,
    pose_errors,
    run_study,
    study_problems,
)

KEY = 20240611
N_POSES = (3, 5)
TRIALS = 8
CHUNK = 4
METHODS = ("kronecker", "refined_paper")
#: XLA options that compile the simulation fast (the tests' choice, not the library's).
FAST = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
BASE = dict(
    n_poses=N_POSES,
    trials=TRIALS,
    chunk_size=CHUNK,
    progress=False,
    method_compiler_options={"simulate": FAST},
)
PADDED = dict(BASE, pad_poses=True)
#: XLA's defaults everywhere (slow tier).
#: The slow tier's numbers of poses: with 3 poses the dual-quaternion solver is not yet
#: more accurate than with 5 on 8 trials, with 4 it is less accurate than with 12.
SLOW_N = (4, 12)
DEFAULT = dict(n_poses=SLOW_N, trials=TRIALS, chunk_size=CHUNK, progress=False)
COMPUTED = ("sigma_1", "sigma_2", "rotation_X_deg", "rotation_Z_deg", "translation_X",
            "translation_Z")  # fmt: skip


def _key():
    return jax.random.key(KEY)


@pytest.fixture(scope="module")
def study():
    """Kronecker and the paper-weighted refinement, 3 conditions, n = 3 and 5 (padded),
    8 trials."""
    return run_study(_key(), methods=METHODS, **PADDED)


@pytest.fixture(scope="module")
def full_study():
    """Every method, unpadded, XLA's default options everywhere (slow tier)."""
    return run_study(_key(), **DEFAULT)


def _same(a: StudyResult, b: StudyResult, atol=0.0, rtol=0.0, methods=None, n=None):
    methods = a.methods if methods is None else methods
    for metric in STUDY_METRICS:
        for method in methods:
            for cond in a.conditions:
                for nn in a.n_poses if n is None else n:
                    x, y = a.get(metric, cond, nn, method), b.get(metric, cond, nn, method)
                    np.testing.assert_allclose(
                        x, y, atol=atol, rtol=rtol, err_msg=f"{metric} {method} {cond} n={nn}"
                    )


def _check_fields(result, methods, n_poses=N_POSES):
    assert result.conditions == ("A", "B", "AB")
    assert result.n_poses == n_poses
    assert result.methods == methods
    assert result.shape == (3, len(n_poses), len(methods), TRIALS)
    assert result.complete and result.trials == result.trials_requested == TRIALS
    for metric in STUDY_METRICS:
        values = result[metric]
        assert values.shape == result.shape and values.dtype == np.float64
        assert np.all(np.isfinite(values)) and np.all(values >= 0)
    np.testing.assert_array_equal(result.sigma_sum, result.sigma_1 + result.sigma_2)
    # Frobenius norm of the 4x4 difference >= the translation error (same unit, mm).
    assert np.all(result.sigma_1 >= result.translation_X * (1 - 1e-12))


@pytest.mark.slow
def test_shapes_and_fields(study):
    _check_fields(study, METHODS)
    # "auto": every method vmapped, everywhere
    assert study.info["map_mode"] == {"kronecker": "vmap", "refined_paper": "vmap"}
    assert study.info["shard_mode"] == "single"
    assert study.info["compiler_options"] == {"simulate": FAST}
    assert study.info["compile_threads"] == 1 and study.info["pad_poses"] == 5
    timings = study.info["timings"]
    assert set(timings) == {"compile", "compile_wall", "run", "simulate"}
    assert 0 < timings["compile_wall"] < study.seconds
    rows = study.to_table()
    assert len(rows) == len(STUDY_METRICS) * np.prod(study.shape[:3])
    row = rows[0]
    assert {"condition", "n", "method", "metric", "median", "q25", "q75", "finite"} <= set(row)
    assert row["q25"] <= row["median"] <= row["q75"] and row["finite"] == TRIALS
    text = study.summary("rotation_X_deg")
    assert "noise on AB" in text and "refined_paper" in text
    with pytest.raises(KeyError):
        study["nope"]


def test_deterministic_for_a_fixed_key(study):
    again = run_study(_key(), methods=("kronecker",), **PADDED)
    _same(study, again, methods=("kronecker",))
    other = run_study(jax.random.key(KEY + 1), methods=("kronecker",), **PADDED)
    assert not np.allclose(
        other.get("sigma_1", "AB", 3, "kronecker"), study.get("sigma_1", "AB", 3, "kronecker")
    )


def test_all_methods_solve_the_same_problems(study):
    """The errors recorded are those of each solver on the problems of study_problems."""
    A, B, X, Z = study_problems(
        _key(), 5, trials=CHUNK, conditions=study.conditions, compiler_options=FAST
    )
    assert A.shape == (3, CHUNK, 5, 4, 4) and X.shape == (3, CHUNK, 4, 4)
    # Trial i is simulate_problem(fold_in(key, i), n): "AB" noisy on both sides, "A" with
    # the exact B, "B" with the exact A (jit vs eager: equal up to round-off).
    i = CHUNK - 1
    simulate = jax.jit(jaxcal.simulate_problem, static_argnums=1, compiler_options=FAST)
    p = simulate(jax.random.fold_in(_key(), i), 5)  # PAPER_NOISE: condition "AB"
    close = dict(rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(A[2, i], p.A, **close)
    np.testing.assert_allclose(B[2, i], p.B, **close)
    np.testing.assert_allclose(B[0, i], p.B_true, **close)
    np.testing.assert_allclose(A[1, i], p.A_true, **close)
    np.testing.assert_allclose(X[1, i], p.X, **close)
    np.testing.assert_allclose(Z[0, i], p.Z, **close)
    # Common random numbers: truth shared by the conditions, A's noise by "A" and "AB".
    np.testing.assert_array_equal(X[0], X[2])
    np.testing.assert_array_equal(A[0], A[2])
    np.testing.assert_array_equal(B[1], B[2])
    # One problem solved on its own: the error the study recorded for it (n = 5 of 5).
    Xe, Ze = jaxcal.kronecker(A[0, i], B[0, i], check=False)
    errors = np.asarray(pose_errors(Xe, Ze, X[0, i], Z[0, i]))
    m = study.methods.index("kronecker")
    for col, metric in enumerate(COMPUTED):
        np.testing.assert_allclose(errors[col], study[metric][0, 1, m, i], rtol=1e-9, atol=1e-9)


def test_padded_study_equals_the_unpadded_one(study):
    """``pad_poses``: every n solved as the first n poses of max(n_poses), the rest weighted
    0, one program per method: the same problems and the same errors."""
    unpadded = run_study(_key(), methods=("kronecker",), **BASE)
    assert unpadded.info["pad_poses"] is None
    _same(study, unpadded, atol=1e-9, rtol=1e-9, methods=("kronecker",))


@pytest.mark.slow
def test_padded_refined_study_equals_the_unpadded_one(full_study):
    padded = run_study(_key(), pad_poses=True, **DEFAULT)
    assert padded.info["pad_poses"] == max(SLOW_N)
    linear = [m for m in STUDY_METHODS if not m.startswith("refined")]
    _same(full_study, padded, atol=1e-9, rtol=1e-9, methods=linear)
    _same(full_study, padded, atol=1e-7, rtol=1e-6, methods=("refined", "refined_paper"))


def _check_exact(exact, n):
    for method in exact.methods:
        for metric in ("sigma_1", "sigma_2", "rotation_X_deg", "rotation_Z_deg"):
            worst = exact[metric][:, exact.n_poses.index(n), exact.methods.index(method)].max()
            assert worst < 1e-6, (method, metric, worst)


def test_errors_vanish_without_noise(study):
    exact = run_study(_key(), methods=METHODS, noise=jaxcal.NO_NOISE, **dict(PADDED, trials=CHUNK))
    _check_exact(exact, 5)


def test_errors_decrease_with_n(study):
    """Pooled over conditions and trials, every method is more accurate with more poses."""
    for metric in ("sigma_sum", "rotation_X_deg", "rotation_Z_deg"):
        values = study[metric]  # (C, N, M, T)
        pooled = np.median(np.moveaxis(values, 1, 0).reshape(len(N_POSES), len(METHODS), -1), -1)
        assert np.all(pooled[1] < pooled[0]), (metric, pooled)


def _check_chunking(study, methods, tol, kw):
    """8 trials in one chunk against two chunks of 4; the first 4 of a 4-trial study are
    the same (a study with fewer trials is a prefix of one with more).

    Equal to round-off, not bit for bit: XLA rounds the batched Kronecker solve's reductions
    differently per batch shape, and the refinement starts from it.
    """
    whole = run_study(_key(), methods=methods, **dict(kw, chunk_size=TRIALS))
    assert whole.info["chunk_size"] == TRIALS and study.info["chunk_size"] == CHUNK
    for method in methods:
        _same(whole, study, atol=tol[method], rtol=tol[method], methods=(method,))
    prefix = run_study(_key(), methods=methods, **dict(kw, trials=CHUNK))
    n = study.n_poses[0]
    for metric in STUDY_METRICS:
        for method in methods:
            np.testing.assert_array_equal(
                prefix.get(metric, "AB", n, method), study.get(metric, "AB", n, method)[:CHUNK]
            )


def test_chunking_does_not_change_results(study):
    _check_chunking(study, ("kronecker",), {"kronecker": 1e-10}, PADDED)


@pytest.mark.slow
def test_chunking_does_not_change_refined_results(full_study):
    _check_chunking(full_study, ("refined",), {"refined": 1e-9}, DEFAULT)


def test_map_and_vmap_agree_linear(study):
    mapped = run_study(_key(), methods=("kronecker",), map_mode={"kronecker": "map"}, **PADDED)
    assert mapped.info["map_mode"] == {"kronecker": "map"}
    # The same program batched differently: XLA fuses (and rounds) the reductions of the
    # Kronecker solve differently for a batch and for one problem.
    _same(mapped, study, atol=1e-10, rtol=1e-10, methods=("kronecker",))


@pytest.mark.slow
def test_map_and_vmap_agree_refined(full_study):
    methods = ("refined", "refined_paper")
    mapped = run_study(_key(), methods=methods, map_mode="map", **DEFAULT)
    assert mapped.info["map_mode"] == {"refined": "map", "refined_paper": "map"}
    grouped = run_study(_key(), methods=("refined",), map_mode="map", map_batch_size=4, **DEFAULT)
    # The LM under vmap stops where the batch's slowest problem allows: equal to the
    # solver's tolerance (sigma in mm, rotations in degrees).
    _same(mapped, full_study, atol=1e-5, rtol=1e-6, methods=methods)
    _same(grouped, full_study, atol=1e-5, rtol=1e-6, methods=("refined",))


_LOOP_KERNELS = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import jaxcal
added = jaxcal.enable_loop_kernels()
assert added, "XLA_FLAGS already set both options"
study = jaxcal.run_study(
    jax.random.key(int(sys.argv[1])), methods=("refined",), map_mode={"refined": "map"},
    n_poses=tuple(int(n) for n in sys.argv[2].split(",")), trials=int(sys.argv[3]),
    chunk_size=int(sys.argv[4]), progress=False,
)
study.save(sys.argv[5])
"""


@pytest.mark.slow
def test_loop_kernels_solve_the_same_problems(full_study, tmp_path):
    """A fresh process that opts in to one-kernel loops (``enable_loop_kernels``) and solves
    the refinement one problem at a time gets the vmapped study's results (at the slow tier's
    largest n), to the solver's tolerance (as ``test_map_and_vmap_agree_refined``)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    path = tmp_path / "study.npz"
    n = SLOW_N[-1]  # one n: the one-kernel program compiles for long
    args = [str(KEY), str(n), str(TRIALS), str(CHUNK), str(path)]
    proc = subprocess.run(
        [sys.executable, "-c", _LOOP_KERNELS, *args],
        capture_output=True, text=True, timeout=900, env=env, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    fused = StudyResult.load(path)
    assert fused.info["map_mode"] == {"refined": "map"}
    _same(fused, full_study, atol=1e-5, rtol=1e-6, methods=("refined",), n=(n,))


def test_compile_options_are_opt_ins(study):
    """Caller-chosen XLA options and compile threads: the same study to round-off; the
    per-program options are added to (and win over) the study-wide ones."""
    opted = run_study(
        _key(),
        methods=("kronecker",),
        compiler_options={
            "xla_cpu_use_fusion_emitters": False,
            "xla_backend_optimization_level": 2,
        },
        compile_threads=2,
        **PADDED,
    )
    options = opted.info["compiler_options"]
    assert opted.info["compile_threads"] == 2
    assert options["kronecker"] == {
        "xla_cpu_use_fusion_emitters": False,
        "xla_backend_optimization_level": 2,
    }
    assert options["simulate"] == FAST
    assert set(opted.info["timings"]["compile"]) == {"n=3/kronecker"}  # padded: one program
    _same(opted, study, atol=1e-9, rtol=1e-9, methods=("kronecker",))


def test_interrupt_keeps_finished_chunks(study):
    calls = []

    def stop_after_first_chunk(partial):
        calls.append(partial.trials)
        raise KeyboardInterrupt

    with pytest.warns(RuntimeWarning, match="interrupted"):
        partial = run_study(_key(), methods=METHODS, callback=stop_after_first_chunk, **PADDED)
    assert calls == [CHUNK]
    assert not partial.complete and partial.trials == CHUNK and partial.trials_requested == TRIALS
    for metric in STUDY_METRICS:
        for method in METHODS:
            np.testing.assert_array_equal(
                partial.get(metric, "B", 3, method), study.get(metric, "B", 3, method)[:CHUNK]
            )
    assert "INTERRUPTED" in partial.summary()


def test_interrupt_during_a_chunk(study, monkeypatch):
    """Ctrl-C in the middle of the second chunk: the first chunk is kept, the rest dropped."""
    from jaxcal.studies import _executor

    real_run = _executor.Executor.run
    count = {"calls": 0}

    def run(self, *args, **kwargs):
        count["calls"] += 1
        if count["calls"] == 1 + len(N_POSES) * len(METHODS):  # chunk 2, first run
            raise KeyboardInterrupt
        return real_run(self, *args, **kwargs)

    monkeypatch.setattr(_executor.Executor, "run", run)
    with pytest.warns(RuntimeWarning, match="4 of 8"):
        partial = run_study(_key(), methods=METHODS, **PADDED)
    assert partial.trials == CHUNK and not partial.complete
    assert np.all(np.isfinite(partial.sigma_1))


def test_checkpoint_save_and_load(study, tmp_path):
    path = study.save(tmp_path / "study.npz")
    back = StudyResult.load(path)
    assert back.conditions == study.conditions and back.n_poses == study.n_poses
    assert back.methods == study.methods and back.complete
    _same(back, study)
    assert back.info["map_mode"] == study.info["map_mode"]
    csv = study.save(tmp_path / "study.csv")
    lines = csv.read_text().splitlines()
    assert lines[0].split(",")[:4] == ["condition", "n", "method", "trial"]
    assert len(lines) == 1 + int(np.prod(study.shape))
    table = study.save(tmp_path / "table.csv", table=True).read_text().splitlines()
    assert len(table) == 1 + len(study.to_table())
    with pytest.raises(ValueError, match="npz or .csv"):
        study.save(tmp_path / "study.txt")
    # checkpoint= writes after every chunk
    ckpt = tmp_path / "ckpt.npz"
    run_study(_key(), methods=("kronecker",), checkpoint=ckpt, **PADDED)
    assert StudyResult.load(ckpt).trials == TRIALS


def test_argument_validation():
    with pytest.raises(ValueError, match="methods"):
        run_study(_key(), methods=("svd",), progress=False)
    with pytest.raises(ValueError, match="conditions"):
        run_study(_key(), conditions=("C",), progress=False)
    with pytest.raises(ValueError, match=">= 3"):
        run_study(_key(), n_poses=(2,), progress=False)
    one = dict(n_poses=(3,), trials=1, methods=("kronecker",), progress=False)
    with pytest.raises(ValueError, match="map_mode"):
        run_study(_key(), map_mode="pmap", **one)
    with pytest.raises(ValueError, match="map_mode must be"):
        run_study(_key(), map_mode={"kronecker": "pmap"}, **one)
    with pytest.raises(ValueError, match=r"map_mode names methods .*\['svd'\]"):
        run_study(_key(), map_mode={"svd": "map"}, **one)
    with pytest.raises(ValueError, match="shard_mode"):
        run_study(_key(), shard_mode="auto", **one)
    with pytest.raises(ValueError, match="compile_threads"):
        run_study(_key(), compile_threads=0, **one)
    with pytest.raises(ValueError, match="unknown program 'lm'"):
        run_study(_key(), method_compiler_options={"lm": {}}, **one)
    with pytest.raises(TypeError, match="simulation keyword"):
        run_study(_key(), rotation_sprad=10.0, **one)


def test_plot_figure1(study):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plot_figure1(study)
    assert isinstance(fig, matplotlib.figure.Figure)
    assert len(fig.axes) == 3
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and len(ax.get_lines()) == len(study.methods)
    np.testing.assert_allclose(ax.get_lines()[0].get_xdata(), N_POSES)
    plt.close(fig)
    fig2, axes = plt.subplots(1, 2)
    out = plot_figure1(
        study,
        "rotation_Z_deg",
        conditions=("A", "B"),
        ax=axes,
        methods=("kronecker", "refined_paper"),
        bands=None,
        logy=False,
    )
    assert out is fig2 and axes[1].get_yscale() == "linear"
    plt.close(fig2)
    with pytest.raises(ValueError, match="one Axes per condition"):
        plot_figure1(study, ax=axes)


def test_plot_without_matplotlib(study, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match=r"pip install jaxcal\[plot\]"):
        plot_figure1(study)


# ----------------------------------------------------------------------------- slow tier


@pytest.mark.slow
def test_every_method(full_study):
    _check_fields(full_study, STUDY_METHODS, SLOW_N)
    assert full_study.info["map_mode"] == {m: "vmap" for m in STUDY_METHODS}
    for metric in ("sigma_sum", "rotation_X_deg", "rotation_Z_deg"):
        values = full_study[metric]
        pooled = np.median(
            np.moveaxis(values, 1, 0).reshape(len(SLOW_N), len(STUDY_METHODS), -1), -1
        )
        assert np.all(pooled[1] < pooled[0]), (metric, pooled)


@pytest.mark.slow
def test_every_method_exact_without_noise():
    kw = dict(DEFAULT, n_poses=(4,), trials=CHUNK)
    _check_exact(run_study(_key(), noise=jaxcal.NO_NOISE, **kw), 4)


#: Seconds the multi-device subprocess may take (then it is killed: a hang fails the test).
SHARDED_TIMEOUT = 900

_SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    import numpy as np
    from jaxcal import run_study
    assert len(jax.devices()) == 2, jax.devices()
    # One chunk of {trials} trials: 3 x {trials} problems, {trials} x 3 / 2 per device, the
    # same shape as the one-device study of {half} trials (its program is reused).
    kw = dict(n_poses=(3,), progress=False, methods=("kronecker", "refined"),
              compile_threads=2, map_mode="map")
    key = jax.random.key({key})
    single = run_study(key, devices=jax.devices()[:1], trials={half}, **kw)
    dispatch = run_study(key, trials={trials}, **kw)
    spmd = run_study(key, shard_mode="spmd", trials={half},
                     **dict(kw, methods=("kronecker",), map_mode="vmap"))
    # Large vmapped batches of LAPACK-using solvers on both devices at once.
    big = run_study(jax.random.key(1), methods=("kronecker", "dual_quaternion"),
                    n_poses=(3, 30), trials=1000, pad_poses=True, progress=False,
                    compile_threads=2)
    assert np.all(np.isfinite(big.sigma_sum)), "non-finite errors in the large study"
    for name, r in [("single", single), ("dispatch", dispatch), ("spmd", spmd)]:
        r.save(sys.argv[1] + f"/{{name}}.npz")
    print(json.dumps([single.info["shard_mode"], dispatch.info["shard_mode"],
                      dispatch.info["devices"], spmd.info["shard_mode"]]))
    """
)


@pytest.mark.slow
def test_sharded_two_cpu_devices_subprocess(tmp_path):
    """MULTI-DEVICE (subprocess, 2 CPU devices, hard timeout: a hang fails the test).

    Per-device dispatch (one program compiled per device) reproduces the one-device study
    with ``map_mode="map"``: the refinement bit for bit, the Kronecker solve to round-off; it
    finishes a large vmapped study (3000 problems per n) of two LAPACK-using solvers on both
    devices at once; SPMD sharding over a Mesh agrees with one device on a linear solver.
    """
    script = _SHARDED_SCRIPT.format(trials=TRIALS, half=TRIALS // 2, key=KEY)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    try:
        proc = subprocess.run(
            [sys.executable, "-c", script, str(tmp_path)],
            env=env,
            capture_output=True,
            text=True,
            timeout=SHARDED_TIMEOUT,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"sharded study did not finish in {SHARDED_TIMEOUT} s (hang?)")
    assert proc.returncode == 0, proc.stderr[-4000:]
    modes = json.loads(proc.stdout.strip().splitlines()[-1])
    assert modes[0] == "single" and modes[1] == "dispatch" and len(modes[2]) == 2
    assert modes[3] == "spmd"
    single, dispatch, spmd = (StudyResult.load(tmp_path / f"{m}.npz") for m in
                              ("single", "dispatch", "spmd"))  # fmt: skip
    half = TRIALS // 2
    for metric in STUDY_METRICS:
        for cond in single.conditions:
            ref = {m: single.get(metric, cond, 3, m) for m in ("kronecker", "refined")}
            got = dispatch.get(metric, cond, 3, "refined")[:half]
            np.testing.assert_array_equal(got, ref["refined"])  # lax.map: bit for bit
            got = dispatch.get(metric, cond, 3, "kronecker")[:half]
            np.testing.assert_allclose(got, ref["kronecker"], rtol=1e-10, atol=1e-10)
            got = spmd.get(metric, cond, 3, "kronecker")
            np.testing.assert_allclose(got, ref["kronecker"], rtol=1e-10, atol=1e-10)
