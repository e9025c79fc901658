"""The MJX radiosurgery arm (``models.arm``), calibrated to Table 1 of Schweikard et al. (2000),
follows the internal target predicted by the correlation model (``kind = "arm_tracking"``).

The paper's deformation model (``models.correlation``) and the linear comparator
(``models.resp_comparators``), with the paper's protocol (initialisation X-rays, 5-snapshot FIFO,
X-ray check every interval, motion detection against delta -> beam off until the table is rebuilt;
``models.correlation.track``), on synthetic patients (``mocap.breathing``) and on the real
IntERAct pairs (``mocap.resp_io``), with and without the beam-off.  Beyond the paper, the
external IR signal is predicted the identified lag ahead (nLMS, RLS = fading AR of
``models.predictors``, wavelet-LMS of ``models.resp_predictors``; 'future' = the measured signal
that far ahead, the non-causal ideal) and the correlation model maps the prediction; the X-ray
snapshots keep the measured readings.  Error = distance of the true target from the beam's
central axis, at the IR samples after ``eval.warmup_s`` of treatment, while the beam is on.

The calibration (L, T) is fitted from the robot_lag config named by ``table1_config``, read
through ``runner.load_config`` (so it is validated as that study's own file, and its content keys
this study's digest as an input): one source of the controller and of Table 1 for both studies.

Pieces: per trace, the correlation model and latency prediction of every run; per batch of
``eval.chunk`` runs, the arm rollouts.  Results: ``<name>.csv`` (summary), ``<name>_runs.csv``
(per trace), ``<name>_latency_prediction.csv`` (lag error removed), ``<name>_series.csv`` (error
over time of the first trace of each source), ``<name>.json`` and ``<name>.png``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from ..config import ConfigError
from ..schema import NAME_DOC, Common, field_range
from ..study import Results, ResultFiles, RunContext, Study


@dataclass(frozen=True)
class RespSensorConfig:
    ir_rate_hz: float = field(default=25.0, metadata=field_range(1.0, 250.0, doc="infrared rate, synthetic (Hz); "
                              "the real traces keep their own (5 Hz); 250 / rate must be an integer"))
    ir_sigma_mm: float = field(default=0.01, metadata=field_range(0.0, 10.0, doc="infrared noise (paper: < 0.01 mm)"))
    xray_sigma_mm: float = field(default=0.3, metadata=field_range(0.0, 10.0, doc="fiducial localisation noise "
                                 "(synthetic; the real internal traces are measurements already)"))
    xray_interval_s: float = field(default=10.0, metadata=field_range(0.1, 600.0, doc="X-ray pair every ... s"))
    vel_window_s: float = field(default=0.4, metadata=field_range(0.0, 10.0, False,
                                doc="backward difference of the external velocity (inhale/exhale)"))


@dataclass(frozen=True)
class RespCorrelationConfig:
    """The correlation models (models.correlation / models.resp_comparators) and the paper's
    protocol: initialisation X-rays, FIFO, patient-motion detection."""

    models: tuple[str, ...] = field(default=("deformation", "linear"), metadata={
        "choices": ("deformation", "deformation_segment", "linear", "quadratic", "dual_linear",
                    "dual_quadratic"), "doc": "correlation models (models.resp_comparators.make_estimator)"})
    init_xrays: int = field(default=10, metadata=field_range(2, 1000))
    init_interval_s: float = field(default=2.0, metadata=field_range(0.01, 600.0))
    table_size: int = field(default=5, metadata=field_range(2, 100, doc="FIFO of snapshots (paper: five)"))
    min_snapshots: int = field(default=5, metadata=field_range(1, 100, doc="beam back on after ... new pairs"))
    delta_scale: float = field(default=1.5, metadata=field_range(0.0, 100.0, False))
    delta_floor_mm: float = field(default=1.0, metadata=field_range(0.0, 100.0))
    poly_clip_margin: float = field(default=-1.0, metadata=field_range(-1.0, 100.0,
                                    doc="clip of the polynomial models' signal; -1: extrapolate"))


#: The patient axes of ``[internal]`` must be perpendicular to within this |cosine| (0.6 deg).
AXIS_COS_TOL = 0.01


@dataclass(frozen=True)
class RespInternalConfig:
    """World directions (unit vectors, mutually perpendicular: ``AXIS_COS_TOL``) of the patient
    axes LR, SI, AP: the patient lies on the couch under the vertical beam, SI along world y, AP
    vertical."""

    lr_axis: tuple[float, ...] = field(default=(1.0, 0.0, 0.0), metadata=field_range(-1.0, 1.0))
    si_axis: tuple[float, ...] = field(default=(0.0, 1.0, 0.0), metadata=field_range(-1.0, 1.0))
    ap_axis: tuple[float, ...] = field(default=(0.0, 0.0, 1.0), metadata=field_range(-1.0, 1.0))


@dataclass(frozen=True)
class RespSyntheticConfig:
    patients: int = field(default=4, metadata=field_range(0, 10000, doc="synthetic patients (mocap.breathing)"))
    treat_s: float = field(default=100.0, metadata=field_range(1.0, 3600.0, doc="treatment after the initialisation"))
    shift_prob: float = field(default=0.75, metadata=field_range(0.0, 1.0, doc="patients with a sudden shift"))
    relax_prob: float = field(default=0.3, metadata=field_range(0.0, 1.0))
    event_t_lo_s: float = field(default=40.0, metadata=field_range(0.0, 3600.0))
    event_t_hi_s: float = field(default=100.0, metadata=field_range(0.0, 3600.0))


@dataclass(frozen=True)
class RespRealConfig:
    enabled: bool = True
    folder: str = field(default="", metadata={"doc": "IntERAct folder; '' = <data root>/respiratory/"
                                                     "interact_lark (skipped with a message if absent)",
                                             "path": True})
    traces: tuple[str, ...] = field(default=(), metadata={"doc": "pair names; () = all"})
    dedupe: bool = True
    treat_s: float = field(default=100.0, metadata=field_range(1.0, 3600.0, doc="at most ... s of treatment"))


#: The latency predictors; 'ekf' is accepted and skipped with a note (``EKF_SKIP``).
PREDICTION_METHODS = ("none", "nlms", "ar", "rls", "wavelet_lms", "ekf", "future")


@dataclass(frozen=True)
class RespPredictionConfig:
    methods: tuple[str, ...] = field(default=("none", "nlms", "rls", "wavelet_lms", "future"), metadata={
        "choices": PREDICTION_METHODS,
        "doc": "latency predictors; 'future' is the non-causal ideal (the model's own output h ahead)"})
    nlms_order: int = field(default=12, metadata=field_range(1, 500))
    nlms_mu: float = field(default=0.3, metadata=field_range(0.0, 2.0, False))
    rls_order: int = field(default=12, metadata=field_range(1, 200))
    rls_fading: float = field(default=0.995, metadata=field_range(0.0, 1.0, False))
    wlms_scales: int = field(default=3, metadata=field_range(0, 10))
    wlms_taps: int = field(default=4, metadata=field_range(1, 100))
    wlms_mu: float = field(default=0.3, metadata=field_range(0.0, 2.0, False))
    max_speed_mm_s: float = field(default=50.0, metadata=field_range(0.0, 1e6, False, doc="plausibility limit: "
                                  "|prediction - newest sample| <= max_speed * horizon, per axis"))


@dataclass(frozen=True)
class RespTrackEvalConfig:
    warmup_s: float = field(default=20.0, metadata=field_range(0.0, 3600.0, doc="treatment seconds not scored "
                            "(predictor warm-up)"))
    chunk: int = field(default=24, metadata=field_range(1, 4096, doc="arm rollouts per compiled batch"))


@dataclass(frozen=True)
class ArmTrackingConfig(Common):
    """``kind = "arm_tracking"``.  ``seed`` keys the synthetic patients; float32 only."""

    name: str = field(default="arm_resp_tracking", metadata={"doc": NAME_DOC, "pattern": "name"})
    table1_config: str = field(default="configs/table1_robot_lag.toml", metadata={
        "doc": "the robot_lag config whose Table 1 and [controller] calibrate the arm", "path": True})
    sensor: RespSensorConfig = RespSensorConfig()
    correlation: RespCorrelationConfig = RespCorrelationConfig()
    internal: RespInternalConfig = RespInternalConfig()
    synthetic: RespSyntheticConfig = RespSyntheticConfig()
    real: RespRealConfig = RespRealConfig()
    prediction: RespPredictionConfig = RespPredictionConfig()
    eval: RespTrackEvalConfig = RespTrackEvalConfig()


def table1(cfg: ArmTrackingConfig):
    """The robot_lag config named by ``table1_config``, validated as that study's own file."""
    from ..runner import load_config

    try:
        study, t1 = load_config(cfg.table1_config)
    except ConfigError as e:
        raise ConfigError(f"table1_config = {cfg.table1_config!r}: {e}") from None
    if study.kind != "robot_lag":
        raise ConfigError(f"table1_config = {cfg.table1_config!r} is a {study.kind!r} config; "
                          f"it must name a robot_lag config (kind = \"robot_lag\")")
    return t1


