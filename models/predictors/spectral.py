"""Initialisation shared by the Fourier-series predictors (Yuen et al. 2009, Section 4.1.3).

1. The heart rate: the highest peak of the Hamming-windowed FFT power spectrum of the first N
   measurements inside a human heart-rate band (0.5-2.5 Hz).
2. Assuming that rate, the harmonic coefficients by least squares on eq. (6),
   y(t) = c0 + sum_i a_i sin(i w0 t) + b_i cos(i w0 t),
   with the time axis chosen so that t = 0 at the *last* of the N samples; then
   r_i = sqrt(a_i^2 + b_i^2) and theta_i = atan2(b_i, a_i) are amplitude and phase at that
   sample (the paper prints (a^2+b^2)^(-1/2), a typo: a sin x + b cos x = r sin(x + phi)).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=32)
def _band_basis(n: int, n_fft: int, rate_hz: float, f_lo: float, f_hi: float):
    """Hamming-windowed DFT rows of the in-band bins (float64 NumPy): (n, 2 nb) and the bins' Hz."""
    freqs = np.fft.rfftfreq(n_fft, 1.0 / rate_hz)
    band = np.nonzero((freqs >= f_lo) & (freqs <= f_hi))[0]
    if band.size == 0:
        raise ValueError(f"no FFT bin of {n_fft} points at {rate_hz} Hz lies in [{f_lo}, {f_hi}] Hz")
    ang = 2.0 * np.pi * np.outer(np.arange(n), band) / n_fft
    win = np.hamming(n)[:, None]
    return np.concatenate([win * np.cos(ang), win * np.sin(ang)], axis=1), freqs[band]


def dominant_frequency(z: jax.Array, rate_hz: float, f_lo: float = 0.5, f_hi: float = 2.5,
                       nfft: int = 0) -> jax.Array:
    """Angular frequency (rad/s) of the largest Hamming-windowed FFT peak in [f_lo, f_hi] Hz.

    The mean is removed first so that the DC term cannot leak into the band.  The result lies on
    the FFT grid of ``max(nfft, N)`` points (zero padding): resolution rate_hz / max(nfft, N).
    The bare grid (nfft = 0) of N = 280 samples at 28 Hz is 0.1 Hz; a heart rate between grid
    points then leaves the least-squares phases up to ~1 rad wrong at the end of the window,
    from which the EKF does not recover (tests/test_predictors.py shows it), so the predictors
    zero-pad to 4096 points (0.007 Hz) by default.

    Only the in-band bins are needed, so the spectrum is the DFT of those bins as one product
    with a fixed (N, 2 n_band) basis (batched, a single matrix product: ~12x faster on the CPU
    than the full zero-padded FFT); ties go to the lowest bin, as ``argmax`` of the FFT did.
    """
    n = z.shape[0]
    n_fft = max(int(nfft), n)
    basis, freqs = _band_basis(n, n_fft, float(rate_hz), float(f_lo), float(f_hi))
    proj = jnp.matmul(z - jnp.mean(z), jnp.asarray(basis, z.dtype), precision=jax.lax.Precision.HIGHEST)
    nb = freqs.size
    power = proj[:nb] ** 2 + proj[nb:] ** 2
    return 2.0 * jnp.pi * jnp.asarray(freqs, z.dtype)[jnp.argmax(power)]


def fourier_design(omega: jax.Array, n: int, m: int, dt: float, dtype) -> jax.Array:
    """Matrix A of eq. (6): columns [1, sin(i w t), cos(i w t)], t = (j - n + 1) dt."""
    t = (jnp.arange(n, dtype=dtype) - (n - 1)) * dt
    arg = jnp.outer(t, omega * jnp.arange(1, m + 1, dtype=dtype))
    return jnp.concatenate([jnp.ones((n, 1), dtype), jnp.sin(arg), jnp.cos(arg)], axis=1)


def fourier_lstsq(z: jax.Array, omega: jax.Array, m: int, dt: float):
    """Least-squares (c0, a, b) of eq. (6) for the samples ``z`` at angular frequency ``omega``."""
    a_mat = fourier_design(omega, z.shape[0], m, dt, z.dtype)
    # A tiny ridge keeps the normal equations solvable when a harmonic reaches the Nyquist rate.
    gram = a_mat.T @ a_mat + 1e-6 * z.shape[0] * jnp.eye(a_mat.shape[1], dtype=z.dtype)
    coef = jnp.linalg.solve(gram, a_mat.T @ z)
    return coef[0], coef[1:m + 1], coef[m + 1:]


def harmonic_init(z: jax.Array, m: int, rate_hz: float, nfft: int = 0):
    """(w0, c0, a, b) from the FFT peak and the least-squares fit; t = 0 at the last sample."""
    omega = dominant_frequency(z, rate_hz, nfft=nfft)
    c0, a, b = fourier_lstsq(z, omega, m, 1.0 / rate_hz)
    return omega, c0, a, b
