"""Yuen et al. (2009) Section 4.2, third study: predictors on RR-modulated traces (Figs. 10-11).

"We modulated the period of the annulus trajectory with clinically obtained cardiac cycle records
[five subjects of the MIT-BIH Normal Sinus Rhythm Database] ... Noise-corrupted measurements were
generated as before, with sigma_R = 1.30 mm."  Each trial is a 40 s trace (30 s to initialise,
10 s evaluated, 1-sample-ahead at 28 Hz) whose beats follow a window of a subject's RR series:
a random beat offset into a real record when ``[subjects] folder`` is given, otherwise a fresh
draw of one of five synthetic subjects (``mocap.rr_synth``, calibrated to nsrdb).  All predictors
see the same measurements (common random numbers).

Keys: ``k_subj, k_trials = split(PRNGKey(seed))``; synthetic subject i is drawn with
``split(k_subj, n)[i]``; the trials of subject i use ``split(fold_in(k_trials, i), eval.trials)``,
computed in resumable pieces of ``eval.chunk`` trials (one piece per subject and chunk).

Result set (``<name>`` = the config's name):
  <name>_subjects.csv  Fig. 10B: per subject mean / std / min / max heart rate (bpm) of the
                       simulated beats, and the std of beat-to-beat heart-rate changes (Fig. 10A);
  <name>.csv           Fig. 11: per subject and predictor the RMSE (mean, std, sem over trials)
                       and the maximum absolute error (mean, std); for the EKF the trials that
                       lost lock (``lost_lock_n``, ``lost_lock_rate``: the rate estimate more than
                       10 % away from the true instantaneous heart rate for more than 2 s of the
                       evaluated span; ``lost_lock_ci95_hi``: the exact (Clopper-Pearson) upper
                       bound of its two-sided 95 % interval, what a "< 1 %" claim must be read
                       against at this many trials; NaN for the other predictors);
  <name>_ordering.csv  per subject, whether the paper's ordering of the predictors holds;
  <name>_trials.npz    per-trial errors; <name>.json; plot <name>.png (Fig. 11 A and B).
The ``source`` column names a real record by its path relative to the data root.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from mocomp.mocap.rr import FORMATS, RRFileError, detect_format, list_records
from mocomp.models.predictors.ekf import LOCK_S, LOCK_TOL  # the lost-lock definition (fig11_ablation uses it too)

from ..config import (ConfigError, EvalConfig, SensorConfig, SweepConfig, field_choices, field_range,
                      predictor_table, validate_study)
from ..schema import Common, NAME_DOC
from ..study import Results, ResultFiles, RunContext, Study

# Paper's parameters (Section 4.2): the third study follows the second, so the EKF uses
# sigma_w^2 = 1 (rad/s)^2 and q_w = 5e-3 (rad/s)^2; the others are as in Fig. 9.
PAPER_PREDICTORS = {
    "last_cycle": {},
    "wflc": {"harmonics": 8, "n_init": 280, "mu0": 7e-6, "mu1": 0.03},
    "ar": {"order": 30, "fading": 1.0},
    "fading_ar": {"order": 30, "fading": 0.985},
    "ekf": {"harmonics": 8, "n_init": 280, "sigma1_sq": 2.0, "sigma_omega_sq": 1.0, "q_omega": 5e-3},
}

RESULT_COLUMNS = ["study", "subject", "source", "predictor", "rmse_mean_mm", "rmse_std_mm",
                  "rmse_sem_mm", "maxabs_mean_mm", "maxabs_std_mm", "n", "n_diverged", "lost_lock_n",
                  "lost_lock_rate", "lost_lock_ci95_hi", "sigma_mm", "horizon", "seed", "dtype"]
SUBJECT_COLUMNS = ["subject", "source", "mean_hr_bpm", "std_hr_bpm", "min_hr_bpm", "max_hr_bpm",
                   "std_dhr_bpm", "n_beats", "ecg_lost_lock_n", "ecg_lost_lock_rate"]


@dataclass(frozen=True)
class SubjectsConfig:
    """Where the subjects' RR series come from."""

    folder: str = field(default="", metadata={
        "doc": "folder of real RR records (as given, else under the data root $MOCOMP_DATA); "
               "empty: synthetic subjects"})
    files: tuple[str, ...] = field(default=(), metadata={"doc": "record names inside folder (default: first n)"})
    format: str = field(default="auto", metadata=field_choices(*FORMATS, doc="record format"))
    units: str = field(default="auto", metadata=field_choices("auto", "s", "ms", doc="text units"))
    out_of_range: str = field(default="split", metadata=field_choices(
        "error", "split", doc="intervals outside 0.25-3 s: refuse, or drop as gaps"))
    n: int = field(default=5, metadata=field_range(1, 100, doc="number of subjects"))


