"""Heart-rate control by phase warping.

Every heart-rate condition of Yuen et al. (2009) is expressed through one mechanism: the beat
phase is a piecewise-linear function of time through knots ``(t_j, phase_j)``.  A beat advances
the phase by 2*pi, so an RR-interval series gives knots at the beat times with phases
0, 2*pi, 4*pi, ...; a fixed rate is an RR series of equal intervals; the step change of Section
4.2 ("30 s at 60 bpm, then 10 s at 60 + dHR, by compression/dilation") is a knot at the step
time where the slope changes.  Evaluating the cycle template at this phase compresses or dilates
the trajectory exactly as the paper describes.

All functions are pure JAX and vmap over a leading batch axis of keys or RR series.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

TWO_PI = 2.0 * jnp.pi


def phase_from_knots(t: jax.Array, knot_t: jax.Array, knot_phase: jax.Array) -> jax.Array:
    """Phase at times ``t`` by linear interpolation through increasing knots.

    Outside the knots the first/last segment is extended linearly (constant rate).
    """
    slope0 = (knot_phase[1] - knot_phase[0]) / (knot_t[1] - knot_t[0])
    slope1 = (knot_phase[-1] - knot_phase[-2]) / (knot_t[-1] - knot_t[-2])
    inside = jnp.interp(t, knot_t, knot_phase)
    before = knot_phase[0] + slope0 * (t - knot_t[0])
    after = knot_phase[-1] + slope1 * (t - knot_t[-1])
    return jnp.where(t < knot_t[0], before, jnp.where(t > knot_t[-1], after, inside))


def phase_from_rr(t: jax.Array, rr_s: jax.Array, offset: jax.Array | float = 0.0) -> jax.Array:
    """Phase at times ``t`` for beats separated by ``rr_s`` seconds.

    ``offset`` in [0, 1) is the fraction of the first beat already elapsed at t = 0, so
    phase(0) = 2*pi*offset.  Within beat j the rate is constant, 1/rr_j beats per second.
    """
    rr_s = jnp.asarray(rr_s)
    beat_t = jnp.concatenate([jnp.zeros((1,), rr_s.dtype), jnp.cumsum(rr_s)]) - offset * rr_s[0]
    beat_phase = TWO_PI * jnp.arange(beat_t.shape[0], dtype=rr_s.dtype)
    return phase_from_knots(t, beat_t, beat_phase)


def rate_from_rr(t: jax.Array, rr_s: jax.Array, offset: jax.Array | float = 0.0) -> jax.Array:
    """True instantaneous heart rate (rad/s) at times ``t`` of ``phase_from_rr``: 2*pi / rr_j
    inside beat j (the slope of the phase), the first/last interval's rate outside the beats."""
    rr_s = jnp.asarray(rr_s)
    return TWO_PI / rr_s[beat_index(t, rr_s, offset)]


def beat_index(t: jax.Array, rr_s: jax.Array, offset: jax.Array | float = 0.0) -> jax.Array:
    """Index j of the beat of ``phase_from_rr`` holding each time of ``t`` (clipped to the
    intervals given)."""
    beat_t = jnp.concatenate([jnp.zeros((1,), rr_s.dtype), jnp.cumsum(rr_s)]) - offset * rr_s[0]
    return jnp.clip(jnp.searchsorted(beat_t, t, side="right") - 1, 0, rr_s.shape[0] - 1)


def last_beat_rate(t: jax.Array, rr_s: jax.Array, offset: jax.Array | float = 0.0) -> jax.Array:
    """The heart rate (rad/s) an ideal ECG reports at times ``t`` of ``phase_from_rr``: 2*pi over
    the last completed interval, rr_{j-1} inside beat j (exact R-peak times, no detection delay;
    rr_0 inside the first beat, whose start precedes the trace).  A causal reference for rate
    tracking (Yuen et al. 2009, Section 7: "ECG information could be used to obtain direct
    measurements of heart rate")."""
    rr_s = jnp.asarray(rr_s)
    return TWO_PI / rr_s[jnp.maximum(beat_index(t, rr_s, offset) - 1, 0)]


def phase_step(t: jax.Array, bpm0: float, delta_bpm: jax.Array | float, t_step: float,
               phase0: jax.Array | float = 0.0) -> jax.Array:
    """Phase for a rate of ``bpm0`` until ``t_step`` and ``bpm0 + delta_bpm`` after it.

    The Section 4.2 step change; the trajectory stays continuous at the step.
    """
    f0 = bpm0 / 60.0
    f1 = (bpm0 + delta_bpm) / 60.0
    dtype = jnp.result_type(t)
    knot_t = jnp.array([0.0, t_step, t_step + 1.0], dtype)
    p_step = phase0 + TWO_PI * f0 * t_step
    knot_phase = jnp.stack(jnp.broadcast_arrays(phase0, p_step, p_step + TWO_PI * f1)).astype(dtype)
    return phase_from_knots(t, knot_t, knot_phase)


def n_beats_needed(duration_s: float, max_bpm: float) -> int:
    """Static number of RR intervals that covers ``duration_s`` at up to ``max_bpm``."""
    return int(duration_s * max_bpm / 60.0) + 3


def rr_gaussian(key: jax.Array, n_beats: int, bpm, sigma_bpm,
                dtype=jnp.float32, min_bpm: float = 20.0, max_bpm: float = 240.0) -> jax.Array:
    """RR intervals (s) whose beat-to-beat heart rate is N(bpm, sigma_bpm^2), independent per beat.

    ``bpm`` may be a scalar or a per-beat array of nominal rates.
    The variable-rate condition of Yuen et al. Section 5.4 (sigma_HR).  The drawn rate is clipped
    to [min_bpm, max_bpm] so that an extreme draw cannot produce a non-physical interval.
    """
    # drawn in float32 whatever ``dtype``, so float32 and float64 runs see the same rates
    hr = bpm + sigma_bpm * jax.random.normal(key, (n_beats,), jnp.float32).astype(dtype)
    return 60.0 / jnp.clip(hr, min_bpm, max_bpm)
