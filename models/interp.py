"""Whittaker-Shannon (sinc) interpolation from the imaging rate to the servo rate.

Yuen et al. (2009) Section 4.1.1: the predicted target trajectory is interpolated from its
measurement rate (28 Hz) to the 1 kHz control rate with the Whittaker-Shannon formula

    x(t) = sum_n x[n] sinc((t - t0) rate - n),   sinc(u) = sin(pi u) / (pi u).

The sum is truncated to the 2W samples n = floor(u) - W + 1 .. floor(u) + W around u = (t - t0)
rate.  ``window="rect"`` keeps the plain truncated sinc (exact for a signal that is a sum of sinc
pulses centred on those samples); ``window="lanczos"`` tapers it by sinc(k / W), which trades a
little pass-band droop for much smaller truncation ripple on general band-limited signals.
``window="hold"`` is no interpolation at all: a zero-order hold of sample floor(u), the reading of
a servo loop that keeps each new 28 Hz prediction until the next one arrives (on average half a
sample, 18 ms at 28 Hz, behind; an ablation of the paper's pipeline, not its formula);
``window="hold_centred"`` holds the nearest sample, round(u): the same staircase without the lag.
Truncation makes the interpolation need W samples after t: a causal servo must predict that many
further samples ahead (``experiments/servo_pipeline.py``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

WINDOWS = ("rect", "lanczos", "hold", "hold_centred")


def kernel_weights(u: jax.Array, half_width: int, window: str = "lanczos"):
    """(base, offsets, weights) of the truncated W-S sum at fractional sample positions ``u``.

    ``base = floor(u)`` (int), ``offsets = -W+1 .. W`` (2W,), ``weights`` shape u.shape + (2W,):
    x(u) ~= sum_j weights[..., j] x[base + offsets[j]].
    """
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    if half_width < 1:
        raise ValueError(f"half_width must be >= 1, got {half_width}")
    base = jnp.floor(u)
    offsets = jnp.arange(-half_width + 1, half_width + 1)
    x = (u - base)[..., None] - offsets.astype(u.dtype)  # distance to each sample
    if window in ("hold", "hold_centred"):  # weight 1 on sample floor(u) (or round(u)), 0 elsewhere
        pick = jnp.zeros_like(u) if window == "hold" else (u - base >= 0.5).astype(u.dtype)
        return base.astype(jnp.int32), offsets, (offsets.astype(u.dtype) == pick[..., None]).astype(u.dtype)
    w = jnp.sinc(x)
    if window == "lanczos":
        w = w * jnp.sinc(x / half_width)
    return base.astype(jnp.int32), offsets, w


def interpolate(samples: jax.Array, rate_hz: float, t: jax.Array, t0: float = 0.0,
                half_width: int = 8, window: str = "lanczos") -> jax.Array:
    """W-S interpolation of uniformly spaced ``samples`` (taken at t0 + n / rate_hz) at times ``t``.

    Samples outside 0 .. N-1 count as zero (the sum's definition), so near the ends of the record
    the result is only as good as the missing terms are small.
    """
    u = (t - t0) * rate_hz
    base, offsets, w = kernel_weights(u, half_width, window)
    idx = base[..., None] + offsets
    inside = (idx >= 0) & (idx < samples.shape[0])
    vals = jnp.where(inside, samples[jnp.clip(idx, 0, samples.shape[0] - 1)], 0.0)
    return jnp.sum(w * vals, axis=-1)
