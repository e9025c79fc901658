"""Computation the respiratory studies share (Schweikard et al. 2000, Materials and Methods).

Treatment timeline ("Computation of a Deformation Model", "Practical Improvements"): an
initialisation interval of ``init_xrays`` X-ray pairs ``init_interval_s`` apart while the
patient breathes regularly (they build the first table and set delta), then treatment with one
X-ray pair every ``xray_interval_s`` (10 s in the paper).  Between X-rays the target is predicted
at the IR rate from the external centre of mass (``models.correlation.track``).

``Setup`` is what one tracking run depends on (methods, patients, sensor, treatment, dtype);
``synthetic_raw`` runs it on synthetic patients in resumable pieces of ``eval.chunk`` patients,
``real_snapshots`` cuts one recorded pair into snapshots and IR streams, ``run_trace`` tracks one
recorded pair with every method (one piece).  Keys: synthetic patient i uses
``split(PRNGKey(seed), patients)[i]``; real trace i ``fold_in(PRNGKey(seed), i)`` (ExtMarker
traces ``1000 + i``).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mocomp.mocap.breathing import make_spec, simulate_batch, xray_localise
from mocomp.mocap.resp_data import interact_selection
from mocomp.models.correlation import Snapshot, beam_on_rmse, calibrate_delta, default_monitor_params, track
from mocomp.models.resp_comparators import make_estimator

from .checkpoint import pack_rows, unpack_rows
from .config import ConfigError
from .resp_sections import PatientsConfig, RespSensorConfig, TreatmentConfig

KEY_DERIVATION = ("synthetic patients: jax.random.split(jax.random.PRNGKey(seed), patients), patient i "
                  "uses key i; real trace i: jax.random.fold_in(jax.random.PRNGKey(seed), i) "
                  "(ExtMarker: 1000 + i)")


@dataclass(frozen=True)
class Setup:
    """What one tracking run depends on (hashable: its compiled function is cached)."""

    methods: tuple[str, ...]
    patients: PatientsConfig
    sensor: RespSensorConfig
    treatment: TreatmentConfig
    dtype: str = "float32"

    @property
    def jnp_dtype(self):
        from .runner import jnp_dtype

        return jnp_dtype(self.dtype)


def setup_of(cfg, methods=None, **changes) -> Setup:
    """The ``Setup`` of a study config (``methods``: instead of ``cfg.methods``; ``changes``:
    replaced sections)."""
    base = Setup(tuple(methods if methods is not None else cfg.methods), cfg.patients, cfg.sensor,
                 cfg.treatment, cfg.dtype)
    return dataclasses.replace(base, **changes)


# ---- data folders -----------------------------------------------------------------------------

def _data_root() -> Path:
    from .runner import data_root

    return data_root()


def interact_folder(real) -> tuple[Path, bool]:
    """(the IntERAct folder, whether the user named it)."""
    if real.folder:
        return Path(real.folder), True
    return _data_root() / "respiratory" / "interact_lark", False


def extmarker_folder(real) -> tuple[Path, bool]:
    """(the ExtMarker folder, whether the user named it)."""
    if real.extmarker_folder:
        return Path(real.extmarker_folder), True
    return _data_root() / "respiratory" / "extmarker", False


def check_folder(key: str, folder: Path, named: bool) -> None:
    """A data folder the user named must exist (a default one may be absent: the part is skipped)."""
    if named and not folder.is_dir():
        raise ConfigError(f"{key} = {str(folder)!r} is not a folder; name an existing data folder, "
                          f"or '' for the default under the data root ($MOCOMP_DATA)")


def interact_paths(real) -> list[Path]:
    """The IntERAct pairs a study reads ([] when the default folder is absent)."""
    folder, _ = interact_folder(real)
    if not folder.is_dir():
        return []
    try:
        return interact_selection(folder, dedupe=real.dedupe, traces=real.traces)
    except ValueError as e:
        raise ConfigError(f"real.traces: {e}") from None


def read_pairs(paths) -> list:
    """The IntERAct pairs of ``paths`` (``mocap.resp_io.read_interact``), all read before a study
    computes anything: a bad file is refused (``TraceFileError``: file and line) with no piece
    done.  A dropped sample or two that a reader filled in (``mocap.io.fill_dropouts``, said in a
    ``TraceWarning``) is marked in ``InteractTrace.measured``: the correlation studies
    (``real_snapshots``) and ``mocomp correlate`` neither image nor score it; the arm study
    follows it as part of the target's path."""
    from mocomp.mocap.resp_io import read_interact

    return [read_interact(p) for p in paths]


