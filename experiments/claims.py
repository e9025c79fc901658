"""The papers' checkable claims, computed from study results (``mocomp reproduce``).

Each ``Claim`` names the study run (a ``Source``: a config and reduced-size overrides) whose
result files it is read from, the paper's value, our value, the tolerance and a verdict.  Its
``kind`` says what the comparison means:

- ``prediction``: nothing in the simulation was set from this number; agreement is a result;
- ``fitted``: a parameter of ours was fitted to this number (agreement is by construction);
- ``input``: the paper states a property of the system that we set as an input.

``reproduce`` runs every source once through the run skeleton (into a work folder, resumable),
evaluates the claims, and writes ``claims.csv`` (one row per claim) and the README block; with
``only`` it evaluates those claims and keeps the other rows of an existing ``claims.csv``.  A
claim's ``evaluate(files) -> (ours, holds)`` reads only written result files.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

COLUMNS = ["id", "paper", "where", "claim", "kind", "paper_value", "ours", "tolerance", "holds",
           "source", "n"]
KINDS = ("prediction", "fitted", "input")


@dataclass(frozen=True)
class Source:
    """A study run that claims read: a config and the overrides of its reduced size."""

    config: str
    overrides: tuple[str, ...] = ()
    name: str = ""  # the result name (default: the config's)


@dataclass(frozen=True)
class Claim:
    id: str
    paper: str
    where: str
    text: str
    kind: str
    source: str
    paper_value: str
    tolerance: str
    evaluate: Callable = field(repr=False, compare=False)


YUEN, SCHWEIKARD = "Yuen et al. 2009", "Schweikard et al. 2000"
FILTERS = ("ar", "fading_ar", "ekf", "wflc")  # the "four filters" of Fig. 9 (last cycle aside)


# ---- readers ------------------------------------------------------------------------------------

def _pivot(files, column="rmse_mean_mm") -> pd.DataFrame:
    """Sweep table as value x predictor."""
    return files.table().pivot(index="value", columns="predictor", values=column)


def _fmt(x, digits=3) -> str:
    return f"{x:.{digits}g}"


def _sweep_sigma(files) -> tuple[pd.DataFrame, np.ndarray]:
    """A σR sweep as value x predictor, and its σR values."""
    p = _pivot(files)
    return p, p.index.to_numpy(float)


def below_sigma(pred: str):
    def f(files):
        p, sig = _sweep_sigma(files)
        ratio = (p[pred].to_numpy() / sig)
        return f"max RMSE/σR {ratio.max():.3f}", bool((ratio < 1).all())
    return f


def about_sigma(pred: str, lo=0.8, hi=1.2):
    def f(files):
        p, sig = _sweep_sigma(files)
        ratio = p[pred].to_numpy() / sig
        return f"RMSE/σR {ratio.min():.2f}-{ratio.max():.2f}", bool((ratio >= lo).all() and (ratio <= hi).all())
    return f


def best_everywhere(pred: str, among=FILTERS):
    def f(files):
        p = _pivot(files)[list(among)]
        best = p.idxmin(axis=1)
        n_best = int((best == pred).sum())
        lost = ", ".join(f"{v:g}: {b}" for v, b in best.items() if b != pred)
        return f"best at {n_best}/{len(best)}" + (f" (else {lost})" if lost else ""), n_best == len(best)
    return f


def ekf_below_sigma_all_steps(files):
    t = files.table()
    e = t[t.predictor == "ekf"]
    ratio = (e.rmse_mean_mm / e.sigma_mm).to_numpy()
    return f"max RMSE/σR {ratio.max():.3f}", bool((ratio < 1).all())


def ar_degrades(files):
    p = _pivot(files)["ar"]
    r = p.loc[[v for v in p.index if abs(v) >= 10]].min() / p.loc[0.0]
    return f"AR at |ΔHR| = 10 / at 0: {r:.2f}", bool(r >= 2.0)


def fading_beats_ar(files):
    p = _pivot(files)
    sel = [v for v in p.index if abs(v) >= 2]
    wins = int((p.loc[sel, "fading_ar"] < p.loc[sel, "ar"]).sum())
    return f"fading AR better at {wins}/{len(sel)} steps", wins == len(sel)


def wflc_near_ekf_at_zero(files):
    p = _pivot(files)
    r = p.loc[0.0, "wflc"] / p.loc[0.0, "ekf"]
    return f"WFLC/EKF at ΔHR = 0: {r:.2f}", bool(r <= 1.2)


def ordered_everywhere(better: str, worse: str, where=lambda v: True):
    """``better`` has a lower RMSE than ``worse`` at every swept value selected by ``where``."""
    def f(files):
        p = _pivot(files)
        sel = [v for v in p.index if where(v)]
        if not sel:
            raise KeyError(f"no swept value selected for {better} < {worse}")
        wins = int((p.loc[sel, better] < p.loc[sel, worse]).sum())
        return f"{better} below {worse} at {wins}/{len(sel)}", wins == len(sel)
    return f


def ratio_at(num: str, den: str, value: float, hi: float):
    """RMSE(num) / RMSE(den) at one swept value, at most ``hi``."""
    def f(files):
        p = _pivot(files)
        r = float(p.loc[value, num] / p.loc[value, den])
        return f"{num}/{den} at {value:g}: {r:.2f}", bool(r <= hi)
    return f


def ratio_band(num: str, den: str, lo=0.8, hi=1.2):
    """RMSE(num) / RMSE(den) inside [lo, hi] at every swept value."""
    def f(files):
        p = _pivot(files)
        r = (p[num] / p[den]).to_numpy()
        return f"{num}/{den} {r.min():.2f}-{r.max():.2f}", bool((r >= lo).all() and (r <= hi).all())
    return f


def only_majority_below_sigma(pred: str):
    """``pred`` is below σR at more than half of the swept values, and no other predictor is."""
    def f(files):
        t = files.table()
        share = {k: float((g.rmse_mean_mm < g.sigma_mm).mean()) for k, g in t.groupby("predictor")}
        others = {k: v for k, v in share.items() if k != pred}
        text = ", ".join(f"{k} {100 * v:.0f} %" for k, v in sorted(share.items()))
        return text, bool(share[pred] > 0.5 and all(v <= 0.5 for v in others.values()))
    return f


def above_sigma_where(pred: str, where):
    def f(files):
        t = files.table()
        g = t[(t.predictor == pred) & t.value.map(where)]
        ratio = (g.rmse_mean_mm / g.sigma_mm).to_numpy()
        if ratio.size == 0:
            raise KeyError(f"no swept value of {pred} selected")
        return f"min RMSE/σR {ratio.min():.2f} over {len(ratio)} steps", bool((ratio > 1).all())
    return f


def fig11_all_subjects(test: Callable[[pd.DataFrame], bool], what: str):
    def f(files):
        t = files.table()
        ok = [bool(test(g)) for _, g in t.groupby("subject")]
        return f"{what} for {sum(ok)}/{len(ok)} subjects", all(ok)
    return f


def _sub(g, pred, col="rmse_mean_mm"):
    return float(g.loc[g.predictor == pred, col].iloc[0])


def servo_value(pred, sigma, column, paper, rel=0.15):
    def f(files):
        t = files.table()
        row = t[(t.predictor == pred) & (t.condition == "compensated") & np.isclose(t.sigma_mm, sigma)
                & np.isclose(t.sigma_hr_bpm, 0.0)]
        v = float(row[column].iloc[0])
        return _fmt(v), bool(abs(v - paper) <= rel * paper)
    return f


def servo_added(sigmas=(1.3, 3.3, 4.3), paper=0.14, tol=0.07):
    def f(files):
        t = files.table()
        e = t[(t.predictor == "ekf") & (t.condition == "compensated") & np.isclose(t.sigma_hr_bpm, 0.0)]
        v = e.set_index("sigma_mm").loc[list(sigmas), "added_by_mci_mm"].to_numpy(float)
        return ", ".join(_fmt(x, 2) for x in v), bool((np.abs(v - paper) <= tol).all())
    return f


def servo_best(files):
    t = files.table()
    c = t[(t.condition == "compensated") & np.isclose(t.sigma_hr_bpm, 0.0)]
    best = c.loc[c.groupby("sigma_mm").mci_rmse_mm.idxmin(), ["sigma_mm", "predictor"]]
    n = int((best.predictor == "ekf").sum())
    return f"EKF best at {n}/{len(best)} noise levels", n == len(best)


from .fit_sensor import FIT_SIGMAS as SENSOR_FIT_SIGMAS  # noqa: E402  (the levels the fit uses)


def _fit_kind(sigma: float) -> str:
    return "fitted" if any(abs(sigma - s) < 1e-9 for s in SENSOR_FIT_SIGMAS) else "prediction"


def sensor_parameter(name, lo, hi, unit):
    """A fitted tracker-model parameter as the servo run used it (its config in the result JSON)."""
    def f(files):
        v = float(files.meta["config"]["sensor"][name])
        return f"{_fmt(v)} {unit}".strip(), bool(lo <= v <= hi)
    return f


def uncompensated(column, delay_ms, paper, rel=0.15):
    def f(files):
        t = files.table()
        row = t[(t.condition == "uncompensated_noiseless") & np.isclose(t.measurement_delay_ms, delay_ms)]
        v = float(row[column].iloc[0])
        return _fmt(v), bool(abs(v - paper) <= rel * paper)
    return f


def ekf_no_degradation(files, limit=1.2):
    t = files.table()
    e = t[(t.predictor == "ekf") & (t.condition == "compensated")]
    e = e[np.isclose(e.sigma_mm, e.sigma_mm.min())].set_index("sigma_hr_bpm")["mci_rmse_mm"]
    r = float(e.max() / e.loc[0.0])
    return f"worst/σHR=0: {r:.2f} ({e.loc[0.0]:.2f} → {e.max():.2f} mm)", bool(r <= limit)


def ekf_in_phase(files, limit=0.01):
    """Section 7 on Fig. 13: "the filter remained in phase with the target" at sigma_HR 1-4 bpm;
    read as the lost-lock rate of the servo study's EKF (rate estimate > 10 % off the true rate for
    > 2 s) below ``limit`` at every sigma_HR > 0, with the 95 % upper bound the trials allow."""
    from .studies.fig11 import rate_upper_95

    t = files.table()
    e = t[(t.predictor == "ekf") & (t.condition == "compensated") & (t.sigma_hr_bpm > 0)]
    e = e[np.isclose(e.sigma_mm, e.sigma_mm.min())].set_index("sigma_hr_bpm")
    lost, n = e["lost_lock_n"].astype(int), e["n"].astype(int)
    text = ", ".join(f"{k:g} bpm {v}/{m}" for k, v, m in zip(lost.index, lost, n))
    hi = max(rate_upper_95(v, m) for v, m in zip(lost, n))
    return f"lost lock {text} (95 % upper bound ≤ {100 * hi:.0f} %)", bool((e["lost_lock_rate"] < limit).all())


def mci_quantity(name, paper, rel, diagnostics=False):
    """A measured MCI quantity; with ``diagnostics`` the same measured without potentiometer
    noise and for the linear loop is shown beside it (the verdict is on the instrument as built)."""
    def f(files):
        t = files.table("_characteristics").set_index("quantity")
        v = float(t.loc[name, "value"])
        ok = abs(v - paper) <= rel * abs(paper) if paper else abs(v) <= rel
        text = _fmt(v)
        if diagnostics:
            text += (f" (no pot noise {_fmt(float(t.loc[name + '_no_noise', 'value']))}, "
                     f"linear loop {_fmt(float(t.loc[name + '_linear', 'value']))})")
        return text, bool(ok)
    return f


# ---- sources and claims ---------------------------------------------------------------------------

SOURCES = {
    "fig9a": Source("fig9a_noise.toml", ("eval.trials=100",)),
    "fig9b": Source("fig9b_dhr.toml", ("eval.trials=100",)),
    # seed 1: synthetic subjects the EKF's re-lock settings were not chosen on (fig11_ablation part
    # C chose them on the seed-0 subjects of configs/fig11_rr.toml and on nsr2db)
    "fig11": Source("fig11_rr.toml", ("eval.trials=50", "seed=1")),
    "servo": Source("servo_3dus.toml", ()),          # the committed size (20 trials): ~5 min
    "servo_hr": Source("servo_variable_hr.toml", ()),
    "mci": Source("", (), name="mci"),  # mocomp mci-characterize
}

CLAIMS: list[Claim] = [
    # Fig. 9A: fixed rate, RMSE against measurement noise
    Claim("Y-9A-ekf", YUEN, "Fig. 9A", "EKF prediction below σR at every σR", "prediction", "fig9a",
          "RMSE < σR", "strict", below_sigma("ekf")),
    Claim("Y-9A-ar", YUEN, "Fig. 9A", "AR filter below σR at every σR", "prediction", "fig9a",
          "RMSE < σR", "strict", below_sigma("ar")),
    Claim("Y-9A-wflc", YUEN, "Fig. 9A", "WFLC below σR at every σR", "prediction", "fig9a",
          "RMSE < σR", "strict", below_sigma("wflc")),
    Claim("Y-9A-fading-below", YUEN, "Fig. 9A", "fading AR below σR at every σR", "prediction", "fig9a",
          "RMSE < σR", "strict", below_sigma("fading_ar")),
    Claim("Y-9A-best", YUEN, "Fig. 9A", "EKF best of the four filters, 0.3 ≤ σR ≤ 3 mm", "prediction",
          "fig9a", "EKF lowest", "at every σR", best_everywhere("ekf")),
    Claim("Y-9A-lc", YUEN, "Fig. 9A", "last cycle about σR", "prediction", "fig9a", "≈ σR",
          "0.8-1.2 σR", about_sigma("last_cycle")),
    Claim("Y-9A-fading", YUEN, "Fig. 9A", "fading AR about σR", "prediction", "fig9a", "≈ σR",
          "0.8-1.2 σR", about_sigma("fading_ar")),
    Claim("Y-9A-fading-lc", YUEN, "Fig. 9A", "fading AR (f = 0.985) no worse than the last cycle",
          "prediction", "fig9a", "fading AR ≤ last cycle", "at every σR",
          ordered_everywhere("fading_ar", "last_cycle")),
    # Fig. 9B: step change of heart rate
    Claim("Y-9B-ekf", YUEN, "Fig. 9B", "EKF below σR for every step ΔHR", "prediction", "fig9b",
          "RMSE < σR", "strict", ekf_below_sigma_all_steps),
    Claim("Y-9B-best", YUEN, "Fig. 9B", "EKF best of the four filters for every step", "prediction",
          "fig9b", "EKF lowest", "at every step", best_everywhere("ekf")),
    Claim("Y-9B-ar", YUEN, "Fig. 9B", "AR filter degrades quickly as |ΔHR| grows", "prediction", "fig9b",
          "degrades", "≥ 2x at |ΔHR| = 10", ar_degrades),
    Claim("Y-9B-fading", YUEN, "Fig. 9B", "fading AR better than AR when the rate changes", "prediction",
          "fig9b", "fading < AR", "every |ΔHR| ≥ 2", fading_beats_ar),
    Claim("Y-9B-wflc", YUEN, "Fig. 9B", "WFLC close to the EKF without a rate change", "prediction",
          "fig9b", "≈ EKF", "≤ 1.2x EKF", wflc_near_ekf_at_zero),
    Claim("Y-9B-only", YUEN, "Fig. 9B", "EKF the only method below σR for most ΔHR", "prediction",
          "fig9b", "EKF only", "> half of the steps; others ≤ half", only_majority_below_sigma("ekf")),
    Claim("Y-9B-ar-small", YUEN, "Fig. 9B", "AR close to the EKF without a rate change", "prediction",
          "fig9b", "≈ EKF", "≤ 1.2x EKF", ratio_at("ar", "ekf", 0.0, 1.2)),
    Claim("Y-9B-wflc-slow", YUEN, "Fig. 9B", "WFLC slow to converge for ΔHR > 4 bpm", "prediction",
          "fig9b", "slow", "above σR at every ΔHR > 4", above_sigma_where("wflc", lambda v: v > 4)),
    Claim("Y-9B-fading-cost", YUEN, "Fig. 9B", "fading AR less accurate than AR without a rate change",
          "prediction", "fig9b", "AR < fading AR", "at ΔHR = 0",
          ordered_everywhere("ar", "fading_ar", lambda v: v == 0.0)),
    Claim("Y-9B-lc", YUEN, "Fig. 9B", "last cycle comparable to the fading AR", "prediction", "fig9b",
          "≈ fading AR", "0.8-1.2x at every ΔHR", ratio_band("last_cycle", "fading_ar")),
    # Fig. 11: RR-modulated subjects
    Claim("Y-11-ekf", YUEN, "Fig. 11", "EKF best for every subject", "prediction", "fig11", "EKF lowest",
          "every subject", fig11_all_subjects(
              lambda g: g.loc[g.rmse_mean_mm.idxmin(), "predictor"] == "ekf", "EKF best")),
    Claim("Y-11-ekf-sigma", YUEN, "Fig. 11", "EKF mean RMSE below σR for every subject", "prediction",
          "fig11", "RMSE < σR", "every subject", fig11_all_subjects(
              lambda g: _sub(g, "ekf") < float(g.sigma_mm.iloc[0]), "EKF < σR")),
    Claim("Y-11-ar", YUEN, "Fig. 11", "AR below σR (deviations from the average motion below the noise)",
          "prediction", "fig11", "RMSE < σR", "every subject", fig11_all_subjects(
              lambda g: _sub(g, "ar") < float(g.sigma_mm.iloc[0]), "AR < σR")),
    Claim("Y-11-wflc", YUEN, "Fig. 11", "WFLC worst for every subject", "prediction", "fig11",
          "WFLC highest", "every subject", fig11_all_subjects(
              lambda g: g.loc[g.rmse_mean_mm.idxmax(), "predictor"] == "wflc", "WFLC worst")),
    Claim("Y-11-ar-fading", YUEN, "Fig. 11", "AR moderately better than the fading AR", "prediction",
          "fig11", "AR < fading AR", "every subject", fig11_all_subjects(
              lambda g: _sub(g, "ar") < _sub(g, "fading_ar"), "AR < fading AR")),
    Claim("Y-11-lc", YUEN, "Fig. 11", "last cycle worse than the AR", "prediction", "fig11",
          "last cycle > AR", "every subject", fig11_all_subjects(
              lambda g: _sub(g, "last_cycle") > _sub(g, "ar"), "last cycle > AR")),
    # Section 6: delay-compensated 3DUS servoing through the MCI
    # The tracker error model (mocap.sensor_errors) is fitted to the EKF prediction RMSE at
    # σR = 1.3 and 4.3 mm (experiments/fit_sensor.py -> results/sensor_fit.json); 3.3 mm is held out.
    *[Claim(f"Y-6-pred-{s}", YUEN, "Sec. 6", f"EKF prediction RMSE at σR = {s} mm, 82 ms ahead",
            _fit_kind(s), "servo", f"{p} mm", "±15 %", servo_value("ekf", s, "pred_rmse_mm", p))
      for s, p in ((1.3, 1.01), (3.3, 1.08), (4.3, 1.22))],
    *[Claim(f"Y-6-mci-{s}", YUEN, "Sec. 6", f"MCI synchronisation RMSE at σR = {s} mm (EKF)",
            _fit_kind(s), "servo", f"{p} mm", "±15 %", servo_value("ekf", s, "mci_rmse_mm", p))
      for s, p in ((1.3, 1.15), (3.3, 1.23), (4.3, 1.28))],
    Claim("Y-6-fit-jitter", YUEN, "Sec. 6.1", "fitted std of the 68 ms imaging delay (tracker model)",
          "fitted", "servo", "not stated", "below half the delay", sensor_parameter("jitter_ms", 0.0, 34.0, "ms")),
    Claim("Y-6-fit-coloured", YUEN, "Sec. 6.2", "fitted AR(1) share of the 1.30 mm segmentation variance",
          "fitted", "servo", "not stated", "in [0, 1]", sensor_parameter("coloured_frac", 0.0, 1.0, "")),
    Claim("Y-6-added", YUEN, "Sec. 6", "error added by the MCI to the prediction", "prediction", "servo",
          "0.14 mm", "±0.07 mm", servo_added()),
    Claim("Y-6-best", YUEN, "Sec. 6", "EKF the best predictor for servoing at every noise level",
          "prediction", "servo", "EKF lowest", "every σR", servo_best),
    Claim("Y-8-rms", YUEN, "Fig. 8", "uncompensated 75 ms delay: RMS synchronisation error",
          "prediction", "servo", "4.60 mm", "±15 %",
          uncompensated("mci_rmse_mm", 75.0, 4.60)),
    Claim("Y-8-peak", YUEN, "Fig. 8", "uncompensated 75 ms delay: peak synchronisation error",
          "prediction", "servo", "14.49 mm", "±15 %", uncompensated("max_error_mm", 75.0, 14.49)),
    Claim("Y-54-ekf", YUEN, "Sec. 5.4/7", "EKF estimates do not degrade for σHR 1-4 bpm", "prediction",
          "servo_hr", "no degradation", "≤ 1.2x σHR = 0", ekf_no_degradation),
    Claim("Y-54-phase", YUEN, "Sec. 7, Fig. 13", "EKF remains in phase with the target for σHR 1-4 bpm (with re-locking)",
          "prediction", "servo_hr", "in phase", "lost lock < 1 % of trials at every σHR", ekf_in_phase),
    # Section 3: the MCI
    Claim("Y-3-f3db", YUEN, "Sec. 3, Fig. 6", "MCI closed-loop -3 dB bandwidth", "fitted", "mci",
          "20.6 Hz", "±2 %", mci_quantity("f_3db_hz", 20.6, 0.02)),
    Claim("Y-3-delay", YUEN, "Sec. 3, Fig. 7", "MCI effective delay on mitral motion", "fitted", "mci",
          "14 ms", "±10 %", mci_quantity("effective_delay_ms", 14.0, 0.10)),
    Claim("Y-3-stat", YUEN, "Sec. 3", "MCI stationary error", "fitted", "mci", "0.009 mm", "±15 %",
          mci_quantity("stationary_error_pot_mm", 0.009, 0.15)),
    Claim("Y-3-rolloff", YUEN, "Sec. 3, Fig. 6", "MCI roll-off above the bandwidth", "prediction", "mci",
          "-40 dB/decade", "±15 %", mci_quantity("rolloff_db_per_decade", -40.0, 0.15, diagnostics=True)),
    # An input: the gains place four real poles (models.mci.fit_pid_gains), the paper's
    # "overdamped" built in; the check is that the 12-bit reading and its noise add none.
    Claim("Y-3-overshoot", YUEN, "Sec. 3", "MCI overdamped, no overshoot (0.2 mm step)", "input",
          "mci", "0 %", "≤ 1 %", mci_quantity("step_overshoot_pct", 0.0, 1.0, diagnostics=True)),
    Claim("Y-3-speed", YUEN, "Sec. 3", "MCI peak speed", "input", "mci", "290 mm/s", "±5 %",
          mci_quantity("peak_speed_mm_s", 290.0, 0.05)),
    Claim("Y-3-accel", YUEN, "Sec. 3", "MCI peak acceleration", "input", "mci", "17.5 m/s²", "±5 %",
          mci_quantity("peak_accel_m_s2", 17.5, 0.05)),
]


def register(claims: list[Claim], sources: dict[str, Source]) -> None:
    """Add another paper's claims (the respiratory ones live beside their studies)."""
    SOURCES.update(sources)
    CLAIMS.extend(claims)


