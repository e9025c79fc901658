"""One-dimensional mitral-annulus cycle template: a Fourier series in beat phase.

The trajectory recorded by Yuen et al. (2009, Fig. 2) is not public.  The default template is a
12-harmonic series y(phi) = c + sum_i r_i sin(i phi + phi_i) designed to have the statistics the
paper reports in Section 2 (at 76 bpm): about 20 mm total travel, peak speed about 210 mm/s, peak
acceleration about 3.8 m/s^2, major components at the 1st, 2nd and 4th harmonic (1.3, 2.6 and
5.2 Hz) with amplitudes decreasing with frequency, and a rapid recoil in ventricular relaxation
that covers most of the travel in about 100 ms.  ``cycle_statistics`` measures these numbers;
``experiments/design_template.py`` documents how the coefficients were found (a least-squares fit
of the amplitudes and phases to those targets).  ``nyquist9`` is the same design with 9 harmonics,
all that a 24 Hz recording at 76 bpm can hold (Section 2); it is an option (``motion.template``),
not the default: on it the Fig. 9A errors of the AR and fading AR filters for sigma_R >= 0.9 mm
are 2-5 % higher (results/fig9a_noise_nyquist9.csv beside results/fig9a_noise.csv), beyond the
2 % that a change of the default may cost any Fig. 9 number.

A user may give a CSV of one recorded cycle instead: ``fit_cycle`` turns it into a template of
the same form, which heart-rate control then compresses and dilates like the default.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class CycleTemplate(NamedTuple):
    offset: jax.Array  # c (mm)
    amp: jax.Array     # (M,) r_i (mm)
    phase: jax.Array   # (M,) phi_i (rad)


# Designed by experiments/design_template.py (see module docstring).
_DEFAULT_AMP = (8.4276, 3.3711, 1.3489, 1.6205, 0.6545, 0.3012, 0.2508, 0.209, 0.1728, 0.1012,
                0.0736, 0.0613)
_DEFAULT_PHASE = (-1.6451, -2.9472, 0.3053, -0.2788, -0.7813, 2.9359, -1.6883, -2.8981, -0.8497,
                  2.9895, 0.339, 0.2826)


# The same design with 9 harmonics (``python -m mocomp.experiments.design_template --harmonics 9``):
# what the paper's recording can hold -- 24 Hz at 76 bpm puts the Nyquist frequency between the
# 9th and 10th harmonic -- with the same targets and constraints.
_NYQUIST9_AMP = (7.8981, 3.2029, 1.2812, 1.5699, 1.066, 0.6288, 0.3753, 0.3128, 0.1332)
_NYQUIST9_PHASE = (2.7533, -1.1393, 1.1105, -2.7014, 1.295, 0.142, 0.6233, 1.8551, 3.1158)

#: Built-in templates by name: (amplitudes, phases).  ``default`` is used unless a config names
#: another (``motion.template``).
TEMPLATES = {"default": (_DEFAULT_AMP, _DEFAULT_PHASE), "nyquist9": (_NYQUIST9_AMP, _NYQUIST9_PHASE)}


def named_template(name: str = "default", dtype=jnp.float32) -> CycleTemplate:
    """A built-in template of ``TEMPLATES``."""
    if name not in TEMPLATES:
        raise ValueError(f"template {name!r} is not built in; choose one of {sorted(TEMPLATES)}")
    amp, phase = TEMPLATES[name]
    return CycleTemplate(offset=jnp.zeros((), dtype), amp=jnp.asarray(amp, dtype),
                         phase=jnp.asarray(phase, dtype))


def default_template(dtype=jnp.float32) -> CycleTemplate:
    return named_template("default", dtype)


def position(tpl: CycleTemplate, phase: jax.Array) -> jax.Array:
    """y(phi) = c + sum_i r_i sin(i phi + phi_i); broadcasts over ``phase``."""
    i = jnp.arange(1, tpl.amp.shape[0] + 1, dtype=tpl.amp.dtype)
    arg = phase[..., None] * i + tpl.phase
    return tpl.offset + jnp.sum(tpl.amp * jnp.sin(arg), axis=-1)


def fit_cycle(t: np.ndarray, y: np.ndarray, n_harmonics: int = 12) -> CycleTemplate:
    """Least-squares Fourier template from one recorded cycle (times ``t`` in s, positions mm).

    The cycle is taken to span [t[0], t[-1] + dt) with dt the mean sample spacing, so the phase
    of sample j is 2 pi (t_j - t_0) / (period).  Needs more than 2 * n_harmonics + 1 samples.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if t.size < 2 * n_harmonics + 2:
        raise ValueError(f"a cycle of {t.size} samples cannot fit {n_harmonics} harmonics; "
                         f"need at least {2 * n_harmonics + 2} samples")
    dt = np.mean(np.diff(t))
    period = t[-1] - t[0] + dt
    ph = 2 * np.pi * (t - t[0]) / period
    i = np.arange(1, n_harmonics + 1)
    a_mat = np.concatenate([np.ones((t.size, 1)), np.sin(np.outer(ph, i)), np.cos(np.outer(ph, i))], 1)
    coef, *_ = np.linalg.lstsq(a_mat, y, rcond=None)
    a, b = coef[1:n_harmonics + 1], coef[n_harmonics + 1:]
    return CycleTemplate(offset=jnp.asarray(coef[0], jnp.float32),
                         amp=jnp.asarray(np.hypot(a, b), jnp.float32),
                         phase=jnp.asarray(np.arctan2(b, a), jnp.float32))


def cycle_statistics(tpl: CycleTemplate, bpm: float, n: int = 4000, window_s: float = 0.1) -> dict:
    """Travel, peak speed/acceleration, harmonic amplitudes and recoil of one cycle at ``bpm``.

    Velocities and accelerations are central finite differences of the sampled position (so this
    does not reuse the series' analytic derivatives).  ``recoil_fraction_in_window`` is the largest
    share of the total travel covered within any ``window_s`` window.
    """
    period = 60.0 / bpm
    dt = period / n
    ph = 2 * np.pi * np.arange(n) / n
    amp, phs = np.asarray(tpl.amp, float), np.asarray(tpl.phase, float)
    i = np.arange(1, amp.size + 1)
    y = float(tpl.offset) + np.sin(np.outer(ph, i) + phs) @ amp
    v = (np.roll(y, -1) - np.roll(y, 1)) / (2 * dt)
    acc = (np.roll(y, -1) - 2 * y + np.roll(y, 1)) / dt ** 2
    travel = y.max() - y.min()
    w = max(1, int(round(window_s / dt)))
    yy = np.concatenate([y, y[:w]])
    win = np.lib.stride_tricks.sliding_window_view(yy, w + 1)[:n]
    recoil_fraction = float((win.max(1) - win.min(1)).max() / travel)
    spec = np.abs(np.fft.rfft(y)) * 2 / n
    return {
        "bpm": bpm,
        "travel_mm": float(travel),
        "peak_speed_mm_s": float(np.abs(v).max()),
        "peak_accel_m_s2": float(np.abs(acc).max() * 1e-3),
        "harmonic_amp_mm": spec[1:tpl.amp.shape[0] + 1].tolist(),
        "recoil_fraction_in_window": recoil_fraction,
        "window_s": window_s,
    }
