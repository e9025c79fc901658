"""Delay-compensated 3DUS servoing of the MCI (Yuen et al. 2009, Sections 5.4 and 6; Figs. 8, 24, 25).

28 Hz measurements with noise sigma_R arrive ``imaging_delay_ms`` late; every predictor of
``[predictors.*]`` predicts (imaging delay + instrument lag) ahead; the Whittaker-Shannon
interpolation of the freshest predictions is the 1 kHz command of the calibrated MCI (MJX), in
free space and -- with ``[contact] enabled`` -- pressed on the compliant pad.  The chain itself is
``experiments.servo_pipeline``; this module holds the configuration, the run (one resumable piece
per row) and the plots.

Conditions: every sigma_HR in ``motion.sigma_hr_bpm`` x every sigma_R in ``sensor.sigma_mm`` x
every predictor (Section 6 is sigma_HR = 0 with three sigma_R; the variable-rate condition of
Section 5.4 is sigma_R = 1.30 mm, 89 ms, four sigma_HR), plus, per sigma_HR, the uncompensated
noiseless servo at each ``baseline.uncompensated_delay_ms`` (Fig. 8: 75 ms injected + the MCI's
~14 ms = 89 ms effective).

Reported per condition (mean and s.d. over trials, evaluated on ``eval_s`` after ``init_s +
lead_s``): RMSE of the predicted positions (imaging delay + lag) ahead of acquisition, taken at the
arrival instants (the paper's "82 ms-ahead prediction"), RMSE of the 1 kHz command against the
target it aims at, MCI-vs-true-target RMSE, the error the instrument adds (MCI RMSE - prediction
RMSE), the instrument's own error following its command (RMS of q(t) - command(t - lag)) and the
peak error; the paper's numbers beside the EKF rows of the Section 6 condition.  For a predictor
that estimates the heart rate (the EKF) also ``lost_lock_n`` / ``lost_lock_rate``: trials on which
its rate estimate, after each measurement arriving in the evaluated span, stays more than 10 %
from the true instantaneous rate (``mocap.traces.beat_rate``) for more than 2 s
(``models.predictors.ekf.lost_lock``; Section 7: "the filter remained in phase with the target").

Compliant target (beyond the paper; ``[contact]``): the operator holds the instrument's base still,
pressed towards the target so that with perfect tracking the 0.5 cm foam pad (Section 5.1:
4.5 N/mm with the pen) carries the preload F0; the pad force F = k s softplus((e + F0/k) / s),
e = y - q (``models.mci.contact_force``) acts back on the carriage.  Reported for every row: the
``percentile``-th percentile of F over all evaluated samples of all trials (the paper's Fig. 16/21
statistic, there measured with people: 8.5 N tracking vs 17.5 N solid tool), the mean per-trial
peak, the fraction of time out of contact, the MCI RMSE in contact, and ``force_rigid_*``: the pad
law applied to the free-space trajectory (a stage that never yields).

Result set: ``<name>.csv`` (one row per condition), ``<name>_examples.npz`` (trial-0 traces of
Figs. 8 and 24 and the force histograms), ``<name>.json``; plots ``<name>.png`` (Fig. 25 style
summary), ``<name>_fig8.png``, ``<name>_fig24.png`` and, with contact, ``<name>_force.png``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from mocomp.mocap.sensor import delay_samples
from mocomp.mocap.sensor_errors import COMBINE
from mocomp.models import interp

from ..config import ConfigError, field_range, predictor_table
from ..plots import save_figure
from ..schema import NAME_DOC, Common
from ..servo_pipeline import PAPER, _timing, n_pieces, servo_chain, servo_pieces, servo_setup
from ..servo_pipeline import _max_bpm, batch_predictor_command, predictor_command, predictor_params
from ..study import Results, ResultFiles, RunContext, Study


@dataclass(frozen=True)
class ServoMotion:
    bpm: float = field(default=60.0, metadata=field_range(20.0, 240.0, doc="heart rate (bpm)"))
    sigma_hr_bpm: tuple[float, ...] = field(default=(0.0,), metadata=field_range(
        0.0, 30.0, doc="beat-to-beat rate std sigma_HR (bpm), Section 5.4; one condition each"))
    random_phase: bool = field(default=True, metadata={"doc": "random cardiac phase per trial"})


@dataclass(frozen=True)
class ServoSensor:
    rate_hz: float = field(default=28.0, metadata=field_range(1.0, 1000.0, doc="3DUS frame rate (Hz)"))
    imaging_delay_ms: float = field(default=68.0, metadata=field_range(0.0, 1000.0, doc="imaging + segmentation delay"))
    sigma_mm: tuple[float, ...] = field(default=(1.30, 3.30, 4.30),
                                        metadata=field_range(0.0, 50.0, doc="noise levels sigma_R (mm)"))
    # the tracker error model of mocap.sensor_errors (Section 6); all off by default: white sigma_R
    segmentation_sigma_mm: float = field(default=0.0, metadata=field_range(
        0.0, 50.0, doc="RMS of the tracker's own error inside each sigma_R (Section 6: 1.30 mm)"))
    combine: str = field(default="linear", metadata={"choices": COMBINE, "doc": (
        "how sigma_R holds the segmentation error: linear sigma_seg + sigma_add (as the paper wrote "
        "1.3 + 2.0 = 3.3) or quadrature sqrt(sigma_seg^2 + sigma_add^2)")})
    coloured_frac: float = field(default=0.0, metadata=field_range(
        0.0, 1.0, doc="share of the segmentation variance that is AR(1) coloured"))
    corr_time_s: float = field(default=0.5, metadata=field_range(
        0.0, 100.0, False, True, doc="correlation time of the coloured error (s)"))
    velocity_gain_ms: float = field(default=0.0, metadata=field_range(
        -100.0, 100.0, doc="velocity-proportional segmentation bias g (mm per mm/ms)"))
    sweep_position: float = field(default=0.0, metadata=field_range(
        -0.5, 0.5, doc="target's imaging instant in the 1/rate sweep, from its middle (fraction)"))
    smear_frac: float = field(default=0.0, metadata=field_range(
        0.0, 1.0, doc="part of the sweep over which the target is imaged (box-car smear)"))
    jitter_ms: float = field(default=0.0, metadata=field_range(
        0.0, 100.0, doc="std of the imaging delay around imaging_delay_ms (ms)"))
    sweep_subsamples: int = field(default=8, metadata=field_range(1, 64, doc="quadrature points of the smear"))


@dataclass(frozen=True)
class ServoInstrument:
    lag_ms: float = field(default=14.0, metadata=field_range(0.0, 200.0, doc="instrument lag covered by prediction"))
    f3db_hz: float = field(default=20.6, metadata=field_range(1.0, 100.0, False, True, doc="closed-loop -3 dB target"))
    effective_delay_ms: float = field(default=14.0, metadata=field_range(0.0, 100.0, doc="closed-loop effective delay target"))
    stationary_error_mm: float = field(default=0.009, metadata=field_range(
        0.0, 1.0, doc="stationary error (pot noise calibration)"))
    pot_lsb_mm: float = field(default=0.0, metadata=field_range(
        0.0, 1.0, doc="quantisation step of the potentiometer reading in the loop (Section 3 DAQ: 54 mm / 4096 = 0.0132)"))
    force_droop: float = field(default=0.0, metadata=field_range(
        0.0, 0.5, doc="loss of the voice coil's force constant at the stroke ends (0.05 assumed)"))


@dataclass(frozen=True)
class ServoEval:
    init_s: float = field(default=20.0, metadata=field_range(0.0, 1e4, False, True, doc="predictor initialisation (s)"))
    lead_s: float = field(default=1.0, metadata=field_range(0.0, 100.0, False, True, doc="settling before evaluation (s)"))
    eval_s: float = field(default=20.0, metadata=field_range(0.0, 1e4, False, True, doc="evaluated span (s)"))
    trials: int = field(default=10, metadata=field_range(1, 100000, doc="Monte Carlo trials per condition"))


@dataclass(frozen=True)
class ServoInterp:
    half_width: int = field(default=4, metadata=field_range(1, 64, doc="W: the W-S sum uses 2W samples"))
    window: str = field(default="lanczos", metadata={"choices": interp.WINDOWS, "doc": "kernel taper"})


@dataclass(frozen=True)
class ServoBaseline:
    uncompensated_delay_ms: tuple[float, ...] = field(default=(75.0,), metadata=field_range(
        0.0, 1000.0, doc="injected delays of the noiseless, uncompensated servo (Fig. 8: 75 ms)"))


@dataclass(frozen=True)
class ServoContact:
    enabled: bool = field(default=True, metadata={"doc": "also run every condition pressed on the pad"})
    stiffness_n_per_mm: float = field(default=4.5, metadata=field_range(
        0.0, 1000.0, False, True, doc="pad + pen stiffness k (Section 5.1: 4.5 N/mm)"))
    preload_n: float = field(default=0.5, metadata=field_range(
        0.0, 100.0, doc="pad force F0 at zero tracking error (below the actuator's stall force)"))
    smoothing_mm: float = field(default=0.01, metadata=field_range(
        0.0, 1.0, False, True, doc="softplus width s of the contact onset"))
    percentile: float = field(default=90.0, metadata=field_range(0.0, 100.0, False, True,
                                                          doc="force percentile reported (paper: 90)"))


# the five predictors with the study's static options when the config has no [predictors.*]
DEFAULT_PREDICTORS = {"ar": {"order": 30}, "fading_ar": {"order": 30},
                      "ekf": {"harmonics": 8, "n_init": 280}, "wflc": {"harmonics": 8, "n_init": 280},
                      "last_cycle": {}}


@dataclass(frozen=True)
class ServoConfig(Common):
    """``kind = "servo"``: the 3DUS servo chain, its conditions, baselines and the pad."""

    name: str = field(default="servo_3dus", metadata={"doc": NAME_DOC, "pattern": "name"})
    motion: ServoMotion = ServoMotion()
    sensor: ServoSensor = ServoSensor()
    instrument: ServoInstrument = ServoInstrument()
    eval: ServoEval = ServoEval()
    interp: ServoInterp = ServoInterp()
    baseline: ServoBaseline = ServoBaseline()
    contact: ServoContact = ServoContact()
    predictors: tuple = field(default=(), metadata=predictor_table(DEFAULT_PREDICTORS))

    @property
    def horizon(self) -> int:
        """Samples the predictor must look ahead to cover imaging delay + instrument lag."""
        return delay_samples(self.sensor.imaging_delay_ms + self.instrument.lag_ms, self.sensor.rate_hz)


def validate_servo(cfg: ServoConfig) -> None:
    """Checks across fields: non-empty condition lists, a settling span before the evaluation, the
    predictors' initialisation and harmonics, a preload the voice coil can hold."""
    from mocomp.models import mci
    from mocomp.models.predictors import make_predictor

    if not cfg.sensor.sigma_mm:
        raise ConfigError("sensor.sigma_mm is empty; give at least one noise level")
    seg = cfg.sensor.segmentation_sigma_mm
    low = [s for s in cfg.sensor.sigma_mm if s < seg]
    if low:
        raise ConfigError(f"sensor.sigma_mm = {list(cfg.sensor.sigma_mm)}: {low} below "
                          f"sensor.segmentation_sigma_mm = {seg}; allowed sigma_mm >= {seg}")
    if not cfg.motion.sigma_hr_bpm:
        raise ConfigError("motion.sigma_hr_bpm is empty; give at least one value (0: fixed rate)")
    if not cfg.baseline.uncompensated_delay_ms:
        raise ConfigError("baseline.uncompensated_delay_ms is empty; give at least one delay (ms), e.g. [75.0]")
    if not cfg.predictors:
        raise ConfigError("predictors must hold at least one predictor table, e.g. [predictors.ekf]")
    names = [p.name for p in cfg.predictors]
    if len(set(names)) != len(names):
        raise ConfigError(f"predictors: {names} lists a predictor twice")
    tm = _timing(cfg)
    if tm["t_sim0"] > tm["t_eval0"] - 0.2:
        raise ConfigError(f"eval.lead_s = {cfg.eval.lead_s}: the first command exists at "
                          f"{tm['t_sim0'] - cfg.eval.init_s:.3f} s after init; allowed lead_s >= "
                          f"{tm['t_sim0'] - cfg.eval.init_s + 0.2:.3f} (0.2 s to settle)")
    for pc in cfg.predictors:
        pred = make_predictor(pc.name, cfg.sensor.rate_hz, **dict(pc.static))
        if tm["n0"] < pred.min_history():
            raise ConfigError(f"eval.init_s = {cfg.eval.init_s}: predictors.{pc.name} needs "
                              f"{pred.min_history()} samples ({pred.min_history() / tm['fs']:.2f} s)")
        m = getattr(pred, "harmonics", None)
        if m is not None and m * cfg.motion.bpm / 60.0 >= cfg.sensor.rate_hz / 2:
            raise ConfigError(f"predictors.{pc.name}.harmonics = {m}: above the Nyquist rate")
    if cfg.contact.enabled:
        stall = float(mci.default_physics().stall_force)
        if cfg.contact.preload_n >= stall:
            raise ConfigError(f"contact.preload_n = {cfg.contact.preload_n!r}: the voice coil cannot hold "
                              f"it; allowed [0, {stall:.3g}) N (the actuator's stall force)")