def default_interact_folder() -> Path:
    from ..runner import data_root

    return data_root() / "respiratory" / "interact_lark"


def interact_folder(cfg: ArmTrackingConfig) -> Path:
    return Path(cfg.real.folder) if cfg.real.folder else default_interact_folder()


def _validate(cfg: ArmTrackingConfig) -> None:
    if cfg.dtype != "float32":
        raise ConfigError(f"dtype = {cfg.dtype!r}: an arm_tracking study runs in float32 only "
                          f"(allowed: 'float32')")
    axes = ("lr_axis", "si_axis", "ap_axis")
    for key in axes:
        v = getattr(cfg.internal, key)
        if len(v) != 3 or not any(v):
            raise ConfigError(f"internal.{key} = {list(v)} must be a non-zero 3-vector")
    for i, a in enumerate(axes):
        for b in axes[i + 1:]:
            va, vb = (getattr(cfg.internal, k) for k in (a, b))
            cos = float(np.dot(va, vb) / (np.linalg.norm(va) * np.linalg.norm(vb)))
            if abs(cos) > AXIS_COS_TOL:
                raise ConfigError(f"internal.{a} = {list(va)} and internal.{b} = {list(vb)} are not "
                                  f"perpendicular (cosine {cos:.3g}); the patient axes LR, SI, AP must be "
                                  f"mutually perpendicular world directions (|cosine| <= {AXIS_COS_TOL:g})")
    step = 250.0 / cfg.sensor.ir_rate_hz
    if abs(step - round(step)) > 1e-9:
        raise ConfigError(f"sensor.ir_rate_hz = {cfg.sensor.ir_rate_hz}: 250 Hz / rate must be an integer "
                          f"(e.g. 5, 10, 25, 50)")
    c = cfg.correlation
    if c.init_xrays <= c.table_size:
        raise ConfigError(f"correlation.init_xrays = {c.init_xrays} must exceed correlation.table_size = "
                          f"{c.table_size} (delta is calibrated on the rest)")
    if c.min_snapshots > c.table_size:
        raise ConfigError(f"correlation.min_snapshots = {c.min_snapshots} must not exceed "
                          f"correlation.table_size = {c.table_size}")
    if not [m for m in cfg.prediction.methods if m != "ekf"]:
        allowed = [m for m in PREDICTION_METHODS if m != "ekf"]
        raise ConfigError(f"prediction.methods = {list(cfg.prediction.methods)} leaves no method to run "
                          f"('ekf' is skipped: breathing is outside its heart band); list at least one of "
                          f"{allowed}, e.g. ['none', 'nlms', 'future']")
    if not cfg.correlation.models:
        raise ConfigError("correlation.models must not be empty, e.g. ['deformation']")
    if cfg.synthetic.event_t_lo_s > cfg.synthetic.event_t_hi_s:
        raise ConfigError(f"synthetic.event_t_lo_s = {cfg.synthetic.event_t_lo_s} must not exceed "
                          f"synthetic.event_t_hi_s = {cfg.synthetic.event_t_hi_s}")
    if cfg.real.enabled and cfg.real.folder and not Path(cfg.real.folder).is_dir():
        raise ConfigError(f"real.folder = {cfg.real.folder!r} is not a folder (set real.folder to the "
                          f"IntERAct folder, '' for the data root's, or real.enabled = false)")
    real = cfg.real.enabled and interact_folder(cfg).is_dir()
    if cfg.synthetic.patients == 0 and not real:
        raise ConfigError("no trace to run: synthetic.patients = 0 and no real data "
                          "(real.enabled = false or the IntERAct folder is absent)")
    w = cfg.eval.warmup_s
    if cfg.synthetic.patients:
        rate, sy = cfg.sensor.ir_rate_hz, cfg.synthetic
        L = int(round(cfg.sensor.xray_interval_s * rate))
        if L < 1:
            raise ConfigError(f"sensor.xray_interval_s = {cfg.sensor.xray_interval_s} is shorter than one IR "
                              f"sample at sensor.ir_rate_hz = {rate}; allowed: >= {1.0 / rate:g} s")
        scored_s = int(round(sy.treat_s * rate)) // L * L / rate   # whole X-ray intervals
        if scored_s <= 0:
            raise ConfigError(f"synthetic.treat_s = {sy.treat_s} is shorter than one X-ray interval "
                              f"(sensor.xray_interval_s = {cfg.sensor.xray_interval_s}); allowed: "
                              f"synthetic.treat_s >= sensor.xray_interval_s")
        if w >= scored_s:
            raise ConfigError(f"eval.warmup_s = {w} leaves no synthetic treatment sample scored: it must be "
                              f"below synthetic.treat_s = {sy.treat_s} (the whole X-ray intervals of it: "
                              f"{scored_s:g} s); allowed [0, {scored_s:g})")
    if real and w >= cfg.real.treat_s:
        raise ConfigError(f"eval.warmup_s = {w} leaves no real treatment sample scored: it must be below "
                          f"real.treat_s = {cfg.real.treat_s}; allowed [0, {cfg.real.treat_s:g})")
    table1(cfg)


