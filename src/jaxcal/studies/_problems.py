"""The problems of a study: trial keys and the simulated chunks of trials of every condition.

Trial ``i`` of a study with key ``key`` is ``simulate_problem(fold_in(key, i), n, ...)`` for
every condition and every ``n`` (common random numbers, see :func:`jaxcal.simulate_problem`).
"""

from collections.abc import Mapping, Sequence
from functools import cache

import jax
import jax.numpy as jnp

from ._simulate import NOISE_CONDITIONS, PAPER_NOISE, NoiseModel, simulate_problem

#: The keywords of :func:`jaxcal.simulate_problem` a study passes on.
SIM_KEYWORDS = (
    "rotation_spread",
    "translation_scale",
    "hand_eye_translation",
    "robot_world_translation",
    "dtype",
)


def trial_keys(key, start: int, stop: int):
    """Keys of trials ``start .. stop-1``: ``fold_in(key, i)`` (independent of the total)."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(start, stop, dtype=jnp.uint32))


def sim_options(sim_kwargs: Mapping) -> tuple:
    """``sim_kwargs`` as a sorted, hashable tuple; ``TypeError`` for an unknown keyword."""
    unknown = set(sim_kwargs) - set(SIM_KEYWORDS)
    if unknown:
        raise TypeError(
            f"unknown simulation keyword(s) {sorted(unknown)}; allowed: {sorted(SIM_KEYWORDS)}"
        )
    items = []
    for k, v in sorted(sim_kwargs.items()):
        if k == "dtype" and v is not None:
            v = jnp.dtype(v)
        items.append((k, v))
    return tuple(items)


def freeze_options(options: Mapping | None) -> tuple:
    """XLA compile options as a sorted, hashable tuple (``()`` for XLA's defaults)."""
    return tuple(sorted((options or {}).items()))


def _simulate_chunk_impl(keys, noise, *, n, conditions, options):
    """``(A, B, X, Z)`` of every trial of every condition, condition-major on axis 0.

    One simulation with noise on both sides gives all three conditions: the truth and each
    side's noise come from their own sub-keys, and an unperturbed side is its truth bit for
    bit, so condition ``"A"`` is ``(A, B_true)`` and ``"B"`` is ``(A_true, B)`` exactly as
    :func:`simulate_problem` returns them.
    """
    kwargs = dict(options)
    p = jax.vmap(lambda k: simulate_problem(k, n, noise=noise, condition="AB", **kwargs))(keys)
    sides = {"A": (p.A, p.B_true), "B": (p.A_true, p.B), "AB": (p.A, p.B)}
    A = jnp.concatenate([sides[c][0] for c in conditions])
    B = jnp.concatenate([sides[c][1] for c in conditions])
    X = jnp.concatenate([p.X] * len(conditions))
    Z = jnp.concatenate([p.Z] * len(conditions))
    return A, B, X, Z


@cache
def _simulate_jit(compiler_options: tuple):
    return jax.jit(
        _simulate_chunk_impl,
        static_argnames=("n", "conditions", "options"),
        compiler_options=dict(compiler_options) or None,
    )


def simulate_chunk(keys, noise, *, n, conditions, options, compiler_options: tuple = ()):
    """The jitted :func:`_simulate_chunk_impl` (compiled with ``compiler_options``)."""
    fn = _simulate_jit(compiler_options)
    return fn(keys, noise, n=n, conditions=conditions, options=options)


def study_problems(
    key,
    n: int,
    *,
    trials: int,
    conditions: Sequence[str] = NOISE_CONDITIONS,
    noise: NoiseModel = PAPER_NOISE,
    start: int = 0,
    compiler_options: Mapping | None = None,
    **sim_kwargs,
):
    """The problems :func:`jaxcal.run_study` solves for ``n`` poses.

    Trial ``i`` (``start + i``) of condition ``c`` is ``simulate_problem(fold_in(key, i), n,
    noise=noise, condition=c, **sim_kwargs)``: poses ``A_i``, ``B_i`` with
    ``A_i X = Z B_i`` up to the noise on the side(s) ``c``, and the true ``X``, ``Z``.

    **Arguments:**

    - `key`: a JAX PRNG key (the study's).
    - `n`: poses per problem.
    - `trials`: how many trials, from ``start``.
    - `conditions`: noise on ``"A"``, ``"B"`` or ``"AB"``.
    - `noise`: the amplitudes (:data:`jaxcal.PAPER_NOISE` by default).
    - `compiler_options`: XLA options for the simulation's program (``None``: XLA's
      defaults; :func:`jaxcal.run_study` uses its ``"simulate"`` options).
    - `sim_kwargs`: more keywords of :func:`jaxcal.simulate_problem` (:data:`SIM_KEYWORDS`).

    **Returns:**

    ``(A, B, X, Z)``: ``A``, ``B`` of shape ``(len(conditions), trials, n, 4, 4)``, ``X``,
    ``Z`` of shape ``(len(conditions), trials, 4, 4)``.
    """
    keys = trial_keys(key, start, start + trials)
    out = simulate_chunk(
        keys,
        noise,
        n=int(n),
        conditions=tuple(conditions),
        options=sim_options(sim_kwargs),
        compiler_options=freeze_options(compiler_options),
    )
    C = len(conditions)
    return tuple(x.reshape(C, trials, *x.shape[1:]) for x in out)
