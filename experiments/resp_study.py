"""Respiratory study: the Schweikard et al. (2000) deformation model against comparators.

``run_resp(config_path, out_dir)`` reads a TOML config (``configs/resp_synthetic.toml``,
``configs/resp_real.toml``), runs every method of it on the same snapshots and writes
``<out_dir>/<name>.csv`` (one row per method, or per method and real trace), ``<name>.json``
(config, environment) and ``<name>.png``.

Treatment timeline (Materials and Methods, "Computation of a Deformation Model" and "Practical
Improvements"): an initialisation interval of ``init_xrays`` X-ray pairs ``init_interval_s``
apart while the patient breathes regularly (they build the first table and set delta), then
treatment with one X-ray pair every ``xray_interval_s`` (10 s in the paper).  Between X-rays the
target is predicted at the IR rate from the external centre of mass.  Per method the table
reports the RMSE of the target prediction over beam-on time, the beam-on fraction and, on
synthetic patients, patient-shift detection (rate, delay, missed, false alarms).

Real data (``mode = "real"``): the IntERAct pairs (internal tumour trajectory, 1-D external
signal; X-ray snapshots are samples of the measured internal trajectory) and, with
``real.extmarker``, the paper's own hypothesis test on the ExtMarker sessions (one abdominal
marker predicts each other marker, 3-D on both sides).  Absent folders are skipped with a message.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mocap.breathing import DEFAULT_SPEC, make_spec, simulate_batch, xray_localise
from mocap.io import TraceFileError
from mocap.resp_io import extmarker_sessions, interact_pairs, read_extmarker, read_interact
from models.correlation import Snapshot, beam_on_rmse, default_monitor_params, track
from models.resp_comparators import METHODS, make_estimator

from .config import ConfigError, check_value, parse_section, read_toml
from .sweep import atomic_write, environment, precision


def _rng(lo, hi, lo_incl=True, hi_incl=True, doc=""):
    return {"range": (lo, hi, lo_incl, hi_incl), "doc": doc}


# ---- configuration ----------------------------------------------------------------------------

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
    [(k, float, field(default=float(DEFAULT_SPEC[k]), metadata=_rng(*_SPEC_RANGES[k])))
     for k in DEFAULT_SPEC],
    frozen=True)
PatientsConfig.__doc__ = "Synthetic patient distribution (mocap.breathing.BreathingSpec)."
PatientsConfig.__module__ = __name__


@dataclass(frozen=True)
class RespSensorConfig:
    ir_rate_hz: float = field(
        default=60.0, metadata=_rng(1.0, 1000.0, doc="IR tracking rate (Hz); >= 60 in the paper"))
    ir_sigma_mm: float = field(default=0.01, metadata=_rng(0.0, 10.0, doc="IR noise per marker axis (mm)"))
    xray_sigma_mm: float = field(
        default=0.3, metadata=_rng(0.0, 20.0, doc="X-ray localisation noise per axis (mm)"))
    xray_interval_s: float = field(
        default=10.0, metadata=_rng(0.1, 600.0, doc="X-ray pair every ... during treatment (s)"))
    vel_window_s: float = field(
        default=0.2, metadata=_rng(0.0, 5.0, False, True, doc="backward difference for the external velocity (s)"))


@dataclass(frozen=True)
class TreatmentConfig:
    init_xrays: int = field(
        default=10, metadata=_rng(3, 1000, doc="X-ray pairs of the initialisation interval (> table_size: the later ones set delta)"))
    init_interval_s: float = field(default=2.0, metadata=_rng(0.1, 600.0, doc="their spacing (s)"))
    treat_s: float = field(default=120.0, metadata=_rng(1.0, 1e5, doc="treatment duration (s)"))
    table_size: int = field(default=5, metadata=_rng(2, 100, doc="FIFO snapshots (5 in the paper)"))
    min_snapshots: int = field(
        default=5, metadata=_rng(2, 100, doc="fresh snapshots before the beam resumes after a detection"))
    detect: bool = field(default=True, metadata={"doc": "patient-motion detection on"})
    delta_scale: float = field(
        default=1.5, metadata=_rng(0.0, 100.0, False, True, doc="delta = scale x max init deviation"))
    delta_floor_mm: float = field(default=1.0, metadata=_rng(0.0, 100.0, doc="lower bound of delta (mm)"))
    gate_window: float = field(
        default=0.3, metadata=_rng(0.0, 1.0, False, True, doc="gating window, fraction of range"))
    poly_extrapolate: bool = field(
        default=True, metadata={"doc": "polynomial models extrapolate freely (false: clip, see poly_clip_margin)"})
    poly_clip_margin: float = field(
        default=0.25, metadata=_rng(0.0, 100.0, doc="polynomial models: clip the signal to the table range +- this fraction"))


@dataclass(frozen=True)
class RespEvalConfig:
    patients: int = field(default=200, metadata=_rng(1, 10_000_000, doc="synthetic patients"))
    chunk: int = field(default=100, metadata=_rng(1, 10_000_000, doc="patients computed at once"))
    detect_window_s: float = field(
        default=30.0, metadata=_rng(0.0, 1e5, False, True, doc="a detection within this time after an event counts"))


@dataclass(frozen=True)
class RealConfig:
    folder: str = field(
        default="", metadata={"doc": "IntERAct folder; '' = $MOCOMP_SHARED_DATA or ../shared/data beside the checkout"})
    dedupe: bool = field(default=True, metadata={"doc": "skip byte-identical duplicate traces"})
    traces: tuple[str, ...] = field(
        default=(), metadata={"doc": "trace names to use (file stems); empty: all pairs"})
    extmarker: bool = field(
        default=False, metadata={"doc": "also predict chest markers from an abdominal one (ExtMarker)"})
    extmarker_folder: str = field(
        default="", metadata={"doc": "'' = the extmarker folder beside the IntERAct one"})
    extmarker_input: str = field(
        default="LAC", metadata={"doc": "input marker code (LAC, UAC, UCC, LAR, UAR)"})
    extmarker_rate_hz: float = field(default=10.0, metadata=_rng(1.0, 100.0, doc="resampling rate (Hz)"))


@dataclass(frozen=True)
class RespConfig:
    name: str = "resp"
    title: str = ""
    seed: int = 0
    dtype: str = "float32"
    mode: str = "synthetic"
    methods: tuple[str, ...] = METHODS
    patients: PatientsConfig = PatientsConfig()
    sensor: RespSensorConfig = RespSensorConfig()
    treatment: TreatmentConfig = TreatmentConfig()
    eval: RespEvalConfig = RespEvalConfig()
    real: RealConfig = RealConfig()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["methods"] = list(self.methods)
        return d


_SECTIONS = {"patients": PatientsConfig, "sensor": RespSensorConfig, "treatment": TreatmentConfig,
             "eval": RespEvalConfig, "real": RealConfig}


def parse_resp_config(raw: dict) -> RespConfig:
    allowed = {"name", "title", "seed", "dtype", "mode", "methods", *_SECTIONS}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"unknown top-level key(s) {unknown}; allowed keys {sorted(allowed)}")
    kw: dict = {}
    for key, typ in (("name", str), ("title", str), ("dtype", str), ("mode", str)):
        if key in raw:
            if not isinstance(raw[key], typ):
                raise ConfigError(f"{key} = {raw[key]!r} must be a string")
            kw[key] = raw[key]
    if "seed" in raw:
        if isinstance(raw["seed"], bool) or not isinstance(raw["seed"], int):
            raise ConfigError(f"seed = {raw['seed']!r} must be an integer")
        check_value("seed", raw["seed"], {"range": (0, 2 ** 32 - 1, True, True)})
        kw["seed"] = raw["seed"]
    check_value("dtype", kw.get("dtype", "float32"), {"choices": ("float32", "float64")})
    check_value("mode", kw.get("mode", "synthetic"), {"choices": ("synthetic", "real")})
    name = kw.get("name", "resp")
    if not name.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"name = {name!r} must be letters, digits, '_' or '-' (it names files)")
    if "methods" in raw:
        m = raw["methods"]
        if not isinstance(m, list) or not m or not all(isinstance(x, str) for x in m):
            raise ConfigError(f"methods = {m!r} must be a non-empty list of names from {list(METHODS)}")
        for i, x in enumerate(m):
            check_value(f"methods[{i}]", x, {"choices": METHODS})
        kw["methods"] = tuple(m)
    for key, cls in _SECTIONS.items():
        if key in raw:
            kw[key] = parse_section(cls, raw[key], key)
    cfg = RespConfig(**kw)
    _validate(cfg)
    return cfg


def _validate(cfg: RespConfig) -> None:
    p, s, tr = cfg.patients, cfg.sensor, cfg.treatment
    for lo, hi in (("period_lo_s", "period_hi_s"), ("amp_si_lo_mm", "amp_si_hi_mm"),
                   ("amp_perp_lo_mm", "amp_perp_hi_mm"), ("hyst_lo_mm", "hyst_hi_mm"),
                   ("shift_lo_mm", "shift_hi_mm"), ("event_t_lo_s", "event_t_hi_s"),
                   ("chest_amp_lo_mm", "chest_amp_hi_mm"), ("abdomen_amp_lo_mm", "abdomen_amp_hi_mm")):
        if getattr(p, lo) > getattr(p, hi):
            raise ConfigError(f"patients.{lo} = {getattr(p, lo)} exceeds patients.{hi} = {getattr(p, hi)}")
    if tr.init_xrays <= tr.table_size:
        raise ConfigError(f"treatment.init_xrays = {tr.init_xrays} must exceed treatment.table_size = "
                          f"{tr.table_size}: the snapshots after a full table set delta")
    if tr.min_snapshots > tr.table_size:
        raise ConfigError(f"treatment.min_snapshots = {tr.min_snapshots} exceeds treatment.table_size = "
                          f"{tr.table_size}; allowed [2, {tr.table_size}]")
    if cfg.mode == "synthetic":
        for name, val in (("sensor.xray_interval_s", s.xray_interval_s), ("treatment.init_interval_s", tr.init_interval_s)):
            steps = val * s.ir_rate_hz
            if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
                raise ConfigError(f"{name} = {val} is not a whole number of IR samples at "
                                  f"{s.ir_rate_hz} Hz; X-ray pairs are triggered on the IR clock")
        if tr.treat_s < s.xray_interval_s:
            raise ConfigError(f"treatment.treat_s = {tr.treat_s} holds no X-ray interval of {s.xray_interval_s} s")


def load_resp_config(path: str | Path) -> RespConfig:
    return parse_resp_config(read_toml(path))


# ---- shared pieces ---------------------------------------------------------------------------

def backward_velocity(x: jax.Array, lag: int, rate_hz: float) -> jax.Array:
    """Causal velocity (x[i] - x[i - lag]) * rate / lag along axis 0 (first rows: x[0])."""
    prev = jnp.concatenate([jnp.repeat(x[:1], lag, axis=0), x[:-lag]], axis=0)
    return (x - prev) * (rate_hz / lag)


def _method_setup(cfg: RespConfig, dtype):
    out = []
    for name in cfg.methods:
        est = make_estimator(name, cfg.treatment.table_size)
        params = est.default_params()
        if name == "gating":
            params = params._replace(window=cfg.treatment.gate_window)
        if hasattr(params, "clip_margin"):
            params = params._replace(clip_margin=math.inf if cfg.treatment.poly_extrapolate
                                     else cfg.treatment.poly_clip_margin)
        params = jax.tree.map(lambda v: jnp.asarray(v, dtype), params)
        out.append((name, est, params))
    return out


def _track_kwargs(name: str, cfg: RespConfig) -> dict:
    """Motion detection applies to the correlation models; gating and the static plan have none."""
    model_based = name not in ("gating", "none")
    return {"detect": cfg.treatment.detect and model_based, "update": name != "none",
            "min_snapshots": cfg.treatment.min_snapshots if model_based else 1}


def _timeline(cfg: RespConfig):
    s, tr = cfg.sensor, cfg.treatment
    rate = s.ir_rate_hz
    init_step = int(round(tr.init_interval_s * rate))
    x_step = int(round(s.xray_interval_s * rate))
    t0 = tr.init_xrays * init_step
    n_x = int(math.floor(tr.treat_s * rate / x_step + 1e-9))
    init_idx = np.arange(tr.init_xrays) * init_step
    x_idx = t0 + np.arange(n_x) * x_step
    return init_idx, x_idx, x_step, t0 + n_x * x_step


# ---- synthetic patients ----------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _synthetic_fn(cfg: RespConfig):
    s, tr = cfg.sensor, cfg.treatment
    rate = s.ir_rate_hz
    init_idx, x_idx, L, n_total = _timeline(cfg)
    lag = max(1, int(round(s.vel_window_s * rate)))
    duration = n_total / rate
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    spec = make_spec(dtype, **dataclasses.asdict(cfg.patients))
    mparams = jax.tree.map(lambda v: jnp.asarray(v, dtype),
                           default_monitor_params(tr.delta_scale, tr.delta_floor_mm))
    methods = _method_setup(cfg, dtype)
    X = len(x_idx)

    def one_patient(trace, key):
        ext_vel = backward_velocity(trace.ext, lag, rate)
        all_idx = np.concatenate([init_idx, x_idx])
        fid = xray_localise(key, trace.fiducials[all_idx], s.xray_sigma_mm)
        snaps = Snapshot(trace.t[all_idx], trace.ext[all_idx], ext_vel[all_idx], fid)
        init = jax.tree.map(lambda a: a[:len(init_idx)], snaps)
        treat = jax.tree.map(lambda a: a[len(init_idx):], snaps)
        sl = slice(int(x_idx[0]), int(x_idx[0]) + X * L)
        e = trace.ext[sl].reshape(X, L, 3)
        v = ext_vel[sl].reshape(X, L, 3)
        y = trace.target[sl].reshape(X, L, 3)
        out = {}
        for name, est, params in methods:
            o = track(est, params, mparams, init, treat, e, v, y, **_track_kwargs(name, cfg))
            out[name] = (beam_on_rmse(o.err, o.beam), jnp.mean(o.beam.astype(dtype)), o.detected, o.delta)
        return out

    def run(keys):
        k_sim, k_x = jax.vmap(lambda k: jax.random.split(k), out_axes=1)(keys)
        t = jnp.arange(n_total, dtype=dtype) / rate
        patients, traces = simulate_batch(k_sim, t, spec, s.ir_sigma_mm, duration)
        res = jax.vmap(one_patient)(traces, k_x)
        events = (patients.shift_t, jnp.linalg.norm(patients.shift_vec, axis=-1), patients.relax_t)
        return res, events

    return jax.jit(run), x_idx / rate


def _detection_stats(det: np.ndarray, t_x: np.ndarray, event_t: np.ndarray, window: float):
    """(n events, n detected, mean delay s, n false alarms) for detections ``det`` (P, X)."""
    has = np.isfinite(event_t)
    in_win = (t_x[None, :] >= event_t[:, None]) & (t_x[None, :] <= event_t[:, None] + window)
    hit = det & in_win
    detected = hit.any(axis=1) & has
    first = np.where(hit, t_x[None, :], np.inf).min(axis=1)
    delays = first[detected] - event_t[detected]
    return int(has.sum()), int(detected.sum()), float(delays.mean()) if delays.size else float("nan"), hit


def run_synthetic(cfg: RespConfig, log: Callable[[str], None]) -> tuple[pd.DataFrame, dict]:
    fn, t_x = _synthetic_fn(cfg)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.eval.patients)
    acc: dict[str, list] = {n: [] for n in cfg.methods}
    ev_acc = []
    for lo in range(0, cfg.eval.patients, cfg.eval.chunk):
        hi = min(cfg.eval.patients, lo + cfg.eval.chunk)
        res, events = fn(keys[lo:hi])
        for n in cfg.methods:
            acc[n].append(tuple(np.asarray(a) for a in res[n]))
        ev_acc.append(tuple(np.asarray(a) for a in events))
        log(f"[{cfg.name}] patients {lo}-{hi - 1} done")
    shift_t, shift_mm, relax_t = (np.concatenate([e[i] for e in ev_acc]) for i in range(3))
    duration_min = (t_x[-1] - t_x[0] + cfg.sensor.xray_interval_s) / 60.0
    rows, per_patient = [], {}
    win = cfg.eval.detect_window_s
    for n in cfg.methods:
        rmse, frac, det, delta = (np.concatenate([a[i] for a in acc[n]]) for i in range(4))
        per_patient[n] = {"rmse_mm": rmse, "beam_on": frac, "delta_mm": delta}
        ns, ds, delay_s, hit_s = _detection_stats(det, t_x, shift_t, win)
        nr, dr, delay_r, hit_r = _detection_stats(det, t_x, relax_t, win)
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
    return pd.DataFrame(rows), per_patient


# ---- real paired traces (IntERAct) -----------------------------------------------------------

def default_real_folder() -> Path:
    env = os.environ.get("MOCOMP_SHARED_DATA")
    base = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    return base / "respiratory" / "interact_lark"


def real_snapshots(t: np.ndarray, internal: np.ndarray, external: np.ndarray, cfg: RespConfig,
                   key: jax.Array, dtype):
    """Snapshots and per-interval IR streams of one real, uniformly sampled pair.

    ``internal`` (N, 3); ``external`` (N, 3), or (N,) for a 1-D signal, embedded as (e, 0, 0)."""
    s, tr = cfg.sensor, cfg.treatment
    rate = 1.0 / float(np.median(np.diff(t)))
    init_step = int(round(tr.init_interval_s * rate))
    L = int(round(s.xray_interval_s * rate))
    if init_step < 1 or L < 1:
        raise ConfigError(f"X-ray spacing below the trace's sample interval {1 / rate:.3g} s")
    lag = max(1, int(round(s.vel_window_s * rate)))
    n = t.shape[0]
    t0 = tr.init_xrays * init_step
    X = (n - t0) // L
    if X < 1:
        raise ConfigError(f"trace of {n / rate:.1f} s is too short for the initialisation "
                          f"({t0 / rate:.1f} s) and one X-ray interval")
    if external.ndim == 1:
        external = np.stack([external, np.zeros_like(external), np.zeros_like(external)], 1)
    ext = jnp.asarray(external, dtype)
    vel = backward_velocity(ext, lag, rate)
    y = jnp.asarray(internal, dtype)
    idx = np.concatenate([np.arange(tr.init_xrays) * init_step, t0 + np.arange(X) * L])
    fid = xray_localise(key, y[idx][:, None, :], s.xray_sigma_mm)
    snaps = Snapshot(jnp.asarray(t[idx], dtype), ext[idx], vel[idx], fid)
    init = jax.tree.map(lambda a: a[:tr.init_xrays], snaps)
    treat = jax.tree.map(lambda a: a[tr.init_xrays:], snaps)
    sl = slice(t0, t0 + X * L)
    return init, treat, ext[sl].reshape(X, L, 3), vel[sl].reshape(X, L, 3), y[sl].reshape(X, L, 3)


def _run_trace(cfg: RespConfig, methods, mparams, name: str, t, internal, external, key, dtype,
               rows: list, traces: dict) -> None:
    init, treat, e, v, y = real_snapshots(t, internal, external, cfg, key, dtype)
    traces[name] = {"t": t, "y": np.asarray(y).reshape(-1, 3)}
    y_np = np.asarray(y)
    for mname, est, params in methods:
        o = _track_jit(est, **_track_kwargs(mname, cfg))(params, mparams, init, treat, e, v, y)
        beam, pred = np.asarray(o.beam), np.asarray(o.pred)
        traces[name][mname] = pred.reshape(-1, 3)
        traces[name][mname + "_beam"] = beam.reshape(-1)
        rows.append({
            "study": cfg.name, "method": mname, "trace": name, "n": int(beam.size),
            "rmse_mm": float(np.asarray(beam_on_rmse(o.err, o.beam))),
            "rmse_si_mm": float(np.sqrt(np.mean((pred[..., 1] - y_np[..., 1])[beam] ** 2)))
            if beam.any() else float("nan"),
            "beam_on_fraction": float(beam.mean()), "detections": int(np.asarray(o.detected).sum()),
            "delta_mm": float(o.delta), "motion_std_mm": float(np.sqrt(np.sum(np.var(internal, 0)))),
            "seed": cfg.seed, "dtype": cfg.dtype,
        })


def default_extmarker_folder() -> Path:
    return default_real_folder().parent / "extmarker"


def extmarker_pairs(folder: Path, input_marker: str, rate_hz: float):
    """(name, t, target (N, 3), input (N, 3)) per session and non-input marker of ``folder``:
    the paper's test of its hypothesis ("the abdominal movement itself was used to predict the
    motion of the chest surface", Results, Sensor System).  Markers are resampled on a common
    uniform grid; axes are reordered (x, z, y) so that column 1 is superior-inferior."""
    out = []
    for session, paths in extmarker_sessions(folder).items():
        tr = {p.name.split("-")[1]: read_extmarker(p) for p in paths}
        if input_marker not in tr:
            continue
        t_end = min(float(v.t[-1]) for v in tr.values())
        t = np.arange(0.0, t_end, 1.0 / rate_hz)

        def grid(m):
            return np.stack([np.interp(t, tr[m].t, tr[m].xyz[:, k]) for k in (0, 2, 1)], 1)

        for m in sorted(tr):
            if m != input_marker:
                out.append((f"extmarker_{session}_{m}_from_{input_marker}", t, grid(m), grid(input_marker)))
    return out


def run_real(cfg: RespConfig, log: Callable[[str], None]) -> tuple[pd.DataFrame, dict]:
    """The IntERAct paired traces (and, with ``real.extmarker``, the ExtMarker sessions)."""
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    tr = cfg.treatment
    mparams = jax.tree.map(lambda v: jnp.asarray(v, dtype),
                           default_monitor_params(tr.delta_scale, tr.delta_floor_mm))
    methods = _method_setup(cfg, dtype)
    rows: list = []
    traces: dict = {}
    key = jax.random.PRNGKey(cfg.seed)
    folder = Path(cfg.real.folder) if cfg.real.folder else default_real_folder()
    if not folder.is_dir():
        log(f"[{cfg.name}] skipped: the IntERAct data folder {folder} is absent "
            f"(set real.folder or MOCOMP_SHARED_DATA)")
    else:
        paths = interact_pairs(folder, dedupe=cfg.real.dedupe)
        if not paths:
            raise TraceFileError(f"{folder}: no IntERAct pairs (<name>.txt with <name>_resp.txt)")
        if cfg.real.traces:
            by_name = {p.stem: p for p in paths}
            missing = [n for n in cfg.real.traces if n not in by_name]
            if missing:
                raise ConfigError(f"real.traces: {missing} not among the pairs of {folder} ({sorted(by_name)})")
            paths = [by_name[n] for n in cfg.real.traces]
        for i, p in enumerate(paths):
            pair = read_interact(p)
            _run_trace(cfg, methods, mparams, pair.name, pair.t, pair.internal, pair.external,
                       jax.random.fold_in(key, i), dtype, rows, traces)
            log(f"[{cfg.name}] {pair.name}: done")
    if cfg.real.extmarker:
        em = Path(cfg.real.extmarker_folder) if cfg.real.extmarker_folder else default_extmarker_folder()
        if not em.is_dir():
            log(f"[{cfg.name}] ExtMarker part skipped: the folder {em} is absent (set real.extmarker_folder)")
        else:
            for j, (name, t, target, inp) in enumerate(extmarker_pairs(em, cfg.real.extmarker_input,
                                                                      cfg.real.extmarker_rate_hz)):
                _run_trace(cfg, methods, mparams, name, t, target, inp,
                           jax.random.fold_in(key, 1000 + j), dtype, rows, traces)
                log(f"[{cfg.name}] {name}: done")
    return pd.DataFrame(rows, columns=REAL_COLUMNS), traces


REAL_COLUMNS = ["study", "method", "trace", "n", "rmse_mm", "rmse_si_mm", "beam_on_fraction",
                "detections", "delta_mm", "motion_std_mm", "seed", "dtype"]


@functools.lru_cache(maxsize=None)
def _track_jit(est, detect: bool, update: bool, min_snapshots: int):
    return jax.jit(lambda params, mp, init, treat, e, v, y: track(
        est, params, mp, init, treat, e, v, y, detect=detect, min_snapshots=min_snapshots, update=update))


# ---- entry point -----------------------------------------------------------------------------

def run_resp(config_path: str | Path, out_dir: str | Path = "results",
             log: Callable[[str], None] | None = None) -> pd.DataFrame:
    """Run the respiratory study of ``config_path``; writes ``<out_dir>/<name>.csv/.json/.png``.

    A real-data config whose data folder is absent logs a clear message and returns an empty
    table (nothing is written)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cfg = load_resp_config(config_path)
    out_dir = Path(out_dir)
    with precision(cfg.dtype):
        if cfg.mode == "synthetic":
            table, extra = run_synthetic(cfg, log)
        else:
            table, extra = run_real(cfg, log)
    if table.empty:
        log(f"[{cfg.name}] no data: nothing written")
        return table
    meta = {"config": cfg.to_dict(), "environment": environment(), "columns": list(table.columns)}
    atomic_write(out_dir / f"{cfg.name}.json", lambda p: p.write_text(json.dumps(meta, indent=2)))
    atomic_write(out_dir / f"{cfg.name}.csv",
                 lambda p: table.to_csv(p, index=False, float_format="%.6g", lineterminator="\n"))
    from .resp_plots import plot_real, plot_synthetic

    if cfg.mode == "synthetic":
        plot_synthetic(table, extra, out_dir / f"{cfg.name}.png", cfg.title or cfg.name)
    else:
        plot_real(table, extra, out_dir / f"{cfg.name}.png", cfg.title or cfg.name)
    return table