def _inputs(cfg: ArmTrackingConfig) -> list:
    """The Table 1 config (the calibration) and the IntERAct files read."""
    return [Path(cfg.table1_config)] + [f for p in real_pairs(cfg) for f in (p, partner(p))]


def partner(p: Path) -> Path:
    """The external trace ``<name>_resp.txt`` of the internal trace ``<name>.txt``."""
    return p.with_name(p.stem + "_resp.txt")


def real_pairs(cfg: ArmTrackingConfig) -> list[Path]:
    """The internal-trace paths of the IntERAct pairs the study reads ([] when disabled or the
    default folder is absent)."""
    from mocomp.mocap.resp_io import interact_pairs

    rc = cfg.real
    folder = interact_folder(cfg)
    if not rc.enabled or not folder.is_dir():
        return []
    paths = interact_pairs(folder, dedupe=rc.dedupe)
    if rc.traces:
        by = {p.stem: p for p in paths}
        missing = [n for n in rc.traces if n not in by]
        if missing:
            raise ConfigError(f"real.traces: {missing} not among the pairs of the IntERAct folder "
                              f"({sorted(by)})")
        paths = [by[n] for n in rc.traces]
    return paths

def backward_velocity(x: np.ndarray, lag: int, rate_hz: float) -> np.ndarray:
    """Causal velocity (x[i] - x[i - lag]) rate / lag along axis 0 (the first rows use x[0])."""
    prev = np.concatenate([np.repeat(x[:1], lag, axis=0), x[:-lag]], axis=0)
    return (x - prev) * (rate_hz / lag)


class RespTrace(NamedTuple):
    """One breathing recording on its IR grid, in patient axes (LR, SI, AP), mm."""

    source: str            # "synthetic" / "interact"
    name: str
    rate_hz: float
    t: np.ndarray          # (N,)
    ext: np.ndarray        # (N, 3) measured external signal (real 1-D: (e, 0, 0))
    xray: np.ndarray       # (N, M, 3) X-ray fiducial positions (used at the X-ray samples only)
    target: np.ndarray     # (N, 3) true internal target
    events_s: tuple        # synthetic patient-motion event times (shift, relax; nan = none)