# ---- running ------------------------------------------------------------------------------------

def run_source(key: str, work: Path, overrides: tuple[str, ...] = (), log=None):
    """Run (or reuse, when its digest is current) the study of source ``key`` into ``work``;
    returns its ResultFiles."""
    from . import runner
    from .study import ResultFiles

    src = SOURCES[key]
    if key == "mci" or not src.config:
        from .mci_characterize import characterize

        out = work / "mci"  # about a minute: measured again every time (no digest of its own)
        characterize(out_dir=out)
        return ResultFiles(out, "mci")
    config = CONFIGS / src.config
    _, cfg = runner.load_config(config, (*src.overrides, *overrides))
    out = work / key
    if not runner.is_current(config, out, (*src.overrides, *overrides)):
        from .config import ConfigError

        try:  # continue an interrupted run of the same source ...
            runner.run_study(config, out, resume=True, overrides=(*src.overrides, *overrides), log=log)
        except ConfigError as e:  # ... or start over when its size or config changed
            if "cannot resume" not in str(e):
                raise
            runner.run_study(config, out, restart=True, overrides=(*src.overrides, *overrides), log=log)
    return ResultFiles(out, cfg.name)


def evaluate(claims, files_of: Callable[[str], object]) -> pd.DataFrame:
    rows = []
    for c in claims:
        files = files_of(c.source)
        try:
            ours, holds = c.evaluate(files)
        except (KeyError, IndexError, FileNotFoundError) as e:
            ours, holds = f"not computed ({type(e).__name__}: {e})", False
        n = ""
        try:
            t = files.table()
            if "n" in t:
                n = int(pd.to_numeric(t["n"], errors="coerce").max())
        except (FileNotFoundError, ValueError):
            pass
        rows.append({"id": c.id, "paper": c.paper, "where": c.where, "claim": c.text, "kind": c.kind,
                     "paper_value": c.paper_value, "ours": ours, "tolerance": c.tolerance,
                     "holds": bool(holds), "source": c.source, "n": n})
    return pd.DataFrame(rows, columns=COLUMNS)