def skipped(ctx, what: str, folder: Path, key: str) -> str:
    msg = (f"{what} skipped: the folder {ctx.rel(folder)} is absent "
           f"(set {key} or MOCOMP_DATA)")
    ctx.log(f"[{ctx.name}] {msg}")
    return msg


# ---- shared pieces ----------------------------------------------------------------------------

def backward_velocity(x: jax.Array, lag: int, rate_hz: float) -> jax.Array:
    """Causal velocity (x[i] - x[i - lag]) * rate / lag along axis 0 (first rows: x[0])."""
    prev = jnp.concatenate([jnp.repeat(x[:1], lag, axis=0), x[:-lag]], axis=0)
    return (x - prev) * (rate_hz / lag)


def method_setup(setup: Setup, dtype):
    """[(name, estimator, params)] of ``setup.methods`` (table size, gating window, clipping)."""
    tr = setup.treatment
    out = []
    for name in setup.methods:
        est = make_estimator(name, tr.table_size)
        params = est.default_params()
        if name == "gating":
            params = params._replace(window=tr.gate_window)
        if hasattr(params, "clip_margin"):
            params = params._replace(clip_margin=math.inf if tr.poly_extrapolate else tr.poly_clip_margin)
        params = jax.tree.map(lambda v: jnp.asarray(v, dtype), params)
        out.append((name, est, params))
    return out


def monitor_params(tr: TreatmentConfig, dtype):
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), default_monitor_params(tr.delta_scale, tr.delta_floor_mm))


def track_kwargs(name: str, tr: TreatmentConfig) -> dict:
    """Motion detection applies to the correlation models; gating and the static plan have none."""
    model_based = name not in ("gating", "none")
    return {"detect": tr.detect and model_based, "update": name != "none",
            "min_snapshots": tr.min_snapshots if model_based else 1}


def timeline(s: RespSensorConfig, tr: TreatmentConfig):
    """(init X-ray indices, treatment X-ray indices, samples per interval, samples in all) on the
    IR clock."""
    rate = s.ir_rate_hz
    init_step = int(round(tr.init_interval_s * rate))
    x_step = int(round(s.xray_interval_s * rate))
    t0 = tr.init_xrays * init_step
    n_x = int(math.floor(tr.treat_s * rate / x_step + 1e-9))
    init_idx = np.arange(tr.init_xrays) * init_step
    x_idx = t0 + np.arange(n_x) * x_step
    return init_idx, x_idx, x_step, t0 + n_x * x_step


@functools.lru_cache(maxsize=None)
def track_jit(est, detect: bool, update: bool, min_snapshots: int):
    return jax.jit(lambda params, mp, init, treat, e, v, y: track(
        est, params, mp, init, treat, e, v, y, detect=detect, min_snapshots=min_snapshots, update=update))