def _estimator(name: str, cfg: ArmTrackingConfig, dtype):
    import jax
    import jax.numpy as jnp

    from mocomp.models.resp_comparators import make_estimator

    est = make_estimator(name, cfg.correlation.table_size)
    params = est.default_params()
    if hasattr(params, "clip_margin"):
        m = cfg.correlation.poly_clip_margin
        params = params._replace(clip_margin=math.inf if m < 0 else m)
    return est, jax.tree.map(lambda v: jnp.asarray(v, dtype), params)


_TRACK_CACHE: dict = {}


def correlation_stream(tr: RespTrace, model: str, detect: bool, cfg: ArmTrackingConfig, n_treat: int,
                       ext_stream: np.ndarray | None = None):
    """The correlation model's target prediction over the treatment (``models.correlation.track``:
    initialisation X-rays, delta from them, an X-ray check + FIFO update every interval).
    ``ext_stream`` (N, 3; default the measured ``tr.ext``) is the external signal the model maps
    at every IR sample -- a latency predictor's output -- while the X-ray snapshots, hence the
    FIFO, delta, the detections and the beam, always pair the X-ray with the MEASURED reading.
    Returns (pred (n, 3), beam (n,), n_detections, delta); n = whole X-ray intervals <= n_treat."""
    import jax
    import jax.numpy as jnp

    from mocomp.models.correlation import Snapshot, default_monitor_params, track

    c, s = cfg.correlation, cfg.sensor
    rate = tr.rate_hz
    init_step = int(round(c.init_interval_s * rate))
    L = int(round(s.xray_interval_s * rate))
    t0 = c.init_xrays * init_step
    X = n_treat // L
    if X < 1:
        raise ConfigError(f"{tr.name}: treatment shorter than one X-ray interval")
    lag = max(1, int(round(s.vel_window_s * rate)))
    f32 = jnp.float32
    vel = backward_velocity(tr.ext, lag, rate)
    idx = np.concatenate([np.arange(c.init_xrays) * init_step, t0 + np.arange(X) * L])
    snaps = Snapshot(jnp.asarray(tr.t[idx], f32), jnp.asarray(tr.ext[idx], f32),
                     jnp.asarray(vel[idx], f32), jnp.asarray(tr.xray[idx], f32))
    init = jax.tree.map(lambda a: a[:c.init_xrays], snaps)
    treat = jax.tree.map(lambda a: a[c.init_xrays:], snaps)
    sl = slice(t0, t0 + X * L)
    ext_s = tr.ext if ext_stream is None else ext_stream
    vel_s = vel if ext_stream is None else backward_velocity(ext_s, lag, rate)
    e, v, y = (jnp.asarray(a[sl].reshape(X, L, 3), f32) for a in (ext_s, vel_s, tr.target))
    key = (model, detect, c)
    if key not in _TRACK_CACHE:
        est, params = _estimator(model, cfg, f32)
        mp = jax.tree.map(lambda q: jnp.asarray(q, f32), default_monitor_params(c.delta_scale, c.delta_floor_mm))
        _TRACK_CACHE[key] = jax.jit(lambda i, tt, ee, vv, yy: track(
            est, params, mp, i, tt, ee, vv, yy, detect=detect, min_snapshots=c.min_snapshots))
    o = _TRACK_CACHE[key](init, treat, e, v, y)
    pred = np.asarray(o.pred, float).reshape(-1, 3)
    beam = np.asarray(o.beam).reshape(-1)
    # a cleared table may leave no usable model: hold the last finite command
    bad = ~np.all(np.isfinite(pred), axis=1)
    if bad.any():
        last = np.nanmean(tr.target[:t0], axis=0)
        for k in range(pred.shape[0]):
            if bad[k]:
                pred[k] = last
            else:
                last = pred[k]
        beam = beam & ~bad
    return pred, beam, int(np.asarray(o.detected).sum()), float(o.delta)


def _predictor(name: str, cfg: ArmTrackingConfig, rate: float, h: int):
    """(predictor, params, n_init) of a causal method, or None for 'none' / 'future'."""
    import jax.numpy as jnp

    from mocomp.models.predictors import make_predictor
    from mocomp.models.resp_predictors import WaveletLMS

    pr = cfg.prediction
    if name == "nlms":  # = models.arm.nlms_predict (WaveletLMS with no wavelet scale)
        p = WaveletLMS(scales=0, taps=pr.nlms_order, horizon=h, rate_hz=rate, name="nlms")
        return p, p.default_params()._replace(mu=jnp.float32(pr.nlms_mu)), 1
    if name == "wavelet_lms":
        p = WaveletLMS(scales=pr.wlms_scales, taps=pr.wlms_taps, horizon=h, rate_hz=rate)
        return p, p.default_params()._replace(mu=jnp.float32(pr.wlms_mu)), 1
    if name in ("ar", "rls"):
        p = make_predictor("ar" if name == "ar" else "fading_ar", rate, order=pr.rls_order)
        params = p.default_params()
        if name == "rls":
            params = params._replace(fading=jnp.float32(pr.rls_fading))
        return p, params, p.min_history()
    return None


