"""Gradient tuning of the predictors' noise terms (Yuen et al. 2009 set them "through
experimentation", Section 4.2).

For every predictor of ``[predictors.*]`` and every condition of ``[conditions.*]``, the tunable
params (``tune = [...]``, default all of ``models.tuning.spec_for(<predictor>)``) are tuned by
optax on the ``data.horizon``-step prediction RMSE of that condition's training traces, and once
on a mixed training set (the conditions with ``in_mixed = true``, equal shares).  Every parameter
set -- hand-tuned (the config's values, the paper's; the EKF's sigma_r = the condition's
sigma_R), per condition, mixed -- is then evaluated on held-out traces of every condition (other
keys, and for RR traces other synthetic subjects).  Training, held-out and mixed-set keys come
from different ``fold_in`` streams of the seed (``tune_common.stream_keys``).

Pieces: each predictor's optimisation per training set (``tune_<predictor>_<set>``; its optimizer
state saved every ``optim.save_every`` steps) and each held-out evaluation
(``eval_<predictor>_<condition>_<setting>``).

Result set: ``<name>.csv`` (one row per predictor x condition x setting), ``<name>_loss.csv``
(loss curves), ``<name>.json`` (config, the tuned params of every training set), plot
``<name>_loss.png``.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..config import ConfigError, field_range
from ..schema import NAME_DOC, Common, parse
from ..study import Results, ResultFiles, RunContext, Study
from ..tune_common import TuneOptim, dump_tune_predictor, parse_tune_predictor

COLUMNS = ["study", "predictor", "condition", "setting", "trained_on", "held_out_condition", "bpm",
           "delta_bpm", "sigma_hr_bpm", "rr_synthetic", "sigma_mm", "horizon", "rmse_mean_mm",
           "rmse_std_mm", "rmse_sem_mm", "n", "n_diverged", "train_loss_start", "train_loss_tuned"]
SETTINGS = ("hand", "per_condition", "mixed")


@dataclass(frozen=True)
class TuneData:
    rate_hz: float = field(default=28.0, metadata=field_range(1.0, 10000.0, doc="sample rate (Hz)"))
    init_s: float = field(default=30.0, metadata=field_range(0.0, 1e4, False, True, doc="data to initialise (s)"))
    eval_s: float = field(default=10.0, metadata=field_range(0.0, 1e4, False, True, doc="scored span (s)"))
    horizon: int = field(default=3, metadata=field_range(1, 1000, doc="samples ahead (3: 82 ms at 28 Hz)"))
    train_traces: int = field(default=128, metadata=field_range(1, 100000, doc="training traces per condition"))
    mixed_traces: int = field(default=128, metadata=field_range(1, 100000, doc="traces of the mixed training set"))
    eval_traces: int = field(default=500, metadata=field_range(1, 1000000, doc="held-out traces per condition"))
    eval_chunk: int = field(default=500, metadata=field_range(1, 1000000, doc="held-out traces evaluated at once"))

    @property
    def n_init(self) -> int:
        return int(math.floor(self.init_s * self.rate_hz + 1e-9))


@dataclass(frozen=True)
class TuneCondition:
    """Heart-rate and noise condition; ``rr_synthetic`` replaces the rate model by RR series of
    fresh synthetic subjects (``mocap.rr_synth``, one subject per trace)."""

    bpm: float = field(default=60.0, metadata=field_range(20.0, 240.0, doc="heart rate (bpm)"))
    delta_bpm: float = field(default=0.0, metadata=field_range(-60.0, 60.0, doc="step change of rate"))
    step_time_s: float = field(default=30.0, metadata=field_range(0.0, 1e5, doc="time of the step (s)"))
    sigma_hr_bpm: float = field(default=0.0, metadata=field_range(0.0, 30.0, doc="beat-to-beat rate std"))
    sigma_mm: float = field(default=1.3, metadata=field_range(0.0, 50.0, doc="measurement noise sigma_R (mm)"))
    rr_synthetic: bool = field(default=False, metadata={"doc": "RR-modulated synthetic subjects"})
    in_mixed: bool = field(default=True, metadata={"doc": "part of the mixed training set"})


def _parse_conditions(raw, path: str) -> tuple:
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{path} must hold at least one table, e.g. [{path}.fixed_60]")
    for k in raw:
        if not k.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"{path}.{k}: a condition name is letters, digits, '_' or '-' (it names pieces)")
    return tuple((k, parse(TuneCondition, v, f"{path}.{k}")) for k, v in raw.items())


def _dump_conditions(conds: tuple) -> dict:
    from ..schema import to_dict

    return {k: to_dict(c) for k, c in conds}


def _parse_predictors(raw, path: str) -> tuple:
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{path} must hold at least one table, e.g. [{path}.ekf]")
    return tuple(parse_tune_predictor(n, d, f"{path}.{n}") for n, d in raw.items())


@dataclass(frozen=True)
class TunePredictorConfig(Common):
    """``kind = "tune_predictor"``: predictors x conditions, tuned per condition and mixed."""

    name: str = field(default="tune", metadata={"doc": NAME_DOC, "pattern": "name"})
    data: TuneData = TuneData()
    optim: TuneOptim = TuneOptim()
    conditions: tuple = field(default=(), metadata={
        "parse": _parse_conditions, "dump": _dump_conditions,
        "doc": "condition tables [conditions.<name>] (bpm, delta_bpm, sigma_mm, rr_synthetic, ...)"})
    predictors: tuple = field(default=(), metadata={
        "parse": _parse_predictors, "dump": lambda ps: {p.name: dump_tune_predictor(p) for p in ps},
        "doc": "predictor tables [predictors.<name>] with their options and tune = [...]"})


def validate(cfg: TunePredictorConfig) -> None:
    """Checks across fields: conditions and predictors given, a mixed set, a scored sample, the
    predictors' initialisation, harmonics below the Nyquist rate of every condition."""
    from mocomp.models.predictors import make_predictor

    d = cfg.data
    if not cfg.conditions:
        raise ConfigError("conditions must hold at least one table, e.g. [conditions.fixed_60]")
    if not any(c.in_mixed for _, c in cfg.conditions):
        raise ConfigError("conditions: no condition has in_mixed = true; the mixed set would be empty")
    if not cfg.predictors:
        raise ConfigError("predictors must hold at least one table, e.g. [predictors.ekf]")
    n_init = d.n_init
    if int(math.floor((d.init_s + d.eval_s) * d.rate_hz + 1e-9)) - n_init < 1:
        raise ConfigError(f"data.eval_s = {d.eval_s} holds no sample at {d.rate_hz} Hz")
    for p in cfg.predictors:
        pred = make_predictor(p.name, d.rate_hz, **dict(p.config.static))
        if n_init - d.horizon + 1 < pred.min_history():
            raise ConfigError(f"data.init_s = {d.init_s}: predictors.{p.name} needs "
                              f"{pred.min_history()} samples of history plus horizon {d.horizon} - 1")
        m = getattr(pred, "harmonics", None)
        for cname, c in cfg.conditions:
            fastest = c.bpm + max(0.0, c.delta_bpm) + 4 * c.sigma_hr_bpm + (40.0 if c.rr_synthetic else 0.0)
            if m is not None and m * fastest / 60.0 >= d.rate_hz / 2:
                raise ConfigError(f"predictors.{p.name}.harmonics = {m}: above the Nyquist rate "
                                  f"for conditions.{cname} ({fastest:g} bpm)")