# ---- synthetic patients -----------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _synthetic_fn(setup: Setup):
    s, tr = setup.sensor, setup.treatment
    rate = s.ir_rate_hz
    init_idx, x_idx, L, n_total = timeline(s, tr)
    lag = max(1, int(round(s.vel_window_s * rate)))
    duration = n_total / rate
    dtype = setup.jnp_dtype
    spec = make_spec(dtype, **dataclasses.asdict(setup.patients))
    mparams = monitor_params(tr, dtype)
    methods = method_setup(setup, dtype)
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
            kw = track_kwargs(name, tr)
            o = track(est, params, mparams, init, treat, e, v, y, **kw)
            # Extra outputs for the correlation and patient-motion studies: per-interval RMSE
            # over beam-on samples (X,), deviations at the X-rays (X,), and delta as the paper's
            # rule would calibrate it even when detection is off.
            w = o.beam.astype(dtype)
            per_int = jnp.sqrt(jnp.sum(w * o.err ** 2, axis=1) / jnp.sum(w, axis=1))
            cal = o.delta if (kw["detect"] or name in ("gating", "none")
                              or tr.init_xrays <= est.table_size) else \
                calibrate_delta(est, params, mparams, init)
            out[name] = (beam_on_rmse(o.err, o.beam), jnp.mean(o.beam.astype(dtype)), o.detected,
                         o.delta, per_int, o.dev, cal)
        return out

    def run(keys):
        k_sim, k_x = jax.vmap(lambda k: jax.random.split(k), out_axes=1)(keys)
        t = jnp.arange(n_total, dtype=dtype) / rate
        patients, traces = simulate_batch(k_sim, t, spec, s.ir_sigma_mm, duration)
        res = jax.vmap(one_patient)(traces, k_x)
        events = (patients.shift_t, jnp.linalg.norm(patients.shift_vec, axis=-1), patients.relax_t)
        return res, events

    return jax.jit(run), x_idx / rate


RAW_FIELDS = ("rmse", "beam_on", "detected", "delta", "per_interval_rmse", "deviation", "calibrated_delta")


def synthetic_raw(setup: Setup, ctx, seed: int, n_patients: int, chunk: int, prefix: str = ""):
    """Per-method arrays over all patients (``RAW_FIELDS``: rmse, beam-on fraction, detected
    (P, X), delta, per-interval rmse (P, X), deviation at the X-rays (P, X), calibrated delta),
    the events (shift time, shift size, relaxation time) and the X-ray times.  Each chunk of
    patients is a piece ``<prefix>p<first patient>``."""
    fn, t_x = _synthetic_fn(setup)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_patients)
    acc: dict[str, list] = {n: [] for n in setup.methods}
    ev_acc = []
    for lo in range(0, n_patients, chunk):
        hi = min(n_patients, lo + chunk)

        def compute(lo=lo, hi=hi):
            res, events = fn(keys[lo:hi])
            out = {f"{n}/{i}": a for n in setup.methods for i, a in enumerate(res[n])}
            out.update({f"events/{i}": a for i, a in enumerate(events)})
            return out

        got = ctx.piece(f"{prefix}p{lo:09d}", compute, f"{prefix.replace('_', ' ')}patients {lo}-{hi - 1}")
        for n in setup.methods:
            acc[n].append(tuple(got[f"{n}/{i}"] for i in range(len(RAW_FIELDS))))
        ev_acc.append(tuple(got[f"events/{i}"] for i in range(3)))
    events = tuple(np.concatenate([e[i] for e in ev_acc]) for i in range(3))
    raw = {n: tuple(np.concatenate([a[i] for a in acc[n]]) for i in range(len(RAW_FIELDS)))
           for n in setup.methods}
    return raw, events, t_x


# ---- recorded pairs ---------------------------------------------------------------------------

def snapshot_mask(t: np.ndarray, every_s: float, origin: float | None = None) -> np.ndarray:
    """(N,) True at the first sample at or after origin + j * every_s, j = 0, 1, ... (``origin``
    default t[0]; samples are taken at or after it).

    Sample i is that sample for some j iff floor((t_i - origin) / every_s) exceeds the same count
    at t_(i-1) (to 1e-9 of a period), so the cost is O(N) whatever gaps the time stamps hold."""
    t = np.asarray(t, float)
    if not t.shape[0]:
        return np.zeros(0, bool)
    k = np.floor((t - (t[0] if origin is None else origin)) / every_s + 1e-9)
    return np.concatenate([[True], k[1:] > k[:-1]])


