"""The CPU EKF kernel (``models.predictors.ekf.cpu``, C++ through the XLA FFI) equals the XLA EKF.

References: the vmapped XLA ``FourierEKF`` (``backend="xla"``; itself tested against the NumPy loop
of the paper's equations in test_predictors.py) for the RMSE sweep, the prediction table and the
initial state; plain NumPy (``numpy.linalg.solve``, ``numpy.fft.rfft``) for the least squares of
eq. (6) and the rate search.  Tolerances: 1e-9 mm in float64 (the kernel's sin/cos is a
polynomial and it sums P H^T in another order), 5e-5 mm (RMSE) and 5e-4 mm (table: single
predictions, where float32 rounding itself moves the filter by up to ~1e-3 mm) in float32.
Without a working C++ compiler the whole module is skipped.
"""
from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.mocap.sensor import sample_times
from mocomp.mocap.template import default_template
from mocomp.mocap.traces import cardiac_batch, make_condition
from mocomp.models.predictors import batch_prediction_table, batch_rmse_checked, make_predictor
from mocomp.models.predictors.ekf import cpu as ekf_cpu
from mocomp.models.predictors.spectral import dominant_frequency

if jax.default_backend() != "cpu":
    pytest.skip("the CPU EKF kernel runs on the CPU backend only", allow_module_level=True)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    if not ekf_cpu.available():
        pytest.skip("no C++ compiler: the CPU EKF kernel is unavailable", allow_module_level=True)

RATE = 28.0
N_INIT = 280  # FourierEKF's default initialisation window (and the sweeps' n_init)


@functools.lru_cache(maxsize=None)
def _pool():
    """(y, z) float64 NumPy (48, 600): simulated traces at 28 Hz, 75 bpm with beat-to-beat
    variability (3 bpm), 0.9 mm noise; generated once (the generator takes seconds per call)."""
    steps = 600
    with jax.enable_x64(True):
        dtype = jnp.float64
        t = sample_times(steps / RATE, RATE, dtype)
        tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
        cond = make_condition(bpm=75.0, sigma_hr_bpm=3.0, sigma_mm=0.9, dtype=dtype)
        gen = jax.jit(lambda keys: cardiac_batch(keys, t, tpl, cond, steps / RATE, 100.0))
        y, z = gen(jax.random.split(jax.random.PRNGKey(3), 48))
        return np.asarray(y), np.asarray(z)


def _batch(dtype, n=24, steps=450, first=0):
    """(y, z) as ``dtype`` arrays (n, steps): traces ``first .. first + n - 1`` of the pool."""
    y, z = _pool()
    assert first + n <= y.shape[0] and steps <= y.shape[1]
    return (jnp.asarray(y[first:first + n, :steps], dtype), jnp.asarray(z[first:first + n, :steps], dtype))


def _params(ekf, dtype):
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), ekf.default_params())


