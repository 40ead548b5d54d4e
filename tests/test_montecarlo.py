"""Monte Carlo studies (jaxcal.studies._montecarlo) and the Figure 1 plot (jaxcal.studies._plot).

Compile time dominates here (the refinement's program takes ~20 s to compile on a small
CPU), so the tests share one small study and reuse its shapes: every refined run at
``n = 4`` pads to the same 16 problems (3 conditions x 4 or 5 trials, padded to a multiple
of the lax.map group of 8), so it reuses one executable.
"""

import json
import os
import subprocess
import sys
import textwrap
import time

import jax

# Same settings as tests/conftest.py (harmless duplicates if it already sets them).
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.studies import _montecarlo as mc  # noqa: E402
from jaxcal.studies._montecarlo import STUDY_METHODS, STUDY_METRICS, StudyResult, run_study  # noqa: E402

KEY = 20240611
N_POSES = (4, 12)
TRIALS = 8
CHUNK = 4
BASE = dict(n_poses=N_POSES, trials=TRIALS, chunk_size=CHUNK, progress=False)


def _key():
    return jax.random.key(KEY)


@pytest.fixture(scope="module")
def sharded_run(request, tmp_path_factory):
    """The multi-device subprocess, started before the rest of the module compiles.

    XLA compiles one program on one core, so the subprocess's compiles overlap with those
    of this process. ``None`` when the sharded test is not selected (or is switched off).
    """
    selected = any("sharded" in item.name for item in request.session.items)
    if not selected or os.environ.get("JAXCAL_SKIP_MULTIDEVICE"):
        yield None
        return
    out = tmp_path_factory.mktemp("sharded")
    noopt = bool(jax.config.values.get("jax_disable_most_optimizations", False))
    script = _SHARDED_SCRIPT.format(noopt=noopt, trials=TRIALS, chunk=CHUNK, key=KEY)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    started = time.monotonic()
    yield proc, out, started
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def study(sharded_run):
    """All methods, 3 conditions, n = 4 and 12, 8 trials in 2 chunks of 4."""
    return run_study(_key(), **BASE)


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


def test_shapes_and_fields(study):
    assert study.conditions == ("A", "B", "AB")
    assert study.n_poses == N_POSES
    assert study.methods == STUDY_METHODS
    assert study.shape == (3, len(N_POSES), len(STUDY_METHODS), TRIALS)
    assert study.complete and study.trials == study.trials_requested == TRIALS
    for metric in STUDY_METRICS:
        values = study[metric]
        assert values.shape == study.shape and values.dtype == np.float64
        assert np.all(np.isfinite(values)) and np.all(values >= 0)
    np.testing.assert_array_equal(study.sigma_sum, study.sigma_1 + study.sigma_2)
    # Frobenius norm of the 4x4 difference >= the translation error (same unit, mm).
    assert np.all(study.sigma_1 >= study.translation_X * (1 - 1e-12))
    assert study.info["map_mode"] == {
        **{m: "vmap" for m in STUDY_METHODS},
        # the refinements: lax.map on CPU (faster)
        **{m: "map" for m in ("refined", "refined_paper") if jax.default_backend() == "cpu"},
    }
    assert study.info["shard_mode"] == "single"
    timings = study.info["timings"]
    assert set(timings) == {"compile", "compile_wall", "run", "simulate", "copied_executables"}
    assert 0 < timings["compile_wall"] < study.seconds
    assert study.info["timings"]["copied_executables"] == 0  # one device: nothing to copy
    rows = study.to_table()
    assert len(rows) == len(STUDY_METRICS) * np.prod(study.shape[:3])
    row = rows[0]
    assert {"condition", "n", "method", "metric", "median", "q25", "q75", "finite"} <= set(row)
    assert row["q25"] <= row["median"] <= row["q75"] and row["finite"] == TRIALS
    text = study.summary("rotation_X_deg")
    assert "noise on AB" in text and "refined" in text
    with pytest.raises(KeyError):
        study["nope"]


def test_deterministic_for_a_fixed_key(study):
    again = run_study(_key(), methods=("zhuang", "refined"), **BASE)
    _same(study, again, methods=("zhuang", "refined"))
    other = run_study(
        jax.random.key(KEY + 1),
        n_poses=(4,),
        trials=TRIALS,
        chunk_size=CHUNK,
        methods=("zhuang",),
        progress=False,
    )
    assert not np.allclose(
        other.get("sigma_1", "AB", 4, "zhuang"), study.get("sigma_1", "AB", 4, "zhuang")
    )


