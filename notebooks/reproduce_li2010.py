# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Reproducing Li, Wang & Wu (2010): Figure 1 and Table 1
#
# A. Li, L. Wang and D. Wu, *Simultaneous robot-world and hand-eye calibration using
# dual-quaternions and Kronecker product*, Int. J. Phys. Sci. 5(10), 2010.
#
# **Figure 1** of the paper: Monte Carlo errors against the number of poses `n`, one panel
# per noise condition (noise on `A` only, on `B` only, on both), for the dual-quaternion
# method, the Kronecker-product method and Zhuang et al.'s linear quaternion method. The
# noise is uniform: ±0.5° on each Z-Y-Z Euler angle and ±1 mm on each coordinate of the
# position (`jaxcal.PAPER_NOISE`). The errors are `σ1 = ||X_est − X||_F` and
# `σ2 = ||Z_est − Z||_F` (Frobenius norm of the 4 × 4 difference, translations in mm).
#
# **Table 1**: `E = Σ_i ||A_i X − Z B_i||_F²` on real data.
#
# We add two Levenberg–Marquardt refinements of the Kronecker estimate, which are not in the
# paper: `jaxcal.calibrate` with its default weighting (labelled *refined*: whitened loop
# errors, noise scales estimated, noise frame chosen by leave-one-out errors) and with
# `weighting="paper"` (*refined_paper*: the paper's own `E` minimised).
#
# **How to run.** The notebook is a plain Python file in jupytext's percent format:
#
# ```
# pip install -e '.[test]'            # jaxcal with matplotlib, jupytext and nbclient
# python notebooks/reproduce_li2010.py                     # as a script, or
# jupytext --to notebook --execute notebooks/reproduce_li2010.py   # as an .ipynb
# ```
#
# (`tests/test_notebook.py` runs it small in the slow test tier: `pytest -m slow`.)
#
# Budget: `TRIALS` trials per (condition, `n`) come from `$JAXCAL_NOTEBOOK_TRIALS`
# (default 200), the numbers of poses from `$JAXCAL_NOTEBOOK_N_POSES` (comma-separated)
# and the real data sets of Table 1 from `$JAXCAL_NOTEBOOK_DATASETS` (comma-separated, of
# `tabb_ds1`, `ali2019_kuka`), so CI can run the notebook small. Most of a small run is
# XLA compiling each method's program once; the default refinement is the most expensive
# method to compile and to run.
#
# Every method solves the very same simulated problems (common random numbers), so the
# comparisons below are paired.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import plot_figure1, run_study  # noqa: E402

TRIALS = int(os.environ.get("JAXCAL_NOTEBOOK_TRIALS", 200))
N_POSES = tuple(
    int(v) for v in os.environ.get("JAXCAL_NOTEBOOK_N_POSES", "3,5,10,15,20,25,30").split(",")
)
DATASETS = tuple(os.environ.get("JAXCAL_NOTEBOOK_DATASETS", "tabb_ds1,ali2019_kuka").split(","))
CONDITIONS = ("A", "B", "AB")
METHODS = ("dual_quaternion", "kronecker", "zhuang", "refined", "refined_paper")
print(f"TRIALS = {TRIALS}, N_POSES = {N_POSES}, devices = {jax.devices()}")

# %% [markdown]
# ## The Monte Carlo study
#
# `pad_poses=True`: every trial is simulated once with the largest `n`, and the problem
# with `n` poses is its first `n` poses, the others given pose weight 0 (`weights=`), so
# there is one compiled program per method, vmapped (or `lax.map`ped, for the two
# refinements) over all trials of all three conditions. (With JAX's partitionable random
# numbers the first `n` poses are exactly the poses drawn for `n`: the same problems as
# without padding.)
#
# Compile settings are the caller's choice, never the library's: here two worker threads
# compile the methods' programs while the next ones are traced (`compile_threads=2`), and
# XLA's default compile options are kept (`compiler_options=None`).

# %%
result = run_study(
    jax.random.key(2010),
    conditions=CONDITIONS,
    n_poses=N_POSES,
    methods=METHODS,
    trials=TRIALS,
    pad_poses=True,
    compile_threads=2,
)
timings = result.info["timings"]
print(
    f"{result.seconds:.0f} s: compile {timings['compile_wall']:.0f} s, "
    f"solve {sum(timings['run'].values()):.0f} s, "
    f"simulate {sum(timings['simulate'].values()):.0f} s"
)
print(result.summary("sigma_sum"))

# %% [markdown]
# ## Figure 1
#
# Median over the trials (lines) and the interquartile range (bands), log scale.

# %%
fig = plot_figure1(result, "sigma_sum")

# %%
fig = plot_figure1(result, "sigma_1")

# %%
fig = plot_figure1(result, "sigma_2")