def parse_servo_config(raw: dict) -> ServoConfig:
    """A validated ServoConfig from a servo table (``kind`` may be left out); errors name the key."""
    from ..schema import parse

    if not isinstance(raw, dict):
        raise ConfigError("the configuration must be a TOML table")
    cfg = parse(ServoConfig, {"kind": "servo", **raw})
    validate_servo(cfg)
    return cfg


def load_servo_config(path: str | Path, overrides=()) -> ServoConfig:
    """The validated ServoConfig of a TOML file (``--set`` items in ``overrides``)."""
    from ..runner import load_config

    study, cfg = load_config(path, overrides)
    if study.kind != "servo":
        raise ConfigError(f"{path}: kind = {study.kind!r}, not a servo study")
    return cfg


# ---- run ----------------------------------------------------------------------------------------

def _example_arrays(examples: dict) -> dict:
    """The trial-0 traces of Figs. 8 and 24 as flat NPZ arrays (``fig8/<key>``, ``fig24/<i>/<key>``)."""
    out = {}
    if "fig8" in examples:
        out.update({f"fig8/{k}": np.asarray(v) for k, v in examples["fig8"].items()})
    for i, ex in enumerate(examples.get("fig24", [])):
        out.update({f"fig24/{i}/{k}": np.asarray(v) for k, v in ex.items()})
    return out


