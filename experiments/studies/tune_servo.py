"""End-to-end gradient tuning of the 3DUS servo chain (Yuen et al. 2009, Sections 5.4 and
6): predictor -> Whittaker-Shannon interpolation -> I-PD at 1 kHz -> the MCI in MJX
(``experiments.servo_pipeline``), on short traces.

Settings, all evaluated on held-out traces and potentiometer noise:

1. ``hand``: the config's predictor params (the paper's; the EKF's sigma_r = sigma_R) and the
   fitted PID gains of ``models.mci``;
2. ``separate``: the predictor tuned on its k-step prediction RMSE (k covers imaging delay + lag),
   then the PID gains tuned on the instrument-to-target RMSE with that predictor fixed
   (``separate_predictor_only``: the tuned predictor with the fitted gains);
3. ``end_to_end``: predictor params and PID gains tuned jointly on the instrument-to-target RMSE,
   from the hand-tuned start.

Pieces: the three optimisations (``tune_predictor``, ``tune_pid``, ``tune_end_to_end``; optimizer
state saved every ``optim.save_every`` steps) and the held-out evaluation of each setting
(``eval_<setting>``).  Result set: ``<name>.csv`` (one row per setting), ``<name>_loss.csv``,
``<name>.json`` (config, timing, the params of every setting), plot ``<name>_loss.png``.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..config import ConfigError, field_choices, field_range
from ..schema import NAME_DOC, Common
from ..study import Results, ResultFiles, RunContext, Study
from ..tune_common import TuneOptim, dump_tune_predictor, parse_tune_predictor, tune_list

SETTINGS = ("hand", "separate", "separate_predictor_only", "end_to_end")
STAGES = {"tune_predictor": "separate: predictor (prediction RMSE)",
          "tune_pid": "separate: PID (servo RMSE)",
          "tune_end_to_end": "end to end: predictor + PID (servo RMSE)"}


@dataclass(frozen=True)
class ServoChain:
    """The servo condition and trace lengths (``experiments.studies.servo`` sections, one value each)."""

    bpm: float = field(default=60.0, metadata=field_range(20.0, 240.0, doc="heart rate (bpm)"))
    sigma_hr_bpm: float = field(default=0.0, metadata=field_range(0.0, 30.0, doc="beat-to-beat rate std"))
    sigma_mm: float = field(default=1.3, metadata=field_range(0.0, 50.0, doc="measurement noise sigma_R (mm)"))
    rate_hz: float = field(default=28.0, metadata=field_range(1.0, 1000.0, doc="3DUS frame rate (Hz)"))
    imaging_delay_ms: float = field(default=68.0, metadata=field_range(0.0, 1000.0, doc="imaging delay"))
    lag_ms: float = field(default=14.0, metadata=field_range(0.0, 200.0, doc="instrument lag covered by prediction"))
    effective_delay_ms: float = field(default=14.0, metadata=field_range(
        0.0, 100.0, doc="closed-loop effective delay target"))
    init_s: float = field(default=10.0, metadata=field_range(0.0, 1e4, False, True, doc="predictor initialisation (s)"))
    lead_s: float = field(default=0.5, metadata=field_range(0.0, 100.0, False, True, doc="settling (s)"))
    eval_s: float = field(default=3.0, metadata=field_range(0.0, 1e4, False, True, doc="scored span (s)"))
    half_width: int = field(default=4, metadata=field_range(1, 64, doc="W-S half width"))
    window: str = field(default="lanczos", metadata=field_choices("rect", "lanczos"))
    train_traces: int = field(default=8, metadata=field_range(1, 10000, doc="training traces"))
    eval_traces: int = field(default=32, metadata=field_range(1, 100000, doc="held-out traces"))


@dataclass(frozen=True)
class ServoStages:
    predictor_steps: int = field(default=40, metadata=field_range(0, 100000, doc="separate: predictor on prediction RMSE"))
    pid_steps: int = field(default=30, metadata=field_range(0, 100000, doc="separate: PID on servo error"))
    joint_steps: int = field(default=30, metadata=field_range(0, 100000, doc="end to end: both on servo error"))
    predictor_lr: float = field(default=0.05, metadata=field_range(0.0, 10.0, False, True))
    pid_lr: float = field(default=0.05, metadata=field_range(0.0, 10.0, False, True))
    joint_lr: float = field(default=0.05, metadata=field_range(0.0, 10.0, False, True))
    pid_tune: tuple[str, ...] = field(default=("kp", "ki", "kd", "tau_d"), metadata={"doc": "PID fields tuned"})


def _parse_predictor(raw, path: str):
    if not isinstance(raw, dict) or "name" not in raw:
        raise ConfigError(f"{path} must be a table with a name, e.g. [{path}] name = \"ekf\"")
    raw = dict(raw)
    name = raw.pop("name")
    if not isinstance(name, str):
        raise ConfigError(f"{path}.name = {name!r} must be a string")
    return parse_tune_predictor(name, raw, path)


@dataclass(frozen=True)
class TuneServoConfig(Common):
    """``kind = "tune_servo"``: one servo condition; predictor and PID gains tuned three ways."""

    name: str = field(default="tune", metadata={"doc": NAME_DOC, "pattern": "name"})
    chain: ServoChain = ServoChain()
    stages: ServoStages = ServoStages()
    optim: TuneOptim = TuneOptim()
    predictor: object = field(default=None, metadata={
        "parse": _parse_predictor, "dump": lambda p: None if p is None else {"name": p.name, **dump_tune_predictor(p)},
        "doc": "the predictor table [predictor] (name, its options, tune = [...])"})

    def servo_config(self):
        """The equivalent ``experiments.studies.servo.ServoConfig`` (validated by that module)."""
        from .servo import parse_servo_config

        c = self.chain
        pc = self.predictor.config
        return parse_servo_config({
            "name": self.name, "seed": self.seed,
            "motion": {"bpm": c.bpm, "sigma_hr_bpm": [c.sigma_hr_bpm]},
            "sensor": {"rate_hz": c.rate_hz, "imaging_delay_ms": c.imaging_delay_ms, "sigma_mm": [c.sigma_mm]},
            "instrument": {"lag_ms": c.lag_ms, "effective_delay_ms": c.effective_delay_ms},
            "eval": {"init_s": c.init_s, "lead_s": c.lead_s, "eval_s": c.eval_s, "trials": c.train_traces},
            "interp": {"half_width": c.half_width, "window": c.window},
            "baseline": {"uncompensated_delay_ms": [0.0]}, "contact": {"enabled": False},
            "predictors": {pc.name: {**dict(pc.static), **dict(pc.params)}}})


def validate(cfg: TuneServoConfig) -> None:
    """float32 only; a predictor given; PID fields tunable; the servo chain's own cross-field checks."""
    if cfg.dtype != "float32":
        raise ConfigError(f"dtype = {cfg.dtype!r}: the servo tuning study runs in float32 only; "
                          f"allowed ['float32']")
    if cfg.predictor is None:
        raise ConfigError("predictor must be a table with a name, e.g. [predictor] name = \"ekf\"")
    tune_list("stages.pid_tune", "pid", list(cfg.stages.pid_tune))
    cfg.servo_config()


