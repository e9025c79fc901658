"""Last-cycle predictor: the previous heart cycle as the prediction of the next (Yuen et al. 4.2).

y_hat[n + k] = z[n + k - j P],  j = ceil(k / P),

with the cycle length P (samples, fractional; linear interpolation between samples).  The
"more sophisticated version" of Bebek & Cavusoglu (2007) synchronises cycles with the ECG; with
no ECG here we re-estimate P after every measurement, as the lag minimising the mean squared
difference between the last ``window`` samples and the same samples one lag earlier (an
average-magnitude-difference search over whole lags, refined by a parabola through the minimum).
The lag is searched within [0.6, 1.5] times the cycle length found at initialisation by the FFT
peak (so it cannot jump to a multiple or a fraction of the period).  The paper's version takes the
cycle from the ECG and "attempts no smoothing", so its error equals sigma_R (Section 4.2).  Here the
period is estimated from the noisy measurements and wanders by about half a sample at sigma_R =
3 mm, and the interpolation between the two samples around one cycle back then averages their
noise: at 60 bpm (a cycle of exactly 28 samples) the error is 0.93 sigma_R at sigma_R = 3 mm
(results/fig9a_noise.csv) and about sigma_R at 0.3 mm, where the motion's own change dominates.
Taking the nearest sample instead (no averaging) measured 1.18 sigma_R at 3 mm and 0.60 mm on a
noiseless trace (against 0.5 mm allowed by tests/models/test_predictors.py): the period estimate's
half-sample wander then becomes a timing error.

The search's costs are window sums, so a step updates them instead of recomputing them: for each
lag L the sum of (z[i] - z[i - L])^2 over the window gains the newest sample's term and loses the
oldest one's, O(lags) a step instead of O(lags x window) (``init`` sums them directly).  The
running sums are floored at 0; their rounding grows like eps sqrt(steps) relative to each sum, and
``tests/models/test_predictors.py`` checks them against the direct sums over a 10-minute trace.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import XLAOnly
from .options import OptionSpec, flag, static
from .spectral import dominant_frequency


class LastCycleParams(NamedTuple):
    pass


class LastCycleState(NamedTuple):
    buffer: jax.Array  # (L,) recent measurements, newest last
    period0: jax.Array  # () cycle length at initialisation (samples)
    period: jax.Array   # () current cycle length (samples)
    sums: jax.Array     # (lags,) window sums of (z[i] - z[i - lag])^2, lags lo-1 .. hi+1


@dataclass(frozen=True)
class LastCycle(XLAOnly):
    """The previous heart cycle as the prediction of the next, its length re-estimated every sample."""

    rate_hz: float = 28.0
    n_fft: int = 280
    nfft: int = 4096  # zero-padded FFT length (see spectral.dominant_frequency)
    adaptive: bool = True
    min_period_s: float = 0.4
    max_period_s: float = 2.0
    window_s: float = 1.0
    name: str = "last_cycle"

    @classmethod
    def options(cls) -> dict[str, OptionSpec]:
        """Static options only (no continuous parameter)."""
        return {"n_fft": static(16, 100000, "samples of the initial FFT rate estimate"),
                "nfft": static(0, 1 << 20, "zero-padded FFT length (0: n_fft points)"),
                "adaptive": flag("re-estimate the cycle length after every measurement")}

    def default_params(self) -> LastCycleParams:
        return LastCycleParams()

    @property
    def _lags(self) -> tuple[int, int, int]:
        lo = max(2, int(math.floor(self.min_period_s * self.rate_hz)))
        hi = int(math.ceil(self.max_period_s * self.rate_hz))
        win = max(2, int(round(self.window_s * self.rate_hz)))
        return lo, hi, win

    def _lag_values(self) -> jax.Array:
        """The searched lags lo-1 .. hi+1 (samples; the ends only serve the parabola)."""
        lo, hi, _ = self._lags
        return jnp.arange(lo - 1, hi + 2)

    def min_history(self) -> int:
        lo, hi, win = self._lags
        return max(self.n_fft, hi + win + 2)

    def window_sums(self, buffer: jax.Array) -> jax.Array:
        """Sum over the last ``window`` samples of (z[i] - z[i - lag])^2, for lags lo-1 .. hi+1."""
        win = self._lags[2]
        n = buffer.shape[0]
        idx = (n - win) - self._lag_values()[:, None] + jnp.arange(win)[None, :]
        diff = buffer[idx] - buffer[n - win:][None, :]
        return jnp.sum(diff * diff, axis=1)

    def _period(self, sums: jax.Array, period0: jax.Array) -> jax.Array:
        """The allowed lag of least cost, refined by a parabola through it and its neighbours."""
        cost = sums / self._lags[2]
        lag_f = self._lag_values().astype(sums.dtype)
        allowed = (lag_f >= 0.6 * period0) & (lag_f <= 1.5 * period0)
        allowed = allowed.at[0].set(False).at[-1].set(False)
        j = jnp.argmin(jnp.where(allowed, cost, jnp.inf))
        c_m, c_0, c_p = cost[j - 1], cost[j], cost[j + 1]
        curv = c_m - 2.0 * c_0 + c_p
        delta = jnp.where(curv > 0, 0.5 * (c_m - c_p) / jnp.where(curv > 0, curv, 1.0), 0.0)
        return lag_f[j] + jnp.clip(delta, -0.5, 0.5)

    def init(self, params: LastCycleParams, history: jax.Array) -> LastCycleState:
        lo, hi, win = self._lags
        omega = dominant_frequency(history[-self.n_fft:], self.rate_hz, nfft=self.nfft)
        period0 = (2.0 * jnp.pi * self.rate_hz / omega).astype(history.dtype)
        buffer = history[-(hi + win + 2):]
        sums = self.window_sums(buffer)
        period = self._period(sums, period0) if self.adaptive else period0
        return LastCycleState(buffer=buffer, period0=period0, period=period, sums=sums)

    def step(self, params: LastCycleParams, state: LastCycleState, z: jax.Array) -> LastCycleState:
        old = state.buffer
        n, win = old.shape[0], self._lags[2]
        buffer = jnp.concatenate([old[1:], jnp.reshape(z, (1,)).astype(old.dtype)])
        if not self.adaptive:
            return state._replace(buffer=buffer)
        lags = self._lag_values()
        d_in = buffer[n - 1] - buffer[n - 1 - lags]       # the newest sample's terms
        d_out = old[n - win] - old[n - win - lags]         # the terms that leave the window
        sums = jnp.maximum(state.sums + (d_in * d_in - d_out * d_out), 0.0)
        return LastCycleState(buffer=buffer, period0=state.period0, period=self._period(sums, state.period0),
                              sums=sums)

    def predict(self, params: LastCycleParams, state: LastCycleState, k: int) -> jax.Array:
        p = state.period
        back = jnp.ceil(k / p) * p - k          # samples before the newest measurement
        pos = (state.buffer.shape[0] - 1) - back
        i0 = jnp.floor(pos).astype(jnp.int32)
        frac = pos - i0
        i1 = jnp.minimum(i0 + 1, state.buffer.shape[0] - 1)
        return (1.0 - frac) * state.buffer[i0] + frac * state.buffer[i1]
