"""The respiratory claims of Schweikard et al. (2000), registered into ``experiments.claims``.

Sources are the respiratory studies at a reduced size.  The robot-lag study computes its own
claim rows (Table 1, the lag falling with speed, the breathing lag error) and writes them as its
``_claims`` table; those rows are taken over as they are, their kind from the same config
(``paper.fit_to``: the numbers its one parameter is fitted to).
"""
from __future__ import annotations

import numpy as np

from .claims import SCHWEIKARD, Claim, Source, register


def _by_points(files, method: str, source: str):
    t = files.table()
    t = t[(t.method == method) & (t.source == source)]
    return t.groupby("n_points").rmse_mean_mm.mean()


def few_points_suffice(source: str, method: str = "deformation", few: int = 7, within: float = 0.25):
    """Paper (Fig. 9): 'only a few time points are sufficient': the error with ``few`` training
    points is within ``within`` of the best error over all training-set sizes, and below the
    error with 2 points."""
    def f(files):
        e = _by_points(files, method, source)
        best = float(e.min())
        r = float(e.loc[few]) / best
        return (f"{few} points: {e.loc[few]:.2f} mm, best {best:.2f} mm, 2 points {e.iloc[0]:.2f} mm",
                bool(r <= 1 + within and e.loc[few] < e.iloc[0]))
    return f


def regression_rms(source: str, paper: float = 0.61, rel: float = 0.5):
    def f(files):
        r = files.table("_regression")
        v = float(r[r.source == source].rms_ext_on_int_mm.median())
        return f"median {v:.2f} mm over {int((r.source == source).sum())} traces", bool(abs(v - paper) <= rel * paper)
    return f


def shift_detected(method: str = "deformation", shift: float = 5.0, at_least: float = 0.9):
    """Paper ("Detecting Patient Motion"): a deviation above delta between predicted and X-ray
    positions flags the shift.  Holds when at least ``at_least`` of the patients are flagged at the
    first X-ray after a rigid ``shift`` mm with the calibrated delta; the row also states what
    decides it (delta, the model's own deviation before the shift, the shift's deviation)."""
    def f(files):
        t = files.table()
        row = t[(t.method == method) & np.isclose(t.shift_mm, shift) & (t.delta.astype(str) == "calibrated")]
        v = float(row.tpr_next_xray.iloc[0])
        fa = float(row.false_alarms_per_min.iloc[0])
        # what decides it: the calibrated delta against the model's own deviation before any shift
        # (95th percentile) and the deviation the shift makes at the next X-ray (median)
        r = row.iloc[0]
        return (f"{100 * v:.0f} % at the next X-ray ({fa:.2f} false alarms/min; δ {r.delta_mean_mm:.1f} mm, "
                f"deviation before the shift p95 {r.dev_before_shift_p95_mm:.1f} mm, after it median "
                f"{r.dev_after_shift_median_mm:.1f} mm)"), bool(v >= at_least)
    return f


def margin_reduced(method: str = "deformation", factor: float = 0.5):
    """Paper (Conclusion): the margin for respiratory motion 'can be reduced by a very substantial
    amount': the median beam-on error with the model is below ``factor`` x the error without
    compensation (the motion a margin must cover), over the IntERAct pairs (internal targets) of
    the table; its ExtMarker traces (a chest marker predicted from another) are left out."""
    from mocomp.mocap.resp_data import EXTMARKER_PREFIX

    def f(files):
        t = files.table()
        t = t[~t.trace.astype(str).str.startswith(EXTMARKER_PREFIX)]
        med = t.groupby("method").rmse_mm.median()
        r = float(med[method] / med["none"])
        return (f"{med[method]:.2f} vs {med['none']:.2f} mm uncompensated (x{r:.2f}) on "
                f"{t.trace.nunique()} pairs"), bool(r < factor)
    return f


def margin_reduced_held_out(model: str = "lagged_drift", fifo: int = 30, factor: float = 0.5):
    """The margin claim for a model designed on part of the real pairs: on the pairs held out of
    its design only (the study's ``held_out``), its median beam-on error below ``factor`` x the
    error without compensation on the same pairs, with its beam-on duty cycle."""
    def f(files):
        t = files.table()
        held = list(files.meta.get("held_out") or [])
        if not held:
            raise KeyError("the correlation study names no held-out traces")
        t = t[(t.source == "interact") & t.trace.isin(held)]
        m = t[(t.method == model) & (t.fifo == fifo)]
        med, none = float(m.rmse_mean_mm.median()), float(t[t.method == "none"].rmse_mean_mm.median())
        duty = float(m.beam_on_fraction.mean())
        r = med / none
        return (f"{med:.2f} vs {none:.2f} mm uncompensated (x{r:.2f}) on {m.trace.nunique()} held-out pairs, "
                f"beam on {100 * duty:.0f} %"), bool(r < factor)
    return f