def _xla_rmse(ekf, params, z, y, n_init, horizon):
    out = batch_rmse_checked(ekf, params, z, y, n_init, horizon)
    return np.asarray(out[0]), np.asarray(out[1])


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 5e-5)])
@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("n_init", ["min", 300])
def test_rmse_kernel_equals_xla_ekf(dtype, tol, horizon, n_init):
    """Kernel per-trace RMSE equals base.batch_rmse_checked of the XLA EKF: 1e-9 mm (f64), 5e-5 mm (f32); flags equal."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE)
        assert ekf.n_init == N_INIT and ekf.harmonics == 8
        params = _params(ekf, dt)
        y, z = _batch(dt)
        # "min": initialise on exactly ekf.n_init samples (no silent steps); 300: n_pre > 0
        n_init = ekf.n_init + horizon - 1 if n_init == "min" else n_init
        ref_r, ref_ok = _xla_rmse(ekf, params, z, y, n_init, horizon)
        r, ok = ekf_cpu.rmse_checked_batch(ekf, params, z, y, n_init, horizon)
        assert r.dtype == dt and r.shape == ok.shape == (z.shape[0],)
        np.testing.assert_array_equal(np.asarray(ok), ref_ok)
        assert ref_ok.all()
        np.testing.assert_allclose(np.asarray(r), ref_r, rtol=0, atol=tol)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_rmse_kernel_flags_nan_measurement(dtype):
    """A NaN measurement after n_init makes that trace unsound in the kernel (as in XLA); the others stay sound (exact flags)."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE)
        params = _params(ekf, dt)
        y, z = _batch(dt, n=12)
        bad = 7
        z = z.at[bad, N_INIT + 60].set(jnp.nan)
        r, ok = ekf_cpu.rmse_checked_batch(ekf, params, z, y, N_INIT, 1)
        expect = np.ones(z.shape[0], bool)
        expect[bad] = False
        np.testing.assert_array_equal(np.asarray(ok), expect)
        assert np.isnan(np.asarray(r)[bad]) and np.isfinite(np.delete(np.asarray(r), bad)).all()
        _, ref_ok = _xla_rmse(ekf, params, z, y, N_INIT, 1)
        np.testing.assert_array_equal(np.asarray(ok), ref_ok)


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-9), ("float32", 5e-4)])
@pytest.mark.parametrize("n0", [N_INIT, 300])
def test_table_kernel_equals_xla(dtype, tol, n0):
    """Kernel prediction table equals base.batch_prediction_table of the XLA EKF, k_max 4: 1e-9 mm (f64); f32 5e-4 mm and per trace within 1.5x XLA's own f32 error + 1e-5 mm."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE)
        params = _params(ekf, dt)
        _, z = _batch(dt, n=20, steps=420)
        k_max = 4
        ref = np.asarray(batch_prediction_table(ekf, params, z, n0, k_max))
        got = np.asarray(ekf_cpu.prediction_table_batch(ekf, params, z, n0, k_max))
        assert got.shape == ref.shape == (20, 420 - n0 + 1, k_max) and got.dtype == dt
        np.testing.assert_allclose(got, ref, rtol=0, atol=tol)
    if dtype == "float32":
        # Float32 rounding alone moves the filter by up to ~1.3e-3 mm from float64 on some traces
        # of the pool (trace 9; XLA and kernel alike), so the direct bound cannot be 1e-4 mm; the
        # kernel must be no less accurate than XLA against the float64 table of the same inputs
        # (the float64 kernel: equal to XLA's to 1e-9 mm above).
        with jax.enable_x64(True):
            f64 = jnp.float64
            exact = np.asarray(ekf_cpu.prediction_table_batch(ekf, _params(ekf, f64), jnp.asarray(np.asarray(z), f64),
                                                              n0, k_max))
        err_kernel = np.abs(got - exact).max(axis=(1, 2))
        err_xla = np.abs(ref - exact).max(axis=(1, 2))
        assert np.all(err_kernel <= 1.5 * err_xla + 1e-5), (err_kernel, err_xla)


def test_init_batch_equals_init_from_samples():
    """ekf_cpu.init_batch equals vmapped FourierEKF.init_from_samples, x and cov, to 1e-9 (float64)."""
    with jax.enable_x64(True):
        dt = jnp.float64
        ekf = make_predictor("ekf", RATE)
        params = _params(ekf, dt)
        _, z = _batch(dt, n=30, steps=N_INIT, first=18)
        ref = jax.vmap(lambda zz: ekf.init_from_samples(params, zz))(z)
        got = ekf_cpu.init_batch(ekf, params, z)
        assert got.x.shape == ref.x.shape == (30, ekf.dim) and got.cov.shape == ref.cov.shape
        m = ekf.harmonics
        # the rate comes from the same spectral.dominant_frequency: exactly equal
        np.testing.assert_array_equal(np.asarray(got.x[:, m + 1]), np.asarray(ref.x[:, m + 1]))
        np.testing.assert_allclose(np.asarray(got.x), np.asarray(ref.x), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(got.cov), np.asarray(ref.cov), rtol=0, atol=1e-9)


def _numpy_lstsq(z, omega, m, dt):
    """Ridge least squares of eq. (6) in NumPy: spectral.fourier_design, written out."""
    n = z.shape[0]
    t = (np.arange(n, dtype=np.float64) - (n - 1)) * dt
    arg = np.outer(t, omega * np.arange(1, m + 1, dtype=np.float64))
    a_mat = np.concatenate([np.ones((n, 1)), np.sin(arg), np.cos(arg)], axis=1)
    gram = a_mat.T @ a_mat + 1e-6 * n * np.eye(2 * m + 1)
    return np.linalg.solve(gram, a_mat.T @ z)


def test_lstsq_kernel_equals_numpy():
    """The kernel's least squares of eq. (6) equals NumPy's ridge normal equations, 1e-8 relative to the largest coefficient (float64)."""
    m, n, dt = 8, N_INIT, 1.0 / RATE
    rng = np.random.default_rng(5)
    # the band's edges, a harmonic at Nyquist (8 x 1.75 Hz = 14 Hz) and random rates
    freqs = np.concatenate([[0.5, 2.5, 1.75, 1.25], rng.uniform(0.5, 2.5, 7)])
    omega = 2.0 * np.pi * freqs
    t = np.arange(n) / RATE
    z = np.stack([
        rng.normal(0.0, 3.0) + sum(rng.normal(0.0, 4.0 / i) * np.sin(i * w * t + rng.uniform(0, 2 * np.pi))
                                   for i in range(1, 6)) + rng.normal(0.0, 1.0, n)
        for w in 2.0 * np.pi * rng.uniform(0.6, 2.4, freqs.size)])
    ref = np.stack([_numpy_lstsq(zz, w, m, dt) for zz, w in zip(z, omega)])
    with jax.enable_x64(True):
        got = ekf_cpu._call("lstsq", jnp.float64, jax.ShapeDtypeStruct((z.shape[0], 2 * m + 1), jnp.float64),
                            jnp.asarray(z), jnp.asarray(omega), m=np.int64(m), dt=np.float64(dt))
        got = np.asarray(got)
    assert got.shape == ref.shape and got.dtype == np.float64
    err = np.abs(got - ref).max(axis=1) / np.abs(ref).max(axis=1)
    assert err.max() <= 1e-8, err


def test_dominant_frequency_equals_numpy_fft():
    """spectral.dominant_frequency equals the NumPy rfft peak (Hamming, 4096 points, 0.5-2.5 Hz): same bin, exactly (float64)."""
    n, nfft = N_INIT, 4096
    rng = np.random.default_rng(7)
    t = np.arange(n) / RATE
    zs = []
    for _ in range(50):
        f0 = rng.uniform(0.55, 2.45)
        z = rng.normal(0.0, 5.0) + rng.normal(0.0, rng.uniform(0.2, 2.0), n)
        for i in range(1, rng.integers(1, 6) + 1):
            z = z + rng.uniform(0.5, 8.0) / i * np.sin(2 * np.pi * i * f0 * t + rng.uniform(0, 2 * np.pi))
        zs.append(z)
    zs = np.stack(zs)
    freqs = np.fft.rfftfreq(nfft, 1.0 / RATE)
    band = (freqs >= 0.5) & (freqs <= 2.5)
    power = np.abs(np.fft.rfft((zs - zs.mean(axis=1, keepdims=True)) * np.hamming(n), n=nfft, axis=1)) ** 2
    ref = 2.0 * np.pi * freqs[band][np.argmax(power[:, band], axis=1)]
    with jax.enable_x64(True):
        got = np.asarray(jax.vmap(lambda zz: dominant_frequency(zz, RATE, nfft=nfft))(jnp.asarray(zs)))
        one = float(dominant_frequency(jnp.asarray(zs[0]), RATE, nfft=nfft))
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, ref)
    assert one == ref[0]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_kernel_batch_independence(dtype, monkeypatch):
    """A trace's kernel RMSE is bit-identical in a batch of 5 or of 37 (positions 0, 9, 30) and on 1 thread or all."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE)
        params = _params(ekf, dt)
        y5, z5 = _batch(dt, n=5, steps=400, first=0)
        yo, zo = _batch(dt, n=37, steps=400, first=5)
        starts = (0, 9, 30)
        zb, yb = zo, yo
        for s in starts:
            zb, yb = zb.at[s:s + 5].set(z5), yb.at[s:s + 5].set(y5)
        r5, ok5 = (np.asarray(a) for a in ekf_cpu.rmse_checked_batch(ekf, params, z5, y5, 300, 2))
        rb, okb = (np.asarray(a) for a in ekf_cpu.rmse_checked_batch(ekf, params, zb, yb, 300, 2))
        assert ok5.all() and okb.all()
        for s in starts:
            assert np.array_equal(rb[s:s + 5], r5), (s, rb[s:s + 5] - r5)
        monkeypatch.setenv("MOCOMP_CPU_THREADS", "1")  # read by the kernel at every call
        r1 = np.asarray(ekf_cpu.rmse_checked_batch(ekf, params, zb, yb, 300, 2)[0])
        assert np.array_equal(r1, rb)