def test_all_methods_solve_the_same_problems(study):
    """The errors recorded are those of each solver on the problems of study_problems."""
    A, B, X, Z = mc.study_problems(_key(), 4, trials=CHUNK, conditions=study.conditions)
    assert A.shape == (3, CHUNK, 4, 4, 4) and X.shape == (3, CHUNK, 4, 4)
    # Trial i is simulate_problem(fold_in(key, i), n): "AB" noisy on both sides, "A" with
    # the exact B, "B" with the exact A (jit vs eager: equal up to round-off).
    i = CHUNK - 1
    p = jaxcal.simulate_problem(jax.random.fold_in(_key(), i), 4, condition="AB")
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
    Xe, Ze = jaxcal.kronecker(A, B, check=False)
    errors = np.asarray(mc.pose_errors(Xe, Ze, X, Z))
    m = study.methods.index("kronecker")
    for col, metric in enumerate(mc._COMPUTED):
        np.testing.assert_allclose(
            errors[..., col], study[metric][:, 0, m, :CHUNK], rtol=1e-9, atol=1e-9
        )


def test_padded_study_equals_the_unpadded_one(study):
    """``pad_poses``: every n solved as the first n poses of max(n_poses), the rest weighted
    0, one program per method: the same problems and the same errors."""
    padded = run_study(_key(), pad_poses=True, **BASE)
    assert padded.info["pad_poses"] == max(N_POSES)
    linear = [m for m in STUDY_METHODS if m not in mc.STUDY_REFINED_METHODS]
    _same(study, padded, atol=1e-9, rtol=1e-9, methods=linear)
    _same(study, padded, atol=1e-7, rtol=1e-6, methods=list(mc.STUDY_REFINED_METHODS))


def test_errors_vanish_without_noise():
    exact = run_study(_key(), n_poses=(4,), trials=CHUNK, noise=jaxcal.NO_NOISE, progress=False)
    for method in exact.methods:
        for metric in ("sigma_1", "sigma_2", "rotation_X_deg", "rotation_Z_deg"):
            worst = exact[metric][:, :, exact.methods.index(method)].max()
            assert worst < 1e-6, (method, metric, worst)


def test_errors_decrease_with_n(study):
    """Pooled over conditions and trials, every method is more accurate with 12 poses."""
    for metric in ("sigma_sum", "rotation_X_deg", "rotation_Z_deg"):
        values = study[metric]  # (C, N, M, T)
        pooled = np.median(
            np.moveaxis(values, 1, 0).reshape(len(N_POSES), len(STUDY_METHODS), -1), -1
        )
        assert np.all(pooled[1] < pooled[0]), (metric, pooled)


def test_chunking_does_not_change_results(study):
    """10 trials in 2 chunks of 5 vs 3 chunks of 4 (and the 8-trial study is their prefix).

    Equal to round-off, not bit for bit: XLA rounds the batched Kronecker solve's reductions
    differently per batch shape (measured 3.7e-12 relative at n = 4 once its translations'
    6 x 6 system was inverted in closed form), and the refinement starts from it.
    """
    methods = ("kronecker", "refined")
    kw = dict(n_poses=(4,), trials=10, methods=methods, progress=False)
    fives = run_study(_key(), chunk_size=5, **kw)
    fours = run_study(_key(), chunk_size=4, **kw)
    assert fives.info["chunk_size"] == 5 and fours.info["chunk_size"] == 4
    tol = {"kronecker": 1e-10, "refined": 1e-9}
    for method in methods:
        _same(fives, fours, atol=tol[method], rtol=tol[method], methods=(method,))
    for metric in STUDY_METRICS:
        for method in methods:
            np.testing.assert_allclose(
                fives.get(metric, "AB", 4, method)[:TRIALS],
                study.get(metric, "AB", 4, method),
                atol=tol[method],
                rtol=tol[method],
            )


