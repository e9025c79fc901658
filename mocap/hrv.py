"""Heart-rate-variability statistics of an RR/NN series (numpy only).

Standard short-term measures (Task Force of the ESC/NASPE 1996), used here to compare the
synthetic RR generator (``mocap.rr_synth``) with the MIT-BIH records behind Yuen et al. (2009)
Section 4.2 / Fig. 10:

* mean NN (ms), SDNN = sample std of the intervals (ms, ddof = 1), RMSSD = root mean square of
  successive differences (ms), mean / std / min / max heart rate (bpm, 60 / RR beat by beat, the
  quantities of Fig. 10B);
* LF/HF: the tachogram (interval value at each beat time) is linearly interpolated onto a uniform
  4 Hz grid, its mean removed, and its Welch PSD taken (periodic Hamming window of 256 samples = 64 s, 50 %
  overlap, zero-padded to 4096 points, one-sided, density scaling); LF and HF are the integrals
  (rectangle rule) over 0.04-0.15 Hz and 0.15-0.4 Hz.  This is the default of the pyhrv toolbox
  that exported the nsrdb segments, except that pyhrv interpolates with a cubic spline.

Windows: ``window_stats`` cuts every contiguous run of an ``RRSeries`` into consecutive
``window_s`` windows (5 min by default); a trailing part of at least ``min_fraction`` of a window
is kept too, so a 299.6 s nsrdb segment counts as one 5-minute window.
"""
from __future__ import annotations

import numpy as np

LF_BAND = (0.04, 0.15)
HF_BAND = (0.15, 0.40)
STAT_NAMES = ("mean_nn_ms", "sdnn_ms", "rmssd_ms", "lf_hf", "lf_ms2", "hf_ms2", "mean_hr_bpm",
              "std_hr_bpm", "min_hr_bpm", "max_hr_bpm", "n_beats", "duration_s")


def time_domain(rr_s: np.ndarray) -> dict:
    """Mean NN, SDNN, RMSSD (ms) and heart-rate mean/std/min/max (bpm) of one interval series."""
    rr = np.asarray(rr_s, float)
    if rr.size < 3:
        raise ValueError(f"time-domain HRV needs at least 3 intervals, got {rr.size}")
    hr = 60.0 / rr
    return {"mean_nn_ms": 1e3 * rr.mean(), "sdnn_ms": 1e3 * rr.std(ddof=1),
            "rmssd_ms": 1e3 * np.sqrt(np.mean(np.diff(rr) ** 2)), "mean_hr_bpm": hr.mean(),
            "std_hr_bpm": hr.std(ddof=1), "min_hr_bpm": hr.min(), "max_hr_bpm": hr.max(),
            "n_beats": int(rr.size), "duration_s": float(rr.sum())}


def tachogram(rr_s: np.ndarray, fs: float = 4.0) -> np.ndarray:
    """The interval series resampled at ``fs`` Hz: value rr_j at beat time t_j = sum(rr[:j+1])."""
    rr = np.asarray(rr_s, float)
    t = np.cumsum(rr)
    grid = np.arange(t[0], t[-1], 1.0 / fs)
    return np.interp(grid, t, rr)


def welch_psd(x: np.ndarray, fs: float, nperseg: int = 256, nfft: int = 4096,
              overlap: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD (density, units^2/Hz) with a Hamming window and mean detrend per segment.

    Segments of ``nperseg`` samples (shortened to the signal if it is shorter) step by
    ``nperseg * (1 - overlap)``; each is mean-removed, windowed and zero-padded to ``nfft``.
    """
    x = np.asarray(x, float)
    nperseg = min(nperseg, x.size)
    step = max(1, int(nperseg * (1 - overlap)))
    nfft = max(nfft, nperseg)
    win = np.hamming(nperseg + 1)[:-1]  # periodic Hamming (the DFT-even window)
    scale = 1.0 / (fs * np.sum(win ** 2))
    starts = range(0, x.size - nperseg + 1, step)
    psd = np.zeros(nfft // 2 + 1)
    for s in starts:
        seg = x[s:s + nperseg]
        spec = np.fft.rfft((seg - seg.mean()) * win, nfft)
        psd += np.abs(spec) ** 2
    psd *= scale / len(starts)
    psd[1:-1 if nfft % 2 == 0 else None] *= 2.0
    return np.fft.rfftfreq(nfft, 1.0 / fs), psd


def band_power(f: np.ndarray, psd: np.ndarray, band: tuple[float, float]) -> float:
    """Rectangle-rule integral of ``psd`` over lo <= f < hi."""
    df = f[1] - f[0]
    sel = (f >= band[0]) & (f < band[1])
    return float(psd[sel].sum() * df)


def frequency_domain(rr_s: np.ndarray, fs: float = 4.0) -> dict:
    """LF, HF (ms^2) and LF/HF of one interval series (see module docstring)."""
    x = tachogram(rr_s, fs) * 1e3
    f, p = welch_psd(x, fs)
    lf, hf = band_power(f, p, LF_BAND), band_power(f, p, HF_BAND)
    return {"lf_ms2": lf, "hf_ms2": hf, "lf_hf": lf / hf if hf > 0 else float("nan")}


def hrv_stats(rr_s: np.ndarray) -> dict:
    """All statistics of one window (``STAT_NAMES``)."""
    return {**time_domain(rr_s), **frequency_domain(rr_s)}


def split_windows(rr_s: np.ndarray, run_start: np.ndarray | None = None, window_s: float = 300.0,
                  min_fraction: float = 0.95) -> list[np.ndarray]:
    """Consecutive windows of ``window_s`` seconds inside each contiguous run (see module doc)."""
    rr = np.asarray(rr_s, float)
    if run_start is None:
        run_start = np.zeros(rr.size, bool)
        run_start[:1] = True
    out = []
    for run in np.split(rr, np.flatnonzero(run_start)[1:]):
        t_end = np.cumsum(run)
        k0 = 0
        while k0 < run.size:
            t0 = t_end[k0 - 1] if k0 else 0.0
            k1 = int(np.searchsorted(t_end, t0 + window_s + 1e-9, side="right"))
            if t_end[k1 - 1] - t0 >= min_fraction * window_s and k1 - k0 >= 3:
                out.append(run[k0:k1])
            k0 = k1
    return out


def window_stats(rr_s: np.ndarray, run_start: np.ndarray | None = None, window_s: float = 300.0,
                 min_fraction: float = 0.95) -> dict[str, np.ndarray]:
    """``hrv_stats`` of every window, as arrays keyed by ``STAT_NAMES``."""
    rows = [hrv_stats(w) for w in split_windows(rr_s, run_start, window_s, min_fraction)]
    return {k: np.asarray([r[k] for r in rows], float) for k in STAT_NAMES}