def run(cfg: TunePredictorConfig, ctx: RunContext) -> Results:
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.models import tuning
    from mocomp.models.predictors import make_predictor

    from ..tune_common import (condition_traces, curve_rows, evaluate, hand_params, make_optimizer,
                               mixed_set, optimize_piece, stream_keys, summary)

    t_start = time.perf_counter()
    d, o = cfg.data, cfg.optim
    n_init = d.n_init
    dtype = ctx.dtype
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    t = sample_times(d.init_s + d.eval_s, d.rate_hz, dtype)
    # traces are made on first use only (a resumed run may need none of them)
    train, held = {}, {}
    for i, (cname, c) in enumerate(cfg.conditions):
        train[cname] = functools.cache(lambda i=i, c=c: condition_traces(
            stream_keys(cfg.seed, 0, i, d.train_traces), c, t, tpl, dtype))
        held[cname] = functools.cache(lambda i=i, c=c: condition_traces(
            stream_keys(cfg.seed, 1, i, d.eval_traces), c, t, tpl, dtype))
    mixed_names = [k for k, c in cfg.conditions if c.in_mixed]
    mixed = functools.cache(lambda: mixed_set(
        [condition_traces(stream_keys(cfg.seed, 2, i, d.mixed_traces), c, t, tpl, dtype)
         for i, (k, c) in enumerate(cfg.conditions) if c.in_mixed], d.mixed_traces))
    ls = tuning.LossSpec(n_init, d.horizon, o.loss, o.checkpoint, o.chunk, o.penalty, o.trace_clip)
    sigma_mixed = float(np.mean([c.sigma_mm for _, c in cfg.conditions if c.in_mixed]))
    optimizer = make_optimizer(o, o.lr, o.steps)
    n_cond = len(cfg.conditions)
    ctx.expect(len(cfg.predictors) * (n_cond + 1 + n_cond * len(SETTINGS)))
    curves, rows, tuned = [], [], {}
    for tp in cfg.predictors:
        pc = tp.config
        pred = make_predictor(pc.name, d.rate_hz, **dict(pc.static))
        spec = tuning.spec_for(pc.name, tp.tune)
        sets = {}  # training set name -> (params, result)
        runs = [(cname, train[cname], c.sigma_mm, d.train_traces) for cname, c in cfg.conditions]
        runs.append(("mixed", mixed, sigma_mixed, d.mixed_traces))
        for set_name, data, sigma, n_traces in runs:
            start = hand_params(pred, pc, sigma, dtype)
            vg = tuning.make_value_and_grad(tuning.predictor_loss_fn(pred, start, spec, ls), ls.penalty,
                                            ls.trace_clip)
            label = (f"tune {pc.name} on {set_name} ({n_traces} traces, {t.shape[0] - 1} filter steps, "
                     f"{o.steps} steps of {o.optimizer})")
            theta, res, secs = optimize_piece(
                ctx, f"tune_{pc.name}_{set_name}", vg, tuning.to_unconstrained(start, spec), optimizer,
                o.steps, lambda data=data: (data()[1], data()[0]), o, label)
            params = tuning.from_unconstrained(theta, start, spec)
            sets[set_name] = (params, res)
            curves += curve_rows(pc.name, set_name, res)
            tuned.setdefault(pc.name, {})[set_name] = {
                "start": tuning.params_dict(start), "tuned": tuning.params_dict(params),
                "tuned_fields": list(spec), "loss_start": float(res.losses[0]),
                "loss_tuned": float(res.losses[res.best_step]), "best_step": res.best_step,
                "seconds": secs}
            ctx.log(f"[{cfg.name}] {pc.name}/{set_name}: train loss {res.losses[0]:.4f} -> "
                    f"{res.losses[res.best_step]:.4f}")
        for cname, c in cfg.conditions:
            settings = [("hand", hand_params(pred, pc, c.sigma_mm, dtype), None),
                        ("per_condition", *sets[cname]), ("mixed", *sets["mixed"])]
            for setting, params, res in settings:
                def compute(params=params, cname=cname):
                    y_ev, z_ev = held[cname]()
                    return {"rmse": evaluate(pred, params, y_ev, z_ev, n_init, d.horizon, d.eval_chunk)}

                r = ctx.piece(f"eval_{pc.name}_{cname}_{setting}", compute,
                              f"held-out {pc.name} {cname} {setting}")["rmse"]
                row = {"study": cfg.name, "predictor": pc.name, "condition": cname, "setting": setting,
                       "trained_on": {"hand": "-", "per_condition": cname, "mixed": "+".join(mixed_names)}[setting],
                       "held_out_condition": setting == "mixed" and not c.in_mixed,
                       "bpm": c.bpm, "delta_bpm": c.delta_bpm, "sigma_hr_bpm": c.sigma_hr_bpm,
                       "rr_synthetic": c.rr_synthetic, "sigma_mm": c.sigma_mm, "horizon": d.horizon,
                       **summary(r),
                       "train_loss_start": float(res.losses[0]) if res is not None else float("nan"),
                       "train_loss_tuned": float(res.losses[res.best_step]) if res is not None else float("nan")}
                rows.append(row)
                ctx.log(f"[{cfg.name}] held-out {pc.name} {cname} {setting}: {row['rmse_mean_mm']:.4f} mm "
                        f"(diverged {row['n_diverged']})")
    table = pd.DataFrame(rows, columns=COLUMNS)
    pivot = table.pivot_table(index=["predictor", "condition"], columns="setting", values="rmse_mean_mm",
                              sort=False, dropna=False)[list(SETTINGS)].reset_index()
    pivot.columns.name = None
    return Results(
        tables={"": table, "_loss": pd.DataFrame(curves)},
        meta={"keys": {"seed": cfg.seed, "derivation": (
                  "stream_keys(seed, stream, condition index, n): stream 0 training, 1 held-out, "
                  "2 mixed set")},
              "runtime_s": time.perf_counter() - t_start, "params": tuned},
        summary=pivot)


def plot(files: ResultFiles) -> list:
    from ..tune_common import plot_curves

    curves = files.table("_loss")
    return [plot_curves(curves, files.plot_path("_loss"), f"{files.name}: training loss")]


STUDY = Study(
    kind="tune_predictor",
    config=TunePredictorConfig,
    run=run,
    plot=plot,
    doc="Gradient tuning of the predictors' noise terms per condition and on a mixed set.",
    trials_key="data.train_traces",
    tiny=("predictors={fading_ar={order=4}}", "conditions={fixed_60={bpm=60.0}}", "data.init_s=11",
          "data.eval_s=1", "data.train_traces=2", "data.mixed_traces=2", "data.eval_traces=2",
          "data.eval_chunk=2", "optim.steps=1", "optim.log_every=1"),
    validate=validate,
)
