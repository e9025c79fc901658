"""Each beat of an RR-modulated trace is the template compressed or dilated to its own RR interval
(Yuen et al. 2009, Section 4.2: "we modulated the period of the annulus trajectory with clinically
obtained cardiac cycle records"), checked against a NumPy loop that scales time beat by beat."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mocomp.mocap.heart import phase_from_rr
from mocomp.mocap.template import default_template, position


def np_beat_scaled(t, rr, offset, tpl):
    """y(t) = template at phase 2 pi (j + (t - t_j) / rr_j) inside beat j (t_j = beat start):
    one cycle of the template stretched to last rr_j seconds; a plain loop over samples."""
    amp, ph, c = (np.asarray(a, float) for a in (tpl.amp, tpl.phase, tpl.offset))
    i = np.arange(1, amp.size + 1)
    starts = np.concatenate([[0.0], np.cumsum(rr)]) - offset * rr[0]
    out = np.empty_like(t)
    for k, tk in enumerate(t):
        j = 0
        while j + 1 < rr.size and starts[j + 1] <= tk:
            j += 1
        frac = (tk - starts[j]) / rr[j]
        out[k] = c + np.sum(amp * np.sin(i * 2 * np.pi * (j + frac) + ph))
    return out


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-9), (jnp.float32, 2e-2)])
def test_each_beat_is_the_template_scaled_to_its_rr(dtype, tol):
    rng = np.random.default_rng(4)
    rr = rng.uniform(0.5, 1.3, 50)            # 46-120 bpm, every beat different
    t = np.arange(0, 30, 1 / 28.0)
    with jax.enable_x64(dtype == jnp.float64):
        tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
        got = np.asarray(position(tpl, phase_from_rr(jnp.asarray(t, dtype), jnp.asarray(rr, dtype), 0.3)))
    want = np_beat_scaled(t, rr, 0.3, default_template())
    np.testing.assert_allclose(got, want, atol=tol, rtol=0)



@pytest.mark.parametrize("sigma_hr, delta", [(0.0, 0.0), (0.0, 8.0), (4.0, 0.0)])
def test_beat_rate_is_the_slope_of_the_beat_phase(sigma_hr, delta):
    """``traces.beat_rate`` against a central finite difference of ``traces.beat_phase`` for the
    same key (float64; 0.1 ms step), away from beat boundaries and the rate step, where the slope
    is not defined: within 1e-6 relative.  And ``cardiac_rate_batch`` uses the beats of
    ``cardiac_batch`` (the same key split): its rate integrates to the phase advance of the trace."""
    from mocomp.mocap.traces import beat_phase, beat_rate, cardiac_rate_batch, make_condition

    jax.config.update("jax_enable_x64", True)
    try:
        cond = make_condition(60.0, delta_bpm=delta, step_time_s=5.0, sigma_hr_bpm=sigma_hr,
                              dtype=jnp.float64)
        key = jax.random.PRNGKey(3)
        t = jnp.linspace(0.05, 9.95, 991, dtype=jnp.float64)
        def fd(h):
            return np.asarray((beat_phase(key, t + h, cond, 16) - beat_phase(key, t - h, cond, 16)) / (2 * h))

        w = np.asarray(beat_rate(key, t, cond, 16))
        slope, half = fd(1e-4), fd(5e-5)
        fwd = np.asarray((beat_phase(key, t + 1e-4, cond, 16) - beat_phase(key, t, cond, 16)) / 1e-4)
        # no knot within +-h of t: both steps and the one-sided difference agree
        smooth = (np.abs(slope - half) < 1e-9 * slope) & (np.abs(slope - fwd) < 1e-9 * slope)
        assert smooth.mean() > 0.8
        np.testing.assert_allclose(w[smooth], slope[smooth], rtol=1e-6)
        if sigma_hr:
            assert np.std(w) > 0.02 * np.mean(w)  # the rates vary from beat to beat
        # the batch: same beats as cardiac_trace's phase (key split (k_hr, k_noise))
        keys = jax.random.split(key, 2)
        wb = np.asarray(cardiac_rate_batch(keys, t, cond, 10.0, 90.0))
        k_hr = jax.random.split(keys[1])[0]
        np.testing.assert_allclose(wb[1], np.asarray(beat_rate(k_hr, t, cond, 18)), rtol=1e-12)
    finally:
        jax.config.update("jax_enable_x64", False)
