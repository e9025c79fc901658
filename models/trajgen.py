"""Online jerk-limited trajectory generator and the command-pipeline latency of the radiosurgery
arm (Schweikard et al. 2000, "Accuracy of Motion Tracking"; ``models.arm`` uses both).

An industrial robot does not jump to each new set-point it receives: its controller's trajectory
generator moves a reference toward the latest target within velocity, acceleration and jerk
limits, and the joint servos follow that reference.  Here the generator is a cascade of three
loops on each Cartesian axis (one control period dt, semi-implicit Euler)::

    v* = lim(v_max, (r - p) / T)          position loop, time constant T
    a* = lim(a_max, k_vel (v* - v))       velocity loop
    j  = lim(j_max, k_acc (a* - a))       acceleration loop -> jerk
    a += dt j;   v += dt a;   p += dt v

with the smooth limit lim(c, x) = c tanh(x / c) (slope 1 at 0, |lim| < c, differentiable
everywhere, like the softplus end stops of ``models.mci``).  Inside the limits it is the linear
filter s^3 + k_acc s^2 + k_acc k_vel s + k_acc k_vel / T (stable for k_acc > 1 / T); a ramp of
speed V is followed with the constant error V T (the inner loops have no steady error at constant
velocity), so T is the generator's ramp lag.  |j| < j_max always; |a| <= a_max is kept exactly
(each step moves a toward a* by at most the fraction k_acc dt < 1); v is limited through v*.
The nested saturated loops are stable only while the position loop is slow against what the
saturated inner loops deliver: with the KR 240-class limits (a_max 2 m/s^2, j_max 20 m/s^3) and
T = 0.22 s a 5 cm step (the whole envelope) is followed without overshoot, at T = 0.1 s it
overshoots by 60 %, at T = 0.05 s a 2 cm step oscillates (a braking-aware square-root law for v*
would be needed for such fast generators; the fitted T is 0.22 s).

Pipeline latency (``PipelineLatency``): the target reaches the generator as a pure delay of the
mean latencies of the chain -- IR tracking at ``ir_rate_hz`` (a frame is on average half a frame
old when read, plus the localiser's processing frames), and the robot's command cycle (one cycle
of transfer plus half a cycle of hold), e.g. 12 ms for KUKA RSI's IPO mode (4 ms in IPO_FAST).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class TrajGenParams(NamedTuple):
    """Generator parameters (array leaves; SI units)."""

    tau_s: jax.Array   # T, position-loop time constant = ramp lag (s)
    k_vel: jax.Array   # 1/s, velocity-loop gain
    k_acc: jax.Array   # 1/s, acceleration-loop gain
    v_max: jax.Array   # m/s, per axis
    a_max: jax.Array   # m/s^2
    j_max: jax.Array   # m/s^3


class TrajGenState(NamedTuple):
    p: jax.Array  # (..., 3) reference position (m)
    v: jax.Array  # reference velocity (m/s)
    a: jax.Array  # reference acceleration (m/s^2)


def smooth_limit(x, c):
    """c tanh(x / c): x near 0, never beyond +-c, smooth (gradients flow through the limit)."""
    return c * jnp.tanh(x / c)


def trajgen_rates(s: TrajGenState, r, prm: TrajGenParams):
    """(v*, a*, j) of the three loops at state ``s`` toward the target ``r`` (module docstring)."""
    v_star = smooth_limit((r - s.p) / prm.tau_s, prm.v_max)
    a_star = smooth_limit(prm.k_vel * (v_star - s.v), prm.a_max)
    j = smooth_limit(prm.k_acc * (a_star - s.a), prm.j_max)
    return v_star, a_star, j


def trajgen_step(s: TrajGenState, r, prm: TrajGenParams, dt) -> tuple[TrajGenState, jax.Array]:
    """One control period toward the latest target ``r``: (new state, jerk applied)."""
    _, _, j = trajgen_rates(s, r, prm)
    a = s.a + dt * j
    v = s.v + dt * a
    p = s.p + dt * v
    return TrajGenState(p=p, v=v, a=a), j


def trajgen_run(r: jax.Array, s0: TrajGenState, prm: TrajGenParams, dt) -> TrajGenState:
    """The generator over a target sequence ``r`` (T, ...): the states after every period."""
    def body(s, rk):
        s, _ = trajgen_step(s, rk, prm, dt)
        return s, s

    return jax.lax.scan(body, s0, r)[1]


def trajgen_numpy(r: np.ndarray, prm: dict, dt: float, p0=None) -> np.ndarray:
    """Generator positions (T, ...) for targets ``r`` in float64 NumPy (the same equations; used
    by the lag calibration, which needs no MJX).  ``prm``: the ``TrajGenParams`` fields as floats;
    starts at rest at ``p0`` (default r[0])."""
    r = np.asarray(r, float)
    p = np.array(r[0] if p0 is None else p0, float)
    v, a = np.zeros_like(p), np.zeros_like(p)
    lim = lambda c, x: c * np.tanh(x / c)  # noqa: E731
    out = np.empty_like(r)
    for k in range(r.shape[0]):
        v_star = lim(prm["v_max"], (r[k] - p) / prm["tau_s"])
        a_star = lim(prm["a_max"], prm["k_vel"] * (v_star - v))
        a = a + dt * lim(prm["j_max"], prm["k_acc"] * (a_star - a))
        v = v + dt * a
        p = p + dt * v
        out[k] = p
    return out


@dataclass(frozen=True)
class PipelineLatency:
    """Mean latencies of the tracking chain (s), summed into the pure delay ahead of the
    generator.  Defaults: IR tracking at 60 Hz with one frame of processing (the paper's IGT
    FlashPoint 5000 class; "60+ Hz"), a 12 ms robot command cycle (KUKA RSI IPO
    mode: the KR C controller's interpolation cycle)."""

    ir_rate_hz: float = 60.0
    ir_processing_frames: float = 1.0
    command_cycle_s: float = 0.012

    def parts(self) -> dict:
        f = 1.0 / self.ir_rate_hz
        return {"ir_sample_age_s": 0.5 * f, "ir_processing_s": self.ir_processing_frames * f,
                "command_transfer_s": self.command_cycle_s, "command_hold_s": 0.5 * self.command_cycle_s}

    def total_s(self) -> float:
        return float(sum(self.parts().values()))