def init_then_treat_mask(t: np.ndarray, every_s: float, init_xrays: int, init_interval_s: float):
    """(snapshot mask (N,), start of treatment in s from t[0]): the initialisation stage of
    Schweikard et al. (2000), "a series of (stereo) X-ray image pairs ... taken while the patient
    is breathing" before treatment, then one X-ray every ``every_s``, on recorded time stamps
    (the real pairs of the studies, ``real_snapshots``, and ``mocomp correlate``): ``init_xrays``
    snapshots ``init_interval_s`` apart from t[0], the treatment from T = ``init_xrays`` x
    ``init_interval_s`` with X-rays at T + j ``every_s``, each at the first sample at or after
    its time (``snapshot_mask``).  ``init_xrays`` = 0: ``snapshot_mask(t, every_s)`` and T = 0."""
    t = np.asarray(t, float)
    start = init_xrays * init_interval_s
    treat = t - t[0] >= start - 1e-9
    mask = snapshot_mask(t, init_interval_s) & ~treat
    mask[treat] = snapshot_mask(t[treat], every_s, origin=t[0] + start)
    return mask, float(start)


def next_recorded(idx: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the first recorded sample at or after each of ``idx``, whether there is one) for the
    ``measured`` mask of a reader (False at a filled-in dropped sample); where there is none the
    last recorded sample is given."""
    rec = np.flatnonzero(measured)
    at = np.searchsorted(rec, idx)
    return rec[np.minimum(at, rec.size - 1)], at < rec.size


def real_snapshots(t: np.ndarray, internal: np.ndarray, external: np.ndarray, s: RespSensorConfig,
                   tr: TreatmentConfig, key: jax.Array, dtype, measured: np.ndarray | None = None):
    """Snapshots and per-interval IR streams of one real, uniformly sampled pair, on the
    timeline of ``init_then_treat_mask`` (the treatment X-rays ``xray_interval_s`` apart rounded
    to whole samples, since the IR streams are cut into equal intervals).

    ``internal`` (N, 3); ``external`` (N, 3), or (N,) for a 1-D signal, embedded as (e, 0, 0).
    X-ray snapshots are samples of the measured internal trajectory (plus ``xray_sigma_mm``).
    Returns (init snapshots, treatment snapshots, IR (X, L, 3), its velocity, target (X, L, 3),
    scored (X, L) bool).  ``measured`` (N,) bool, False at an internal sample a reader filled in
    (a dropped frame, ``mocap.io.fill_dropouts``): an X-ray due there is taken at the next
    recorded sample (an initialisation X-ray at the previous one if the next lies in treatment),
    and ``scored`` is False at the filled samples and at the samples of an interval before its
    X-ray so taken late (the model they use would know the future); None: all recorded."""
    dt = float(np.median(np.diff(t)))
    rate = 1.0 / dt
    L = int(round(s.xray_interval_s * rate))
    if tr.init_interval_s < dt * (1 - 1e-6) or L < 1:
        raise ConfigError(f"X-ray spacing below the trace's sample interval {dt:.3g} s")
    lag = max(1, int(round(s.vel_window_s * rate)))
    n = t.shape[0]
    mask, start = init_then_treat_mask(t, s.xray_interval_s, tr.init_xrays, tr.init_interval_s)
    t0 = int(np.searchsorted(t - t[0], start - 1e-9))   # the first treatment sample
    init_idx = np.flatnonzero(mask[:t0])
    X = (n - t0) // L
    if X < 1 or init_idx.size != tr.init_xrays:
        raise ConfigError(f"trace of {n * dt:.1f} s is too short for the initialisation "
                          f"({start:.1f} s) and one X-ray interval")
    if external.ndim == 1:
        external = np.stack([external, np.zeros_like(external), np.zeros_like(external)], 1)
    ext = jnp.asarray(external, dtype)
    vel = backward_velocity(ext, lag, rate)
    y = jnp.asarray(internal, dtype)
    idx = np.concatenate([init_idx, t0 + np.arange(X) * L])
    measured = np.ones(n, bool) if measured is None else np.asarray(measured, bool)
    scored = measured[t0:t0 + X * L].reshape(X, L).copy()
    if not measured.all():
        rec = np.flatnonzero(measured)
        nxt, _ = next_recorded(idx, measured)
        prv = rec[np.maximum(np.searchsorted(rec, idx, side="right") - 1, 0)]
        init_late = (np.arange(idx.size) < tr.init_xrays) & (nxt >= t0)
        moved = np.where(measured[idx], idx, np.where(init_late, prv, nxt))
        for j in range(X):   # an interval's samples before its (late) X-ray are not scored
            scored[j, :min(moved[tr.init_xrays + j] - idx[tr.init_xrays + j], L)] = False
        idx = moved
    fid = xray_localise(key, y[idx][:, None, :], s.xray_sigma_mm)
    snaps = Snapshot(jnp.asarray(t[idx], dtype), ext[idx], vel[idx], fid)
    init = jax.tree.map(lambda a: a[:tr.init_xrays], snaps)
    treat = jax.tree.map(lambda a: a[tr.init_xrays:], snaps)
    sl = slice(t0, t0 + X * L)
    return (init, treat, ext[sl].reshape(X, L, 3), vel[sl].reshape(X, L, 3), y[sl].reshape(X, L, 3),
            scored)


def run_trace(cfg, setup: Setup, ctx, name: str, t, internal, external, key, piece: str,
              measured=None):
    """One recorded pair, every method of ``setup``: one piece.  Returns (rows, trace arrays:
    t, y and per method its prediction and beam flags).  ``measured``: ``real_snapshots``'s (the
    RMSEs are over the beam-on ``scored`` samples)."""
    dtype = setup.jnp_dtype
    methods = method_setup(setup, dtype)
    mparams = monitor_params(setup.treatment, dtype)

    def compute():
        init, treat, e, v, y, scored = real_snapshots(t, internal, external, setup.sensor, setup.treatment,
                                                      key, dtype, measured)
        y_np = np.asarray(y)
        out, trows = {"y": y_np.reshape(-1, 3)}, []
        for mname, est, params in methods:
            o = track_jit(est, **track_kwargs(mname, setup.treatment))(params, mparams, init, treat, e, v, y)
            beam, pred = np.asarray(o.beam), np.asarray(o.pred)
            out[f"pred/{mname}"] = pred.reshape(-1, 3)
            out[f"beam/{mname}"] = beam.reshape(-1)
            hit = beam & scored   # beam on at a recorded sample
            trows.append({
                "study": cfg.name, "method": mname, "trace": name, "n": int(beam.size),
                "rmse_mm": float(np.asarray(beam_on_rmse(o.err, jnp.asarray(hit)))),
                "rmse_si_mm": float(np.sqrt(np.mean((pred[..., 1] - y_np[..., 1])[hit] ** 2)))
                if hit.any() else float("nan"),
                "beam_on_fraction": float(beam.mean()), "detections": int(np.asarray(o.detected).sum()),
                "delta_mm": float(o.delta), "motion_std_mm": float(np.sqrt(np.sum(np.var(internal, 0)))),
                "seed": cfg.seed, "dtype": cfg.dtype,
            })
        return {**out, **pack_rows(trows)}

    got = ctx.piece(piece, compute, name)
    trace = {"t": np.asarray(t), "y": got["y"]}
    for mname, _, _ in methods:
        trace[f"pred/{mname}"] = got[f"pred/{mname}"]
        trace[f"beam/{mname}"] = got[f"beam/{mname}"]
    return unpack_rows(got), trace
