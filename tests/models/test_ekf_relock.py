"""EKF re-locking (``relock_every``), the lost-lock test and the true instantaneous heart rate,
against plain NumPy restatements; float32 and float64."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mocomp.mocap.heart import last_beat_rate, phase_from_knots, rate_from_rr
from mocomp.mocap.template import default_template, position
from mocomp.models.predictors import make_predictor
from mocomp.models.predictors.ekf import EKFState, lost_lock
from mocomp.models.predictors.ekf import dispatch

FS = 28.0
DTYPES = [jnp.float32, jnp.float64]


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fn,late", [(rate_from_rr, 0), (last_beat_rate, 1)], ids=["true", "ideal_ecg"])
def test_beat_rates_match_numpy(fn, late, dtype):
    """2 pi / rr_j inside beat j (the true rate) and 2 pi / rr_{j-1} (the ideal ECG's, rr_0 in the
    first beat), against a plain loop over samples."""
    rng = np.random.default_rng(1)
    rr = rng.uniform(0.6, 1.2, 30)
    offset = 0.37
    t = np.arange(0, 20, 1 / FS)
    beat_t = np.concatenate([[0.0], np.cumsum(rr)]) - offset * rr[0]
    ref = np.empty_like(t)
    for k, tk in enumerate(t):  # plain loop: the beat holding tk
        j = 0
        while j + 1 < rr.size and beat_t[j + 1] <= tk:
            j += 1
        ref[k] = 2 * np.pi / rr[max(j - late, 0)]
    got = np.asarray(fn(jnp.asarray(t, dtype), jnp.asarray(rr, dtype), offset))
    np.testing.assert_allclose(got, ref, rtol=1e-5 if dtype == jnp.float32 else 1e-12)


def test_trace_ecg_rate_is_the_true_rate_one_beat_late():
    """For the traces ``record_batch`` draws, ``trace_ecg_rate`` takes over, at every beat, the
    true rate of the beat before (same phase offset), and equals it in the first beat."""
    from mocomp.mocap.rr_traces import RecordWindows, record_batch, trace_ecg_rate
    from mocomp.mocap.template import default_template

    rr_rec = jnp.asarray(np.random.default_rng(3).uniform(0.55, 1.25, 80), jnp.float32)
    rec = RecordWindows(rr_rec, jnp.arange(0, 40, dtype=jnp.int32), 30, "")
    t = jnp.arange(0, 15, 1 / FS, dtype=jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    _, _, rr, w = record_batch(keys, t, default_template(), rec, 1.0, with_rate=True)
    ecg = np.asarray(jax.vmap(trace_ecg_rate, in_axes=(0, None, 0))(keys, t, rr))
    w = np.asarray(w)
    for wi, ei in zip(w, ecg):
        change = np.flatnonzero(np.diff(wi) != 0) + 1   # first samples of beats 1, 2, ...
        assert change.size >= 10
        np.testing.assert_array_equal(ei[:change[0]], wi[:change[0]])
        np.testing.assert_array_equal(ei[change], wi[change - 1])


def test_lost_lock_matches_numpy_runs():
    rng = np.random.default_rng(2)
    w = np.full((50, 200), 2 * np.pi)
    w_hat = w * (1 + rng.choice([0.0, 0.2], size=w.shape, p=[0.3, 0.7]))
    got = np.asarray(lost_lock(jnp.asarray(w_hat), jnp.asarray(w), 10.0, 0.1, 2.0))
    ref = []
    for a, b in zip(w_hat, w):
        run = best = 0
        for x, y in zip(a, b):
            run = run + 1 if abs(x - y) > 0.1 * y else 0
            best = max(best, run)
        ref.append(best > 20)
    assert got.tolist() == ref and 0 < sum(ref) < len(ref)


def _ekf(dtype, **kw):
    ekf = make_predictor("ekf", FS, harmonics=8, n_init=280, **kw)
    p = ekf.default_params()._replace(sigma_r=jnp.asarray(0.3), sigma_omega_sq=jnp.asarray(0.11))
    return ekf, jax.tree.map(lambda v: jnp.asarray(v, dtype), p)


def test_off_keeps_the_paper_state():
    ekf, p = _ekf(jnp.float32)
    s = ekf.init(p, jnp.sin(jnp.arange(300) / 4.0))
    assert s.buf is None and s.count is None and len(jax.tree.leaves(s)) == 2


@pytest.mark.parametrize("dtype", DTYPES)
def test_relock_reinitialises_as_numpy(dtype):
    """A due check with a wrong omega: x equals the Section 4.1.3 start on the buffer, computed with
    NumPy (zero-padded Hamming FFT peak in 0.5-2.5 Hz, least squares of eq. (6), t = 0 last)."""
    ekf, p = _ekf(dtype, relock_every=28, relock_window=140)
    rng = np.random.default_rng(3)
    t = np.arange(140) / FS
    buf = 3 * np.sin(2 * np.pi * 1.1 * t + 0.4) + 1.2 * np.sin(4 * np.pi * 1.1 * t) + 0.1 * rng.standard_normal(140)
    m, n = 8, 18
    x0 = np.zeros(n)
    x0[m + 1] = 2 * np.pi * 1.6  # far off
    s = EKFState(x=jnp.asarray(x0, dtype), cov=jnp.eye(n, dtype=dtype), buf=jnp.asarray(buf, dtype),
                 count=jnp.asarray(28, jnp.int32))
    out = ekf.relock(p, s)
    spec = np.abs(np.fft.rfft((buf - buf.mean()) * np.hamming(140), 4096)) ** 2
    f = np.fft.rfftfreq(4096, 1 / FS)
    band = (f >= 0.5) & (f <= 2.5)
    w = 2 * np.pi * f[band][np.argmax(spec[band])]
    tt = (np.arange(140) - 139) / FS
    i = np.arange(1, m + 1)
    a_mat = np.concatenate([np.ones((140, 1)), np.sin(np.outer(tt, w * i)), np.cos(np.outer(tt, w * i))], 1)
    coef = np.linalg.lstsq(a_mat, buf, rcond=None)[0]
    a, b = coef[1:m + 1], coef[m + 1:]
    tol = 2e-3 if dtype == jnp.float32 else 1e-5  # the ridge 1e-6 N of spectral.fourier_lstsq
    x = np.asarray(out.x, float)
    assert x[m + 1] == pytest.approx(w, rel=1e-5)
    np.testing.assert_allclose(x[0], coef[0], atol=tol)
    np.testing.assert_allclose(x[1:m + 1], np.hypot(a, b), atol=tol)
    big = np.hypot(a, b) > 0.5
    np.testing.assert_allclose(x[m + 2:][big], np.arctan2(b, a)[big], atol=tol)
    assert int(out.count) == 0
    np.testing.assert_allclose(np.diag(np.asarray(out.cov))[m + 1], 0.11, rtol=1e-5)
    # not due: nothing changes but the buffer/count
    s2 = s._replace(count=jnp.asarray(5, jnp.int32))
    out2 = ekf.relock(p, s2)
    np.testing.assert_array_equal(np.asarray(out2.x), np.asarray(s2.x))
    assert int(out2.count) == 5


def _jump_trace(dtype, key=0):
    """60 bpm for 30 s, then 96 bpm (a 60 % rate jump), sigma_R = 1.3 mm, 40 s at 28 Hz."""
    t = jnp.arange(int(40 * FS), dtype=dtype) / FS
    f0, f1 = 1.0, 1.6
    knots_t = jnp.asarray([0.0, 30.0, 31.0], dtype)
    knots_p = jnp.asarray([0.0, 2 * np.pi * f0 * 30, 2 * np.pi * (f0 * 30 + f1)], dtype)
    y = position(jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template()), phase_from_knots(t, knots_t, knots_p))
    z = y + 1.3 * jax.random.normal(jax.random.PRNGKey(key), y.shape, jnp.float32).astype(dtype)
    w = jnp.where(t < 30.0, 2 * np.pi * f0, 2 * np.pi * f1).astype(dtype)
    return z, w


@pytest.mark.parametrize("dtype", DTYPES)
def test_rate_jump_loses_lock_without_and_keeps_it_with_relock(dtype):
    z, w = _jump_trace(dtype)
    start = 280
    off, p = _ekf(dtype)
    p = p._replace(sigma_r=jnp.asarray(1.3, dtype))
    on, _ = _ekf(dtype, relock_every=28, relock_window=140)
    w_off = off.rate_track(p, z, start)
    w_on = on.rate_track(p, z, start)
    assert bool(lost_lock(w_off, w[start:], FS))  # the paper's filter: off for the last 10 s
    assert bool(lost_lock(w_off, w[start:], FS, max_s=8.0))
    # re-locked: off at most W + K samples (6 s) after the jump, within 10 % at the end
    assert not bool(lost_lock(w_on, w[start:], FS, max_s=6.0))
    assert abs(float(w_on[-1]) - float(w[-1])) < 0.1 * float(w[-1])
    assert abs(float(w_off[-1]) - float(w[-1])) > 0.1 * float(w[-1])


def test_kernels_refuse_relock():
    ekf = make_predictor("ekf", FS, relock_every=28)
    with pytest.raises(ValueError, match="relock_every = 28 is not implemented in the fused"):
        dispatch.kernel_module(ekf)
    with pytest.raises(ValueError, match="relock_every = 28 is not implemented in the fused"):
        make_predictor("ekf", FS, relock_every=28, fused=True)  # the run flag: refused when built
    assert make_predictor("ekf", FS, fused=True).kernel_refusal() is None


def test_relock_window_bounds():
    with pytest.raises(ValueError, match="relock_window = 400 exceeds n_init = 280"):
        make_predictor("ekf", FS, relock_every=28, relock_window=400)


def test_relock_is_differentiable():
    ekf, p = _ekf(jnp.float32, relock_every=28, relock_window=140)
    z, _ = _jump_trace(jnp.float32)
    from mocomp.models.predictors import rmse

    g = jax.grad(lambda q: rmse(ekf, p._replace(q_omega=q), z, z, 840, 1))(p.q_omega)
    assert np.isfinite(float(g))


def test_relock_check_is_a_branch_under_vmap_and_matches_each_trace():
    """The rate check runs only when due: under vmap its ``cond`` keeps an unbatched predicate (the
    schedule is shared), and the batched rollout equals each trace's own rollout (to float32 rounding)."""
    from mocomp.models.predictors import rollout

    ekf, p = _ekf(jnp.float32, relock_every=14, relock_window=140)
    p = p._replace(sigma_r=jnp.float32(1.3))
    z = jnp.stack([_jump_trace(jnp.float32, key=k)[0] for k in range(3)])
    run = jax.vmap(lambda zz: rollout(ekf, p, zz, 840, 1))
    jaxpr = jax.make_jaxpr(run)(z)
    conds = [e for e in _eqns(jaxpr.jaxpr) if e.primitive.name == "cond"]
    assert conds and all(not hasattr(e.invars[0].aval, "shape") or e.invars[0].aval.shape == () for e in conds)
    batched = np.asarray(jax.jit(run)(z))
    single = np.stack([np.asarray(jax.jit(lambda zz: rollout(ekf, p, zz, 840, 1))(z[i])) for i in range(3)])
    # float32: batched and single-trace XLA code round differently (1e-5 mm here); a wrong
    # re-initialisation moves predictions by millimetres
    np.testing.assert_allclose(batched, single, atol=1e-3)


def _eqns(jaxpr):
    """Every equation of a jaxpr and of the jaxprs nested in it (scan bodies, cond branches)."""
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    yield from _eqns(inner if hasattr(inner, "eqns") else inner.jaxpr)
