"""RR-modulated mitral-annulus traces (Yuen et al. 2009, Section 4.2, third study; Fig. 11).

"We modulated the period of the annulus trajectory with clinically obtained cardiac cycle
records": the beat phase is warped through the beat times of an RR series
(``mocap.heart.phase_from_rr``), the cycle template is evaluated at that phase
(``mocap.template.position``), and sensor noise is added (``mocap.sensor.add_noise``).

Two sources of RR series, both vmapped over thousands of keys:

* ``record_batch``: windows of one real record at random beat offsets (only windows inside one
  contiguous run, see ``mocap.rr.window_starts``) and a random phase within the first beat;
* ``synthetic_batch``: a fresh draw of one synthetic subject's RR process per trace
  (``mocap.rr_synth.subject_rr``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .heart import last_beat_rate, phase_from_rr, rate_from_rr
from .rr import RRSeries, window_starts
from .rr_synth import SubjectParams, subject_rr
from .sensor import add_noise
from .template import CycleTemplate, position


class RecordWindows(NamedTuple):
    """A real record prepared for windowing (``prepare_record``)."""

    rr: jax.Array       # (n + n_beats,) intervals, padded so that a slice never runs off the end
    starts: jax.Array   # (k,) int32 valid window starts
    n_beats: int        # static number of intervals per window
    source: str


def prepare_record(series: RRSeries, duration_s: float, dtype=jnp.float32) -> RecordWindows:
    """Valid windows of ``duration_s`` of ``series``; raises ``RRFileError`` naming any shortfall."""
    starts, n_beats = window_starts(series, duration_s)
    pad = np.full(n_beats, series.rr_s[-1])  # only read beyond the covered span
    return RecordWindows(jnp.asarray(np.concatenate([series.rr_s, pad]), dtype),
                         jnp.asarray(starts, jnp.int32), n_beats, series.source)


def _phase_offset(k_trace: jax.Array, dtype) -> jax.Array:
    """The fraction of the first beat already elapsed at t = 0 of the trace drawn from ``k_trace``
    (``rr_trace``; ``rr_trace_rate`` and ``trace_ecg_rate`` take the same)."""
    k_off, _ = jax.random.split(k_trace)
    return jax.random.uniform(k_off, (), dtype)


def rr_trace(key: jax.Array, t: jax.Array, tpl: CycleTemplate, rr_s: jax.Array, sigma_mm):
    """(y, z) of one trace whose beats follow ``rr_s``, starting at a random phase of the first beat."""
    _, k_noise = jax.random.split(key)
    y = position(tpl, phase_from_rr(t, rr_s.astype(t.dtype), _phase_offset(key, t.dtype)))
    return y, add_noise(k_noise, y, sigma_mm)


def rr_trace_rate(key: jax.Array, t: jax.Array, rr_s: jax.Array) -> jax.Array:
    """True instantaneous heart rate (rad/s) at ``t`` of the trace ``rr_trace(key, t, ., rr_s, .)``
    (the same phase offset)."""
    return rate_from_rr(t, rr_s.astype(t.dtype), _phase_offset(key, t.dtype))


def trace_ecg_rate(key: jax.Array, t: jax.Array, rr_s: jax.Array) -> jax.Array:
    """The ideal-ECG rate (``heart.last_beat_rate``, rad/s) at ``t`` of the trace that
    ``record_batch`` / ``synthetic_batch`` draw from ``key`` (their per-trial key, split into
    window / RR and trace keys) with the intervals ``rr_s``; vmappable over (key, rr_s)."""
    _, k_tr = jax.random.split(key)
    return last_beat_rate(t, rr_s.astype(t.dtype), _phase_offset(k_tr, t.dtype))


def record_window(key: jax.Array, rr: jax.Array, starts: jax.Array, n_beats: int) -> jax.Array:
    """The ``n_beats`` intervals from a random valid start of a padded record."""
    i = jax.random.choice(key, starts)
    return jax.lax.dynamic_slice(rr, (i,), (n_beats,))


def record_batch(keys: jax.Array, t: jax.Array, tpl: CycleTemplate, rec: RecordWindows, sigma_mm,
                 with_rate: bool = False):
    """(y, z, rr) for windows of a real record at random offsets; rr: (B, n_beats) intervals used.
    With ``with_rate`` also the true instantaneous rate (rad/s) at ``t``: (y, z, rr, omega)."""
    def one(key):
        k_win, k_tr = jax.random.split(key)
        rr = record_window(k_win, rec.rr, rec.starts, rec.n_beats)
        y, z = rr_trace(k_tr, t, tpl, rr, sigma_mm)
        return (y, z, rr, rr_trace_rate(k_tr, t, rr)) if with_rate else (y, z, rr)

    return jax.vmap(one)(keys)


def synthetic_batch(keys: jax.Array, t: jax.Array, tpl: CycleTemplate, subject: SubjectParams,
                    sigma_mm, duration_s: float, with_rate: bool = False):
    """(y, z, rr) for fresh RR draws of one synthetic subject (``duration_s`` static, >= t[-1]);
    with ``with_rate`` also the true instantaneous rate (rad/s) at ``t``, as ``record_batch``."""
    def one(key):
        k_rr, k_tr = jax.random.split(key)
        rr = subject_rr(k_rr, subject, duration_s)
        y, z = rr_trace(k_tr, t, tpl, rr, sigma_mm)
        return (y, z, rr, rr_trace_rate(k_tr, t, rr)) if with_rate else (y, z, rr)

    return jax.vmap(one)(keys)


def beats_in_span(rr: np.ndarray, duration_s: float) -> list[np.ndarray]:
    """Per trace, the intervals of the beats that start within the first ``duration_s`` s.

    Used for the per-subject heart-rate statistics (Fig. 10B) of the beats a study simulated
    (the small random phase offset of the first beat is ignored).
    """
    rr = np.asarray(rr, float)
    out = []
    for r in rr.reshape(-1, rr.shape[-1]):
        t0 = np.concatenate([[0.0], np.cumsum(r)[:-1]])
        out.append(r[t0 < duration_s])
    return out