def study_claim(row_id: str):
    """A claim row the study wrote itself (``<name>_claims.csv``)."""
    def f(files):
        t = files.table("_claims").set_index("id")
        r = t.loc[row_id]
        holds = str(r["holds"]).strip().lower() == "true"
        return f"{r['ours']:.3g}" if isinstance(r["ours"], float) else str(r["ours"]), holds
    return f


SOURCES = {
    "resp_train": Source("resp_training_size.toml", ("eval.patients=20",)),  # ~2 min
    # the regression line is computed on the real pairs: synthetic patients off, two models
    "resp_corr": Source("resp_correlation.toml", ("correlation_study.synthetic=false",
                                                  "correlation_study.models=['linear:5', 'deformation:5', "
                                                  "'lagged_drift:30', 'none:5']")),
    "resp_pm": Source("resp_patient_motion.toml", ("eval.patients=50",)),
    "resp_real": Source("resp_real.toml", ()),
    "table1": Source("table1_robot_lag.toml", ()),
}

TABLE1_ROWS = [  # (row id of the study's claims table, where, claim, paper value, tolerance)
    ("table1_rms_3", "Table 1", "RMS lag error at 3 mm/s", "0.9 mm", "±15 %"),
    ("table1_rms_6", "Table 1", "RMS lag error at 6 mm/s", "1.8 mm", "±15 %"),
    ("table1_rms_10", "Table 1", "RMS lag error at 10 mm/s", "2.8 mm", "±15 %"),
    ("table1_lag_3", "Table 1", "time lag at 3 mm/s", "0.33 s", "±15 %"),
    ("table1_lag_6", "Table 1", "time lag at 6 mm/s", "0.30 s", "±15 %"),
    ("table1_lag_10", "Table 1", "time lag at 10 mm/s", "0.30 s", "±15 %"),
    ("table1_lag_falls", "Table 1", "the lag falls with speed (10 mm/s below 3 mm/s)", "-0.03 s", "< 0"),
    ("breathing_lag_error", "Fig. 14", "lag error 1-2 mm at breathing speeds of 2-4 mm/s", "1-2 mm",
     "within [1, 2] mm"),
]


def _table1_kind(row_id: str) -> str:
    """The kind of a Table 1 row: "fitted" for the numbers the robot-lag study fits its time
    constant to (``paper.fit_to`` of the config the claim's source runs), else "prediction"."""
    from . import schema
    from .claims import CONFIGS
    from .runner import apply_overrides, read_toml
    from .studies.robot_lag import STUDY  # this study only: the registry would import every study

    src = SOURCES["table1"]
    raw, _ = apply_overrides(STUDY, read_toml(CONFIGS / src.config), src.overrides)
    cfg = schema.parse(STUDY.config, raw)
    return "fitted" if row_id.removeprefix("table1_") in cfg.paper.fit_to else "prediction"


CLAIMS = [
    Claim("S-9-synthetic", SCHWEIKARD, "Fig. 9", "a few training points suffice (synthetic patients)",
          "prediction", "resp_train", "few points suffice", "7 points within 25 % of the best",
          few_points_suffice("synthetic")),
    Claim("S-9-extmarker", SCHWEIKARD, "Fig. 9", "a few training points suffice (real ExtMarker markers)",
          "prediction", "resp_train", "few points suffice", "7 points within 25 % of the best",
          few_points_suffice("extmarker")),
    Claim("S-reg", SCHWEIKARD, "Results", "RMS deviation from the external-internal regression line "
          "(IntERAct pairs, 50 snapshots)", "prediction", "resp_corr", "0.61 mm", "±50 %",
          regression_rms("interact")),
    Claim("S-pm", SCHWEIKARD, "Methods", "patient motion detected at the next X-ray check "
          "(5 mm shift, deformation model, calibrated δ)", "prediction", "resp_pm", "detected",
          "≥ 90 %", shift_detected()),
    Claim("S-pm-lagged_drift", SCHWEIKARD, "Methods", "patient motion detected at the next X-ray check "
          "(5 mm shift, the paper's δ rule with mocomp's lagged_drift model, calibrated δ)", "prediction",
          "resp_pm", "detected", "≥ 90 %", shift_detected("lagged_drift")),
    Claim("S-margin-lagged_drift", SCHWEIKARD, "Conclusion", "tracking reduces the margin for respiratory "
          "motion substantially (IntERAct pairs held out of lagged_drift's design)", "prediction", "resp_corr",
          "very substantial", "error < 0.5 x uncompensated", margin_reduced_held_out()),
    Claim("S-margin", SCHWEIKARD, "Conclusion", "tracking reduces the margin for respiratory motion "
          "substantially (IntERAct pairs, deformation model)", "prediction", "resp_real",
          "very substantial", "error < 0.5 x uncompensated", margin_reduced()),
    *[Claim(f"S-{rid}", SCHWEIKARD, where, text, _table1_kind(rid), "table1", paper, tol, study_claim(rid))
      for rid, where, text, paper, tol in TABLE1_ROWS],
]

register(CLAIMS, SOURCES)
