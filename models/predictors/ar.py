"""AR filter and fading-memory AR filter (Yuen et al. 2009, Sections 4.1.1-4.1.2).

Model, eq. (1):  y[k] = sum_{i=1..n} a_i y[k-i].
Estimator, eqs. (2)-(3) with the fading modification of 4.1.2:

    Z[k] = [z[k-n], ..., z[k-1]]                     (the paper prints k-n-1: one index too many)
    R[k] = f R[k-1] + Z[k]^T Z[k]
    a[k] = a[k-1] + R[k]^{-1} Z[k]^T (z[k] - Z[k] a[k-1])

f = 1 is the AR filter, 0 < f < 1 the fading AR filter.  Coefficients are stored oldest-first,
``coef[j]`` multiplies ``Z[k][j]``, i.e. ``coef[n - i] = a_i``.

Recursion.  We propagate P = R^{-1} (the rank-one recursive least squares form, O(n^2) a step
instead of an O(n^3) solve; algebraically the same recursion), in Potter's square-root form: the
state holds S with P = S S^T and, with phi = S^T Z^T, alpha = f + phi^T phi,

    K = S phi / alpha,      S <- (S - S phi phi^T / (alpha + sqrt(f alpha))) / sqrt(f),

which is exactly P <- (P - P Z^T Z P / (f + Z P Z^T)) / f (Sherman-Morrison of R <- f R + Z^T Z),
but P = S S^T stays symmetric positive semi-definite whatever the rounding and the arithmetic
spans the square root of P's condition number.  Why: on a noise-free or nearly noise-free trace
the windows span only the few dimensions of the heart's harmonics, P grows (by 1/f a step, for
f < 1) in the others and the plain update P - u u^T / denom cancels catastrophically -- it lost
positivity and returned NaN in 20/20 float32 trials at sigma_R <= 0.001 mm and on ~97 % of the
samples of a noiseless 10-minute trace, in float64 too.  As a bound on that wind-up, trace(P) is
capped at n / delta, the largest value it can have at the start (P(0) <= (delta I)^{-1}, below):
S is scaled down when the cap is reached.  The trace of the update is taken in closed form,
trace(P') = (|S|^2 - |P Z^T|^2 / alpha) / f, so that one pass over S writes the capped S'
instead of a reduction over the new S and a second rescaling pass (on an H200 at 10^5 traces, 1.75
against 1.55 x 10^8 trace-steps/s; BENCHMARKS.md, "A sixth H200 lease").  For f = 1 trace(P) never
grows, and at any noise level
of the paper's figures the cap is never reached, so the recursion is eqs. (2)-(3) unchanged.

Initialisation: the paper starts from R[0] = 0, a[0] = 0, where R is singular for the first n
steps.  Running (2)-(3) exactly keeps R[k] a[k] = sum_j f^(k-j) Z[j]^T z[j], so ``init`` solves
that batch system over the history directly, with a ridge delta = ``ridge * trace(R) / n`` added
to R (the classical RLS start P(0) = (delta I)^{-1}; it only matters when the history is not
persistently exciting, e.g. a noiseless sum of fewer than n/2 sinusoids), by the eigenvalues of
R (S = V diag(lambda)^(-1/2), eigenvalues floored at delta against rounding).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import XLAOnly
from .options import OptionSpec, param, static


class ARParams(NamedTuple):
    fading: jax.Array  # f in (0, 1]


class ARState(NamedTuple):
    """P = sqrt_cov @ sqrt_cov.T is positive semi-definite by construction, so a sound AR state
    is a finite one (``base.state_is_sound`` checks the leaves)."""

    coef: jax.Array      # (n,) oldest-first AR coefficients
    sqrt_cov: jax.Array  # (n, n) S, P = R^{-1} = S S^T
    window: jax.Array    # (n,) the last n measurements, oldest first
    trace_cap: jax.Array  # () the bound n / delta on trace(P)


def _windows(history: jax.Array, n: int) -> jax.Array:
    """Rows Z[k] = history[k-n:k] for k = n .. N-1."""
    idx = jnp.arange(history.shape[0] - n)[:, None] + jnp.arange(n)[None, :]
    return history[idx]


@dataclass(frozen=True)
class ARPredictor(XLAOnly):
    """AR(n) predictor with a recursive (optionally fading-memory) least-squares estimator."""

    order: int = 30
    rate_hz: float = 28.0
    default_fading: float = 1.0
    ridge: float = 1e-6
    name: str = "ar"

    @classmethod
    def options(cls) -> dict[str, OptionSpec]:
        """Model order n (eq. 1) and the fading factor f of Section 4.1.2."""
        return {"order": static(1, 200, "n, the AR model order of eq. (1)"),
                "fading": param(0.0, 1.0, False, True, "logit", "fading factor f (1: the AR filter)")}

    def default_params(self) -> ARParams:
        return ARParams(fading=jnp.asarray(self.default_fading))

    def min_history(self) -> int:
        return 2 * self.order + 1

    @property
    def cpu_traces_per_block(self) -> int:
        """Traces per block of a batch on the CPU (``base.blocked_vmap``): as many float32 square
        roots S (n x n) as fill 2 MiB, the L2 of the 2-core CPU (582 for n = 30).  There, at 10^4
        traces, the AR ran 1.8x and the fading AR 1.6x faster in blocks (BENCHMARKS.md)."""
        return max(64, (2 << 20) // (4 * self.order * self.order))

    def init(self, params: ARParams, history: jax.Array) -> ARState:
        n = self.order
        dtype = history.dtype
        zmat = _windows(history, n)
        target = history[n:]
        f = jnp.asarray(params.fading, dtype)
        weights = f ** jnp.arange(zmat.shape[0] - 1, -1, -1, dtype=dtype)
        r_mat = (zmat * weights[:, None]).T @ zmat
        delta = self.ridge * jnp.trace(r_mat) / n
        r_mat = r_mat + delta * jnp.eye(n, dtype=dtype)
        rhs = (zmat * weights[:, None]).T @ target
        lam, vec = jnp.linalg.eigh(r_mat)
        lam = jnp.maximum(lam, delta)
        coef = vec @ ((vec.T @ rhs) / lam)
        return ARState(coef=coef, sqrt_cov=vec / jnp.sqrt(lam), window=history[-n:],
                       trace_cap=(n / delta).astype(dtype))

    def step(self, params: ARParams, state: ARState, z: jax.Array) -> ARState:
        """Eqs. (2)-(3) in Potter's square-root form (module docstring), trace(P) capped."""
        f = jnp.asarray(params.fading, state.coef.dtype)
        zrow = state.window
        phi = state.sqrt_cov.T @ zrow
        pz = state.sqrt_cov @ phi                              # P Z^T
        alpha = f + phi @ phi                                  # f + Z P Z^T
        gamma = 1.0 / (alpha + jnp.sqrt(f * alpha))
        # trace(P') = (trace(P) - |P Z^T|^2 / alpha) / f, trace(P) = |S|^2 of the current S (no
        # drift), so the cap's scale folds into the one pass that writes S'.
        trace = (jnp.sum(state.sqrt_cov * state.sqrt_cov) - (pz @ pz) / alpha) / f
        cap = jnp.where(trace > state.trace_cap, jnp.sqrt(state.trace_cap / trace), 1.0)
        sqrt_cov = (state.sqrt_cov - jnp.outer(gamma * pz, phi)) / jnp.sqrt(f) * cap
        gain = pz / alpha                                      # R[k]^{-1} Z[k]^T
        coef = state.coef + gain * (z - zrow @ state.coef)     # eq. (3)
        window = jnp.concatenate([zrow[1:], jnp.reshape(z, (1,)).astype(zrow.dtype)])
        return ARState(coef=coef, sqrt_cov=sqrt_cov, window=window, trace_cap=state.trace_cap)
    def predict(self, params: ARParams, state: ARState, k: int) -> jax.Array:
        """Iterate eq. (1) k times, feeding predictions back in place of future samples."""

        def body(_, w):
            y_hat = w @ state.coef
            return jnp.concatenate([w[1:], y_hat[None]])

        window = jax.lax.fori_loop(0, k, body, state.window)
        return window[-1]