@dataclass(frozen=True)
class Fig11Config(Common):
    """``kind = "fig11"``: the template warped beat by beat through RR series, five predictors."""

    name: str = field(default="fig11_rr", metadata={"doc": NAME_DOC, "pattern": "name"})
    subjects: SubjectsConfig = SubjectsConfig()
    sensor: SensorConfig = SensorConfig()
    eval: EvalConfig = EvalConfig()
    predictors: tuple = field(default=(), metadata=predictor_table(PAPER_PREDICTORS))

    def study(self):
        """The equivalent sweep config (template motion, this sensor) used for validation and
        predictor set-up."""
        from .sweep import SweepStudyConfig

        return SweepStudyConfig(name=self.name, seed=self.seed, dtype=self.dtype, sensor=self.sensor,
                           eval=self.eval, predictors=self.predictors,
                           sweep=SweepConfig(param="sensor.sigma_mm", values=(self.sensor.sigma_mm,)))


# ---- the subjects' records ----------------------------------------------------------------------

def record_folder(s: SubjectsConfig) -> Path | None:
    """The folder ``subjects.folder`` names, absolute: as given (relative to the working folder),
    else relative to the data root; None when it is empty (synthetic subjects) or absent."""
    if not s.folder:
        return None
    from ..runner import data_root

    for p in (Path(s.folder), data_root() / s.folder):
        if p.is_dir():
            return p.resolve()
    return None


def record_paths(s: SubjectsConfig) -> list[Path]:
    """The ``subjects.n`` records read (``files`` inside ``folder``, else its first n)."""
    folder = record_folder(s)
    if folder is None:
        raise ConfigError(f"subjects.folder = {s.folder!r} is not a folder (looked in the working "
                          f"folder and under the data root $MOCOMP_DATA); name an existing folder "
                          f"of RR records, or '' for synthetic subjects")
    if s.files:
        return [folder / f for f in s.files]
    try:
        paths = list_records(folder, s.format)
    except RRFileError as e:
        raise ConfigError(f"subjects.folder = {s.folder!r}: {e}") from None
    if len(paths) < s.n:
        raise ConfigError(f"subjects.folder = {s.folder!r} holds {len(paths)} record(s); "
                          f"subjects.n = {s.n}; allowed n <= {len(paths)}")
    return paths[:s.n]


def record_files(path: Path, fmt: str) -> list[Path]:
    """The files reading one record opens, the one it needs first: the text file, or a WFDB
    record's annotation (``.ecg``) and, where present, its header (``.hea``)."""
    if (detect_format(path) if fmt == "auto" else fmt) != "wfdb":
        return [path]
    rec = path.with_suffix("") if path.suffix in (".hea", ".ecg") else path
    hea = rec.with_name(rec.name + ".hea")
    return [rec.with_name(rec.name + ".ecg")] + ([hea] if hea.is_file() else [])


def _inputs(cfg: Fig11Config) -> list:
    if not cfg.subjects.folder:
        return []
    return [f for p in record_paths(cfg.subjects) for f in record_files(p, cfg.subjects.format)]


