"""Target motion and sensor: template statistics (Yuen et al. Section 2), phase warping, noise."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.mocap.heart import phase_from_rr, phase_step, rr_gaussian
from mocomp.mocap.sensor import add_noise, delay_samples, sample_times
from mocomp.mocap.template import cycle_statistics, default_template, fit_cycle, named_template, position
from mocomp.mocap.traces import cardiac_batch, make_condition


def _trace_at(bpm, rate=2000.0, seconds=8.0, **kw):
    t = sample_times(seconds, rate, jnp.float32)
    cond = make_condition(bpm=bpm, sigma_mm=0.0, **kw)
    y, _ = cardiac_batch(jax.random.split(jax.random.PRNGKey(0), 1), t, default_template(), cond,
                         seconds, bpm + 10)
    return np.asarray(t, float), np.asarray(y[0], float)


def test_template_statistics_match_section_2():
    """From a generated 76 bpm trace sampled at 2 kHz (finite differences of the samples):
    travel 20 +- 1 mm, peak speed 210 +- 10 mm/s, peak acceleration 3.8 +- 0.2 m/s^2 (the
    paper's "approximately" values), >= 75 % of the travel within 100 ms (the recoil)."""
    t, y = _trace_at(76.0)
    dt = t[1] - t[0]
    v = np.gradient(y, dt)
    a = np.gradient(v, dt)
    core = slice(10, -10)
    assert y.max() - y.min() == pytest.approx(20.0, abs=1.0)
    assert np.abs(v[core]).max() == pytest.approx(210.0, abs=10.0)
    assert np.abs(a[core]).max() * 1e-3 == pytest.approx(3.8, abs=0.2)
    w = int(0.1 / dt)
    swing = max(np.ptp(y[i:i + w]) for i in range(0, len(y) - w, 5))
    assert swing / np.ptp(y) >= 0.75


def test_template_spectrum_dominant_harmonics():
    """Spectrum of 6 whole beats at 76 bpm: the three largest components are at 1.27, 2.53 and
    5.07 Hz (1st, 2nd, 4th harmonic; the paper's 1.3, 2.6, 5.2 Hz) in decreasing order, and the
    harmonics above the 4th decrease with frequency."""
    f0 = 76.0 / 60.0
    seconds = 6 / f0
    t, y = _trace_at(76.0, rate=1000.0, seconds=seconds)
    spec = np.abs(np.fft.rfft(y - y.mean())) / len(y) * 2
    freqs = np.fft.rfftfreq(len(y), t[1] - t[0])
    amps = np.array([spec[np.argmin(np.abs(freqs - k * f0))] for k in range(1, 13)])
    order = np.argsort(amps)[::-1]
    assert list(order[:3] + 1) == [1, 2, 4]
    assert np.all(np.diff(amps[3:]) < 0)


def test_cycle_statistics_agrees_with_generated_trace():
    stats = cycle_statistics(default_template(), 76.0)
    t, y = _trace_at(76.0)
    assert stats["travel_mm"] == pytest.approx(np.ptp(y), rel=2e-3)


@pytest.mark.parametrize("name", ["default", "nyquist9"])
def test_committed_template_meets_the_design_targets(name):
    """Section 2 statistics at 76 bpm (experiments/design_template.py), measured by finite
    differences (``cycle_statistics``, not the design's analytic derivatives): 20 mm travel,
    210 mm/s, 3.8 m/s^2 within 1 % (the coefficients are rounded to 4 digits), at least 80 % of
    the travel within 100 ms; the design objective itself below 1e-4."""
    from mocomp.experiments import design_template as dt

    stats = cycle_statistics(named_template(name, jnp.float64), 76.0)
    assert stats["travel_mm"] == pytest.approx(20.0, rel=0.01)
    assert stats["peak_speed_mm_s"] == pytest.approx(210.0, rel=0.01)
    assert stats["peak_accel_m_s2"] == pytest.approx(3.8, rel=0.01)
    assert stats["recoil_fraction_in_window"] >= 0.8 * 0.99
    assert dt.objective(dt.committed_parameters(name)) < 1e-4
    assert len(stats["harmonic_amp_mm"]) == {"default": 12, "nyquist9": 9}[name]


def test_fixed_rate_phase_advances_2pi_per_beat():
    t = jnp.linspace(0.0, 10.0, 1001)
    ph = phase_step(t, 72.0, 0.0, 5.0, phase0=0.3)
    np.testing.assert_allclose(np.asarray(ph), 0.3 + 2 * np.pi * 1.2 * np.asarray(t), rtol=1e-5)


def test_step_change_compresses_the_cycle():
    """After the step the phase advances at (60 + dHR)/60 beats per second; it is continuous."""
    t = jnp.linspace(0.0, 40.0, 40001)
    ph = np.asarray(phase_step(t, 60.0, 10.0, 30.0))
    tt = np.asarray(t)
    slope_before = np.polyfit(tt[tt < 29], ph[tt < 29], 1)[0]
    slope_after = np.polyfit(tt[tt > 31], ph[tt > 31], 1)[0]
    assert slope_before == pytest.approx(2 * np.pi * 1.0, rel=1e-5)
    assert slope_after == pytest.approx(2 * np.pi * 70 / 60, rel=1e-5)
    assert np.max(np.abs(np.diff(ph))) < 2 * np.pi * 70 / 60 * 1e-3 * 1.01


def test_rr_series_phase_hits_2pi_k_at_beats():
    rr = jnp.array([0.8, 1.0, 0.9, 1.1, 0.7])
    beats = np.concatenate([[0.0], np.cumsum(np.asarray(rr))])
    ph = np.asarray(phase_from_rr(jnp.asarray(beats[:-1] + 1e-9), rr))
    np.testing.assert_allclose(ph, 2 * np.pi * np.arange(5), atol=1e-4)
    mid = np.asarray(phase_from_rr(jnp.asarray(beats[:-1] + np.asarray(rr) / 2), rr))
    np.testing.assert_allclose(mid, 2 * np.pi * (np.arange(5) + 0.5), atol=1e-4)


def test_gaussian_rr_statistics():
    """Beat rates drawn N(70, 3^2): sample mean and std within 3 standard errors (n = 20000)."""
    rr = np.asarray(rr_gaussian(jax.random.PRNGKey(0), 20000, 70.0, 3.0))
    hr = 60.0 / rr
    assert hr.mean() == pytest.approx(70.0, abs=3 * 3.0 / np.sqrt(hr.size))
    assert hr.std() == pytest.approx(3.0, rel=0.03)


def test_variable_rate_trace_has_the_drawn_beat_lengths():
    """With sigma_HR > 0 the trace is periodic beat by beat: the cycle template repeats."""
    t = sample_times(20.0, 500.0)
    cond = make_condition(bpm=60.0, sigma_hr_bpm=4.0, sigma_mm=0.0)
    y, z = cardiac_batch(jax.random.split(jax.random.PRNGKey(2), 3), t, default_template(), cond, 20.0, 90.0)
    assert np.array_equal(np.asarray(y), np.asarray(z))
    assert not np.allclose(np.asarray(y[0]), np.asarray(y[1]))
    assert np.ptp(np.asarray(y)) == pytest.approx(20.0 * 1.0, abs=1.5)


def test_sensor_noise_and_delay():
    y = jnp.zeros((200, 1000))
    z = np.asarray(add_noise(jax.random.PRNGKey(0), y, 1.3))
    assert z.std() == pytest.approx(1.3, rel=0.01)
    assert abs(z.mean()) < 3 * 1.3 / np.sqrt(z.size)
    assert delay_samples(82.0, 28.0) == 3  # 82 ms = 2.3 frames at 28 Hz
    assert delay_samples(0.0, 28.0) == 0
    assert sample_times(40.0, 28.0).shape == (1120,)


def test_same_key_same_trace_and_vmap():
    t = sample_times(10.0, 28.0)
    cond = make_condition(sigma_mm=1.3, sigma_hr_bpm=2.0)
    keys = jax.random.split(jax.random.PRNGKey(5), 1000)
    a = cardiac_batch(keys, t, default_template(), cond, 10.0, 80.0)
    b = cardiac_batch(keys, t, default_template(), cond, 10.0, 80.0)
    assert a[1].shape == (1000, 280)
    assert np.array_equal(np.asarray(a[1]), np.asarray(b[1]))
    one = cardiac_batch(keys[7:8], t, default_template(), cond, 10.0, 80.0)
    np.testing.assert_allclose(np.asarray(one[1][0]), np.asarray(a[1][7]), atol=1e-5)


def test_fit_cycle_recovers_template():
    tpl = default_template()
    ph = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    y = np.asarray(position(tpl, jnp.asarray(ph)))
    fitted = fit_cycle(ph / (2 * np.pi) * 0.8, y, n_harmonics=12)
    np.testing.assert_allclose(np.asarray(fitted.amp), np.asarray(tpl.amp), atol=1e-4)
    with pytest.raises(ValueError, match="cannot fit"):
        fit_cycle(ph[:10], y[:10], n_harmonics=12)
