"""Patient-motion detection (Schweikard et al. 2000, "Detecting Patient Motion"): a sweep of the
threshold delta and of the shift size, ROC-style.

Every synthetic patient shifts once, rigidly (internal and vest), in a random direction, at a
time drawn in [event_t_lo_s, event_t_hi_s]; per shift size the same patients (same seed; one
piece per chunk of patients and shift size).  Detection is judged on the deviations of a run
without detection: before the first detection a run with detection is identical, so the first
exceedance of delta IS the first detection (``models.correlation.track``).  Per method, shift
size and delta (each fixed value, and "calibrated": the paper's rule, delta_scale x largest
deviation of the initialisation interval, floor delta_floor_mm) the table gives the detection
rate at the next X-ray and within ``eval.detect_window_s``, and the false alarms before the shift.

What the false-alarm columns count: ``patients_with_false_alarm`` is exact (a patient's first
exceedance before the shift is the run-with-detection's first, false, alarm).  After it the real
system rebuilds its model, which the run without detection does not, so ``false_alarm_per_check``
and ``false_alarms_per_min`` count every pre-shift check that exceeds delta in the run without
detection: the rate of a model that is never rebuilt, each check taken as a trial of its own.
``tpr_next_xray_no_prior_alarm`` counts only patients without such an alarm before the shift.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from mocomp.models.resp_comparators import METHODS

from ..config import field_range
from ..resp_common import KEY_DERIVATION, setup_of, synthetic_raw
from ..resp_sections import (PatientsConfig, RespEvalConfig, RespSensorConfig, TreatmentConfig,
                             check_ir_clock, check_nonempty, check_patients, check_treatment)
from ..schema import Common
from ..study import Results, ResultFiles, RunContext, Study

PAPER = ("Detecting Patient Motion: a deviation above delta between predicted and X-ray positions "
         "switches the beam off; 'small values for delta give better accuracy, but necessitate "
         "frequent re-computations'; delta set from the initialisation interval.")


@dataclass(frozen=True)
class PatientMotionConfig:
    """Patient-motion detection: sweep of the threshold delta and of the shift size."""
    delta_mm: tuple[float, ...] = field(default=(0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0), metadata=field_range(
        0.0, 1000.0, False, True, doc="thresholds (mm)"))
    shift_mm: tuple[float, ...] = field(default=(1.0, 2.0, 3.0, 5.0, 8.0), metadata=field_range(
        0.0, 100.0, False, True, doc="rigid shift sizes (mm)"))
    methods: tuple[str, ...] = field(default=("deformation", "linear"), metadata={
        "choices": tuple(m for m in METHODS if m not in ("gating", "none")), "doc": "correlation models"})


@dataclass(frozen=True)
class RespPatientMotionConfig(Common):
    """``kind = "resp_patient_motion"``.  ``patients.shift_*`` and ``relax_prob`` are set by the
    sweep (every patient shifts once by each ``shift_mm``, none relaxes)."""

    patient_motion: PatientMotionConfig = PatientMotionConfig()
    patients: PatientsConfig = PatientsConfig()
    sensor: RespSensorConfig = RespSensorConfig()
    treatment: TreatmentConfig = TreatmentConfig()
    eval: RespEvalConfig = RespEvalConfig()


def _rows(cfg, method: str, s_mm: float, dev, cal, shift_t, t_x) -> list[dict]:
    """The table rows of one method and shift size: one per delta."""
    win = cfg.eval.detect_window_s
    after = t_x[None, :] >= shift_t[:, None]
    nxt = np.argmax(after, axis=1)
    has_next = after.any(axis=1)
    in_win = after & (t_x[None, :] <= shift_t[:, None] + win)
    pre = ~after
    rows = []
    for label, d in [(f"{x:g}", np.full(dev.shape[0], x)) for x in cfg.patient_motion.delta_mm] + [("calibrated", cal)]:
        exceed = dev > d[:, None]
        first_pre = (exceed & pre).any(axis=1)
        rows.append({
            "study": cfg.name, "method": method, "shift_mm": float(s_mm), "delta": label,
            "delta_mean_mm": float(np.mean(d)), "n_patients": int(dev.shape[0]),
            "tpr_next_xray": float(np.mean(exceed[np.arange(dev.shape[0]), nxt][has_next])),
            "tpr_window": float(np.mean((exceed & in_win).any(axis=1)[has_next])),
            "tpr_next_xray_no_prior_alarm": float(np.mean(
                (exceed[np.arange(dev.shape[0]), nxt] & ~first_pre)[has_next])),
            "false_alarm_per_check": float((exceed & pre).sum() / max(pre.sum(), 1)),
            "false_alarms_per_min": float((exceed & pre).sum()
                                          / max(pre.sum() * cfg.sensor.xray_interval_s / 60.0, 1e-9)),
            "patients_with_false_alarm": float(first_pre.mean()),
            "dev_after_shift_median_mm": float(np.median(dev[np.arange(dev.shape[0]), nxt][has_next])),
            "dev_before_shift_p95_mm": float(np.percentile(dev[pre], 95)),
            "seed": cfg.seed, "dtype": cfg.dtype})
    return rows


def run(cfg: RespPatientMotionConfig, ctx: RunContext) -> Results:
    mc, ev = cfg.patient_motion, cfg.eval
    ctx.expect(len(mc.shift_mm) * -(-ev.patients // ev.chunk))
    tr = dataclasses.replace(cfg.treatment, detect=False)
    rows = []
    for si, s_mm in enumerate(mc.shift_mm):
        pat = dataclasses.replace(cfg.patients, shift_prob=1.0, shift_lo_mm=s_mm, shift_hi_mm=s_mm,
                                  relax_prob=0.0)
        setup = setup_of(cfg, methods=mc.methods, patients=pat, treatment=tr)
        raw, (shift_t, _, _), t_x = synthetic_raw(setup, ctx, cfg.seed, ev.patients, ev.chunk, f"shift{si:02d}_")
        for n in mc.methods:
            rows.extend(_rows(cfg, n, s_mm, raw[n][5], raw[n][6], shift_t, t_x))
    table = pd.DataFrame(rows)
    return Results(tables={"": table}, meta={"paper": PAPER, "columns": list(table.columns),
                                             "keys": {"seed": cfg.seed, "derivation": KEY_DERIVATION}})


def plot(files: ResultFiles) -> list:
    from ..resp_plots import plot_motion

    return [plot_motion(files.table(), files.plot_path(), files.title or files.name)]


def _validate(cfg: RespPatientMotionConfig) -> None:
    mc = cfg.patient_motion
    check_nonempty("patient_motion.delta_mm", mc.delta_mm, "threshold")
    check_nonempty("patient_motion.shift_mm", mc.shift_mm, "shift size")
    check_nonempty("patient_motion.methods", mc.methods, "method")
    check_patients(cfg.patients)
    check_treatment(cfg.treatment)
    check_ir_clock(cfg.sensor, cfg.treatment)


STUDY = Study(
    kind="resp_patient_motion",
    config=RespPatientMotionConfig,
    run=run,
    plot=plot,
    doc="Patient-motion detection: ROC over the threshold delta and the shift size (Schweikard et al. 2000).",
    trials_key="eval.patients",
    tiny=("eval.patients=2", "eval.chunk=1", "sensor.ir_rate_hz=10", "patient_motion.shift_mm=[5.0]",
          "patient_motion.methods=['linear']"),
    validate=_validate,
)