def test_map_and_vmap_agree(study):
    methods = ("kronecker", "refined")
    vmapped = run_study(
        _key(),
        n_poses=(4,),
        trials=TRIALS,
        chunk_size=CHUNK,
        methods=methods,
        map_mode="vmap",
        progress=False,
    )
    assert vmapped.info["map_mode"] == {"kronecker": "vmap", "refined": "vmap"}
    mapped = run_study(
        _key(),
        n_poses=(4,),
        trials=TRIALS,
        chunk_size=CHUNK,
        methods=("kronecker",),
        map_mode="map",
        progress=False,
    )
    # The same program batched differently: XLA fuses (and rounds) the reductions of the
    # Kronecker solve differently for a batch and for one problem (measured 4.2e-12 mm, 2e-12
    # relative, at n = 4).
    _same(mapped, study, atol=1e-10, rtol=1e-10, methods=("kronecker",), n=(4,))
    _same(vmapped, study, atol=1e-10, rtol=1e-10, methods=("kronecker",), n=(4,))
    # The LM under vmap stops where the batch's slowest problem allows: equal to the
    # solver's tolerance (sigma in mm, rotations in degrees).
    _same(vmapped, study, atol=1e-5, rtol=1e-6, methods=("refined",), n=(4,))


def test_interrupt_keeps_finished_chunks(study):
    calls = []

    def stop_after_first_chunk(partial):
        calls.append(partial.trials)
        raise KeyboardInterrupt

    kw = dict(
        n_poses=(4,),
        trials=TRIALS,
        chunk_size=CHUNK,
        methods=("kronecker", "refined"),
        progress=False,
    )
    with pytest.warns(RuntimeWarning, match="interrupted"):
        partial = run_study(_key(), callback=stop_after_first_chunk, **kw)
    assert calls == [CHUNK]
    assert not partial.complete and partial.trials == CHUNK and partial.trials_requested == TRIALS
    for metric in STUDY_METRICS:
        for method in ("kronecker", "refined"):
            np.testing.assert_array_equal(
                partial.get(metric, "B", 4, method), study.get(metric, "B", 4, method)[:CHUNK]
            )
    assert "INTERRUPTED" in partial.summary()


def test_interrupt_during_a_chunk(monkeypatch):
    """Ctrl-C in the middle of the second chunk: the first chunk is kept, the rest dropped."""
    real_run = mc._Executor.run
    count = {"calls": 0}

    def run(self, *args, **kwargs):
        count["calls"] += 1
        if count["calls"] == 3:  # chunk 2, first method
            raise KeyboardInterrupt
        return real_run(self, *args, **kwargs)

    monkeypatch.setattr(mc._Executor, "run", run)
    with pytest.warns(RuntimeWarning, match="4 of 8"):
        partial = run_study(
            _key(),
            n_poses=(4,),
            trials=TRIALS,
            chunk_size=CHUNK,
            methods=("kronecker", "shah"),
            progress=False,
        )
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
    run_study(
        _key(),
        n_poses=(4,),
        trials=TRIALS,
        chunk_size=CHUNK,
        methods=("kronecker",),
        progress=False,
        checkpoint=ckpt,
    )
    assert StudyResult.load(ckpt).trials == TRIALS


def test_argument_validation():
    with pytest.raises(ValueError, match="methods"):
        run_study(_key(), methods=("svd",), progress=False)
    with pytest.raises(ValueError, match="conditions"):
        run_study(_key(), conditions=("C",), progress=False)
    with pytest.raises(ValueError, match=">= 3"):
        run_study(_key(), n_poses=(2,), progress=False)
    with pytest.raises(ValueError, match="map_mode"):
        run_study(
            _key(), n_poses=(4,), trials=1, methods=("kronecker",), map_mode="pmap", progress=False
        )
    with pytest.raises(TypeError, match="simulation keyword"):
        run_study(_key(), n_poses=(4,), trials=1, progress=False, rotation_sprad=10.0)


def test_plot_figure1(study):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = jaxcal_plot().plot_figure1(study)
    assert isinstance(fig, matplotlib.figure.Figure)
    assert len(fig.axes) == 3
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and len(ax.get_lines()) == len(study.methods)
    np.testing.assert_allclose(ax.get_lines()[0].get_xdata(), N_POSES)
    plt.close(fig)
    fig2, axes = plt.subplots(1, 2)
    out = jaxcal_plot().plot_figure1(
        study,
        "rotation_Z_deg",
        conditions=("A", "B"),
        ax=axes,
        methods=("kronecker", "refined"),
        bands=None,
        logy=False,
    )
    assert out is fig2 and axes[1].get_yscale() == "linear"
    plt.close(fig2)
    with pytest.raises(ValueError, match="one Axes per condition"):
        jaxcal_plot().plot_figure1(study, ax=axes)


