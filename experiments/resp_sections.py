"""The TOML sections the respiratory studies share (Schweikard et al. 2000).

``[patients]`` (the synthetic patient distribution, ``mocap.breathing.BreathingSpec``),
``[sensor]`` (IR tracking and X-ray localisation), ``[treatment]`` (the timeline and the FIFO
table of "Computation of a Deformation Model" / "Practical Improvements", the motion threshold
delta of "Detecting Patient Motion"), ``[eval]`` (how many synthetic patients) and ``[real]``
(the recorded traces).  Each field carries its allowed range; the checks that span fields are
the ``check_*`` functions, called by each study's ``validate``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mocomp.mocap.breathing import DEFAULT_SPEC
from mocomp.models.resp_comparators import METHODS

from .config import ConfigError, field_range

_SPEC_RANGES = {
    "period_lo_s": (2.0, 6.0), "period_hi_s": (2.0, 6.0), "period_cv": (0.0, 1.0),
    "amp_si_lo_mm": (0.0, 50.0), "amp_si_hi_mm": (0.0, 50.0), "amp_perp_lo_mm": (0.0, 50.0),
    "amp_perp_hi_mm": (0.0, 50.0), "amp_cv": (0.0, 1.0), "deep_prob": (0.0, 1.0),
    "deep_scale": (1.0, 5.0), "hyst_lo_mm": (0.0, 20.0), "hyst_hi_mm": (0.0, 20.0),
    "drift_max_mm_s": (0.0, 1.0), "shift_prob": (0.0, 1.0), "shift_lo_mm": (0.0, 50.0),
    "shift_hi_mm": (0.0, 50.0), "relax_prob": (0.0, 1.0), "relax_mm": (0.0, 50.0),
    "relax_tau_s": (0.1, 1000.0), "event_t_lo_s": (0.0, 1e5), "event_t_hi_s": (0.0, 1e5),
    "chest_amp_lo_mm": (0.0, 50.0), "chest_amp_hi_mm": (0.0, 50.0),
    "abdomen_amp_lo_mm": (0.0, 50.0), "abdomen_amp_hi_mm": (0.0, 50.0),
    "ext_phase_max": (0.0, 1.5), "ext_tilt": (0.0, 2.0), "fiducial_strain": (0.0, 1.0),
}

PatientsConfig = dataclasses.make_dataclass(
    "PatientsConfig",
    [(k, float, field(default=float(DEFAULT_SPEC[k]), metadata=field_range(*_SPEC_RANGES[k])))
     for k in DEFAULT_SPEC],
    frozen=True)
PatientsConfig.__doc__ = "Synthetic patient distribution (mocap.breathing.BreathingSpec)."
PatientsConfig.__module__ = __name__


@dataclass(frozen=True)
class RespSensorConfig:
    ir_rate_hz: float = field(
        default=60.0, metadata=field_range(1.0, 1000.0, doc="IR tracking rate (Hz); >= 60 in the paper"))
    ir_sigma_mm: float = field(default=0.01, metadata=field_range(0.0, 10.0, doc="IR noise per marker axis (mm)"))
    xray_sigma_mm: float = field(
        default=0.3, metadata=field_range(0.0, 20.0, doc="X-ray localisation noise per axis (mm)"))
    xray_interval_s: float = field(
        default=10.0, metadata=field_range(0.1, 600.0, doc="X-ray pair every ... during treatment (s)"))
    vel_window_s: float = field(
        default=0.2, metadata=field_range(0.0, 5.0, False, True,
                                          doc="backward difference for the external velocity (s)"))


@dataclass(frozen=True)
class TreatmentConfig:
    init_xrays: int = field(default=10, metadata=field_range(
        3, 1000, doc="X-ray pairs of the initialisation interval (> table_size: the later ones set delta)"))
    init_interval_s: float = field(default=2.0, metadata=field_range(0.1, 600.0, doc="their spacing (s)"))
    treat_s: float = field(default=120.0, metadata=field_range(1.0, 1e5, doc="treatment duration (s)"))
    table_size: int = field(default=5, metadata=field_range(2, 100, doc="FIFO snapshots (5 in the paper)"))
    min_snapshots: int = field(default=5, metadata=field_range(
        2, 100, doc="fresh snapshots before the beam resumes after a detection"))
    detect: bool = field(default=True, metadata={"doc": "patient-motion detection on"})
    delta_scale: float = field(default=1.5, metadata=field_range(
        0.0, 100.0, False, True, doc="delta = scale x max init deviation"))
    delta_floor_mm: float = field(default=1.0, metadata=field_range(0.0, 100.0, doc="lower bound of delta (mm)"))
    gate_window: float = field(default=0.3, metadata=field_range(
        0.0, 1.0, False, True, doc="gating window, fraction of range"))
    poly_extrapolate: bool = field(default=True, metadata={
        "doc": "polynomial models extrapolate freely (false: clip, see poly_clip_margin)"})
    poly_clip_margin: float = field(default=0.25, metadata=field_range(
        0.0, 100.0, doc="polynomial models: clip the signal to the table range +- this fraction"))


@dataclass(frozen=True)
class PatientsEvalConfig:
    patients: int = field(default=200, metadata=field_range(1, 10_000_000, doc="synthetic patients"))
    chunk: int = field(default=100, metadata=field_range(
        1, 10_000_000, doc="patients computed at once (one resumable piece)"))


@dataclass(frozen=True)
class RespEvalConfig(PatientsEvalConfig):
    detect_window_s: float = field(default=30.0, metadata=field_range(
        0.0, 1e5, False, True, doc="a detection within this time after an event counts"))


@dataclass(frozen=True)
class TrainingEvalConfig:
    patients: int = field(default=200, metadata=field_range(1, 10_000_000, doc="synthetic vests"))


FOLDER_DOC = "IntERAct folder; '' = respiratory/interact_lark under the data root ($MOCOMP_DATA)"
EXTMARKER_FOLDER_DOC = "ExtMarker folder; '' = respiratory/extmarker under the data root ($MOCOMP_DATA)"
EXTMARKER_INPUT_DOC = "input marker code (LAC, UAC, UCC, LAR, UAR)"


@dataclass(frozen=True)
class InteractConfig:
    """The IntERAct paired traces (internal tumour trajectory, 1-D external signal)."""
    folder: str = field(default="", metadata={"doc": FOLDER_DOC, "path": True})
    dedupe: bool = field(default=True, metadata={"doc": "skip byte-identical duplicate traces"})
    traces: tuple[str, ...] = field(default=(), metadata={
        "doc": "trace names to use (file stems); empty: all pairs"})


@dataclass(frozen=True)
class ExtMarkerConfig:
    """The ExtMarker sessions (3-D external markers) of the training-size study."""
    extmarker_folder: str = field(default="", metadata={"doc": EXTMARKER_FOLDER_DOC, "path": True})
    extmarker_input: str = field(default="LAC", metadata={"doc": EXTMARKER_INPUT_DOC})


@dataclass(frozen=True)
class RealConfig(InteractConfig):
    """The tracking study's real data: IntERAct pairs, optionally the ExtMarker sessions."""
    extmarker: bool = field(default=False, metadata={
        "doc": "also predict chest markers from an abdominal one (ExtMarker)"})
    extmarker_folder: str = field(default="", metadata={"doc": EXTMARKER_FOLDER_DOC, "path": True})
    extmarker_input: str = field(default="LAC", metadata={"doc": EXTMARKER_INPUT_DOC})
    extmarker_rate_hz: float = field(default=10.0, metadata=field_range(1.0, 100.0, doc="resampling rate (Hz)"))