def test_no_compiler_falls_back_to_xla(monkeypatch, tmp_path):
    """Without a compiler (bad $CXX, empty cache) available() warns and is False; backend="kernel" then gives the XLA numbers exactly."""
    y, z = _batch(jnp.float32, n=6, steps=400)
    on = off = make_predictor("ekf", RATE)
    params = _params(off, jnp.float32)
    monkeypatch.setenv("MOCOMP_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    ekf_cpu._library.cache_clear()
    try:
        with pytest.warns(UserWarning, match="unavailable") as caught:
            assert not ekf_cpu.available()
        assert any("no-such-c++" in str(w.message) for w in caught)  # $CXX was the compiler tried
        assert not list(tmp_path.rglob("*.so"))      # the failed build left nothing behind
        assert on.kernel_rmse_checked(params, z, y, N_INIT, 1) is None
        assert on.kernel_prediction_table(params, z, N_INIT, 2) is None
        r, ok = batch_rmse_checked(on, params, z, y, N_INIT, 1, backend="kernel")
        ref_r, ref_ok = _xla_rmse(off, params, z, y, N_INIT, 1)
        np.testing.assert_array_equal(np.asarray(r), ref_r)
        np.testing.assert_array_equal(np.asarray(ok), ref_ok)
    finally:
        monkeypatch.undo()
        ekf_cpu._library.cache_clear()
    assert ekf_cpu.available()                       # the real library again, for later tests


def test_fused_ekf_uses_cpu_kernel(monkeypatch):
    """backend="kernel" of base.batch_rmse_checked / batch_prediction_table runs the CPU kernel: bit-identical to ekf.cpu."""
    y, z = _batch(jnp.float32, n=10, steps=400)
    on = make_predictor("ekf", RATE)
    params = _params(on, jnp.float32)
    direct_r, direct_ok = ekf_cpu.rmse_checked_batch(on, params, z, y, N_INIT + 2, 3)
    direct_tab = ekf_cpu.prediction_table_batch(on, params, z, N_INIT, 3)
    calls = []
    for name in ("rmse_checked_batch", "prediction_table_batch"):
        orig = getattr(ekf_cpu, name)
        monkeypatch.setattr(ekf_cpu, name, lambda *a, _f=orig, _n=name, **k: calls.append(_n) or _f(*a, **k))
    r, ok = batch_rmse_checked(on, params, z, y, N_INIT + 2, 3, backend="kernel")
    tab = batch_prediction_table(on, params, z, N_INIT, 3, backend="kernel")
    assert calls == ["rmse_checked_batch", "prediction_table_batch"]
    assert np.array_equal(np.asarray(r), np.asarray(direct_r))
    assert np.array_equal(np.asarray(ok), np.asarray(direct_ok)) and np.asarray(ok).all()
    assert np.array_equal(np.asarray(tab), np.asarray(direct_tab))
