"""What the two studies of the MJX radiosurgery arm (``models.arm``) share: the compiled batch
rollout and the Table 1 calibration of its lag (Schweikard et al. 2000).

``robot_lag`` (Table 1, Fig. 13) fits the one free parameter of the arm's controller (the
trajectory generator's time constant T; every other parameter is an input) to the paper's RMS
errors and time lags and runs the arm; ``arm_tracking`` makes the same fit from the same Table 1
config and lets the arm follow a predicted internal target.  Both run
every rollout through one ``jit(vmap(arm.rollout))`` made once per process and dtype.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mocomp.models import arm, trajgen


def unit(v) -> np.ndarray:
    """``v`` normalised (a world direction of a config)."""
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def make_runner(a: arm.Arm, center):
    """jit(vmap) of ``arm.rollout`` over (targets (B, T, 3), gains and start poses (B, 6) with a
    leading B axis): one compilation for every run of the same shape."""
    return jax.jit(jax.vmap(lambda tt, gg, qq: arm.rollout(a, tt, qq, gg, center)))


_RUNNERS: dict = {}


def arm_runner(dtype, center) -> tuple[arm.Arm, object]:
    """(arm, ``make_runner``) for ``dtype`` and the nominal target ``center``, made once per
    process: a later study (or a resumed one) in the same process reuses the compilation."""
    key = (jnp.dtype(dtype).name, tuple(np.asarray(center, float).tolist()))
    if key not in _RUNNERS:
        a = arm.make_arm(dtype)
        _RUNNERS[key] = a, make_runner(a, jnp.asarray(center, dtype))
    return _RUNNERS[key]


def stack_gains(g: arm.TrackGains, b: int) -> arm.TrackGains:
    """``g`` with a leading batch axis of ``b`` (one row per rollout)."""
    return jax.tree.map(lambda v: jnp.broadcast_to(v, (b,) + jnp.shape(v)), g)


def latency(controller) -> trajgen.PipelineLatency:
    """The pipeline latency of a ``[controller]`` section (IR rate and processing, command cycle)."""
    return trajgen.PipelineLatency(ir_rate_hz=controller.ir_rate_hz,
                                   ir_processing_frames=controller.ir_processing_frames,
                                   command_cycle_s=controller.command_cycle_s)


def controller_values(controller, tau_s: float, latency_s: float | None = None) -> dict:
    """``arm.gain_values`` with the inputs of a ``[controller]`` section: pipeline latency
    (``latency``; or ``latency_s``), generator limits and inner gains, joint servo, IK; ``tau_s``
    is the generator time constant (the fitted parameter)."""
    c = controller
    lat = latency(c).total_s() if latency_s is None else latency_s
    return arm.gain_values(lat, tau_s, v_max=c.v_max_m_s, a_max=c.a_max_m_s2, j_max=c.j_max_m_s3,
                           k_vel=c.k_vel, k_acc=c.k_acc, kv_pos=c.kv_pos, omega_vel=c.omega_vel,
                           k_ff=c.k_ff, k_task=c.k_task, damping_dls=c.damping_dls)


def controller_gains(controller, tau_s: float, dtype, latency_s: float | None = None) -> arm.TrackGains:
    """``controller_values`` as ``arm.TrackGains`` of ``dtype``."""
    return arm.TrackGains(**{k: jnp.asarray(v, dtype)
                             for k, v in controller_values(controller, tau_s, latency_s).items()})


def fit_table1(t1, dt: float) -> tuple[arm.GeneratorFit, dict]:
    """The one parameter fitted to Table 1 -- the generator time constant T
    (``arm.fit_generator_tau``) to the numbers of ``paper.fit_to``, every other parameter an
    input of the robot_lag config ``t1``
    -- and the predicted ramp lag of each stage (``arm.predicted_ramp_lag_s``)."""
    from .studies.robot_lag import table1_ids

    mt, pp, c = t1.motion_table, t1.paper, t1.controller
    g = controller_values(c, 0.2)
    use = [rid in pp.fit_to for rid in table1_ids(mt.speeds_mm_s)]
    fit = arm.fit_generator_tau(mt.speeds_mm_s, pp.rms_mm, pp.lag_s, mt.stroke_mm, mt.duration_s,
                                mt.settle_s, dt, g, bounds=tuple(c.tau_bounds_s), use=use)
    return fit, arm.predicted_ramp_lag_s({**g, "tau_s": fit.tau_s})