EKF_SKIP = ("ekf skipped: models.predictors' FourierEKF (and WFLC, LastCycle) initialise the "
            "fundamental from the FFT peak in a hard-coded 0.5-2.5 Hz heart band "
            "(spectral.dominant_frequency defaults, no option); breathing is 0.1-0.5 Hz")


_PRED_CACHE: dict = {}


def predict_stream(p, params, n_init: int, z: np.ndarray, h: int) -> np.ndarray:
    """out[k] = prediction of z[k + h] made after z[..k] (k >= n_init - 1); hold z[k] before.
    ``z`` (n, D) is predicted per column, relative to its first value (a known offset)."""
    import jax
    import jax.numpy as jnp

    z0 = z[:1]
    zz = jnp.asarray(z - z0, jnp.float32)
    key = (p, n_init, h)
    if key not in _PRED_CACHE:
        def one(prm, col):
            st = p.init(prm, col[:n_init])

            def body(s, zk):
                s = p.step(prm, s, zk)
                return s, p.predict(prm, s, h)

            _, out = jax.lax.scan(body, st, col[n_init:])
            return jnp.concatenate([col[:n_init - 1], p.predict(prm, st, h)[None], out])

        _PRED_CACHE[key] = jax.jit(jax.vmap(one, in_axes=(None, 1), out_axes=1))
    out = np.asarray(_PRED_CACHE[key](params, zz), float) + z0
    const = np.ptp(z, axis=0) == 0
    out[:, const] = z[:, const]
    return out