def methods_field(default=METHODS, choices=METHODS, doc="compensation methods, run on identical snapshots"):
    return field(default=tuple(default), metadata={"choices": tuple(choices), "doc": doc})


# ---- checks that span fields ------------------------------------------------------------------

_PAIRS = (("period_lo_s", "period_hi_s"), ("amp_si_lo_mm", "amp_si_hi_mm"),
          ("amp_perp_lo_mm", "amp_perp_hi_mm"), ("hyst_lo_mm", "hyst_hi_mm"),
          ("shift_lo_mm", "shift_hi_mm"), ("event_t_lo_s", "event_t_hi_s"),
          ("chest_amp_lo_mm", "chest_amp_hi_mm"), ("abdomen_amp_lo_mm", "abdomen_amp_hi_mm"))


def check_patients(p) -> None:
    """Every ``*_lo`` bound of the patient distribution at most its ``*_hi``."""
    for lo, hi in _PAIRS:
        if getattr(p, lo) > getattr(p, hi):
            raise ConfigError(f"patients.{lo} = {getattr(p, lo)} exceeds patients.{hi} = {getattr(p, hi)}")


def check_treatment(tr: TreatmentConfig) -> None:
    if tr.init_xrays <= tr.table_size:
        raise ConfigError(f"treatment.init_xrays = {tr.init_xrays} must exceed treatment.table_size = "
                          f"{tr.table_size}: the snapshots after a full table set delta")
    if tr.min_snapshots > tr.table_size:
        raise ConfigError(f"treatment.min_snapshots = {tr.min_snapshots} exceeds treatment.table_size = "
                          f"{tr.table_size}; allowed [2, {tr.table_size}]")


def check_ir_clock(s: RespSensorConfig, tr: TreatmentConfig) -> None:
    """Synthetic patients: X-ray pairs are triggered on the IR clock, and treatment holds one."""
    for name, val in (("sensor.xray_interval_s", s.xray_interval_s),
                      ("treatment.init_interval_s", tr.init_interval_s)):
        steps = val * s.ir_rate_hz
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ConfigError(f"{name} = {val} is not a whole number of IR samples at "
                              f"{s.ir_rate_hz} Hz; X-ray pairs are triggered on the IR clock")
    if tr.treat_s < s.xray_interval_s:
        raise ConfigError(f"treatment.treat_s = {tr.treat_s} holds no X-ray interval of {s.xray_interval_s} s")


def check_nonempty(key: str, values, what: str) -> None:
    if not values:
        raise ConfigError(f"{key} = [] must list at least one {what}")