def _validate(cfg: Fig11Config) -> None:
    s = cfg.subjects
    if s.files and not s.folder:
        raise ConfigError("subjects.files needs subjects.folder")
    if s.files and len(s.files) != s.n:
        raise ConfigError(f"subjects.files names {len(s.files)} record(s) but subjects.n = {s.n}; "
                          f"they must agree")
    if s.folder:
        paths = record_paths(s)  # a named folder must exist and hold the records
        missing = [record_files(p, s.format)[0].name for p in paths
                   if not record_files(p, s.format)[0].is_file()]
        if missing:
            key = "subjects.files" if s.files else "subjects.folder"
            raise ConfigError(f"{key}: {missing} not found in subjects.folder = {s.folder!r}")
    if not cfg.predictors:
        raise ConfigError("predictors must hold at least one predictor table, e.g. [predictors.ekf]")
    for p in cfg.predictors:  # run flags this study cannot honour are refused, not ignored
        if dict(p.static).get("fused"):
            raise ConfigError(f"predictors.{p.name}.fused = true: this study reports the EKF's lost-lock rate "
                              f"from the XLA filter's rate track, which the fused kernels do not give; allowed: false")
    validate_study(cfg.study())


# ---- computation -----------------------------------------------------------------------------------

def error_fn(pred, n_init: int, horizon: int):
    """Jitted per-trial (RMSE, max |error|) of the predictions of samples n_init.. (vmapped)."""
    import jax
    import jax.numpy as jnp

    from mocomp.models.predictors import rollout

    def one(params, z, y):
        err = rollout(pred, params, z, n_init, horizon) - y[n_init:]
        return jnp.sqrt(jnp.mean(err * err)), jnp.max(jnp.abs(err))

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def lock_fn(pred, n_init: int, horizon: int, rate_hz: float):
    """Jitted per-trial lost-lock flag of an EKF (vmapped): its rate estimate over the evaluated
    span against the true instantaneous rate ``w`` (rad/s, per sample), ``ekf.lost_lock``."""
    import jax

    from mocomp.models.predictors.ekf import lost_lock

    start = n_init - horizon + 1

    def one(params, z, w):
        return lost_lock(pred.rate_track(params, z, start), w[start:], rate_hz, LOCK_TOL, LOCK_S)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def ecg_lock_fn(t, n_init: int, horizon: int, rate_hz: float):
    """Jitted per-trial lost-lock flag of the rate an ideal ECG reports (the last completed RR
    interval, ``mocap.heart.last_beat_rate``) over the EKF's evaluated span, for the traces drawn
    from ``keys`` with intervals ``rr`` and true rate ``w``: what part of the lost-lock rate the
    definition itself charges to a causal estimator that knows every past beat exactly."""
    import jax

    from mocomp.mocap.rr_traces import trace_ecg_rate
    from mocomp.models.predictors.ekf import lost_lock

    start = n_init - horizon + 1

    def flags(keys, rr, w):
        ecg = jax.vmap(trace_ecg_rate, in_axes=(0, None, 0))(keys, t, rr)
        return lost_lock(ecg[:, start:], w[:, start:], rate_hz, LOCK_TOL, LOCK_S)

    return jax.jit(flags)


def hr_stats(rr_used: list[np.ndarray]) -> dict:
    """Fig. 10: heart rate 60 / RR of every simulated beat, and its beat-to-beat changes."""
    hr = [60.0 / r for r in rr_used]
    allhr = np.concatenate(hr)
    dhr = np.concatenate([np.diff(h) for h in hr])
    return {"mean_hr_bpm": allhr.mean(), "std_hr_bpm": allhr.std(ddof=1), "min_hr_bpm": allhr.min(),
            "max_hr_bpm": allhr.max(), "std_dhr_bpm": dhr.std(ddof=1), "n_beats": int(allhr.size)}


def summary(r: np.ndarray) -> tuple[float, float, float, int, int]:
    """(mean, std, sem, n) of the finite values of ``r``, and the count of non-finite ones."""
    ok = np.isfinite(r)
    g = r[ok].astype(np.float64)
    n = int(g.size)
    std = float(g.std(ddof=1)) if n > 1 else float("nan")
    return (float(g.mean()) if n else float("nan"), std, std / math.sqrt(n) if n > 1 else float("nan"),
            n, int((~ok).sum()))


