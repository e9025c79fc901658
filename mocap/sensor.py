"""Imaging sensor model: uniform sampling, additive Gaussian noise, latency.

Yuen et al. (2009) Sections 4.2 and 6: 3D ultrasound at 28 Hz, zero-mean Gaussian noise of
standard deviation sigma_R (1.30 mm measured), and a measurement delay of 70-90 ms.  A sample
acquired at ``t_k`` holds ``y(t_k) + v_k`` and becomes available at ``t_k + delay``; a
predictor that must act on the present has to predict ``ceil(delay * rate)`` samples ahead.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def sample_times(duration_s: float, rate_hz: float, dtype=jnp.float32) -> jax.Array:
    """Acquisition times 0, 1/rate, ... strictly below ``duration_s`` (static length)."""
    n = int(math.floor(duration_s * rate_hz + 1e-9))
    return jnp.arange(n, dtype=dtype) / jnp.asarray(rate_hz, dtype)


def add_noise(key: jax.Array, y: jax.Array, sigma_mm: jax.Array | float) -> jax.Array:
    """Measurements z_k = y_k + v_k with v_k ~ N(0, sigma_mm^2) i.i.d.

    The normals are always drawn in float32 and then cast, so a float64 run sees the same noise
    as a float32 run of the same key (JAX draws different numbers for different dtypes).
    """
    return y + sigma_mm * jax.random.normal(key, y.shape, jnp.float32).astype(y.dtype)


def delay_samples(delay_ms: float, rate_hz: float) -> int:
    """Whole samples a predictor must look ahead to cover ``delay_ms`` (rounded up)."""
    return int(math.ceil(delay_ms * 1e-3 * rate_hz - 1e-9))
