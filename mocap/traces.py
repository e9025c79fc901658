"""Monte Carlo batches of mitral-annulus traces and their ultrasound measurements.

A trace is the cycle template evaluated at a warped beat phase (``mocap.heart``) and sampled by
the sensor (``mocap.sensor``).  One key gives one trace; ``cardiac_batch`` vmaps over keys.
The heart-rate condition is described by a small pytree of arrays (``HeartCondition``), so a
sweep can vary rate, step size, variability and noise without recompiling.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .heart import TWO_PI, n_beats_needed, phase_from_rr, phase_step, rate_from_rr, rr_gaussian
from .sensor import add_noise
from .template import CycleTemplate, position


class HeartCondition(NamedTuple):
    """Heart-rate and noise condition of a batch (all scalars, traced).

    rate: ``bpm`` until ``step_time_s``, ``bpm + delta_bpm`` after (Section 4.2); if
    ``sigma_hr_bpm > 0`` every beat's rate is additionally drawn N(rate, sigma_hr^2) (Section 5.4).
    """

    bpm: jax.Array
    delta_bpm: jax.Array
    step_time_s: jax.Array
    sigma_hr_bpm: jax.Array
    sigma_mm: jax.Array
    amplitude_scale: jax.Array


def make_condition(bpm=60.0, delta_bpm=0.0, step_time_s=30.0, sigma_hr_bpm=0.0, sigma_mm=1.3,
                   amplitude_scale=1.0, dtype=jnp.float32) -> HeartCondition:
    return HeartCondition(*(jnp.asarray(v, dtype) for v in (
        bpm, delta_bpm, step_time_s, sigma_hr_bpm, sigma_mm, amplitude_scale)))


def _beats(key: jax.Array, t: jax.Array, cond: HeartCondition, n_beats: int, random_phase: bool):
    """The draws of one trace: phase offset u in [0, 1) and, for sigma_HR > 0, the RR intervals
    drawn per beat around the rate in force at each beat's nominal start."""
    k_phase, k_rr = jax.random.split(key)
    u = (jax.random.uniform(k_phase, (), jnp.float32).astype(t.dtype) if random_phase
         else jnp.zeros((), t.dtype))
    nominal_t = jnp.arange(n_beats, dtype=t.dtype) * 60.0 / cond.bpm
    base = jnp.where(nominal_t < cond.step_time_s, cond.bpm, cond.bpm + cond.delta_bpm)
    return u, rr_gaussian(k_rr, n_beats, base, cond.sigma_hr_bpm, dtype=t.dtype)


def beat_phase(key: jax.Array, t: jax.Array, cond: HeartCondition, n_beats: int,
               random_phase: bool = True) -> jax.Array:
    """Beat phase at times ``t`` for one trace under ``cond``.

    With no beat-to-beat variability this is the step-change warp (a fixed rate when
    ``delta_bpm = 0``).  With variability, RR intervals are drawn per beat around the rate in
    force at each beat's nominal start, and the phase is warped through the beat times.
    """
    u, rr = _beats(key, t, cond, n_beats, random_phase)
    smooth = phase_step(t, cond.bpm, cond.delta_bpm, cond.step_time_s, phase0=TWO_PI * u)
    return jnp.where(cond.sigma_hr_bpm > 0, phase_from_rr(t, rr, u), smooth)


def beat_rate(key: jax.Array, t: jax.Array, cond: HeartCondition, n_beats: int,
              random_phase: bool = True) -> jax.Array:
    """True instantaneous heart rate (rad/s) at times ``t`` of ``beat_phase`` for the same key:
    the slope of its phase (2 pi bpm / 60 before the step, 2 pi (bpm + delta) / 60 after it; with
    variability 2 pi / rr_j inside beat j).  What a rate estimate is scored against (lost lock)."""
    u, rr = _beats(key, t, cond, n_beats, random_phase)
    smooth = TWO_PI / 60.0 * jnp.where(t < cond.step_time_s, cond.bpm, cond.bpm + cond.delta_bpm)
    return jnp.where(cond.sigma_hr_bpm > 0, rate_from_rr(t, rr, u), smooth)


def cardiac_trace(key: jax.Array, t: jax.Array, tpl: CycleTemplate, cond: HeartCondition,
                  n_beats: int, random_phase: bool = True):
    """(y, z): true positions and noisy measurements at the sample times ``t``."""
    k_hr, k_noise = jax.random.split(key)
    phase = beat_phase(k_hr, t, cond, n_beats, random_phase)
    y = tpl.offset + cond.amplitude_scale * (position(tpl, phase) - tpl.offset)
    return y, add_noise(k_noise, y, cond.sigma_mm)


def cardiac_batch(keys: jax.Array, t: jax.Array, tpl: CycleTemplate, cond: HeartCondition,
                  duration_s: float, max_bpm: float, random_phase: bool = True):
    """vmapped ``cardiac_trace`` over ``keys``.

    ``duration_s`` and ``max_bpm`` (static) bound the number of beats drawn per trace.
    """
    n_beats = n_beats_needed(duration_s + 1.0, max_bpm)
    return jax.vmap(lambda k: cardiac_trace(k, t, tpl, cond, n_beats, random_phase))(keys)


def cardiac_rate_batch(keys: jax.Array, t: jax.Array, cond: HeartCondition, duration_s: float,
                       max_bpm: float, random_phase: bool = True) -> jax.Array:
    """True heart rate (rad/s, ``beat_rate``) of the traces ``cardiac_batch`` draws from ``keys``
    (same key split, same beats): (len(keys), len(t))."""
    n_beats = n_beats_needed(duration_s + 1.0, max_bpm)
    return jax.vmap(lambda k: beat_rate(jax.random.split(k)[0], t, cond, n_beats, random_phase))(keys)


def recorded_batch(keys: jax.Array, t: jax.Array, t_src: jax.Array, y_src: jax.Array,
                   sigma_mm: jax.Array, random_offset: bool = True):
    """Traces cut from one recorded trajectory ``(t_src, y_src)`` at random start offsets.

    Each key draws an offset in [0, span - duration] (0 if ``random_offset`` is false),
    the trajectory is linearly interpolated at the sample times and noise is added.
    """
    span = t_src[-1] - t_src[0]
    room = jnp.maximum(span - (t[-1] - t[0]), 0.0)

    def one(key):
        k_off, k_noise = jax.random.split(key)
        off = jax.random.uniform(k_off, (), jnp.float32).astype(t.dtype) * room if random_offset else 0.0
        y = jnp.interp(t + t_src[0] + off, t_src, y_src)
        return y, add_noise(k_noise, y, sigma_mm)

    return jax.vmap(one)(keys)