def reproduce(out_dir: str | Path = "results", work: str | Path = "runs/reproduce",
              only: tuple[str, ...] = (), log=None) -> pd.DataFrame:
    """Run every source, evaluate every claim, write ``<out_dir>/claims.csv``.

    ``only`` (claim ids or sources), ``out_dir`` and ``work`` are checked before any study runs.
    """
    from .checkpoint import atomic_write
    from .outputs import check_out_dir, check_targets

    _load_respiratory()
    check_only(only)
    out = check_out_dir(out_dir) / "claims.csv"
    check_targets([out])
    work = check_out_dir(work, "--work")
    claims = [c for c in CLAIMS if not only or c.source in only or c.id in only]
    cache: dict = {}

    def files_of(key):
        if key not in cache:
            cache[key] = run_source(key, work, log=log)
        return cache[key]

    table = evaluate(claims, files_of)
    if only and out.is_file():
        table = merge_rows(read_table(out), table)
    atomic_write(out, lambda p: table.to_csv(p, index=False, lineterminator="\n"))
    return table


def check_only(only) -> None:
    """Refuse ``only`` entries that are neither a registered claim id nor a source, listing both
    (an unknown one would select nothing and write an empty claims.csv)."""
    from .config import ConfigError

    ids = [c.id for c in CLAIMS]
    unknown = [x for x in only if x not in SOURCES and x not in ids]
    if unknown:
        raise ConfigError(f"--only: unknown claim id or source {', '.join(map(repr, unknown))}; "
                          f"sources: {', '.join(map(repr, SOURCES))}; claim ids: {', '.join(map(repr, ids))}")