def synthetic_traces(cfg: ArmTrackingConfig) -> list[RespTrace]:
    """Synthetic patients of ``mocap.breathing`` on the IR grid (init + treatment)."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.breathing import make_spec, simulate_batch, xray_localise

    sy, s, c = cfg.synthetic, cfg.sensor, cfg.correlation
    if sy.patients == 0:
        return []
    rate = s.ir_rate_hz
    n = c.init_xrays * int(round(c.init_interval_s * rate)) + int(round(sy.treat_s * rate))
    t = jnp.arange(n, dtype=jnp.float32) / jnp.float32(rate)
    spec = make_spec(jnp.float32, shift_prob=sy.shift_prob, relax_prob=sy.relax_prob,
                     event_t_lo_s=sy.event_t_lo_s, event_t_hi_s=sy.event_t_hi_s)
    key = jax.random.PRNGKey(cfg.seed)
    k_sim, k_x = jax.random.split(key)
    keys = jax.random.split(k_sim, sy.patients)
    patients, traces = simulate_batch(keys, t, spec, jnp.float32(s.ir_sigma_mm), n / rate)
    out = []
    for i in range(sy.patients):
        fid = xray_localise(jax.random.fold_in(k_x, i), traces.fiducials[i], jnp.float32(s.xray_sigma_mm))
        ev = (float(patients.shift_t[i]), float(patients.relax_t[i]))
        out.append(RespTrace("synthetic", f"patient_{i}", rate, np.asarray(t, float),
                             np.asarray(traces.ext[i], float), np.asarray(fid, float),
                             np.asarray(traces.target[i], float), ev))
    return out


def _check_real_length(cfg: ArmTrackingConfig, name: str, treat_s: float, init_s: float, rate: float) -> None:
    """A recording must hold an X-ray interval of treatment after its initialisation stage, and
    more treatment than the warm-up that is not scored."""
    where = (f"{name}: {max(treat_s, 0.0):.4g} s of treatment after the {init_s:g} s initialisation "
             f"stage (correlation.init_xrays x init_interval_s)")
    L = int(round(cfg.sensor.xray_interval_s * rate)) / rate
    if treat_s < L:
        raise ConfigError(f"{where}; at least one X-ray interval (sensor.xray_interval_s = "
                          f"{cfg.sensor.xray_interval_s}) is needed: a longer recording, or fewer "
                          f"correlation.init_xrays")
    if cfg.eval.warmup_s >= treat_s:
        raise ConfigError(f"{where}; eval.warmup_s = {cfg.eval.warmup_s} leaves none of it scored; "
                          f"allowed [0, {treat_s:.4g}) for this recording")


def real_traces(cfg: ArmTrackingConfig, ctx: RunContext) -> list[RespTrace]:
    """The IntERAct paired traces (internal tumour + external signal, 5 Hz); [] with a message
    when the default folder is absent (a folder named in real.folder is checked by validate)."""
    from mocomp.mocap.resp_io import read_interact

    rc, c = cfg.real, cfg.correlation
    if not rc.enabled:
        return []
    folder = interact_folder(cfg)
    if not folder.is_dir():
        ctx.log(f"[{cfg.name}] real part skipped: the IntERAct folder {ctx.rel(folder)} is absent "
                f"(set real.folder or MOCOMP_DATA)")
        return []
    out = []
    for p in real_pairs(cfg):
        pr = read_interact(p)
        rate = 1.0 / float(np.median(np.diff(pr.t)))
        step = 250.0 / rate
        if abs(step - round(step)) > 0.01 * step:   # 1 %: the time-stamp jitter fill_dropouts says
            raise ConfigError(f"{ctx.rel(p)}: rate {rate:.4g} Hz does not divide the 250 Hz control rate")
        rate = 250.0 / round(step)   # the clock the samples are taken on
        n_init = c.init_xrays * int(round(c.init_interval_s * rate))
        n = min(pr.t.size, n_init + int(round(rc.treat_s * rate)))
        _check_real_length(cfg, ctx.rel(p), (n - n_init) / rate, n_init / rate, rate)
        ext = np.stack([pr.external, np.zeros_like(pr.external), np.zeros_like(pr.external)], 1)[:n]
        internal = np.asarray(pr.internal, float)[:n]
        out.append(RespTrace("interact", pr.name, round(rate, 6), np.asarray(pr.t[:n], float), ext,
                             internal[:, None, :], internal, (math.nan, math.nan)))
    return out


def key_record(cfg: ArmTrackingConfig) -> dict:
    return {"seed": cfg.seed, "derivation": (
        "k_sim, k_x = jax.random.split(jax.random.PRNGKey(seed)); patient i: jax.random.split(k_sim, "
        "patients)[i], X-ray noise jax.random.fold_in(k_x, i)")}


def run(cfg: ArmTrackingConfig, ctx: RunContext) -> Results:
    """The calibrated arm follows the correlation model's target on every trace, model,
    beam-off setting and latency predictor (module docstring)."""
    import jax.numpy as jnp

    from mocomp.models import arm

    from ..arm_runs import arm_runner, controller_gains, fit_table1, stack_gains, unit
    from ..schema import to_dict

    t1 = table1(cfg)
    real = real_traces(cfg, ctx)   # the recorded pairs read (and checked) before anything is computed
    traces = synthetic_traces(cfg) + real
    if not traces:
        raise ConfigError("no trace to run: synthetic.patients = 0 and no real data")
    mj = arm.load_model(differentiable=False)
    dt = float(mj.opt.timestep)
    q_home = arm.home_qpos(mj)
    x0, r_home = arm.focus_pose(mj, q_home)
    fit, ramp = fit_table1(t1, dt)
    lag_total = ramp["total_s"]   # predicted ramp lag of the chain: latency + generator + servo
    rot = np.stack([unit(cfg.internal.lr_axis), unit(cfg.internal.si_axis), unit(cfg.internal.ap_axis)], 1)
    methods = list(cfg.prediction.methods)
    notes = []
    if "ekf" in methods:
        methods.remove("ekf")
        notes.append(EKF_SKIP)
        ctx.log(f"[{cfg.name}] {EKF_SKIP}")
    c = cfg.correlation
    B = cfg.eval.chunk
    n_runs = len(traces) * len(c.models) * 2 * len(methods)
    ctx.expect(len(traces) + math.ceil(n_runs / B))

    # 1. correlation model (per trace, model, detection) and latency prediction -> IR-rate commands
    runs = []   # dicts: meta + command (n, 3) patient mm + truth + beam
    n_clipped: dict = {}
    for ti, tr in enumerate(traces):
        rate = tr.rate_hz
        step = int(round(1.0 / (rate * dt)))
        t0 = c.init_xrays * int(round(c.init_interval_s * rate))
        n_treat = tr.t.size - t0
        # horizon: predicted lag (latency + generator + servo) plus half an IR sample (ZOH onto 250 Hz)
        h = max(1, int(round(lag_total * rate + 0.5)))
        nom = tr.target[:t0].mean(axis=0)   # nominal target: mean over the initialisation

        def compute(tr=tr, rate=rate, h=h, n_treat=n_treat):
            # the latency predictors run on the external (IR) signal from the first sample on
            ext_cmd, out = {}, {}
            for meth in methods:
                if meth == "none":
                    ext_cmd[meth] = tr.ext
                elif meth == "future":   # non-causal ideal: the measured signal h samples later
                    ext_cmd[meth] = np.concatenate([tr.ext[h:], np.repeat(tr.ext[-1:], h, 0)])
                else:
                    p, params, n_init = _predictor(meth, cfg, rate, h)
                    raw = predict_stream(p, params, n_init, tr.ext, h)
                    # an iterated AR can blow up after a sudden shift (seen: 1e6 mm once): limit the
                    # predicted increment to a plausible breathing speed, and count the clips
                    lim = cfg.prediction.max_speed_mm_s * h / rate
                    ext_cmd[meth] = tr.ext + np.clip(raw - tr.ext, -lim, lim)
                    out[f"clipped/{meth}"] = int(np.sum(np.abs(raw - tr.ext) > lim))
            for model in c.models:
                for detect in (False, True):
                    out[f"{model}/{detect:d}/corr"] = correlation_stream(tr, model, detect, cfg, n_treat)[0]
                    for meth in methods:
                        pred, beam, n_det, delta = correlation_stream(tr, model, detect, cfg, n_treat, ext_cmd[meth])
                        out.update({f"{model}/{detect:d}/{meth}/cmd": pred, f"{model}/{detect:d}/{meth}/beam": beam,
                                    f"{model}/{detect:d}/{meth}/detections": n_det,
                                    f"{model}/{detect:d}/{meth}/delta": delta})
            return out

        got = ctx.piece(f"trace{ti:04d}", compute, f"{tr.source} {tr.name}: correlation + prediction")
        for meth in methods:
            if f"clipped/{meth}" in got:
                n_clipped[(tr.name, meth)] = int(got[f"clipped/{meth}"])
        for model in c.models:
            for detect in (False, True):
                base = got[f"{model}/{detect:d}/corr"]   # the model's own error
                for meth in methods:
                    k = f"{model}/{detect:d}/{meth}"
                    pred, beam = got[f"{k}/cmd"], got[f"{k}/beam"]
                    n = pred.shape[0]
                    truth = tr.target[t0:t0 + n]
                    ahead = np.concatenate([tr.target[t0 + h:t0 + n + h],
                                            np.repeat(tr.target[-1:], max(0, t0 + n + h - tr.t.size), 0)])
                    runs.append({"source": tr.source, "trace": tr.name, "model": model, "detect": detect,
                                 "method": meth, "rate_hz": rate, "step": step, "horizon": h,
                                 "cmd": pred, "corr": base, "truth": truth, "truth_ahead": ahead,
                                 "beam": beam, "nom": nom, "detections": int(got[f"{k}/detections"]),
                                 "delta_mm": float(got[f"{k}/delta"]),
                                 "t": tr.t[t0:t0 + n] - tr.t[t0], "events": tr.events_s,
                                 "t_treat0": float(tr.t[t0])})

    # 2. the arm: ZOH onto the 250 Hz grid, one compiled batch shape for all runs
    n_ctrl = max(r["cmd"].shape[0] * r["step"] for r in runs)
    g = controller_gains(t1.controller, fit.tau_s, jnp.float32)
    _, roll = arm_runner(jnp.float32, x0)
    world = lambda p, nom: x0 + ((p - nom) @ rot.T) * arm.MM  # noqa: E731  (patient mm -> world m)

    def arm_target(r):
        """(250 Hz world target (n_ctrl, 3), IK start pose) of one run."""
        zoh = np.repeat(r["cmd"], r["step"], axis=0)
        zoh = np.concatenate([zoh, np.repeat(zoh[-1:], n_ctrl - zoh.shape[0], 0)])
        tg = world(zoh, r["nom"])
        return tg, arm.ik(mj, tg[0], r_home, q_home)[0]

    q_ir = []
    for lo in range(0, len(runs), B):
        idx = list(range(lo, min(lo + B, len(runs))))

        def compute(idx=idx):
            pad = idx + [idx[-1]] * (B - len(idx)) if len(runs) > B else idx
            start = {i: arm_target(runs[i]) for i in idx}
            tg = jnp.asarray(np.stack([start[i][0] for i in pad]), jnp.float32)
            q0 = jnp.asarray(np.stack([start[i][1] for i in pad]), jnp.float32)
            _, q, _ = roll(tg, stack_gains(g, len(pad)), q0)
            q = np.asarray(q, float)
            return {f"q/{i}": q[j, ::runs[i]["step"]][:runs[i]["cmd"].shape[0]] for j, i in enumerate(idx)}

        got = ctx.piece(f"arm{lo:05d}", compute, f"arm rollouts {lo}-{idx[-1]} of {len(runs)}")
        q_ir += [got[f"q/{i}"] for i in idx]

    # 3. scoring at the IR samples: beam-axis distance of the true target, focus distance
    rows, series = [], []
    for r, q in zip(runs, q_ir):
        p_true = world(r["truth"], r["nom"])
        e_axis, e_f = (e / arm.MM for e in arm.beam_errors(mj, q, p_true))
        scored = r["t"] >= cfg.eval.warmup_s
        on = scored & (r["beam"] if r["detect"] else np.ones_like(scored))
        e_corr = np.linalg.norm(r["corr"] - r["truth"], axis=1)
        e_cmd = np.linalg.norm(r["cmd"] - r["truth_ahead"], axis=1)
        rows.append({
            "source": r["source"], "trace": r["trace"], "model": r["model"], "beam_off": r["detect"],
            "method": r["method"], "horizon_s": r["horizon"] / r["rate_hz"],
            "rms_axis_mm": float(np.sqrt(np.mean(e_axis[on] ** 2))) if on.any() else math.nan,
            "p95_axis_mm": float(np.percentile(e_axis[on], 95)) if on.any() else math.nan,
            "rms_focus_mm": float(np.sqrt(np.mean(e_f[on] ** 2))) if on.any() else math.nan,
            "rms_correlation_mm": float(np.sqrt(np.mean(e_corr[on] ** 2))) if on.any() else math.nan,
            "rms_command_mm": float(np.sqrt(np.mean(e_cmd[on] ** 2))) if on.any() else math.nan,
            "beam_on_fraction": float(on.sum() / max(1, scored.sum())),
            "detections": r["detections"], "delta_mm": r["delta_mm"],
            "motion_std_mm": float(np.sqrt(np.sum(np.var(r["truth"], 0)))),
        })
        r["e_axis"] = e_axis
    runs_df = pd.DataFrame(rows)
    summary_df = (runs_df.groupby(["source", "model", "beam_off", "method"], sort=False)
                  .agg(n_traces=("trace", "size"), rms_axis_mm=("rms_axis_mm", "mean"),
                       p95_axis_mm=("p95_axis_mm", "mean"), rms_focus_mm=("rms_focus_mm", "mean"),
                       rms_correlation_mm=("rms_correlation_mm", "mean"),
                       rms_command_mm=("rms_command_mm", "mean"),
                       beam_on_fraction=("beam_on_fraction", "mean"), detections=("detections", "mean"))
                  .reset_index())
    # time series of the first trace of each source (model 0, with and without beam-off)
    for src in dict.fromkeys(r["source"] for r in runs):
        first = next(r for r in runs if r["source"] == src)
        for r in runs:
            if r["source"] == src and r["trace"] == first["trace"] and r["model"] == c.models[0]:
                series.append(pd.DataFrame({"source": src, "trace": r["trace"], "model": r["model"],
                                            "beam_off": r["detect"], "method": r["method"], "t_s": r["t"],
                                            "error_axis_mm": r["e_axis"], "beam_on": r["beam"] if r["detect"]
                                            else np.ones(r["t"].size, bool)}))
    meta = {"table1_config": to_dict(t1), "keys": key_record(cfg),
            "identified_lag_s": lag_total, "L_s": ramp["latency_s"], "T_s": fit.tau_s,
            "servo_lag_s": ramp["servo_s"],
            "horizons": {f"{r['source']}@{r['rate_hz']:g}Hz": r["horizon"] for r in runs},
            "scoring": "distance of the true target from the beam's central axis at the IR samples, "
                       f"treatment t >= {cfg.eval.warmup_s} s, beam on (beam_off = patient-motion detection)",
            "lag_error_removed": "(MS_none - MS_method) / (MS_none - MS_future), mean squares over the traces",
            "traces": {src: sorted({r["trace"] for r in runs if r["source"] == src})
                       for src in dict.fromkeys(r["source"] for r in runs)},
            "events_s": {r["trace"]: list(r["events"]) for r in runs if r["source"] == "synthetic"},
            "prediction_clipped_samples": {f"{k[0]}:{k[1]}": v for k, v in n_clipped.items() if v},
            "notes": notes}
    return Results(tables={"": summary_df, "_runs": runs_df, "_latency_prediction": latency_table(runs_df),
                           "_series": pd.concat(series, ignore_index=True)},
                   meta=meta)


def latency_table(runs_df: pd.DataFrame) -> pd.DataFrame:
    """Per (source, model, beam_off, method): beam-axis RMS (mean over traces) and the fraction of
    the lag error removed.  Lag error = what the non-causal ideal ('future') removes; with mean
    squares over the traces (lag and correlation errors add roughly in quadrature):
    removed = (MS_none - MS_method) / (MS_none - MS_future); also the per-trace median of the
    same ratio (unstable where a trace has little lag error)."""
    key = ["source", "trace", "model", "beam_off"]
    df = runs_df.copy()
    df["ms"] = df.rms_axis_mm ** 2
    ix = pd.MultiIndex.from_frame(df[key])
    ref = {m: df[df.method == m].set_index(key)["ms"].reindex(ix).to_numpy()
           if (df.method == m).any() else np.full(len(df), np.nan) for m in ("none", "future")}
    df["ms_none"], df["ms_future"] = ref["none"], ref["future"]
    df["ratio"] = (df.ms_none - df.ms) / (df.ms_none - df.ms_future)
    g = df.groupby(["source", "model", "beam_off", "method"], sort=False)
    out = g.agg(n_traces=("trace", "size"), rms_axis_mm=("rms_axis_mm", "mean"),
                rms_none_mm=("ms_none", lambda v: float(np.sqrt(np.mean(v)))),
                rms_future_mm=("ms_future", lambda v: float(np.sqrt(np.mean(v)))),
                ms=("ms", "mean"), ms_none=("ms_none", "mean"), ms_future=("ms_future", "mean"),
                lag_error_removed_median=("ratio", "median"),
                rms_command_mm=("rms_command_mm", "mean"),
                beam_on_fraction=("beam_on_fraction", "mean")).reset_index()
    out.insert(7, "lag_error_removed", (out.ms_none - out.ms) / (out.ms_none - out.ms_future))
    return out.drop(columns=["ms", "ms_none", "ms_future"])


def plot(files: ResultFiles) -> list:
    """Beam-axis error over the treatment of the first trace of each source, per predictor, with
    and without the patient-motion beam-off (from ``<name>_series.csv``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = files.table("_series")
    groups = list(series.groupby(["source", "trace"], sort=False))
    fig, axes = plt.subplots(2 * len(groups), 1, figsize=(10, 2.6 * 2 * len(groups)),
                             constrained_layout=True, squeeze=False)
    for gi, ((src, trace), df) in enumerate(groups):
        for j, off in enumerate((False, True)):
            ax = axes[2 * gi + j, 0]
            sub = df[df.beam_off == off]
            for meth, d in sub.groupby("method", sort=False):
                ax.plot(d.t_s, np.where(d.beam_on, d.error_axis_mm, np.nan), lw=0.9, label=meth)
            if off:
                d0 = sub[sub.method == sub.method.iloc[0]]
                ax.fill_between(d0.t_s, 0, 1, where=~d0.beam_on.to_numpy(bool), color="0.85",
                                transform=ax.get_xaxis_transform(), label="beam off")
            ax.set_ylabel("beam-axis error (mm)")
            ax.set_title(f"{src} {trace}, {df.model.iloc[0]} model, "
                         f"{'with' if off else 'without'} patient-motion beam-off", fontsize=9)
            ax.legend(fontsize=7, ncol=6, loc="upper right")
    axes[-1, 0].set_xlabel("treatment time (s)")
    path = files.plot_path()
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
    return [path]


STUDY = Study(
    kind="arm_tracking",
    config=ArmTrackingConfig,
    run=run,
    plot=plot,
    doc="The Table 1-calibrated MJX arm follows the correlation model's predicted internal target "
        "(Schweikard et al. 2000), with latency prediction and patient-motion beam-off.",
    trials_key="synthetic.patients",
    tiny=("synthetic.patients=1", "synthetic.treat_s=10.0", "real.enabled=false",
          "correlation.models=['deformation']", "prediction.methods=['none', 'nlms', 'future']",
          "eval.warmup_s=2.0"),
    validate=_validate,
    inputs=_inputs,
)
