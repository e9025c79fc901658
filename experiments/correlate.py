"""Run one correlation model on a user's paired internal/external recording (``mocomp correlate``).

Schweikard et al. (2000), "Computation of a Deformation Model" and "Practical Improvements":
snapshots (X-ray pairs) are taken every ``xray_every_s`` seconds -- here, samples of the
recorded internal trace play the X-ray role -- and the external trace plays the IR role at its
full rate.  The FIFO of ``fifo`` snapshots is updated at every new snapshot and the model
predicts the internal position at every sample from the external reading alone.  The
prediction at time t uses only snapshots taken at or before t (``models.correlation.track_stream``).

Inputs (``mocap.resp_io``):

* an IntERAct text pair: ``internal`` = ``<name>.txt`` (``t LR SI AP rot1 rot2 rot3``) and
  ``external`` = ``<name>_resp.txt`` (``t displacement_mm``; default: the partner beside it);
* one CSV with a header: ``t``, external columns ``ext_*``, internal columns ``int_*``
  (``external`` must then be None).  1-3 external columns are one point (missing axes zero);
  3k columns (k > 1) are k markers, x/y/z in column order, and their centre of mass is the
  external signal, as in the paper.  Internal columns likewise: 1-3 columns are one target,
  3k columns k fiducials (the error is that of their centre of mass, as in the study).

Defaults: ``model``, ``fifo`` and the imaging protocol (``init_xrays``, ``init_interval_s``,
``xray_every_s``) are the recommendation of the real-pair correlation study and the protocol it
was ranked under (``recommended``: results/resp_correlation.json, else ``FALLBACK_MODEL`` /
``FALLBACK_FIFO`` / ``FALLBACK_PROTOCOL``).

Output: one row per sample from the first snapshot on: ``t``, the external columns, for every
internal column its true value and ``pred_<column>``, ``err_mm`` (3-D distance of the predicted
target from the true one), ``beam`` (1 on / 0 off: off during an initialisation stage; then off until the table holds
``fifo`` snapshots -- a gated model: until its own check passes, a fading one: until its memory
is filled, ``first_beam_snapshots``; with a stage, at most its X-rays, as in the studies -- and
after a detected patient motion until it is rebuilt),
``snapshot`` (1 where an X-ray was taken), ``n_snapshots`` (table fill) and ``measured`` (0 where
a dropped internal sample was filled in, ``mocap.io.fill_dropouts``: no X-ray is taken there --
one due moves to the next recorded sample -- and no error is scored).  The summary's
``rmse_3d_mm`` is over the beam-on recorded samples; the summary is also written beside ``out``
as JSON (``<out>.json``).

Real pairs need not share their time stamps: an IntERAct pair is aligned by time
(``mocap.resp_io.align_pair``: the internal stream is the reference grid, both are cut to their
common span and the external signal is linearly interpolated at the internal times where the
grids differ).  How many samples were trimmed or resampled, and why, is printed on stderr and
given in the summary's ``alignment``; every reader warning is in its ``warnings``.  Streams that
do not overlap, broken time stamps and impossible values (positions beyond ±1000 mm) are refused
with file and line (``TraceFileError``); non-finite predictions raise ``NonFiniteOutput`` and
nothing is written.
"""
from __future__ import annotations

import functools
import json
import math
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mocomp.mocap.io import MAX_MISSING, TraceFileError, TraceWarning
from mocomp.mocap.resp_io import read_interact, read_paired_csv
from mocomp.models.correlation import track_stream
from mocomp.models.resp_comparators import METHODS, make_estimator

from .config import ConfigError, check_value
from .predict_csv import check_finite, check_max_missing
from .resp_common import init_then_treat_mask, next_recorded, snapshot_mask  # noqa: F401 (the timeline; re-exported)
from .outputs import check_out_dir, check_targets, write_all
from .runner import jnp_dtype, precision

FIFO_RANGE = (2, 100)

