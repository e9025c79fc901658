"""AR filter and fading-memory AR filter (Yuen et al. 2009, Sections 4.1.1-4.1.2).

Model, eq. (1):  y[k] = sum_{i=1..n} a_i y[k-i].
Estimator, eqs. (2)-(3) with the fading modification of 4.1.2:

    Z[k] = [z[k-n], ..., z[k-1]]                     (the paper prints k-n-1: one index too many)
    R[k] = f R[k-1] + Z[k]^T Z[k]
    a[k] = a[k-1] + R[k]^{-1} Z[k]^T (z[k] - Z[k] a[k-1])

f = 1 is the AR filter, 0 < f < 1 the fading AR filter.  We propagate P = R^{-1} by the
Sherman-Morrison identity (the rank-one recursive least squares form, O(n^2) a step instead of
an O(n^3) solve); it is algebraically the same recursion.  Coefficients are stored oldest-first,
``coef[j]`` multiplies ``Z[k][j]``, i.e. ``coef[n - i] = a_i``.

Initialisation: the paper starts from R[0] = 0, a[0] = 0, where R is singular for the first n
steps.  Running (2)-(3) exactly keeps R[k] a[k] = sum_j f^(k-j) Z[j]^T z[j], so ``init`` solves
that batch system over the history directly, with a ridge ``ridge * trace(R) / n`` added to R
(the classical RLS start P(0) = (delta I)^{-1}; it only matters when the history is not
persistently exciting, e.g. a noiseless sum of fewer than n/2 sinusoids).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp


class ARParams(NamedTuple):
    fading: jax.Array  # f in (0, 1]


class ARState(NamedTuple):
    coef: jax.Array   # (n,) oldest-first AR coefficients
    cov: jax.Array    # (n, n) P = R^{-1}
    window: jax.Array  # (n,) the last n measurements, oldest first


def _windows(history: jax.Array, n: int) -> jax.Array:
    """Rows Z[k] = history[k-n:k] for k = n .. N-1."""
    idx = jnp.arange(history.shape[0] - n)[:, None] + jnp.arange(n)[None, :]
    return history[idx]


@dataclass(frozen=True)
class ARPredictor:
    """AR(n) predictor with a recursive (optionally fading-memory) least-squares estimator."""

    order: int = 30
    rate_hz: float = 28.0
    default_fading: float = 1.0
    ridge: float = 1e-6
    name: str = "ar"

    def default_params(self) -> ARParams:
        return ARParams(fading=jnp.asarray(self.default_fading))

    def min_history(self) -> int:
        return 2 * self.order + 1

    def init(self, params: ARParams, history: jax.Array) -> ARState:
        n = self.order
        dtype = history.dtype
        zmat = _windows(history, n)
        target = history[n:]
        f = jnp.asarray(params.fading, dtype)
        weights = f ** jnp.arange(zmat.shape[0] - 1, -1, -1, dtype=dtype)
        r_mat = (zmat * weights[:, None]).T @ zmat
        r_mat = r_mat + self.ridge * jnp.trace(r_mat) / n * jnp.eye(n, dtype=dtype)
        rhs = (zmat * weights[:, None]).T @ target
        cov = jnp.linalg.inv(r_mat)
        cov = 0.5 * (cov + cov.T)
        coef = jnp.linalg.solve(r_mat, rhs)
        return ARState(coef=coef, cov=cov, window=history[-n:])

    def step(self, params: ARParams, state: ARState, z: jax.Array) -> ARState:
        f = params.fading
        zrow = state.window
        pz = state.cov @ zrow
        denom = f + zrow @ pz
        cov = (state.cov - jnp.outer(pz, pz) / denom) / f  # (f R + Z^T Z)^{-1}
        cov = 0.5 * (cov + cov.T)
        gain = cov @ zrow                                      # R[k]^{-1} Z[k]^T
        coef = state.coef + gain * (z - zrow @ state.coef)     # eq. (3)
        window = jnp.concatenate([zrow[1:], jnp.reshape(z, (1,)).astype(zrow.dtype)])
        return ARState(coef=coef, cov=cov, window=window)

    def predict(self, params: ARParams, state: ARState, k: int) -> jax.Array:
        """Iterate eq. (1) k times, feeding predictions back in place of future samples."""

        def body(_, w):
            y_hat = w @ state.coef
            return jnp.concatenate([w[1:], y_hat[None]])

        window = jax.lax.fori_loop(0, k, body, state.window)
        return window[-1]
