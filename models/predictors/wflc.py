"""Weighted-frequency Fourier linear combiner (Riviere, Rader & Thakor 1998), as used by Yuen et al.

With phase accumulator Phi_k = sum_{t<=k} w0_t (rad/sample; a sum of w0, not w0 * k) and
reference x_k = [sin(r Phi_k), cos(r Phi_k)], r = 1..m:

    eps_k     = s_k - w_k^T x_k - wb_k
    w0_{k+1}  = w0_k + 2 mu0 eps_k sum_r r (w_{r,k} x_{m+r,k} - w_{m+r,k} x_{r,k})
    w_{k+1}   = w_k + 2 mu1 eps_k x_k
    wb_{k+1}  = wb_k + 2 mu_b eps_k

Initialised "in the same manner as the EKF" (Yuen et al. 4.2): FFT peak and least-squares fit of
eq. (6) on the first N samples (sine weights a_i, cosine weights b_i, bias c0, Phi = 0 at the last
of them), then the recursion runs over the rest of the history.  Prediction k samples ahead
evaluates the combiner at Phi + k w0.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import XLAOnly, scan_steps
from .ekf.model import wrap_angle
from .options import OptionSpec, param, static
from .spectral import harmonic_init


class WFLCParams(NamedTuple):
    mu0: jax.Array   # frequency adaptation gain
    mu1: jax.Array   # Fourier weight adaptation gain
    mu_b: jax.Array  # bias weight adaptation gain


class WFLCState(NamedTuple):
    w: jax.Array      # (2m,) [sine weights, cosine weights]
    bias: jax.Array   # ()
    omega: jax.Array  # () rad/sample
    phase: jax.Array  # () accumulated phase Phi, wrapped to [-pi, pi)


@dataclass(frozen=True)
class WFLC(XLAOnly):
    """Weighted-frequency Fourier linear combiner: m harmonics, adaptive frequency and weights (LMS)."""

    harmonics: int = 8
    n_init: int = 280
    rate_hz: float = 28.0
    nfft: int = 4096  # zero-padded FFT length of the rate search (0: bare N-point FFT)
    name: str = "wflc"

    @classmethod
    def options(cls) -> dict[str, OptionSpec]:
        """Static options and the three adaptation gains (mu_b is not tuned)."""
        return {
            "harmonics": static(1, 30, "m, harmonics of the combiner"),
            "n_init": static(16, 100000, "N, samples of the FFT + least-squares start"),
            "nfft": static(0, 1 << 20, "zero-padded FFT length of the rate search (0: N points)"),
            "mu0": param(0.0, 1.0, True, True, "log", "frequency adaptation gain"),
            "mu1": param(0.0, 1.0, True, True, "log", "Fourier weight adaptation gain"),
            "mu_b": param(0.0, 1.0, True, True, None, "bias weight adaptation gain"),
        }

    def default_params(self) -> WFLCParams:
        return WFLCParams(mu0=jnp.asarray(7e-6), mu1=jnp.asarray(0.03), mu_b=jnp.asarray(0.03))

    def min_history(self) -> int:
        return self.n_init

    def _reference(self, phase: jax.Array) -> jax.Array:
        arg = jnp.arange(1, self.harmonics + 1, dtype=phase.dtype) * phase
        return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)])

    def init(self, params: WFLCParams, history: jax.Array) -> WFLCState:
        z0 = history[:self.n_init]
        omega, c0, a, b = harmonic_init(z0, self.harmonics, self.rate_hz, self.nfft)
        dtype = history.dtype
        state = WFLCState(w=jnp.concatenate([a, b]).astype(dtype), bias=c0.astype(dtype),
                          omega=(omega / self.rate_hz).astype(dtype), phase=jnp.zeros((), dtype))
        rest = history[self.n_init:]
        if rest.shape[0] == 0:
            return state
        return scan_steps(self, params, state, rest)[0]

    def step(self, params: WFLCParams, state: WFLCState, z: jax.Array) -> WFLCState:
        m = self.harmonics
        phase = wrap_angle(state.phase + state.omega)
        x = self._reference(phase)
        eps = z - state.w @ x - state.bias
        r = jnp.arange(1, m + 1, dtype=x.dtype)
        w_s, w_c = state.w[:m], state.w[m:]
        x_s, x_c = x[:m], x[m:]
        omega = state.omega + 2.0 * params.mu0 * eps * jnp.sum(r * (w_s * x_c - w_c * x_s))
        w = state.w + 2.0 * params.mu1 * eps * x
        bias = state.bias + 2.0 * params.mu_b * eps
        return WFLCState(w=w, bias=bias, omega=omega, phase=phase)

    def predict(self, params: WFLCParams, state: WFLCState, k: int) -> jax.Array:
        x = self._reference(state.phase + k * state.omega)
        return state.w @ x + state.bias