def _force_arrays(forces: dict, pct: float) -> dict:
    """The force plot's content: common histogram bins (0 .. the largest 99.9th percentile), per
    force set its label, density and ``pct``-th percentile (``force/<i>/...``)."""
    if not forces:
        return {}
    hi = max(float(np.percentile(f, 99.9)) for f in forces.values())
    bins = np.linspace(0.0, max(hi, 1e-3), 60)
    out = {"force/bins": bins}
    for i, (label, f) in enumerate(forces.items()):
        density, _ = np.histogram(f, bins=bins, density=True)
        out.update({f"force/{i}/label": np.asarray(label), f"force/{i}/density": density,
                    f"force/{i}/percentile": np.asarray(np.percentile(f, pct))})
    return out


def run(cfg: ServoConfig, ctx: RunContext) -> Results:
    """Every row of the study as one piece (``servo_pipeline.servo_pieces``)."""
    from mocomp.models import mci

    su = servo_setup(cfg, ctx.dtype)
    chain = servo_chain(cfg, su)
    ctx.expect(n_pieces(cfg))
    rows, examples, forces = servo_pieces(cfg, su, chain, ctx.piece, ctx.log)
    table = pd.DataFrame(rows)
    servo = su.servo
    meta = {
        "keys": {"seed": cfg.seed, "trials": cfg.eval.trials, "derivation": (
            "jax.random.split(jax.random.PRNGKey(seed), trials): trial i uses key i in every "
            "condition; potentiometer noise from jax.random.fold_in(jax.random.PRNGKey(seed), 1)")},
        "servo": {"gains": {k: float(v) for k, v in servo.gains._asdict().items()},
                  "pot_noise_mm": float(servo.phys.pot_noise) / mci.MM, "command_latency_steps": su.latency,
                  "stall_force_n": float(servo.phys.stall_force), **su.info},
        "contact": None if su.contact is None else {k: float(v) for k, v in su.contact._asdict().items()},
        "timing": su.tm,
        "paper": {k: (v if not isinstance(v, dict) else {str(a): b for a, b in v.items()})
                  for k, v in PAPER.items()},
    }
    arrays = {**_example_arrays(examples), **_force_arrays(forces, cfg.contact.percentile)}
    cols = [c for c in ("predictor", "condition", "sigma_hr_bpm", "sigma_mm", "pred_rmse_mm", "mci_rmse_mm",
                        "max_error_mm", "force_p_n") if c in table]
    return Results(tables={"": table}, arrays={"_examples": arrays} if arrays else {}, meta=meta,
                   summary=table[cols])


