"""Synthetic respiratory motion: internal target (4 gold fiducials) and six external IR markers.

Schweikard et al. (2000), Introduction and Materials and Methods: internal and external motion are
correlated but differ in direction and amplitude ("large external motion may occur together with
very small internal motion, and vice versa"); inhalation and exhalation follow different curves
(hysteresis) and some sectors are traversed faster than others; patients drift and shift
(muscle relaxation, sneezing, voluntary movement); the individual vest markers "are allowed to
change their relative placement", and the external signal is their centre of mass.

Shape (Lujan et al. 1999, ref. 8 of the paper), per axis ``a`` with its own amplitude and phase:

    x_a(t) = x0_a - b_a * A(t) * |cos(theta(t)/2 - phi_a)|^(2n)

where ``theta`` advances by 2*pi per breath (``theta/2 = pi t / tau`` for a fixed period tau),
the period varies breath to breath (2-6 s) and the depth ``A`` too (occasional deep breaths).
The superior-inferior (SI) axis has phase 0; LR and AP lag it by one phase ``d``, which opens the
inhale/exhale loop.  For a loop perpendicular amplitude ``b_p = |(b_LR, b_AP)|`` the largest
separation of the two branches at equal SI level is ``b_p * g_n(d)`` with

    g_n(d) = max_{u in [0, pi/2]} |cos^(2n)(u - d) - cos^(2n)(u + d)|       (g_1(d) = sin 2d),

so ``d`` is chosen by inverting ``g_n`` to give each patient a drawn hysteresis of 1-5 mm.

Coordinates are patient axes (LR, SI, AP) in mm.  Every function is pure JAX: one key gives one
patient, ``jax.vmap`` over keys gives thousands.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .heart import TWO_PI, phase_from_rr
from .sensor import add_noise

N_FIDUCIALS = 4
N_MARKERS = 6  # 3 chest, 3 abdomen (Fig. 2b, Fig. 11)
_U_GRID = 257
_D_GRID = 129
_D_MAX = math.pi / 4


class BreathingSpec(NamedTuple):
    """Distribution of synthetic patients (all scalars, traced: a sweep does not recompile)."""

    period_lo_s: jax.Array        # patient's mean period ~ U(lo, hi); breaths clipped to [2, 6] s
    period_hi_s: jax.Array
    period_cv: jax.Array          # breath-to-breath coefficient of variation of the period
    amp_si_lo_mm: jax.Array       # internal SI amplitude b_SI ~ U(lo, hi)
    amp_si_hi_mm: jax.Array
    amp_perp_lo_mm: jax.Array     # internal perpendicular amplitude |(b_LR, b_AP)| ~ U(lo, hi)
    amp_perp_hi_mm: jax.Array
    amp_cv: jax.Array             # breath-to-breath depth variation (std of A)
    deep_prob: jax.Array          # probability that a breath is a deep breath
    deep_scale: jax.Array         # depth multiplier of a deep breath
    hyst_lo_mm: jax.Array         # target hysteresis ~ U(lo, hi)
    hyst_hi_mm: jax.Array
    drift_max_mm_s: jax.Array     # internal baseline drift speed ~ U(0, max)
    shift_prob: jax.Array         # probability of one sudden patient shift
    shift_lo_mm: jax.Array        # its size ~ U(lo, hi), random direction
    shift_hi_mm: jax.Array
    relax_prob: jax.Array         # probability of one slow muscle relaxation
    relax_mm: jax.Array           # its final size
    relax_tau_s: jax.Array        # its time constant
    event_t_lo_s: jax.Array       # events start ~ U(lo, hi)
    event_t_hi_s: jax.Array
    chest_amp_lo_mm: jax.Array    # external chest marker amplitude ~ U(lo, hi)
    chest_amp_hi_mm: jax.Array
    abdomen_amp_lo_mm: jax.Array  # external abdomen marker amplitude ~ U(lo, hi)
    abdomen_amp_hi_mm: jax.Array
    ext_phase_max: jax.Array      # marker phase ~ U(-max, max) rad (relative to internal SI)
    ext_tilt: jax.Array           # std (rad-ish) of marker direction tilt away from AP
    fiducial_strain: jax.Array    # std of per-fiducial amplitude deviation (organ deformation)


def make_spec(dtype=jnp.float32, **values) -> BreathingSpec:
    """A ``BreathingSpec`` from keyword values over the defaults of ``DEFAULT_SPEC``."""
    unknown = set(values) - set(BreathingSpec._fields)
    if unknown:
        raise KeyError(f"unknown breathing option(s) {sorted(unknown)}; allowed {BreathingSpec._fields}")
    merged = {**DEFAULT_SPEC, **values}
    return BreathingSpec(**{k: jnp.asarray(merged[k], dtype) for k in BreathingSpec._fields})


DEFAULT_SPEC = dict(
    period_lo_s=3.0, period_hi_s=5.0, period_cv=0.15, amp_si_lo_mm=5.0, amp_si_hi_mm=20.0,
    amp_perp_lo_mm=3.0, amp_perp_hi_mm=8.0, amp_cv=0.1, deep_prob=0.05, deep_scale=1.8,
    hyst_lo_mm=1.0, hyst_hi_mm=5.0, drift_max_mm_s=0.05, shift_prob=0.0, shift_lo_mm=3.0,
    shift_hi_mm=8.0, relax_prob=0.0, relax_mm=4.0, relax_tau_s=20.0, event_t_lo_s=60.0,
    event_t_hi_s=120.0, chest_amp_lo_mm=2.0, chest_amp_hi_mm=8.0, abdomen_amp_lo_mm=4.0,
    abdomen_amp_hi_mm=15.0, ext_phase_max=0.3, ext_tilt=0.2, fiducial_strain=0.05,
)


class Patient(NamedTuple):
    """One drawn patient (all arrays; a vmapped draw gives a leading batch axis)."""

    periods: jax.Array        # (B,) breath durations (s)
    depth: jax.Array          # (B + 1,) depth A of each breath (1 = normal)
    phase0: jax.Array         # fraction of the first breath elapsed at t = 0
    n: jax.Array              # Lujan exponent n in {1, 2, 3}
    amp: jax.Array            # (3,) internal (b_LR, b_SI, b_AP) (mm)
    lag: jax.Array            # phase lag d of LR and AP behind SI (rad, signed)
    hysteresis: jax.Array     # target hysteresis b_p g_n(|d|) (mm)
    base: jax.Array           # (3,) internal target at rest (mm)
    fid_offset: jax.Array     # (F, 3) fiducial offsets from the target (mm)
    fid_scale: jax.Array      # (F,) fiducial motion scale (local deformation)
    drift: jax.Array          # (3,) internal drift velocity (mm/s)
    marker_base: jax.Array    # (6, 3) vest marker rest positions (mm)
    marker_dir: jax.Array     # (6, 3) unit directions of marker motion (mostly AP)
    marker_amp: jax.Array     # (6,) marker amplitudes (mm)
    marker_phase: jax.Array   # (6,) marker phases (rad)
    shift_t: jax.Array        # sudden shift time (s; inf when none)
    shift_vec: jax.Array      # (3,) sudden shift (mm; zero when none)
    relax_t: jax.Array        # relaxation start (s; inf when none)
    relax_vec: jax.Array      # (3,) final relaxation offset (mm)
    relax_tau: jax.Array      # relaxation time constant (s)


def lujan(u: jax.Array, n: jax.Array) -> jax.Array:
    """cos^(2n)(u): the normalised Lujan et al. (1999) breathing shape.

    0 at the exhale rest position z0 (where the shape dwells longest for n > 1), 1 at
    end-inhale (z0 - b)."""
    return jnp.abs(jnp.cos(u)) ** (2.0 * n)


def loop_width(d: jax.Array, n: jax.Array) -> jax.Array:
    """g_n(d): largest inhale/exhale separation of a unit-amplitude axis lagging SI by ``d``."""
    u = jnp.linspace(0.0, jnp.pi / 2, _U_GRID, dtype=jnp.result_type(d, float))
    return jnp.max(jnp.abs(lujan(u - d, n) - lujan(u + d, n)))


def lag_for_hysteresis(h_mm: jax.Array, b_perp: jax.Array, n: jax.Array) -> jax.Array:
    """The lag d in [0, pi/4] with b_perp * g_n(d) = h_mm (g_n tabulated, made monotone)."""
    dt = jnp.result_type(h_mm, float)
    d = jnp.linspace(0.0, _D_MAX, _D_GRID, dtype=dt)
    g = jax.lax.cummax(jax.vmap(lambda x: loop_width(x, n))(d))
    return jnp.interp(h_mm / b_perp, g, d)


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def n_breaths_needed(duration_s: float) -> int:
    """Static number of breaths that covers ``duration_s`` at the shortest period, 2 s."""
    return int(duration_s / 2.0) + 3


def draw_patient(key: jax.Array, spec: BreathingSpec, n_breaths: int) -> Patient:
    """Draw one patient from ``spec`` (``n_breaths`` static)."""
    dt = spec.period_lo_s.dtype
    ks = jax.random.split(key, 25)
    u = lambda k, lo, hi, shape=(): lo + (hi - lo) * jax.random.uniform(k, shape, jnp.float32).astype(dt)  # noqa: E731
    mean_period = u(ks[0], spec.period_lo_s, spec.period_hi_s)
    periods = jnp.clip(mean_period * (1.0 + spec.period_cv * jax.random.normal(ks[1], (n_breaths,), jnp.float32).astype(dt)),
                       2.0, 6.0)
    deep = jax.random.uniform(ks[2], (n_breaths + 1,), jnp.float32).astype(dt) < spec.deep_prob
    depth = jnp.maximum(1.0 + spec.amp_cv * jax.random.normal(ks[3], (n_breaths + 1,), jnp.float32).astype(dt), 0.2)
    depth = jnp.where(deep, depth * spec.deep_scale, depth)
    n = jax.random.randint(ks[4], (), 1, 4).astype(dt)
    b_si = u(ks[5], spec.amp_si_lo_mm, spec.amp_si_hi_mm)
    h = u(ks[6], spec.hyst_lo_mm, spec.hyst_hi_mm)
    # The loop can be at most b_perp wide (g_n <= 1): keep b_perp >= h / 0.8.
    b_perp = jnp.maximum(u(ks[7], spec.amp_perp_lo_mm, spec.amp_perp_hi_mm), h / 0.8)
    ang = u(ks[8], 0.0, jnp.pi / 2)
    amp = jnp.stack([b_perp * jnp.cos(ang), b_si, b_perp * jnp.sin(ang)])
    sign = jnp.where(jax.random.bernoulli(ks[9]), 1.0, -1.0).astype(dt)
    lag = sign * lag_for_hysteresis(h, b_perp, n)
    base = jnp.asarray([0.0, 0.0, 0.0], dt) + 5.0 * jax.random.normal(ks[10], (3,), jnp.float32).astype(dt)
    fid_offset = 10.0 * jax.random.normal(ks[11], (N_FIDUCIALS, 3), jnp.float32).astype(dt)
    fid_scale = 1.0 + spec.fiducial_strain * jax.random.normal(ks[12], (N_FIDUCIALS,), jnp.float32).astype(dt)
    drift_dir = _unit(jax.random.normal(ks[13], (3,), jnp.float32).astype(dt) * jnp.asarray([0.5, 1.0, 0.5], dt))
    drift = u(ks[14], 0.0, spec.drift_max_mm_s) * drift_dir
    # Vest: chest row (SI +120 mm) and abdomen row (SI -30 mm), LR -60/0/+60, on the surface AP 100.
    lr = jnp.asarray([-60.0, 0.0, 60.0, -60.0, 0.0, 60.0], dt)
    si = jnp.asarray([120.0, 120.0, 120.0, -30.0, -30.0, -30.0], dt)
    marker_base = jnp.stack([lr, si, jnp.full((N_MARKERS,), 100.0, dt)], axis=1)
    tilt = spec.ext_tilt * jax.random.normal(ks[15], (N_MARKERS, 2), jnp.float32).astype(dt)
    marker_dir = _unit(jnp.concatenate([tilt, jnp.ones((N_MARKERS, 1), dt)], axis=1))
    chest = u(ks[16], spec.chest_amp_lo_mm, spec.chest_amp_hi_mm, (3,))
    abdomen = u(ks[17], spec.abdomen_amp_lo_mm, spec.abdomen_amp_hi_mm, (3,))
    marker_amp = jnp.concatenate([chest, abdomen])
    marker_phase = u(ks[18], -spec.ext_phase_max, spec.ext_phase_max, (N_MARKERS,))
    has_shift = jax.random.uniform(ks[19], (), jnp.float32).astype(dt) < spec.shift_prob
    shift_t = jnp.where(has_shift, u(ks[20], spec.event_t_lo_s, spec.event_t_hi_s), jnp.inf)
    shift_vec = jnp.where(has_shift, u(ks[21], spec.shift_lo_mm, spec.shift_hi_mm)
                          * _unit(jax.random.normal(ks[22], (3,), jnp.float32).astype(dt)), 0.0)
    kr = jax.random.split(ks[23], 3)
    has_relax = jax.random.uniform(kr[0], (), jnp.float32).astype(dt) < spec.relax_prob
    relax_t = jnp.where(has_relax, u(kr[1], spec.event_t_lo_s, spec.event_t_hi_s), jnp.inf)
    # Muscle relaxation: the patient sinks posteriorly and slides a little along SI.
    relax_dir = _unit(jnp.asarray([0.0, 0.0, -1.0], dt) + 0.3 * jax.random.normal(kr[2], (3,), jnp.float32).astype(dt))
    relax_vec = jnp.where(has_relax, spec.relax_mm * relax_dir, 0.0)
    return Patient(periods, depth, jax.random.uniform(ks[24], (), jnp.float32).astype(dt), n, amp, lag, h, base,
                   fid_offset, fid_scale, drift, marker_base, marker_dir, marker_amp, marker_phase,
                   shift_t, shift_vec, relax_t, relax_vec, jnp.broadcast_to(spec.relax_tau_s, ()))


def breathing_phase(p: Patient, t: jax.Array) -> jax.Array:
    """theta(t): 2*pi per breath, breath j lasting ``p.periods[j]``."""
    return phase_from_rr(t, p.periods, p.phase0)


def breath_depth(p: Patient, theta: jax.Array) -> jax.Array:
    """Depth A(theta), linear in phase between successive breaths (continuous motion)."""
    k = theta / TWO_PI
    return jnp.interp(k, jnp.arange(p.depth.shape[0], dtype=theta.dtype), p.depth)


def patient_offset(p: Patient, t: jax.Array) -> jax.Array:
    """(N, 3) rigid patient displacement: sudden shift plus muscle relaxation."""
    step = jnp.where(t[:, None] >= p.shift_t, p.shift_vec, 0.0)
    since = jnp.maximum(t - jnp.where(jnp.isfinite(p.relax_t), p.relax_t, 0.0), 0.0)
    relax = jnp.where(t[:, None] >= p.relax_t, (1.0 - jnp.exp(-since / p.relax_tau))[:, None] * p.relax_vec, 0.0)
    return step + relax


def internal_motion(p: Patient, t: jax.Array) -> jax.Array:
    """(N, F, 3) true fiducial positions: Lujan shape per axis + drift + patient motion."""
    theta = breathing_phase(p, t)
    a = breath_depth(p, theta)
    phases = jnp.stack([p.lag, jnp.zeros_like(p.lag), p.lag])
    shape = lujan(theta[:, None] / 2.0 - phases[None, :], p.n)          # (N, 3)
    resp = -p.amp[None, :] * a[:, None] * shape                          # (N, 3)
    target = p.base + resp + p.drift[None, :] * t[:, None] + patient_offset(p, t)
    return target[:, None, :] + p.fid_offset[None] + (p.fid_scale[None, :, None] - 1.0) * resp[:, None, :]


def marker_motion(p: Patient, t: jax.Array) -> jax.Array:
    """(N, 6, 3) true vest marker positions (each its own amplitude, phase and direction)."""
    theta = breathing_phase(p, t)
    a = breath_depth(p, theta)
    shape = lujan(theta[:, None] / 2.0 - p.marker_phase[None, :], p.n)   # (N, 6)
    # Inhalation lifts the surface anteriorly: +amp at end-inhale (shape 1), 0 at exhale rest.
    disp = (p.marker_amp[None, :] * a[:, None] * shape)[..., None] * p.marker_dir[None]
    return p.marker_base[None] + disp + patient_offset(p, t)[:, None, :]


class RespTrace(NamedTuple):
    t: jax.Array          # (N,) IR sample times (s)
    fiducials: jax.Array  # (N, F, 3) true internal fiducials (mm)
    target: jax.Array     # (N, 3) true target = fiducial centre of mass (mm)
    ext: jax.Array        # (N, 3) measured external signal: centre of mass of the noisy IR markers
    ext_true: jax.Array   # (N, 3) the same without IR noise


def simulate(key: jax.Array, t: jax.Array, spec: BreathingSpec, ir_sigma_mm, n_breaths: int):
    """(patient, trace) for one key at IR sample times ``t`` (IR noise ``ir_sigma_mm`` per axis)."""
    k_pat, k_ir = jax.random.split(key)
    p = draw_patient(k_pat, spec, n_breaths)
    fid = internal_motion(p, t)
    markers = marker_motion(p, t)
    noisy = add_noise(k_ir, markers, ir_sigma_mm)
    return p, RespTrace(t, fid, fid.mean(axis=1), noisy.mean(axis=1), markers.mean(axis=1))


def simulate_batch(keys: jax.Array, t: jax.Array, spec: BreathingSpec, ir_sigma_mm, duration_s: float):
    """vmapped ``simulate`` over ``keys`` (``duration_s`` static: it bounds the breaths drawn)."""
    nb = n_breaths_needed(duration_s + 6.0)
    return jax.vmap(lambda k: simulate(k, t, spec, ir_sigma_mm, nb))(keys)


def xray_localise(key: jax.Array, fiducials: jax.Array, sigma_mm) -> jax.Array:
    """Stereo X-ray fiducial positions: truth plus isotropic localisation noise (mm)."""
    return add_noise(key, fiducials, sigma_mm)


def xray_indices(n_samples: int, rate_hz: float, interval_s: float, start_s: float = 0.0) -> tuple[int, ...]:
    """IR sample indices of X-ray pairs every ``interval_s`` from ``start_s`` (time-stamp sync).

    An X-ray pair acquired at time t is paired with the IR reading of the same time stamp; the
    acquisition is triggered on the IR clock, so X-ray times fall on IR samples.
    """
    step = interval_s * rate_hz
    out, k = [], 0
    while True:
        i = int(round(start_s * rate_hz + k * step))
        if i >= n_samples:
            return tuple(out)
        out.append(i)
        k += 1


def breath_periods_in(p: Patient, duration_s: float) -> jax.Array:
    """Periods of the breaths that start before ``duration_s`` (for statistics; not jittable)."""
    import numpy as np

    start = np.concatenate([[0.0], np.cumsum(np.asarray(p.periods))]) - float(p.phase0) * float(p.periods[0])
    return np.asarray(p.periods)[start[:-1] < duration_s]