def run(cfg: TuneServoConfig, ctx: RunContext) -> Results:
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.mocap.traces import cardiac_batch, make_condition
    from mocomp.models import mci, tuning
    from mocomp.models.predictors import make_predictor

    from ..servo_pipeline import _timing, predictor_command
    from ..evaluation import batch_checked_fn
    from ..tune_common import curve_rows, hand_params, make_optimizer, optimize_piece, stream_keys, summary

    t_start = time.perf_counter()
    scfg = cfg.servo_config()
    c, st, o = cfg.chain, cfg.stages, cfg.optim
    tm = _timing(scfg)
    fs = tm["fs"]
    dtype = jnp.float32
    tpl = default_template(dtype)
    servo, info = mci.make_servo(dtype)
    fh, wh = mci.motion_spectrum(tpl, c.bpm)
    latency = mci.fit_command_latency(info["mass_kg"], servo.gains, info["dt_s"],
                                      c.effective_delay_ms * 1e-3, fh, wh)
    dt = info["dt_s"]
    n_sim = int(round((tm["t_end"] - tm["t_sim0"]) / dt))
    t_sim = jnp.asarray(tm["t_sim0"] + dt * np.arange(n_sim), dtype)
    eval_mask = jnp.asarray(np.asarray(t_sim) >= tm["t_eval0"])
    t_samp = sample_times(tm["t_end"] + 1.0, fs, dtype)
    duration = float(t_samp.shape[0]) / fs
    max_bpm = c.bpm + 10.0 + 5.0 * c.sigma_hr_bpm
    pc = cfg.predictor.config
    pred = make_predictor(pc.name, fs, **dict(pc.static))
    hw, win = c.half_width, c.window
    n_pred0 = int(math.ceil(tm["t_eval0"] * fs))  # first scored sample of the prediction loss

    def data(stream: int, n: int):
        keys = stream_keys(cfg.seed, stream, 0, n)
        cond = make_condition(c.bpm, sigma_hr_bpm=c.sigma_hr_bpm, sigma_mm=c.sigma_mm, dtype=dtype)
        y_s, z_s = cardiac_batch(keys, t_samp, tpl, cond, duration, max_bpm)
        y_sim = cardiac_batch(keys, t_sim, tpl, cond, duration, max_bpm)[0]
        k_pot = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 100 + stream)
        pot = servo.phys.pot_noise * jax.random.normal(k_pot, (n, n_sim), jnp.float32).astype(dtype)
        return y_s, z_s, y_sim, pot

    train = functools.cache(lambda: data(0, c.train_traces))  # made on first use only
    held = functools.cache(lambda: data(1, c.eval_traces))
    start_pred = hand_params(pred, pc, c.sigma_mm, dtype)
    pspec = tuning.spec_for(pc.name, cfg.predictor.tune)
    gspec = tuning.spec_for("pid", st.pid_tune)

    def servo_error(pparams, gains, z, y_sim, pot):
        """Instrument-to-target RMSE (mm) of one trace over the evaluated span."""
        cmd = predictor_command(pred, pparams, z, t_sim, tm, hw, win)
        q, _ = mci.rollout(servo._replace(gains=gains), cmd * mci.MM, pot, cmd[0] * mci.MM, y_sim * mci.MM,
                           latency)
        err = jnp.where(eval_mask, q / mci.MM - y_sim, 0.0)
        return jnp.sqrt(jnp.sum(err * err) / jnp.sum(eval_mask) + 1e-12)

    def joint_fn(theta, z, y_sim, pot):
        return servo_error(tuning.from_unconstrained(theta["pred"], start_pred, pspec),
                           tuning.from_unconstrained(theta["pid"], servo.gains, gspec), z, y_sim, pot)

    ctx.expect(len(STAGES) + len(SETTINGS))
    curves, meta_params = [], {}

    def record(key, vg, theta0, lr, steps, batch):
        stage = STAGES[key]
        theta, res, _ = optimize_piece(ctx, key, vg, theta0, make_optimizer(o, lr, steps), steps, batch, o,
                                       f"{stage}: {steps} steps of {o.optimizer}")
        curves.extend(curve_rows(stage, "train", res))
        ctx.log(f"[{cfg.name}] {stage}: train loss {res.losses[0]:.4f} -> {res.losses[res.best_step]:.4f}")
        return theta

    # (1) separately: predictor on its k-step prediction RMSE ...
    ls = tuning.LossSpec(n_pred0, scfg.horizon, o.loss, o.checkpoint, o.chunk, o.penalty, o.trace_clip)
    vg = tuning.make_value_and_grad(tuning.predictor_loss_fn(pred, start_pred, pspec, ls), o.penalty, o.trace_clip)
    theta = record("tune_predictor", vg, tuning.to_unconstrained(start_pred, pspec), st.predictor_lr,
                   st.predictor_steps, lambda: (train()[1], train()[0]))
    sep_pred = tuning.from_unconstrained(theta, start_pred, pspec)
    # ... then the PID gains on the servo error with that predictor fixed.
    vg_g = tuning.make_value_and_grad(
        lambda th, z, ys, n: servo_error(sep_pred, tuning.from_unconstrained(th, servo.gains, gspec), z, ys, n),
        o.penalty, o.trace_clip)
    theta = record("tune_pid", vg_g, tuning.to_unconstrained(servo.gains, gspec), st.pid_lr, st.pid_steps,
                   lambda: train()[1:])
    sep_gains = tuning.from_unconstrained(theta, servo.gains, gspec)
    # (2) end to end: both at once on the servo error, from the hand-tuned start.
    vg_j = tuning.make_value_and_grad(joint_fn, o.penalty, o.trace_clip)
    theta0 = {"pred": tuning.to_unconstrained(start_pred, pspec), "pid": tuning.to_unconstrained(servo.gains, gspec)}
    theta = record("tune_end_to_end", vg_j, theta0, st.joint_lr, st.joint_steps, lambda: train()[1:])
    e2e_pred = tuning.from_unconstrained(theta["pred"], start_pred, pspec)
    e2e_gains = tuning.from_unconstrained(theta["pid"], servo.gains, gspec)

    # held-out evaluation
    ev_servo = jax.jit(jax.vmap(servo_error, in_axes=(None, None, 0, 0, 0)))
    ev_pred = batch_checked_fn(pred, n_pred0, scfg.horizon)
    train_servo = jax.jit(jax.vmap(servo_error, in_axes=(None, None, 0, 0, 0)))
    rows = []
    settings = [("hand", start_pred, servo.gains), ("separate", sep_pred, sep_gains),
                ("separate_predictor_only", sep_pred, servo.gains), ("end_to_end", e2e_pred, e2e_gains)]
    for setting, pp, gg in settings:
        def compute(pp=pp, gg=gg):
            y_s, z_s, y_sim, pot = held()
            r = np.asarray(ev_servo(pp, gg, z_s, y_sim, pot))
            rp, ok = ev_pred(pp, z_s, y_s)
            tr = train()
            return {"mci_rmse": r, "pred_rmse": np.where(np.asarray(ok), np.asarray(rp), np.nan),
                    "train_mci_rmse": np.asarray(train_servo(pp, gg, tr[1], tr[2], tr[3]))}

        got = ctx.piece(f"eval_{setting}", compute, f"held-out {setting}")
        r, rp, tr = got["mci_rmse"], got["pred_rmse"], got["train_mci_rmse"]
        s = summary(r)
        rows.append({"study": cfg.name, "setting": setting, "predictor": pc.name, "bpm": c.bpm,
                     "sigma_hr_bpm": c.sigma_hr_bpm, "sigma_mm": c.sigma_mm, "horizon": scfg.horizon,
                     "mci_rmse_mm": s["rmse_mean_mm"], "mci_rmse_std_mm": s["rmse_std_mm"],
                     "mci_rmse_sem_mm": s["rmse_sem_mm"], "n": s["n"], "n_diverged": s["n_diverged"],
                     "pred_rmse_mm": float(np.nanmean(rp)), "train_mci_rmse_mm": float(np.nanmean(tr)),
                     **{f"gain_{k}": float(v) for k, v in gg._asdict().items()}})
        meta_params[setting] = {"predictor": tuning.params_dict(pp), "pid": tuning.params_dict(gg)}
        ctx.log(f"[{cfg.name}] held-out {setting}: MCI {s['rmse_mean_mm']:.4f} mm, prediction "
                f"{np.nanmean(rp):.4f} mm")
    table = pd.DataFrame(rows)
    return Results(
        tables={"": table, "_loss": pd.DataFrame(curves)},
        meta={"keys": {"seed": cfg.seed, "derivation": (
                  "stream_keys(seed, stream, 0, n): stream 0 training, 1 held-out; potentiometer noise "
                  "jax.random.fold_in(jax.random.PRNGKey(seed), 100 + stream)")},
              "runtime_s": time.perf_counter() - t_start, "timing": tm,
              "command_latency_steps": latency, "params": meta_params},
        summary=table[["setting", "mci_rmse_mm", "mci_rmse_std_mm", "pred_rmse_mm", "train_mci_rmse_mm",
                       "n", "n_diverged"]])


def plot(files: ResultFiles) -> list:
    from ..tune_common import plot_curves

    return [plot_curves(files.table("_loss"), files.plot_path("_loss"), f"{files.name}: training loss")]


STUDY = Study(
    kind="tune_servo",
    config=TuneServoConfig,
    run=run,
    plot=plot,
    doc="End-to-end gradient tuning of predictor and PID gains through the MJX servo chain.",
    trials_key="chain.train_traces",
    tiny=("chain.init_s=10", "chain.lead_s=0.5", "chain.eval_s=0.3", "chain.train_traces=1",
          "chain.eval_traces=1", "stages.predictor_steps=1", "stages.pid_steps=1", "stages.joint_steps=1",
          "optim.log_every=1"),
    validate=validate,
)