#: Where the real-pair correlation study writes its recommendation (``mocomp run
#: configs/resp_correlation.toml --out results``: the JSON's ``recommended`` model and fifo).
STUDY_RECOMMENDATION = Path(__file__).resolve().parents[1] / "results" / "resp_correlation.json"
#: The copy of its ``recommended`` entry that installs with the package (an install that is not
#: editable has no results/ folder; ``write_packaged_recommendation`` refreshes it, and
#: tests/experiments/studies/test_resp_correlation.py checks that the two agree).
PACKAGED_RECOMMENDATION = Path(__file__).resolve().parent / "recommended_correlation.json"
#: What the defaults are read from: the study's file where the source tree has it, else the copy.
RECOMMENDATION_JSON = STUDY_RECOMMENDATION if STUDY_RECOMMENDATION.is_file() else PACKAGED_RECOMMENDATION


def write_packaged_recommendation(src: str | Path = STUDY_RECOMMENDATION,
                                  dst: str | Path = PACKAGED_RECOMMENDATION) -> None:
    """Copy ``src``'s ``recommended`` entry to ``dst`` (after the study's committed result set
    changed: ``python -c "from mocomp.experiments.correlate import write_packaged_recommendation as w; w()"``)."""
    rec = json.loads(Path(src).read_text())["recommended"]
    text = json.dumps({"source": "results/resp_correlation.json", "recommended": rec}, indent=1) + "\n"
    Path(dst).write_text(text)

#: The default when that file is absent, unreadable or names no valid (model, fifo): the linear
#: Synchrony-style model over 10 snapshots (the study's recommendation before the lagged models).
FALLBACK_MODEL, FALLBACK_FIFO = "linear", 10


#: The protocol when that file gives none: X-rays every 10 s from the start, no initialisation stage.
FALLBACK_PROTOCOL = {"init_xrays": 0, "init_interval_s": 1.5, "xray_interval_s": 10.0}


def _valid_fifo(fifo) -> bool:
    return isinstance(fifo, int) and not isinstance(fifo, bool) and FIFO_RANGE[0] <= fifo <= FIFO_RANGE[1]