def _sources(cfg: Fig11Config, ctx: RunContext, duration: float, fs: float, k_subj):
    """[(label, source, spec)]: the real records (``RecordWindows``) or the synthetic subjects."""
    import jax

    from mocomp.mocap.rr import read_rr
    from mocomp.mocap.rr_synth import DEFAULT_POPULATION, draw_subject
    from mocomp.mocap.rr_traces import prepare_record

    s = cfg.subjects
    if s.folder:
        out = []
        for p in record_paths(s):
            series = read_rr(p, s.format, s.units, s.out_of_range)
            out.append((Path(series.source).name, ctx.rel(series.source),
                        prepare_record(series, duration + 1.0 / fs, ctx.dtype)))
        return out
    subj_keys = jax.random.split(k_subj, s.n)
    return [(f"synthetic_{i + 1}", f"rr_synth DEFAULT_POPULATION seed {cfg.seed} #{i}",
             draw_subject(subj_keys[i], DEFAULT_POPULATION, ctx.dtype)) for i in range(s.n)]


def run(cfg: Fig11Config, ctx: RunContext) -> Results:
    """Every subject x predictor; per-trial RMSE and maximum absolute error kept in ``_trials``."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.rr_traces import RecordWindows, beats_in_span, record_batch, synthetic_batch
    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template

    from ..evaluation import predictor_setup

    ev, sen = cfg.eval, cfg.sensor
    study = cfg.study()
    dtype = ctx.dtype
    duration = ev.init_s + ev.eval_s
    fs = sen.rate_hz
    n_init = int(math.floor(ev.init_s * fs + 1e-9))
    t = sample_times(duration, fs, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    sigma = jnp.asarray(sen.sigma_mm, dtype)
    k_subj, k_trials = jax.random.split(jax.random.PRNGKey(cfg.seed))
    setups = [(p.name, *predictor_setup(p, study, dtype)) for p in cfg.predictors]
    fns = {name: error_fn(pred, n_init, study.total_horizon) for name, pred, _ in setups}
    locks = {name: lock_fn(pred, n_init, study.total_horizon, fs) for name, pred, _ in setups
             if hasattr(pred, "rate_track")}
    sources = _sources(cfg, ctx, duration, fs, k_subj)
    ecg_lost = ecg_lock_fn(t, n_init, study.total_horizon, fs)
    synth_fn = jax.jit(lambda k, subj: synthetic_batch(k, t, tpl, subj, sigma, duration, with_rate=True))
    n_chunks = math.ceil(ev.trials / ev.chunk)
    ctx.expect(len(sources) * n_chunks)
    rows, subj_rows, trials = [], [], {}
    for si, (label, source, spec) in enumerate(sources):
        keys = jax.random.split(jax.random.fold_in(k_trials, si), ev.trials)
        if cfg.subjects.folder:
            rec_fn = jax.jit(lambda k, rr, st, n=spec.n_beats: record_batch(
                k, t, tpl, RecordWindows(rr, st, n, ""), sigma, with_rate=True))
            make = lambda k, spec=spec, rec_fn=rec_fn: rec_fn(k, spec.rr, spec.starts)  # noqa: E731
        else:
            make = lambda k, spec=spec: synth_fn(k, spec)  # noqa: E731

        def compute(lo, make=make, keys=keys):
            y, z, rr, w = make(keys[lo:lo + ev.chunk])
            beats = beats_in_span(np.asarray(rr), duration)
            out = {"beats": np.concatenate(beats), "beat_counts": np.array([len(b) for b in beats]),
                   "ecg_lost_lock": ecg_lost(keys[lo:lo + ev.chunk], rr, w)}
            for name, _, params in setups:
                out[f"{name}/rmse"], out[f"{name}/maxabs"] = fns[name](params, z, y)
                if name in locks:
                    out[f"{name}/lost_lock"] = locks[name](params, z, w)
            return out

        per = {name: ([], [], []) for name, _, _ in setups}
        used, ecg = [], []
        for lo in range(0, ev.trials, ev.chunk):
            hi = min(ev.trials, lo + ev.chunk)
            chunk = ctx.piece(f"s{si:04d}_t{lo:09d}", lambda: compute(lo),
                              f"subject {si + 1}/{len(sources)} {label} trials {lo}-{hi - 1}")
            used += np.split(chunk["beats"], np.cumsum(chunk["beat_counts"])[:-1])
            ecg.append(chunk["ecg_lost_lock"])
            for name, _, _ in setups:
                per[name][0].append(chunk[f"{name}/rmse"])
                per[name][1].append(chunk[f"{name}/maxabs"])
                if name in locks:
                    per[name][2].append(chunk[f"{name}/lost_lock"])
        hr = hr_stats(used)
        ecg = np.concatenate(ecg).astype(bool)
        trials[f"{label}/ecg_last_rr/lost_lock"] = ecg
        subj_rows.append({"subject": label, "source": source, **hr, "ecg_lost_lock_n": int(ecg.sum()),
                          "ecg_lost_lock_rate": float(ecg.mean())})
        msg = []
        for name, _, _ in setups:
            r, m = np.concatenate(per[name][0]), np.concatenate(per[name][1])
            trials[f"{label}/{name}/rmse"], trials[f"{label}/{name}/maxabs"] = r, m
            rm, rs, rse, n, nd = summary(r)
            mm, ms, _, _, _ = summary(m)
            lost = np.concatenate(per[name][2]).astype(bool) if name in locks else None
            if lost is not None:
                trials[f"{label}/{name}/lost_lock"] = lost
            rows.append({"study": cfg.name, "subject": label, "source": source, "predictor": name,
                         "rmse_mean_mm": rm, "rmse_std_mm": rs, "rmse_sem_mm": rse,
                         "maxabs_mean_mm": mm, "maxabs_std_mm": ms, "n": n, "n_diverged": nd,
                         "lost_lock_n": np.nan if lost is None else int(lost.sum()),
                         "lost_lock_rate": np.nan if lost is None else float(lost.mean()),
                         "lost_lock_ci95_hi": np.nan if lost is None else rate_upper_95(int(lost.sum()), lost.size),
                         "sigma_mm": sen.sigma_mm, "horizon": study.total_horizon,
                         "seed": cfg.seed, "dtype": cfg.dtype})
            msg.append(f"{name}={rm:.3f}" + ("" if lost is None else f" (lost lock {lost.mean():.1%})"))
        ctx.log(f"[{cfg.name}] subject {si + 1}/{len(sources)} {label}: HR {hr['mean_hr_bpm']:.1f} "
                f"+- {hr['std_hr_bpm']:.1f} bpm; RMSE " + " ".join(msg)
                + f"; ideal-ECG rate lost lock {ecg.mean():.1%}")
    table = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    subjects = pd.DataFrame(subj_rows, columns=SUBJECT_COLUMNS)
    keys = {"seed": cfg.seed, "trials": ev.trials, "chunk": ev.chunk,
            "derivation": "k_subj, k_trials = jax.random.split(jax.random.PRNGKey(seed)); synthetic "
                          "subject i from jax.random.split(k_subj, n)[i]; trials of subject i use "
                          "jax.random.split(jax.random.fold_in(k_trials, i), trials)"}
    return Results(tables={"": table, "_subjects": subjects, "_ordering": ordering(table, trials)},
                   arrays={"_trials": trials},
                   meta={"columns": RESULT_COLUMNS, "subject_columns": SUBJECT_COLUMNS, "keys": keys},
                   summary=table[["subject", "predictor", "rmse_mean_mm", "rmse_std_mm",
                                  "maxabs_mean_mm", "n", "n_diverged", "lost_lock_rate"]])


def rate_upper_95(k: int, n: int) -> float:
    """Upper end of the two-sided 95 % Clopper-Pearson interval of a rate of k events in n trials:
    the p at which P(X <= k | n, p) = 0.025 (1 for k = n)."""
    from scipy.stats import beta

    return 1.0 if k >= n else float(beta.ppf(0.975, k + 1, n - k))


def ordering(table: pd.DataFrame, trials: dict) -> pd.DataFrame:
    """Per subject, the paper's qualitative findings (Section 4.2) checked on the measured RMSEs.

    ``ekf_best``: EKF lowest mean RMSE; ``ar_beats_fading``: AR below fading AR, with the paired
    (same traces) difference ``ar_minus_fading_mm`` and its standard error; ``last_cycle_worse``:
    last cycle above both AR filters; ``wflc_worst``: WFLC highest.  Columns are absent-safe: a
    check whose predictors were not run is NaN.
    """
    rows = []
    for subj, g in table.groupby("subject", sort=False):
        m = dict(zip(g["predictor"], g["rmse_mean_mm"]))
        row = {"subject": subj}
        has = lambda *n: all(k in m for k in n)  # noqa: E731
        row["ekf_best"] = m.get("ekf") == min(m.values()) if has("ekf") else np.nan
        row["wflc_worst"] = m.get("wflc") == max(m.values()) if has("wflc") else np.nan
        if has("ar", "fading_ar"):
            d = trials[f"{subj}/ar/rmse"] - trials[f"{subj}/fading_ar/rmse"]
            d = d[np.isfinite(d)]
            row["ar_beats_fading"] = m["ar"] < m["fading_ar"]
            row["ar_minus_fading_mm"] = float(d.mean())
            row["ar_minus_fading_sem_mm"] = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else np.nan
        if has("last_cycle", "ar", "fading_ar"):
            row["last_cycle_worse"] = m["last_cycle"] > max(m["ar"], m["fading_ar"])
        rows.append(row)
    return pd.DataFrame(rows)


# ---- plot ---------------------------------------------------------------------------------------------

def plot_fig11(table: pd.DataFrame, out: str | Path, title: str = "") -> Path:
    """Fig. 11 style: A, RMSE; B, maximum absolute error, per subject and predictor (+-1 s.d.)."""
    import matplotlib.pyplot as plt

    from ..plots import LABELS, STYLE, save_figure

    out = Path(out)
    subjects = list(dict.fromkeys(table["subject"]))
    preds = list(dict.fromkeys(table["predictor"]))
    x = np.arange(len(subjects))
    width = 0.8 / len(preds)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, col, ylabel in ((axes[0], "rmse", "RMSE (mm)"), (axes[1], "maxabs", "Max. absolute error (mm)")):
        for j, name in enumerate(preds):
            g = table[table["predictor"] == name].set_index("subject").loc[subjects]
            color, _ = STYLE.get(name, (None, "o"))
            ax.bar(x + (j - (len(preds) - 1) / 2) * width, g[f"{col}_mean_mm"], width,
                   yerr=g[f"{col}_std_mm"], color=color, label=LABELS.get(name, name), capsize=2,
                   error_kw={"lw": 0.8})
        if col == "rmse":
            ax.axhline(float(table["sigma_mm"].iloc[0]), color="k", ls="--", lw=1, label=r"$\sigma_R$")
        ax.set_xticks(x, [f"{i + 1}" for i in range(len(subjects))])
        ax.set_xlabel("Subject")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
        ax.set_title(f"{'AB'[col != 'rmse']}", loc="left", fontweight="bold")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    n = int(table["n"].max())
    fig.suptitle(f"{title or table['study'].iloc[0]}\n{n} trials per subject; error bars ±1 s.d. over trials; "
                 f"subjects: {', '.join(str(s) for s in subjects)}", fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return save_figure(fig, out)


def plot(files: ResultFiles) -> list:
    return [plot_fig11(files.table(), files.plot_path(), title=files.title)]


STUDY = Study(
    kind="fig11",
    config=Fig11Config,
    run=run,
    plot=plot,
    doc="Predictor RMSE and max. error on RR-modulated traces, five subjects (Yuen et al. 2009, Figs. 10-11).",
    trials_key="eval.trials",
    tiny=("eval.trials=2", "eval.chunk=2", "eval.init_s=11", "eval.eval_s=1", "subjects.n=1"),
    validate=_validate,
    inputs=_inputs,
)