def jaxcal_plot():
    from jaxcal.studies import _plot

    return _plot


def test_plot_without_matplotlib(study, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match=r"pip install jaxcal\[plot\]"):
        jaxcal_plot().plot_figure1(study)


# ----------------------------------------------------------------------------- devices

#: Seconds the multi-device subprocess may take from its start (then it is killed).
SHARDED_TIMEOUT = 420

_SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    jax.config.update("jax_disable_most_optimizations", {noopt})
    from jaxcal.studies._montecarlo import run_study
    assert len(jax.devices()) == 2, jax.devices()
    kw = dict(n_poses=(4,), trials={trials}, chunk_size={chunk}, progress=False)
    dispatch = run_study(jax.random.key({key}), methods=("kronecker", "refined"), **kw)
    spmd = run_study(jax.random.key({key}), methods=("kronecker",), shard_mode="spmd", **kw)
    # Large vmapped batches of LAPACK-using solvers on both devices (3000 problems per n):
    # launched on the two devices at once they deadlocked XLA:CPU; dispatch now runs
    # vmapped programs one device after the other.
    big = run_study(jax.random.key(1), methods=("kronecker", "dual_quaternion"),
                    n_poses=(3, 30), trials=1000, pad_poses=True, progress=False)
    import numpy as np
    assert np.all(np.isfinite(big.sigma_sum)), "non-finite errors in the large study"
    # Where loading the program on the other device fails, it is compiled there.
    import jaxcal.studies._montecarlo as mc
    mc.copy_to_device = lambda compiled, device: None
    fallback = run_study(jax.random.key({key}), methods=("kronecker",), **kw)
    dispatch.save(sys.argv[1] + "/dispatch.npz")
    spmd.save(sys.argv[1] + "/spmd.npz")
    fallback.save(sys.argv[1] + "/fallback.npz")
    modes = [dispatch.info["shard_mode"], dispatch.info["devices"], spmd.info["shard_mode"],
             dispatch.info["timings"]["copied_executables"],
             fallback.info["timings"]["copied_executables"]]
    print(json.dumps(modes))
    """
)


def test_sharded_two_cpu_devices_subprocess(study, sharded_run):
    """MULTI-DEVICE (subprocess, 2 fake CPU devices, hard timeout: a hang fails the test).

    Per-device dispatch (the CPU default) must reproduce the single-device study exactly,
    the refinement included, also where the program cannot be loaded on the second device
    and is compiled there instead, and must finish a large vmapped study (3000 problems per n)
    of two LAPACK-using solvers; SPMD sharding over a Mesh is checked on a linear solver
    (small batches: large vmapped ones hung under SPMD on 2 fake CPU devices).
    Skipped with ``JAXCAL_SKIP_MULTIDEVICE=1``.
    """
    if sharded_run is None:
        pytest.skip("JAXCAL_SKIP_MULTIDEVICE is set")
    proc, out, started = sharded_run
    timeout = SHARDED_TIMEOUT - (time.monotonic() - started)
    try:
        stdout, stderr = proc.communicate(timeout=max(timeout, 1.0))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"sharded study did not finish in {SHARDED_TIMEOUT} s (hang?)")
    assert proc.returncode == 0, stderr[-4000:]
    modes = json.loads(stdout.strip().splitlines()[-1])
    assert modes[0] == "dispatch" and len(modes[1]) == 2 and modes[2] == "spmd"
    # Each method's program compiled once, loaded on the second device (jaxcal.studies._executables):
    # the results below are then the copies' on device 1.
    assert modes[3] == 2
    assert modes[4] == 0  # copy_to_device made to fail: compiled on each device instead
    dispatch = StudyResult.load(out / "dispatch.npz")
    spmd = StudyResult.load(out / "spmd.npz")
    fallback = StudyResult.load(out / "fallback.npz")
    _same(fallback, dispatch, atol=0, rtol=0, methods=("kronecker",), n=(4,))
    # Round-off of a differently batched program (see test_map_and_vmap_agree), and the LM
    # started from it.
    _same(dispatch, study, atol=1e-10, rtol=1e-10, methods=("kronecker",), n=(4,))
    _same(dispatch, study, atol=1e-9, rtol=1e-9, methods=("refined",), n=(4,))
    _same(spmd, study, atol=1e-10, rtol=1e-10, methods=("kronecker",), n=(4,))
