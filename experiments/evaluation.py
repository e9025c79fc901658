"""Monte Carlo evaluation of the predictors, shared by the cardiac studies (the sweep, Fig. 11,
tuning): where traces come from (``TraceSource``: the template, a recorded cycle or trace), how a
predictor is set up for a condition (``predictor_setup``), and the jitted per-trace RMSE of a
batch (``batch_rmse_fn``, ``batch_checked_fn``; sharded over devices with a mesh).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mocomp.mocap.io import read_columns
from mocomp.mocap.template import fit_cycle, named_template
from mocomp.mocap.traces import cardiac_batch, make_condition, recorded_batch
from mocomp.models.predictors import batch_rmse_checked, make_predictor, rmse

from .config import ConfigError, conditions
from .sharding import shard_over_trials

def predictor_setup(pcfg, cond, dtype):
    """(predictor, params) for one condition; the EKF's sigma_R follows the sensor by default."""
    pred = make_predictor(pcfg.name, cond.sensor.rate_hz, **dict(pcfg.static))
    params = pred.default_params()
    values = dict(pcfg.params)
    if pcfg.name == "ekf" and "sigma_r" not in values:
        values["sigma_r"] = max(cond.sensor.sigma_mm, 1e-2)
    params = params._replace(**values)
    return pred, jax.tree.map(lambda v: jnp.asarray(v, dtype), params)


@functools.lru_cache(maxsize=None)
def batch_rmse_fn(pred, n_init: int, horizon: int):
    """Jitted per-trace RMSE over a batch (z, y: (n, T))."""
    def f(params, z, y):
        return jax.vmap(lambda zz, yy: rmse(pred, params, zz, yy, n_init, horizon))(z, y)

    return jax.jit(f)


@functools.lru_cache(maxsize=None)
def batch_checked_fn(pred, n_init: int, horizon: int, mesh=None, backend: str = "xla",
                     per_trace: bool = False):
    """Jitted per-trace (RMSE, sound) over a batch (z, y: (n, T)): see
    ``models.predictors.batch_rmse_checked`` (``per_trace``: one parameter set per trace).  With
    a ``mesh`` of several devices each device runs its share of the trials (``shard_map``: trials
    are independent, nothing is exchanged); ``n`` must then be a multiple of the device count
    (``shard_trials`` pads)."""
    def f(params, z, y):
        return batch_rmse_checked(pred, params, z, y, n_init, horizon, backend=backend,
                                  per_trace=per_trace)

    if mesh is not None and mesh.devices.size > 1:
        f = shard_over_trials(f, mesh, split_params=per_trace)
    return jax.jit(f)


@functools.lru_cache(maxsize=None)
def _template_batch_fn(duration_s: float, max_bpm: float, random_phase: bool):
    return jax.jit(lambda keys, t, tpl, cond: cardiac_batch(keys, t, tpl, cond, duration_s,
                                                           max_bpm, random_phase))


_recorded_batch_fn = jax.jit(recorded_batch, static_argnames=("random_offset",))


class TraceSource:
    """Makes (y, z) batches for one study: the template, a recorded cycle, or a recorded trace."""

    def __init__(self, cfg, dtype):
        self.cfg, self.dtype = cfg, dtype
        conds = conditions(cfg)
        # static bound on the beat rate over every condition (fixes the number of beats drawn)
        self.max_bpm = float(max(c.motion.bpm + max(0.0, c.motion.delta_bpm) for c in conds)
                             + 6 * max(c.motion.sigma_hr_bpm for c in conds) + 10)
        m = cfg.motion
        if m.source == "trace_csv":
            cols = read_columns(m.csv, ("t", "position"), min_rows=4)
            self.t_src = jnp.asarray(cols["t"], dtype)
            self.y_src = jnp.asarray(cols["position"], dtype)
            need = cfg.eval.init_s + cfg.eval.eval_s
            if cols["t"][-1] - cols["t"][0] < need - 1.0 / cfg.sensor.rate_hz:
                raise ConfigError(f"motion.csv = {m.csv!r} spans {cols['t'][-1] - cols['t'][0]:.3f} s; "
                                  f"the study needs {need:.3f} s (eval.init_s + eval.eval_s)")
        elif m.source == "cycle_csv":
            cols = read_columns(m.csv, ("t", "position"), min_rows=26, uniform=True)
            self.tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), fit_cycle(cols["t"], cols["position"]))
        else:
            self.tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), named_template(m.template))

    def job(self, keys, cond_cfg, t) -> tuple:
        """The jitted generator of one condition's (y, z) batch and its arguments, ``(fn, args)``:
        ``fn(*args)`` is the batch, and ``experiments.compile_pool.compiled_all`` can compile it
        beside the predictors' programs."""
        m, s = cond_cfg.motion, cond_cfg.sensor
        if m.source == "trace_csv":
            return _recorded_batch_fn, (keys, t, self.t_src, self.y_src, jnp.asarray(s.sigma_mm, self.dtype))
        cond = make_condition(m.bpm, m.delta_bpm, m.step_time_s, m.sigma_hr_bpm, s.sigma_mm,
                              m.amplitude_scale, dtype=self.dtype)
        duration = float(t.shape[0]) / s.rate_hz
        return _template_batch_fn(duration, self.max_bpm, m.random_phase), (keys, t, self.tpl, cond)

    def __call__(self, keys, cond_cfg, t):
        fn, args = self.job(keys, cond_cfg, t)
        return fn(*args)
