"""Latency predictors for respiratory signals (beyond Schweikard et al. 2000, which leaves the
~0.3 s lag of the robot uncompensated: "the regularity of breathing patterns may allow for such a
prediction", Discussion).

``WaveletLMS`` -- the wavelet-based LMS predictor in the style of Ernst et al. (2013, "Evaluating
and comparing algorithms for respiratory motion prediction", Phys. Med. Biol. 58:3911; the wLMS
of Ernst, Schlaefer & Schweikard 2007): the recent signal is split by a causal a-trous (stationary,
undecimated) Haar wavelet transform into detail scales W_1 .. W_J and the approximation c_J,

    c_0(k) = z(k),   c_j(k) = (c_{j-1}(k) + c_{j-1}(k - 2^(j-1))) / 2,   W_j(k) = c_{j-1}(k) - c_j(k),

so that z(k) = W_1(k) + ... + W_J(k) + c_J(k) exactly, and a normalised LMS learns the
``horizon``-step increment from the last ``taps`` values of every scale:

    phi(k) = [W_1(k - taps + 1 .. k), ..., W_J(...), c_J(...) - z(k), 1]
    z_hat(k + h) = z(k) + w . phi(k)
    on arrival of z(k):  e = (z(k) - z(k - h)) - w . phi(k - h),
                         w <- w + mu e phi(k - h) / (eps + |phi(k - h)|^2).

Zero weights give the newest sample (no prediction), so the filter starts as the uncompensated
system and learns from there.  With ``scales = 0`` the regressor is the window relative to its
newest sample and a 1: exactly the nLMS of ``models.arm.nlms_predict`` (tests check both against
plain NumPy loops).  Simplifications against Ernst's wLMS: one step size for all scales, no
separate per-scale weighting, Haar (not B3-spline) filter, consecutive lags on every scale.

Protocol of ``models.predictors`` (``init(params, history)``, ``step(params, state, z)``,
``predict(params, state, k)``; static options in a frozen dataclass), so that
``models.predictors.rollout`` runs it like the cardiac predictors.  ``horizon`` is static: the
filter learns one horizon directly, and ``predict`` refuses another one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp


class WLMSParams(NamedTuple):
    mu: jax.Array    # nLMS step size (0 < mu < 2)
    eps: jax.Array   # regulariser of the normalisation


class WLMSState(NamedTuple):
    w: jax.Array     # (n_features,) weights
    buf: jax.Array   # (window + horizon,) last measurements, oldest first


def atrous_haar(x: jax.Array, scales: int):
    """Causal a-trous Haar decomposition of the window ``x`` (n,): (details (J, n - 2^J + 1),
    approximation (n - 2^J + 1,)), aligned on the last sample; sum of all = x[2^J - 1:]."""
    c = x
    details = []
    for j in range(1, scales + 1):
        s = 2 ** (j - 1)
        c_new = 0.5 * (c[s:] + c[:-s])
        details.append(c[s:] - c_new)
        c = c_new
    m = c.shape[0]
    details = [d[d.shape[0] - m:] for d in details]
    return (jnp.stack(details) if details else jnp.zeros((0, m), x.dtype)), c


@dataclass(frozen=True)
class WaveletLMS:
    scales: int = 3        # J detail scales (J = 0: plain nLMS)
    taps: int = 4          # last values used per scale
    horizon: int = 8       # samples ahead (static: the filter learns this one)
    rate_hz: float = 25.0
    default_mu: float = 0.3
    name: str = "wavelet_lms"

    @property
    def window(self) -> int:
        """Samples that one regressor needs."""
        return 2 ** self.scales - 1 + self.taps

    @property
    def n_features(self) -> int:
        return (self.scales + 1) * self.taps + 1

    def default_params(self) -> WLMSParams:
        return WLMSParams(mu=jnp.asarray(self.default_mu), eps=jnp.asarray(1e-6))

    def min_history(self) -> int:
        return 1

    def features(self, window: jax.Array) -> jax.Array:
        """phi of the window (``self.window`` samples ending at the newest one)."""
        det, approx = atrous_haar(window, self.scales)
        t = self.taps
        parts = [det[:, -t:].reshape(-1), approx[-t:] - window[-1], jnp.ones((1,), window.dtype)]
        return jnp.concatenate(parts)

    def step(self, params: WLMSParams, state: WLMSState, z: jax.Array) -> WLMSState:
        n = self.window
        buf = jnp.concatenate([state.buf[1:], jnp.reshape(z, (1,)).astype(state.buf.dtype)])
        old = buf[:n]                                   # window ending at k - h
        phi = self.features(old)
        e = (buf[-1] - old[-1]) - state.w @ phi
        w = state.w + params.mu * e * phi / (params.eps + phi @ phi)
        return WLMSState(w=w, buf=buf)

    def init(self, params: WLMSParams, history: jax.Array) -> WLMSState:
        """Zero weights, buffer filled with the first sample, then every sample of ``history``
        absorbed (learning starts as soon as a full window and its target exist)."""
        st = WLMSState(w=jnp.zeros(self.n_features, history.dtype),
                       buf=jnp.full((self.window + self.horizon,), history[0], history.dtype))

        def body(s, z):
            return self.step(params, s, z), None

        st, _ = jax.lax.scan(body, st, history)
        return st

    def predict(self, params: WLMSParams, state: WLMSState, k: int) -> jax.Array:
        if k != self.horizon:
            raise ValueError(f"{self.name} learns horizon {self.horizon} only, asked for {k}")
        new = state.buf[self.horizon:]
        return new[-1] + state.w @ self.features(new)


def wlms_predict(z: jax.Array, scales: int, taps: int, horizon: int, mu, eps=1e-6) -> jax.Array:
    """out[k] predicts z[k + horizon] from z[..k] (scan of ``WaveletLMS.step`` from the first
    sample; before a window and its target exist the weights stay ~0: hold)."""
    p = WaveletLMS(scales=scales, taps=taps, horizon=horizon)
    params = WLMSParams(mu=jnp.asarray(mu, z.dtype), eps=jnp.asarray(eps, z.dtype))
    st = p.init(params, z[:1])

    def body(s, zk):
        s = p.step(params, s, zk)
        return s, p.predict(params, s, horizon)

    _, out = jax.lax.scan(body, st, z)
    return out
