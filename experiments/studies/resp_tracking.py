"""Respiratory tracking: the Schweikard et al. (2000) deformation model against comparators.

Every method of ``methods`` runs on the same snapshots: the deformation model (5-snapshot FIFO,
patient-motion detection; Materials and Methods, "Computation of a Deformation Model",
"Detecting Patient Motion") against Synchrony-style linear, quadratic and dual polynomial
models, gating and no compensation.  Per method the table reports the RMSE of the target
prediction over beam-on time, the beam-on fraction and, on synthetic patients
(``mode = "synthetic"``), patient-shift and relaxation detection (rate, delay, false alarms).

``mode = "real"``: the IntERAct pairs (internal tumour trajectory, 1-D external signal; X-ray
snapshots are samples of the measured internal trajectory) and, with ``real.extmarker``, the
paper's own test of its hypothesis on the ExtMarker sessions (one abdominal marker predicts each
other marker, 3-D on both sides).  A default data folder that is absent is skipped with a
message; a folder named in the config must exist.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import numpy as np
import pandas as pd

from mocomp.mocap.resp_data import extmarker_files, extmarker_pairs, interact_files

from ..config import field_choices
from ..resp_common import (KEY_DERIVATION, check_folder, extmarker_folder, interact_folder, interact_paths,
                           read_pairs, run_trace, setup_of, skipped, synthetic_raw)
from ..resp_sections import (PatientsConfig, RealConfig, RespEvalConfig, RespSensorConfig, TreatmentConfig,
                             check_ir_clock, check_nonempty, check_patients, check_treatment, methods_field)
from ..schema import Common
from ..study import Results, ResultFiles, RunContext, Study

SYNTHETIC_COLUMNS = [
    "study", "method", "trace", "n", "rmse_mean_mm", "rmse_median_mm", "rmse_p95_mm", "beam_on_fraction",
    "delta_mean_mm", "n_shifts", "shifts_detected", "shifts_missed", "shift_delay_mean_s", "n_relax",
    "relax_detected", "relax_delay_mean_s", "false_alarms_per_min", "seed", "dtype"]
REAL_COLUMNS = ["study", "method", "trace", "n", "rmse_mm", "rmse_si_mm", "beam_on_fraction",
                "detections", "delta_mm", "motion_std_mm", "seed", "dtype"]


@dataclass(frozen=True)
class RespTrackingConfig(Common):
    """``kind = "resp_tracking"``: every method on synthetic patients or on recorded pairs."""

    mode: str = field(default="synthetic", metadata=field_choices(
        "synthetic", "real", doc="synthetic patients, or the recorded pairs of [real]"))
    methods: tuple[str, ...] = methods_field()
    patients: PatientsConfig = PatientsConfig()
    sensor: RespSensorConfig = RespSensorConfig()
    treatment: TreatmentConfig = TreatmentConfig()
    eval: RespEvalConfig = RespEvalConfig()
    real: RealConfig = RealConfig()


# ---- synthetic patients -----------------------------------------------------------------------

def detection_stats(det: np.ndarray, t_x: np.ndarray, event_t: np.ndarray, window: float):
    """(n events, n detected, mean delay s, hits (P, X)) of the detections ``det`` (P, X): an
    event counts as detected by an X-ray within ``window`` s after it; NaN event times: none."""
    has = np.isfinite(event_t)
    in_win = (t_x[None, :] >= event_t[:, None]) & (t_x[None, :] <= event_t[:, None] + window)
    hit = det & in_win
    detected = hit.any(axis=1) & has
    first = np.where(hit, t_x[None, :], np.inf).min(axis=1)
    delays = first[detected] - event_t[detected]
    return int(has.sum()), int(detected.sum()), float(delays.mean()) if delays.size else float("nan"), hit


def run_synthetic(cfg: RespTrackingConfig, ctx: RunContext) -> Results:
    ev = cfg.eval
    ctx.expect(-(-ev.patients // ev.chunk))
    raw, (shift_t, _, relax_t), t_x = synthetic_raw(setup_of(cfg), ctx, cfg.seed, ev.patients, ev.chunk)
    duration_min = (t_x[-1] - t_x[0] + cfg.sensor.xray_interval_s) / 60.0
    rows, per_patient = [], {}
    for n in cfg.methods:
        rmse, frac, det, delta = raw[n][:4]
        per_patient[f"rmse_mm/{n}"] = rmse
        ns, ds, delay_s, hit_s = detection_stats(det, t_x, shift_t, ev.detect_window_s)
        nr, dr, delay_r, hit_r = detection_stats(det, t_x, relax_t, ev.detect_window_s)
        false = det & ~hit_s & ~hit_r
        ok = np.isfinite(rmse)
        rows.append({
            "study": cfg.name, "method": n, "trace": "synthetic", "n": int(rmse.size),
            "rmse_mean_mm": float(rmse[ok].mean()) if ok.any() else float("nan"),
            "rmse_median_mm": float(np.median(rmse[ok])) if ok.any() else float("nan"),
            "rmse_p95_mm": float(np.percentile(rmse[ok], 95)) if ok.any() else float("nan"),
            "beam_on_fraction": float(frac.mean()), "delta_mean_mm": float(np.mean(delta)),
            "n_shifts": ns, "shifts_detected": ds, "shifts_missed": ns - ds,
            "shift_delay_mean_s": delay_s, "n_relax": nr, "relax_detected": dr,
            "relax_delay_mean_s": delay_r,
            "false_alarms_per_min": float(false.sum() / (rmse.size * duration_min)),
            "seed": cfg.seed, "dtype": cfg.dtype,
        })
    table = pd.DataFrame(rows, columns=SYNTHETIC_COLUMNS)
    return Results(tables={"": table}, arrays={"_patients": per_patient},
                   meta={"keys": {"seed": cfg.seed, "derivation": KEY_DERIVATION},
                         "columns": SYNTHETIC_COLUMNS})


# ---- recorded pairs ---------------------------------------------------------------------------

def run_real(cfg: RespTrackingConfig, ctx: RunContext) -> Results:
    """The IntERAct pairs (and, with ``real.extmarker``, the ExtMarker sessions): one piece per
    trace.  Every recording is read (and checked) before the first piece.  The plot's time series
    (the first trace) is kept in ``_trace``."""
    setup = setup_of(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    notes: list[str] = []
    folder, _ = interact_folder(cfg.real)
    pairs = read_pairs(interact_paths(cfg.real))
    if not folder.is_dir():
        notes.append(skipped(ctx, "IntERAct part", folder, "real.folder"))
    em_pairs = []
    if cfg.real.extmarker:
        em, _ = extmarker_folder(cfg.real)
        if em.is_dir():
            em_pairs = extmarker_pairs(em, cfg.real.extmarker_input, cfg.real.extmarker_rate_hz)
        else:
            notes.append(skipped(ctx, "ExtMarker part", em, "real.extmarker_folder"))
    ctx.expect(len(pairs) + len(em_pairs))
    rows, first = [], None
    for i, pair in enumerate(pairs):
        r, tr = run_trace(cfg, setup, ctx, pair.name, pair.t, pair.internal, pair.external,
                          jax.random.fold_in(key, i), f"interact{i:03d}", pair.measured)
        rows.extend(r)
        first = first or (pair.name, tr)
    for j, (name, t, target, inp) in enumerate(em_pairs):
        r, tr = run_trace(cfg, setup, ctx, name, t, target, inp, jax.random.fold_in(key, 1000 + j),
                          f"extmarker{j:03d}")
        rows.extend(r)
        first = first or (name, tr)
    meta = {"keys": {"seed": cfg.seed, "derivation": KEY_DERIVATION}, "columns": REAL_COLUMNS}
    if notes:
        meta["skipped"] = notes
    if not rows:
        ctx.log(f"[{cfg.name}] no data: no table written")
        return Results(meta=meta)
    name, tr = first
    return Results(tables={"": pd.DataFrame(rows, columns=REAL_COLUMNS)},
                   arrays={"_trace": {"name": np.asarray(name), **tr}}, meta=meta)


def run(cfg: RespTrackingConfig, ctx: RunContext) -> Results:
    return run_synthetic(cfg, ctx) if cfg.mode == "synthetic" else run_real(cfg, ctx)


def plot(files: ResultFiles) -> list:
    from ..resp_plots import plot_real, plot_synthetic

    if not files.has("", "csv"):  # no data (a default data folder was absent)
        return []
    title = files.title or files.name
    if files.has("_patients", "npz"):
        return [plot_synthetic(files.table(), files.arrays("_patients"), files.plot_path(), title)]
    return [plot_real(files.table(), files.arrays("_trace"), files.plot_path(), title)]


def _validate(cfg: RespTrackingConfig) -> None:
    check_nonempty("methods", cfg.methods, "method")
    check_patients(cfg.patients)
    check_treatment(cfg.treatment)
    if cfg.mode == "synthetic":
        check_ir_clock(cfg.sensor, cfg.treatment)
        return
    check_folder("real.folder", *interact_folder(cfg.real))
    if cfg.real.extmarker:
        check_folder("real.extmarker_folder", *extmarker_folder(cfg.real))
    interact_paths(cfg.real)  # real.traces must name pairs of the folder


def _inputs(cfg: RespTrackingConfig) -> list:
    if cfg.mode != "real":
        return []
    files = interact_files(interact_paths(cfg.real))
    em, _ = extmarker_folder(cfg.real)
    if cfg.real.extmarker and em.is_dir():
        files += extmarker_files(em)
    return files


STUDY = Study(
    kind="resp_tracking",
    config=RespTrackingConfig,
    run=run,
    plot=plot,
    doc="Respiratory tracking: the deformation model vs comparators (Schweikard et al. 2000).",
    trials_key="eval.patients",
    tiny=("eval.patients=2", "eval.chunk=2", "treatment.treat_s=20", "sensor.ir_rate_hz=10",
          "methods=['deformation', 'none']", "real.traces=['1.Mean_motion_1_092']", "real.extmarker=false"),
    validate=_validate,
    inputs=_inputs,
)