def read_table(path: str | Path) -> pd.DataFrame:
    """A written claims.csv, typed as ``evaluate`` returns it (``holds`` bool, ``n`` int or '')."""
    t = pd.read_csv(path, dtype=str, keep_default_na=False)
    t["holds"] = t["holds"].str.strip().str.lower() == "true"
    t["n"] = [int(v) if v.strip() else "" for v in t["n"]]
    return t[COLUMNS]


def merge_rows(old: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    """``old`` with the rows of ``new`` put in place of those with the same id, in the order of
    the registered claims (a ``reproduce --only`` run keeps the other claims' finished rows;
    rows of claims no longer registered are dropped)."""
    rows = {r["id"]: r for r in old.to_dict("records")}
    rows.update({r["id"]: r for r in new.to_dict("records")})
    order = [c.id for c in CLAIMS if c.id in rows]
    return pd.DataFrame([rows[i] for i in order], columns=COLUMNS)


def _load_respiratory() -> None:
    """The respiratory claims register themselves from their module, if it is there."""
    import importlib

    try:
        importlib.import_module("mocomp.experiments.claims_resp")
    except ModuleNotFoundError as e:
        if "claims_resp" not in str(e):
            raise


def summary(table: pd.DataFrame) -> str:
    pred = table[table.kind == "prediction"]
    return (f"{len(table)} claims: {int(pred.holds.sum())}/{len(pred)} predictions hold "
            f"({100 * pred.holds.mean():.0f} %), "
            + ", ".join(f"{k} {int((table.kind == k).sum())}" for k in KINDS))


def markdown(table: pd.DataFrame) -> str:
    """The README's comparison table, generated from claims.csv."""
    lines = ["| id | paper | where | claim | kind | paper | ours | tolerance | holds |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table.itertuples():
        cells = (r.id, r.paper, r.where, r.claim, r.kind, r.paper_value, r.ours, r.tolerance,
                 "yes" if r.holds else "**no**")
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines)


def _cell(value) -> str:
    """A table cell: a ``|`` inside it (``|ΔHR|``) escaped, so the row keeps its columns."""
    return str(value).replace("|", r"\|")


README_START, README_END = "<!-- claims:start -->", "<!-- claims:end -->"


def update_readme(table: pd.DataFrame, readme: str | Path = "README.md") -> bool:
    """Replace the block between the claims markers of the README; False if there is none."""
    p = Path(readme)
    text = p.read_text()
    if README_START not in text or README_END not in text:
        return False
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    block = (f"{README_START}\n<!-- generated by `mocomp reproduce` from results/claims.csv -->\n\n"
             f"{summary(table)}.\n\n{markdown(table)}\n{README_END}")
    p.write_text(head + block + tail)
    return True