# %% [markdown]
# `σ` mixes the unitless rotation block with the translation in mm, and with the paper's
# noise it is almost all translation. The rotation errors on their own:

# %%
fig = plot_figure1(result, "rotation_X_deg")
fig = plot_figure1(result, "rotation_Z_deg")

# %% [markdown]
# ## The paper's claims, checked on these numbers
#
# The paper concludes from Figure 1 that the Kronecker method is more accurate than the
# dual-quaternion method, and that both are better than Zhuang et al.'s quaternion method.
# For each claim and error measure the cell below counts the `(condition, n)` cells in which
# the claimed-better method has the lower median, and the fraction of (paired) trials it
# wins. A claim counts as *reproduced* when it holds in at least 80% of the cells, *not
# reproduced* when it holds in at most 20%, and *mixed* otherwise.

# %%
CLAIMS = [
    ("kronecker", "dual_quaternion"),
    ("dual_quaternion", "zhuang"),
    ("kronecker", "zhuang"),
    ("refined", "kronecker"),
    ("refined_paper", "kronecker"),
    ("refined_paper", "refined"),
]
MEASURES = ("sigma_sum", "sigma_1", "sigma_2", "rotation_X_deg", "rotation_Z_deg")


def verdict(share):
    return "reproduced" if share >= 0.8 else "NOT reproduced" if share <= 0.2 else "mixed"


verdicts = {}
print(f"{'claim':<42}{'measure':<16}{'cells won':>10}{'trials won':>12}  verdict")
for better, worse in CLAIMS:
    b, w = result.methods.index(better), result.methods.index(worse)
    for measure in MEASURES:
        med = result.median(measure)  # (condition, n, method)
        cells = med[:, :, b] < med[:, :, w]
        values = result[measure]
        paired = np.mean(values[:, :, b] < values[:, :, w])
        share = cells.mean()
        verdicts[(better, worse, measure)] = (share, paired)
        print(
            f"{better + ' better than ' + worse:<42}{measure:<16}"
            f"{int(cells.sum()):>5}/{cells.size:<4}{paired:>12.2f}  {verdict(share)}"
        )

# %% [markdown]
# The medians behind the verdicts (median ratio of the claimed-better method to the other,
# per condition and `n`; below 1 means the claim holds in that cell):

# %%
for better, worse in CLAIMS:
    b, w = result.methods.index(better), result.methods.index(worse)
    ratio = result.median("sigma_sum")[:, :, b] / result.median("sigma_sum")[:, :, w]
    print(f"median sigma_sum ratio {better} / {worse}")
    print("   n " + "".join(f"{c:>8}" for c in result.conditions))
    for j, n in enumerate(result.n_poses):
        print(f"{n:>4} " + "".join(f"{ratio[c, j]:>8.3f}" for c in range(len(result.conditions))))

# %% [markdown]
# ### What we found
#
# The cell after this one states the outcome for the run you are looking at, computed from
# the tables above. What we saw in our own run (same key, every method at 1000 trials for
# n = 3, 5, 10, 15, 20, 25, 30; jaxcal at commit 5b95b96; numbers are medians). An earlier
# run of this notebook (commit 60a34d6, before the
# Kronecker translations were re-solved given the projected `R_Z`) had the first claim the
# other way round: dual quaternion lower in all 21 cells, 3.19 against Kronecker's 3.70 at
# n = 30, noise on A.
#
# * **"Kronecker is more accurate than dual quaternion": reproduced** for the paper's
#   `σ1 + σ2`, in 18 of 21 (condition, n) cells, all but n = 3 (Kronecker / dual-quaternion
#   ratio 0.82-0.95 for n ≥ 5, 1.05-1.06 at n = 3; e.g. 2.73 vs 3.19 at n = 30, noise on A;
#   3.83 vs 4.55 with noise on both); Kronecker wins 62% of the paired trials. Split up, the
#   gain is the translation of X (`σ1`, 20 of 21 cells: 0.53 vs 0.92 at n = 30, noise on A);
#   `σ2` is mixed (10 of 21 cells, 2.25 vs 2.22), and in both rotation errors the
#   dual-quaternion method is better in every cell, by 5-20%.
# * **"Both are better than Zhuang's quaternion method": reproduced.** Kronecker beats
#   Zhuang's method in all 21 cells in every measure (`σ1 + σ2` ratio 0.80-0.88). The
#   dual-quaternion method does in `σ1 + σ2`, `σ2` and both rotations (all 21 cells; X:
#   0.150, 0.161, 0.192 degrees for dual quaternion, Kronecker, Zhuang at n = 30, noise on
#   A), but not in `σ1` (3 of 21 cells): Zhuang's method gets its translations from a
#   separate least-squares step given the rotations (0.57 vs 0.92 mm at n = 30, noise on A).
# * Shah's method (not in the paper; same key, 1000 trials, run apart) lies between: `σ1 + σ2`
#   3.09 at n = 30 with noise on A (Kronecker 2.73, dual quaternion 3.19), rotations between
#   Kronecker's and Zhuang's (X: 0.183 degrees).
# * The LM refinement (ours, `jaxcal.calibrate`'s default `weighting="auto"`) beats its
#   Kronecker start in all 21 cells in every measure: `σ1 + σ2` ratio 0.41-0.48 for n ≥ 5
#   (1.52 vs 3.52 at n = 20, noise on A; 2.19 vs 4.80 with noise on both), 0.77-0.83 at
#   n = 3; it wins 66-89% of the paired trials (least in `σ1`).
# * The refinement of the paper's own `E` (`refined_paper`, `weighting="paper"`) also beats
#   the Kronecker start in every cell and measure (ratio 0.38-0.48 for n ≥ 5). Against the
#   default refinement it is mixed (it wins 49% of the paired trials): better with noise on
#   B (ratio 0.75-0.97) and on both (0.84-0.99), worse with noise on A from n = 10
#   (1.10-1.14).

