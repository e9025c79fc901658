"""The EKF of Section 4.1.3 with a known heart rate (Yuen et al. 2009, Section 7; an ablation).

Section 7: "ECG information could be used to obtain direct measurements of heart rate ... perfect
knowledge of omega(t) turns this into a linear estimation problem (6)".  Here omega is not
estimated: the state's omega is overwritten with the true instantaneous rate ``w`` (rad/s) at
every sample, and its variance and cross-covariances are zero (q_omega = 0), so the remaining
states [c, r_1..r_m, theta_1..theta_m] are filtered exactly as in ``FourierEKF.step``:

    x(t_j | t_j) = step(x(t_{j-1}) with omega := w_{j-1}, z_j),  then omega := w_j,

and a k-step prediction from t_j advances theta_i by i * w_j * k dt (``FourierEKF.predict``).
Comparing this filter with the normal one on the same traces splits the EKF's error into the part
due to estimating the rate and the rest (noise, the template's harmonics above m, amplitude and
phase process noise).  The start is the paper's (FFT + least squares of eq. (6) on the first N
samples); only the filtering after it uses the known rate.  An analysis tool, not a predictor of
the registry: it needs the true rate, which a measurement never gives.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import EKFParams, EKFState, FourierEKF


def with_rate(ekf: FourierEKF, state: EKFState, omega: jax.Array) -> EKFState:
    """``state`` with omega := ``omega`` and its row / column of P zeroed (omega known)."""
    j = ekf.harmonics + 1
    cov = state.cov.at[j, :].set(0.0).at[:, j].set(0.0)
    return state._replace(x=state.x.at[j].set(omega.astype(state.x.dtype)), cov=cov)


def known_rate_step(ekf: FourierEKF, params: EKFParams, state: EKFState, z: jax.Array,
                    w_prev: jax.Array, w_now: jax.Array) -> EKFState:
    """One Section 4.1.3 update with omega known: propagate at ``w_prev`` (the rate at t_{j-1}),
    absorb ``z`` (at t_j), and leave omega = ``w_now`` (the rate at t_j)."""
    p0 = params._replace(q_omega=jnp.zeros_like(params.q_omega))
    out = ekf.step(p0, with_rate(ekf, state, w_prev), z)
    return with_rate(ekf, out, w_now)


def known_rate_rollout(ekf: FourierEKF, params: EKFParams, z: jax.Array, w: jax.Array,
                       n_init: int, horizon: int) -> jax.Array:
    """``base.rollout`` of the known-rate filter: predictions of samples ``n_init ..`` of one
    trace ``z`` (T,), whose true rate at each sample is ``w`` (T,) rad/s.

    Started as the paper's filter on ``z[:N]`` (N = ``ekf.n_init``); every later sample is
    absorbed by ``known_rate_step``; the prediction of sample s uses measurements up to
    s - horizon only (as ``rollout``)."""
    if ekf.relock_every:
        raise ValueError("known_rate_rollout: relock_every must be 0 (the rate is known)")
    n0 = ekf.n_init
    start = n_init - horizon + 1
    if start < n0:
        raise ValueError(f"known_rate_rollout: n_init - horizon + 1 = {start} < N = {n0}")
    state = with_rate(ekf, ekf.init_from_samples(params, z[:n0]), w[n0 - 1])

    def body(s, inp):
        zz, wp, wn = inp
        pred = ekf.predict(params, s, horizon)
        return known_rate_step(ekf, params, s, zz, wp, wn), pred

    _, preds = jax.lax.scan(body, state, (z[n0:], w[n0 - 1:-1], w[n0:]))
    # the prediction emitted before absorbing z[j] (j = n0 + index) targets j - 1 + horizon
    lo = start - n0
    return preds[lo:lo + z.shape[0] - n_init]