# ---- plots (from the written files only) ---------------------------------------------------------

def _group(arrays: dict, prefix: str) -> dict:
    """{key: value} of the NPZ entries ``<prefix>/<key>`` (0-d arrays as Python scalars)."""
    head = f"{prefix}/"
    return {k[len(head):]: (v.item() if v.ndim == 0 else v)
            for k, v in arrays.items() if k.startswith(head) and "/" not in k[len(head):]}


def _indexed(arrays: dict, prefix: str) -> list[dict]:
    """[``_group(arrays, f"{prefix}/{i}")`` for i = 0, 1, ...] while entries exist."""
    out = []
    while any(k.startswith(f"{prefix}/{len(out)}/") for k in arrays):
        out.append(_group(arrays, f"{prefix}/{len(out)}"))
    return out


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_fig8(ex: dict, out: Path) -> Path:
    """Fig. 8 style: uncompensated (delayed, noiseless) tracking, MCI and target, and the error."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    t = ex["t"] - ex["t"][0]
    a1.plot(t, ex["y"], "k-", lw=1.2, label="target")
    a1.plot(t, ex["q"], "tab:blue", lw=1.0, label="MCI")
    a1.set_ylabel("Position (mm)")
    a1.legend(fontsize=8)
    a1.set_title("A", loc="left", fontsize=9)
    a2.plot(t, ex["q"] - ex["y"], "tab:red", lw=0.9)
    a2.set_ylabel("Tracking error (mm)")
    a2.set_xlabel("Time (s)")
    a2.set_title("B", loc="left", fontsize=9)
    for a in (a1, a2):
        a.grid(alpha=0.3)
    fig.suptitle(f"MCI tracking with {ex['delay_ms']:g} ms measurement delay, no prediction "
                 f"(sigma_HR {ex['sigma_hr']:g} bpm, trial 0)\nRMS {ex['rmse']:.2f} mm, max {ex['max']:.2f} mm "
                 f"over the evaluated span (paper Fig. 8: 4.60 / 14.49 mm)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out)


def plot_fig24(exs: list, out: Path) -> Path:
    """Fig. 24 style: per noise level, measurements + predictions (left), MCI vs target (right)."""
    plt = _plt()
    fig, axes = plt.subplots(len(exs), 2, figsize=(10.0, 2.6 * len(exs)), sharex=True, squeeze=False)
    for row, ex in zip(axes, exs):
        t0 = ex["t"][0]
        a, b = row
        a.plot(ex["tz"] - t0, ex["z"], ".", color="0.5", ms=3, label="measurements (at acquisition)")
        a.plot(ex["t"] + ex["lag"] - t0, ex["cmd"], "tab:red", lw=0.9,
               label=f"{ex['predictor']} prediction ({(ex['d_img'] + ex['lag']) * 1e3:.0f} ms ahead)")
        a.plot(ex["t"] - t0, ex["y"], "k-", lw=0.8, label="true target")
        a.set_ylabel("Position (mm)")
        a.set_title(f"sigma_R = {ex['sigma']:g} mm, sigma_HR = {ex['sigma_hr']:g} bpm", fontsize=8)
        b.plot(ex["t"] - t0, ex["y"], "k-", lw=1.0, label="true target")
        b.plot(ex["t"] - t0, ex["q"], "tab:blue", lw=0.9, label="MCI")
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[0, 1].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("Time (s)")
    fig.suptitle("Fig. 24 style: data, prediction (left) and MCI tracking (right), trial 0", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out)


def plot_summary(df: pd.DataFrame, out: Path, title: str = "") -> Path:
    """Fig. 25 style: prediction and MCI RMSE per predictor against the varied condition (sigma_R
    or sigma_HR, whichever has more values), error bars = standard error; paper EKF values and
    the uncompensated baseline for reference."""
    plt = _plt()
    comp = df[df["condition"] == "compensated"]
    base = df[df["condition"] == "uncompensated_noiseless"]
    xkey = "sigma_mm" if comp["sigma_mm"].nunique() >= comp["sigma_hr_bpm"].nunique() else "sigma_hr_bpm"
    xlabel = "Measurement noise sigma_R (mm)" if xkey == "sigma_mm" else "Beat-to-beat rate s.d. sigma_HR (bpm)"
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2), sharey=True)
    for ax, (key, lab) in zip(axes, (("pred_rmse_mm", "Prediction RMSE (mm)"), ("mci_rmse_mm", "MCI - target RMSE (mm)"))):
        for name, g in comp.groupby("predictor", sort=False):
            g = g.groupby(xkey, as_index=False).mean(numeric_only=True).sort_values(xkey)
            ax.errorbar(g[xkey], g[key], yerr=g[key.replace("_mm", "_std_mm")] / np.sqrt(g["n"]),
                        marker="o", ms=4, capsize=3, label=name)
        pk = f"paper_{key}"
        if pk in comp:
            p = comp[comp[pk].notna()]
            if len(p):
                ax.plot(p[xkey], p[pk], "k*", ms=10, label="paper (EKF)")
        if key == "mci_rmse_mm" and len(base):
            for _, b in base[base["sigma_hr_bpm"] == base["sigma_hr_bpm"].min()].iterrows():
                ax.axhline(b["mci_rmse_mm"], color="0.6", ls=":", lw=1)
                ax.text(comp[xkey].min(), b["mci_rmse_mm"],
                        f" uncompensated {b['measurement_delay_ms']:g} ms", fontsize=7, va="bottom", color="0.4")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title or "servo study", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out)


def plot_forces(bins: np.ndarray, sets: list, pct: float, out: Path, title: str = "") -> Path:
    """Fig. 21 style: histograms (density) of the pad force, delayed vs compensated, with the
    ``pct``-th percentile; ``sets``: dicts of label, density (over ``bins``) and percentile."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    for fs, c in zip(sets, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        ax.stairs(fs["density"], bins, color=c, lw=1.2,
                  label=f"{fs['label']}: {pct:g}th pct {fs['percentile']:.2f} N")
        ax.axvline(fs["percentile"], color=c, ls="--", lw=0.8)
    ax.set_xlabel("Tool-target force (N)")
    ax.set_ylabel("Density")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def plot(files: ResultFiles) -> list:
    """The summary (Fig. 25 style), Fig. 8, Fig. 24 and the force histograms of a result set."""
    paths = [plot_summary(files.table(), files.plot_path(), files.title)]
    if not files.has("_examples", "npz"):
        return paths
    arrays = files.arrays("_examples")
    fig8 = _group(arrays, "fig8")
    if fig8:
        paths.append(plot_fig8(fig8, files.plot_path("_fig8")))
    fig24 = _indexed(arrays, "fig24")
    if fig24:
        paths.append(plot_fig24(fig24, files.plot_path("_fig24")))
    if "force/bins" in arrays:
        cc = files.meta.get("config", {}).get("contact", {})
        sets = _indexed(arrays, "force")
        paths.append(plot_forces(arrays["force/bins"], sets, cc.get("percentile", 90.0),
                                 files.plot_path("_force"),
                                 f"{files.title}\npad k = {cc.get('stiffness_n_per_mm', float('nan')):g} N/mm, "
                                 f"preload {cc.get('preload_n', float('nan')):g} N"))
    return paths


STUDY = Study(
    kind="servo",
    config=ServoConfig,
    run=run,
    plot=plot,
    doc="Delay-compensated 3DUS servoing of the MCI (Yuen et al. 2009, Sections 5.4 and 6, Figs. 8, 24, 25).",
    trials_key="eval.trials",
    tiny=("eval.trials=1", "eval.init_s=11", "eval.lead_s=0.5", "eval.eval_s=0.5", "sensor.sigma_mm=[1.3]",
          "motion.sigma_hr_bpm=[0.0]", "baseline.uncompensated_delay_ms=[75.0]", "contact.enabled=false",
          "predictors={ar = {order = 10}, last_cycle = {}}"),
    validate=validate_servo,
)

__all__ = ["STUDY", "ServoBaseline", "ServoConfig", "ServoContact", "ServoEval", "ServoInstrument",
           "ServoInterp", "ServoMotion", "ServoSensor", "load_servo_config", "parse_servo_config",
           "plot_fig8", "plot_fig24", "plot_forces", "plot_summary", "validate_servo",
           # the chain (experiments.servo_pipeline), as experiments.bench_mjx reaches it here
           "_max_bpm", "_timing", "batch_predictor_command", "predictor_command", "predictor_params",
           "servo_setup"]