def _recommendation(path: str | Path) -> dict:
    """The ``recommended`` entry of ``path`` ({} when the file is absent or unreadable)."""
    try:
        rec = json.loads(Path(path).read_text())["recommended"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return rec if isinstance(rec, dict) else {}


def recommended(path: str | Path = RECOMMENDATION_JSON) -> tuple[str, int]:
    """(model, fifo) that ``path``'s ``recommended`` names, or (``FALLBACK_MODEL``,
    ``FALLBACK_FIFO``) when the file is absent or unreadable, or its entry is not a registered
    model with a fifo in ``FIFO_RANGE``."""
    rec = _recommendation(path)
    model, fifo = rec.get("model"), rec.get("fifo")
    return (model, fifo) if model in METHODS and _valid_fifo(fifo) else (FALLBACK_MODEL, FALLBACK_FIFO)


def recommended_protocol(path: str | Path = RECOMMENDATION_JSON) -> tuple[int, float, float]:
    """(init_xrays, init_interval_s, xray_interval_s) of the protocol the study ranked its models
    under (``recommended.protocol`` of ``path``: its initialisation stage, then one X-ray every
    ``xray_interval_s``), or ``FALLBACK_PROTOCOL`` when it is absent or out of range."""
    pr = _recommendation(path).get("protocol")
    fb = FALLBACK_PROTOCOL
    try:
        n, gap, every = pr["init_xrays"], float(pr["init_interval_s"]), float(pr["xray_interval_s"])
        check_stage(n, gap)
        ok = 0 < every < math.inf
    except (KeyError, TypeError, ValueError, ConfigError):
        ok = False
    return (n, gap, every) if ok else (fb["init_xrays"], fb["init_interval_s"], fb["xray_interval_s"])


def check_stage(init_xrays, init_interval_s) -> None:
    """The initialisation stage's ranges: ``init_xrays`` an integer in [0, 1000] (0: none),
    ``init_interval_s`` in (0, 600] s; ``ConfigError`` naming the field otherwise."""
    if isinstance(init_xrays, bool) or not isinstance(init_xrays, (int, np.integer)) or not 0 <= init_xrays <= 1000:
        raise ConfigError(f"init_xrays = {init_xrays!r} is out of range; allowed integers [0, 1000] "
                          "(0: no initialisation stage)")
    if not (isinstance(init_interval_s, (int, float)) and not isinstance(init_interval_s, bool)
            and 0 < init_interval_s <= 600):
        raise ConfigError(f"init_interval_s = {init_interval_s!r} is out of range; allowed (0, 600] s")


#: The model the respiratory studies recommend and the protocol it was ranked under (computed
#: from ``RECOMMENDATION_JSON`` on import).
RECOMMENDED_MODEL, RECOMMENDED_FIFO = recommended()
RECOMMENDED_INIT_XRAYS, RECOMMENDED_INIT_INTERVAL_S, RECOMMENDED_XRAY_EVERY_S = recommended_protocol()


def default_fifo(model: str, path: str | Path = RECOMMENDATION_JSON) -> int:
    """The FIFO size for ``model`` when none is given: the recommended one for the recommended
    model, else the best-ranked FIFO of ``model`` in the study's ranking, else ``FALLBACK_FIFO``."""
    rec_model, rec_fifo = recommended(path)
    if model == rec_model:
        return rec_fifo
    try:
        fifos = [r["fifo"] for r in _recommendation(path).get("ranking", []) if r["method"] == model]  # best first
    except (KeyError, TypeError):
        fifos = []
    return next((k for k in fifos if _valid_fifo(k)), FALLBACK_FIFO)


def load_recording(internal: str | Path, external: str | Path | None = None, max_missing: int = MAX_MISSING):
    """(t (N,), ext columns (N, E), ext (N, 3), int (N, M, 3), ext_names, int_names, source,
    alignment dict or None, measured (N,) bool: False where a dropped internal sample was filled
    in)."""
    ip = Path(internal)
    if ip.suffix.lower() == ".csv":
        if external is not None:
            raise ConfigError(f"external = {str(external)!r}: a CSV recording holds both traces "
                              f"(columns ext_* and int_*); give no external file")
        rec = read_paired_csv(ip, max_missing=max_missing)
        ext = _points(rec.external, rec.path, "ext_*").mean(axis=1)
        intl = _points(rec.internal, rec.path, "int_*")
        return (rec.t, rec.external, ext, intl, rec.ext_names, rec.int_names, "csv", None, rec.measured)
    tr = read_interact(ip, external, max_missing)
    ext = np.stack([tr.external, np.zeros_like(tr.external), np.zeros_like(tr.external)], 1)
    return (tr.t, tr.external[:, None], ext, tr.internal[:, None, :], ("ext_disp",),
            ("int_lr", "int_si", "int_ap"), "interact", tr.alignment.as_dict(), tr.measured)


def on_measured(mask: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """The X-ray snapshot mask with each snapshot that falls on a filled-in internal sample (a
    dropped frame: there is no recorded position to image) moved to the next recorded sample;
    one past the last recorded sample is dropped."""
    mask, measured = np.asarray(mask, bool), np.asarray(measured, bool)
    if measured.all():
        return mask
    to, ok = next_recorded(np.flatnonzero(mask), measured)
    out = np.zeros_like(mask)
    out[to[ok]] = True
    return out


def _load_reporting(internal, external, max_missing: int = MAX_MISSING):
    """``load_recording`` with the readers' ``TraceWarning``s printed on stderr and returned."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TraceWarning)
        rec = load_recording(internal, external, max_missing)
    said = []
    for w in caught:
        if issubclass(w.category, TraceWarning):
            said.append(str(w.message))
            print(f"mocomp: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return rec, said


def _points(a: np.ndarray, path: Path, what: str) -> np.ndarray:
    """(N, k, 3) points from (N, C) columns: C <= 3 one point (zero-padded), C = 3k k points."""
    n, c = a.shape
    if c <= 3:
        return np.concatenate([a, np.zeros((n, 3 - c))], 1)[:, None, :]
    if c % 3:
        raise TraceFileError(f"{path}, line 1: {c} {what} columns; use 1-3 (one point) or a "
                             f"multiple of 3 (markers, x/y/z each)")
    return a.reshape(n, c // 3, 3)


def backward_velocity_np(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Causal velocity (x[i] - x[i - lag]) / (t[i] - t[i - lag]), lag ~ window_s (first rows 0)."""
    dt = float(np.median(np.diff(t)))
    lag = max(1, int(round(window_s / dt)))
    v = np.zeros_like(x)
    if x.shape[0] > lag:
        v[lag:] = (x[lag:] - x[:-lag]) / (t[lag:] - t[:-lag])[:, None]
    return v


def check_options(model: str, xray_every_s: float, fifo: int, delta_mm, dtype: str) -> None:
    check_value("model", model, {"choices": METHODS})
    if isinstance(fifo, bool) or not isinstance(fifo, (int, np.integer)):
        raise ConfigError(f"fifo = {fifo!r} must be an integer; allowed [{FIFO_RANGE[0]}, {FIFO_RANGE[1]}]")
    check_value("fifo", int(fifo), {"range": (*FIFO_RANGE, True, True)})
    if not isinstance(xray_every_s, (int, float)) or isinstance(xray_every_s, bool) \
            or not math.isfinite(xray_every_s) or xray_every_s <= 0:
        raise ConfigError(f"xray_every_s = {xray_every_s!r} is out of range; allowed (0, inf) s, "
                          f"at least one sample interval")
    if delta_mm is not None:
        check_value("delta_mm", float(delta_mm), {"range": (0.0, math.inf, False, False)})
    check_value("dtype", dtype, {"choices": ("float32", "float64")})


def correlate_recording(internal: str | Path, external: str | Path | None = None,
                        model: str = RECOMMENDED_MODEL, xray_every_s: float = RECOMMENDED_XRAY_EVERY_S,
                        fifo: int = RECOMMENDED_FIFO,
                        out: str | Path | None = None, delta_mm: float | None = None,
                        vel_window_s: float = 0.4, dtype: str = "float32",
                        init_xrays: int = RECOMMENDED_INIT_XRAYS,
                        init_interval_s: float = RECOMMENDED_INIT_INTERVAL_S,
                        max_missing: int = MAX_MISSING):
    """Run ``model`` over a paired recording; returns (per-sample DataFrame, summary dict).

    ``init_xrays`` > 0: an initialisation stage before treatment (``init_then_treat_mask``:
    that many X-rays ``init_interval_s`` apart, the beam off until it ends), as the studies'
    protocol: the beam comes on when the stage ends if the model waits for no more snapshots than
    the stage took (``first_beam_snapshots``), else with the stage's snapshots (a FIFO larger than
    the stage starts from them, as in the studies).  0: X-rays every ``xray_every_s`` from the
    start, the beam on as soon as the model has the snapshots it waits for.  Defaults: the
    protocol the study's recommendation was ranked under (``recommended_protocol``).  ``delta_mm``: patient-motion threshold (None: no detection).  ``vel_window_s``: backward
    difference of the external signal for the inhale/exhale branch of the dual models.  Writes
    ``out`` (CSV, atomically) only when everything succeeded.  Bad files raise
    ``mocap.io.TraceFileError`` (file and line), bad options ``ConfigError`` (option, range)."""
    check_options(model, xray_every_s, fifo, delta_mm, dtype)
    check_stage(init_xrays, init_interval_s)
    check_max_missing(max_missing)
    if out is not None:  # before anything is read or computed
        check_out_dir(Path(out).parent)
        check_targets([Path(out), summary_path(out)])
    if not (isinstance(vel_window_s, (int, float)) and 0 < vel_window_s <= 10):
        raise ConfigError(f"vel_window_s = {vel_window_s!r} is out of range; allowed (0, 10] s")
    (t, ext_raw, ext, intl, ext_names, int_names, source, alignment, measured), said = \
        _load_reporting(internal, external, max_missing)
    dt = float(np.median(np.diff(t)))
    duration = float(t[-1] - t[0])
    est = make_estimator(model, int(fifo))
    # The recording must hold the snapshots the beam waits for (the whole FIFO, or fewer for a
    # model that starts early), not necessarily the whole FIFO.
    need = first_beam_snapshots(est, int(fifo), float(xray_every_s), int(init_xrays))
    init_s = init_xrays * float(init_interval_s)
    if init_xrays and (init_interval_s < dt * (1 - 1e-6) or init_s >= duration):
        raise ConfigError(f"init_xrays = {init_xrays} at init_interval_s = {init_interval_s:g} is out "
                          f"of range for this recording ({t.size} samples, {dt:g} s apart, {duration:g} s): "
                          f"the interval must be at least {dt:g} s and the stage shorter than the recording "
                          "(init_xrays = 0: no initialisation stage)")
    # the X-rays still needed after the stage must fit into the rest of the recording
    max_every = (duration - init_s) / max(need - init_xrays - 1, 1) if need > init_xrays else math.inf
    if xray_every_s < dt * (1 - 1e-6) or xray_every_s > max_every:
        raise ConfigError(f"xray_every_s = {xray_every_s:g} is out of range for this recording "
                          f"({t.size} samples, {dt:g} s apart, {duration:g} s) and fifo = {fifo} "
                          f"(the beam needs {need} snapshots); allowed [{dt:g}, {max_every:g}] s")
    mask, treat_s = init_then_treat_mask(t, float(xray_every_s), int(init_xrays), float(init_interval_s))
    mask = on_measured(mask, measured)
    vel = backward_velocity_np(t, ext, vel_window_s)
    jdt = jnp_dtype(dtype)
    model_based = model not in ("gating", "none")
    with precision(dtype):
        params = jax.tree.map(lambda v: jnp.asarray(v, jdt), est.default_params())
        delta = math.inf if (delta_mm is None or not model_based) else float(delta_mm)
        o = _stream_jit(est, need, model == "none")(
            params, jnp.asarray(mask), jnp.asarray(t - t[0], jdt), jnp.asarray(ext, jdt),
            jnp.asarray(vel, jdt), jnp.asarray(intl, jdt), jnp.asarray(delta, jdt))
        pred = np.asarray(o.pred, float)
        beam = np.asarray(o.beam) & (t - t[0] >= treat_s - 1e-9)   # no treatment while initialising
        det = np.asarray(o.detected)
        count = np.asarray(o.count)
    check_finite(pred, "predictions", f"{internal}, {model}")
    target = intl.mean(axis=1)
    err = np.linalg.norm(pred.mean(axis=1) - target, axis=-1)
    df = _frame(t, ext_raw, intl, pred, err, beam, mask, count, ext_names, int_names, measured)
    on = beam.astype(bool) & measured  # scored where the target position was recorded
    summary = {
        "internal": str(internal), "external": None if external is None else str(external),
        "format": source, "model": model, "fifo": int(fifo), "xray_every_s": float(xray_every_s),
        "delta_mm": None if delta_mm is None else float(delta_mm), "n_samples": int(t.size),
        "sample_interval_s": dt, "n_snapshots": int(mask.sum()),
        "init_xrays": int(init_xrays), "init_interval_s": float(init_interval_s) if init_xrays else None,
        "treatment_start_s": treat_s,
        "beam_on_fraction": float(beam.astype(bool).mean()),
        "rmse_3d_mm": float(np.sqrt(np.mean(err[on] ** 2))) if on.any() else float("nan"),
        "rmse_3d_all_mm": float(np.sqrt(np.mean(err[(count >= 1) & measured] ** 2))),
        "filled_samples": int((~measured).sum()),
        "max_err_mm": float(err[on].max()) if on.any() else float("nan"),
        "detections": int(det.sum()), "dtype": dtype, "out": None if out is None else str(out),
        "alignment": alignment, "warnings": said,
    }
    if out is not None:
        out = Path(out)
        js = summary_path(out)
        summary["summary_json"] = str(js)
        write_all({out: lambda p: df.to_csv(p, index=False, float_format="%.6g", lineterminator="\n"),
                   js: lambda p: p.write_text(json.dumps(summary, indent=2, allow_nan=True) + "\n")})
    return df, summary


def summary_path(out: str | Path) -> Path:
    """Where the summary JSON of ``out`` goes: ``o.csv`` -> ``o.json``."""
    out = Path(out)
    return out.with_suffix(".json") if out.suffix.lower() not in ("", ".json") \
        else out.with_name(out.name + ".summary.json")


#: A fading model's memory: snapshots older than this many ``fade_s`` weigh below e^-3 (5 %).
MEMORY_FADES = 3.0


def first_beam_snapshots(est, fifo: int, xray_every_s: float | None = None, init_xrays: int = 0) -> int:
    """Snapshots needed before the beam may come on: the full FIFO, except for a model with its
    own beam check (``gated``, e.g. ``lagged_gated``: its leave-one-out RMSE over the snapshots
    taken so far at most ``loo_gate_mm``), which starts with the two snapshots a score needs and
    grows to the FIFO size, and for a model whose snapshot weights fade (``fade_s``, e.g.
    ``lagged_drift``): the snapshots of its memory, 1 + ceil(``MEMORY_FADES`` fade_s /
    ``xray_every_s``) (those it lacks for a full FIFO would weigh below e^-3 each), at most the
    FIFO; with two time scales (``lagged_level``) the longer of its two fading times.  After an
    initialisation stage of ``init_xrays`` X-rays (> 0), at most those: the stage is the check,
    as in the studies, whose FIFOs larger than the stage start from its snapshots."""
    if getattr(est, "gated", False):
        need = 2
    else:
        fade = getattr(est, "fade_s", math.inf)
        if getattr(est, "shape_fade_s", None) is not None:  # lagged_level: the terms' memory too
            fade = max(fade, est.shape_fade_s)
        need = fifo
        if xray_every_s is not None and math.isfinite(fade):
            need = int(min(fifo, 1 + math.ceil(MEMORY_FADES * fade / xray_every_s - 1e-9)))
    return min(need, init_xrays) if init_xrays > 0 else need


@functools.lru_cache(maxsize=None)
def _stream_jit(est, min_snapshots: int, freeze: bool):
    return jax.jit(lambda p, m, tt, e, v, y, delta: track_stream(
        est, p, m, tt, e, v, y, delta, min_snapshots, freeze_when_full=freeze))


def _frame(t, ext_raw, intl, pred, err, beam, mask, count, ext_names, int_names, measured) -> pd.DataFrame:
    n = len(t)
    true_cols = intl.reshape(n, -1)[:, :len(int_names)]
    pred_cols = pred.reshape(n, -1)[:, :len(int_names)]
    out = pd.DataFrame({"t": t})
    for j, name in enumerate(ext_names):
        out[name] = ext_raw[:, j]
    for j, name in enumerate(int_names):
        out[name] = true_cols[:, j]
    for j, name in enumerate(int_names):
        out["pred_" + name] = pred_cols[:, j]
    out["err_mm"] = err
    out["beam"] = beam.astype(np.int8)
    out["snapshot"] = mask.astype(np.int8)
    out["n_snapshots"] = count.astype(np.int32)
    out["measured"] = measured.astype(np.int8)
    return out


def format_summary(s: dict) -> str:
    """The one-line stdout summary of ``mocomp correlate``."""
    init = (f", after {s['init_xrays']} initial X-rays {s['init_interval_s']:g} s apart"
            if s.get("init_xrays") else "")
    return (f"{s['model']} (FIFO {s['fifo']}, X-ray every {s['xray_every_s']:g} s{init}): 3-D RMSE "
            f"{s['rmse_3d_mm']:.3f} mm over beam-on samples ({s['beam_on_fraction']:.1%} of "
            f"{s['n_samples']}), {s['n_snapshots']} snapshots, {s['detections']} motion detections"
            + (f"; wrote {s['out']}" if s.get("out") else ""))