# %%
for (better, worse, measure), (share, paired) in verdicts.items():
    if measure != "sigma_sum":
        continue
    print(
        f"In this run, '{better} more accurate than {worse}' (median sigma_1 + sigma_2) is "
        f"{verdict(share)}: it holds in {share:.0%} of the (condition, n) cells, "
        f"and {better} wins {paired:.0%} of the paired trials."
    )

# %% [markdown]
# ## Table 1 analogue: `E` on real data
#
# `E = Σ_i ||A_i X − Z B_i||_F²` for each linear method and for the refinement, on the real
# data sets kept in `shared/datasets` (skipped if there are none). Translations are in mm
# (the KUKA data set, recorded in metres, is converted), so `E` adds the unitless rotation
# part and the translation part in mm². "refined (paper weighting)" minimises `E` itself;
# "refined" (the default, `weighting="auto"`) minimises whitened residuals instead.

# %%
datasets_dir = jaxcal.find_datasets_dir()
if datasets_dir is None:
    print("No shared/datasets folder: Table 1 skipped (set $JAXCAL_DATASETS to run it).")
else:
    rows = []
    loaders = {"tabb_ds1": jaxcal.load_tabb_ds1, "ali2019_kuka": jaxcal.load_ali2019_kuka}
    for name in DATASETS:
        try:
            data = loaders[name]()
        except (FileNotFoundError, ValueError) as err:
            print(f"{name}: skipped ({err})")
            continue
        A, B = np.array(data.A), np.array(data.B)
        if data.units == "m":  # to mm, like the paper
            A[:, :3, 3] *= 1000.0
            B[:, :3, 3] *= 1000.0
        estimates = {}
        for method in ("dual_quaternion", "kronecker", "zhuang", "shah"):
            estimates[method] = tuple(getattr(jaxcal, method)(A, B))
        cal = jaxcal.calibrate(A, B, method="kronecker", warn=False)
        estimates["refined"] = (cal.X, cal.Z)
        cal = jaxcal.calibrate(A, B, method="kronecker", weighting="paper", warn=False)
        estimates["refined (paper weighting)"] = (cal.X, cal.Z)
        for name, (X, Z) in estimates.items():
            D = np.asarray(jaxcal.loop_difference(A, B, X, Z))
            rows.append(
                (
                    data.name,
                    len(data),
                    name,
                    float(np.sum(D * D)),
                    float(np.sum(D[:, :3, :3] ** 2)),
                    float(np.sum(D[:, :3, 3] ** 2)),
                )
            )
    print(f"{'data set':<16}{'n':>4}  {'method':<28}{'E':>14}{'rotation':>12}{'translation':>14}")
    for name, n, method, E, E_rot, E_trans in rows:
        print(f"{name:<16}{n:>4}  {method:<28}{E:>14.2f}{E_rot:>12.4f}{E_trans:>14.2f}")

# %% [markdown]
# In our run (commit 5b95b96) `E` was almost entirely its translation part (mm²) on both
# data sets, and the linear methods ranked dual quaternion < Kronecker < Zhuang ≈ Shah on
# both (Tabb DS1, 88 pairs: 19594, 19757, 21046, 21042; KUKA, 30 pairs: 40.8, 47.1, 65.8,
# 65.9), the same order as their rotation accuracy in the simulations. The paper-weighted
# refinement had the smallest `E` (19257 and 14.3), as it must, since it minimises `E`.
# The default refinement minimises whitened residuals, not `E`: its `E` (19647 and 70.2)
# lies between the dual-quaternion and Kronecker values on Tabb DS1 and above every linear
# method on KUKA. (Which estimate predicts *held-out* poses best is another question:
# `benchmarks/bench_crossval.py` answers it.)
