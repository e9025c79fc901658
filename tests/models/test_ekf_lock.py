"""The lost-lock measure on constructed cases (exactly at and just past 2 s), and the re-lock
tolerance the Fig. 11 config uses (30 %): a subharmonic lock (omega / 2) is re-initialised, an
ordinary 20 % tracking error is not; the in-band FFT peak computed with NumPy."""
import numpy as np
import pytest

import jax.numpy as jnp

from mocomp.models.predictors import make_predictor
from mocomp.models.predictors.ekf import EKFState, lost_lock

FS = 28.0


@pytest.mark.parametrize("run,lost", [(56, False), (57, True), (0, False)])
def test_lost_lock_needs_more_than_two_seconds(run, lost):
    """w_hat 15 % off for ``run`` consecutive samples at 28 Hz: lost only for > 2 s (> 56 samples);
    an 8 %-off stretch (inside the 10 % band) never counts."""
    w = np.full(400, 2 * np.pi * 1.2)
    w_hat = w * 1.08
    w_hat[100:100 + run] = w[100:100 + run] * 0.85
    assert bool(lost_lock(jnp.asarray(w_hat), jnp.asarray(w), FS)) is lost


def test_lost_lock_batched_and_split_runs():
    """Two 1.5 s stretches off, separated by one sample back in the band, are not > 2 s."""
    w = np.full((2, 300), 8.0)
    w_hat = w.copy()
    w_hat[0, 10:52] = 4.0
    w_hat[0, 53:95] = 4.0     # 42 + 42 samples, interrupted
    w_hat[1, 10:95] = 4.0     # 85 samples
    assert np.asarray(lost_lock(jnp.asarray(w_hat), jnp.asarray(w), FS)).tolist() == [False, True]


def _np_fft_rate(buf):
    spec = np.abs(np.fft.rfft((buf - buf.mean()) * np.hamming(buf.size), 4096)) ** 2
    f = np.fft.rfftfreq(4096, 1 / FS)
    band = (f >= 0.5) & (f <= 2.5)
    return 2 * np.pi * f[band][np.argmax(spec[band])]


@pytest.mark.parametrize("ratio,redo", [(0.5, True), (1 / 3, True), (0.8, False), (1.2, False), (1.0, False)])
def test_relock_tolerance_30_separates_subharmonics(ratio, redo):
    ekf = make_predictor("ekf", FS, harmonics=8, n_init=280, relock_every=28, relock_window=140,
                         relock_tol_pct=30)
    p = ekf.default_params()
    t = np.arange(140) / FS
    buf = 8 * np.sin(2 * np.pi * 1.3 * t) + 3 * np.sin(4 * np.pi * 1.3 * t + 1.0) + 0.5 * np.sin(6 * np.pi * 1.3 * t)
    w = _np_fft_rate(buf)
    x = np.zeros(18, np.float32)
    x[9] = ratio * w
    s = EKFState(x=jnp.asarray(x), cov=jnp.eye(18), buf=jnp.asarray(buf, jnp.float32),
                 count=jnp.asarray(28, jnp.int32))
    w_dft, off = ekf.rate_check(s.buf, s.x[9])
    assert float(w_dft) == pytest.approx(w, rel=1e-5)
    assert bool(off) is redo
    out = ekf.relock(p, s)
    assert float(out.x[9]) == pytest.approx(w if redo else ratio * w, rel=1e-5)
