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

