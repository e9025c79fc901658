"""Each predictor against a plain NumPy loop of the same equations (tests/reference.py).

Tolerances: in float64 the JAX and NumPy computations differ only by rounding and by
algebraically equivalent rearrangements (Sherman-Morrison vs a fresh solve, symmetrised
covariance), so predictions agree to 1e-6 mm (AR, EKF) and 1e-9 mm (WFLC, last cycle) over a
several-hundred-step rollout of a 20 mm signal.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.mocap.sensor import sample_times
from mocomp.mocap.template import default_template
from mocomp.mocap.traces import cardiac_batch, make_condition
from mocomp.models.predictors import (make_predictor, rmse_checked, rollout, rollout_state, scan_steps,
                                      state_is_sound)

import reference as ref

RATE = 28.0
# the traces as one program per shape (called eagerly, the generator compiles some 80 small ones)
_cardiac_batch = jax.jit(cardiac_batch, static_argnums=(4, 5))


def _trace(seconds=22.0, sigma=1.3, delta_bpm=0.0, seed=0, dtype=jnp.float64):
    with jax.enable_x64(True):
        t = sample_times(seconds, RATE, dtype)
        tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
        cond = make_condition(sigma_mm=sigma, delta_bpm=delta_bpm, step_time_s=seconds / 2, dtype=dtype)
        y, z = _cardiac_batch(jax.random.split(jax.random.PRNGKey(seed), 1), t, tpl, cond, seconds, 80.0)
        return np.asarray(y[0]), np.asarray(z[0])


def _jax_rollout(name, z, n_init, h, **params):
    with jax.enable_x64(True):
        pred = make_predictor(name, RATE)
        p = pred.default_params()._replace(**{k: jnp.asarray(v) for k, v in params.items()})
        p = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), p)
        return np.asarray(jax.jit(lambda zz: rollout(pred, p, zz, n_init, h))(jnp.asarray(z)))


@pytest.mark.parametrize("name,f", [("ar", 1.0), ("fading_ar", 0.985)])
@pytest.mark.parametrize("h", [1, 3])
def test_ar_matches_numpy_least_squares(name, f, h):
    _, z = _trace(14.0)
    n_init = 280
    got = _jax_rollout(name, z, n_init, h)
    want = ref.ar_reference(z, n_init, h, order=30, f=f)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)


@pytest.mark.parametrize("h", [1, 3])
def test_ekf_matches_numpy_loop(h):
    _, z = _trace(22.0, delta_bpm=6.0)
    n_init = 420
    params = dict(sigma_r=1.3, sigma1_sq=2.0, sigma_omega_sq=0.11, q_omega=1e-3)
    got = _jax_rollout("ekf", z, n_init, h, **params)
    want, _ = ref.ekf_reference(z, n_init, h, m=8, n0=280, rate=RATE, sigma_r=1.3, sigma1_sq=2.0,
                                sigma_w_sq=0.11, q_omega=1e-3)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)


@pytest.mark.parametrize("h", [1, 3])
def test_wflc_matches_numpy_loop(h):
    _, z = _trace(22.0, delta_bpm=-4.0)
    n_init = 420
    got = _jax_rollout("wflc", z, n_init, h)
    want = ref.wflc_reference(z, n_init, h, m=8, n0=280, rate=RATE, mu0=7e-6, mu1=0.03, mu_b=0.03)
    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)


@pytest.mark.parametrize("h", [1, 5, 40])
def test_last_cycle_matches_numpy_loop(h):
    _, z = _trace(22.0, delta_bpm=5.0)
    n_init = 420
    got = _jax_rollout("last_cycle", z, n_init, h)
    want = ref.last_cycle_reference(z, n_init, h, RATE)
    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)


def test_ar_recovers_known_ar_process():
    """AR(4) driven by white noise: the estimated coefficients converge to the true ones.

    With N = 20000 samples the standard error of each coefficient is about 1/sqrt(N) ~ 0.007,
    so 0.04 is more than five standard errors.
    """
    true = np.array([0.5, -0.3, 0.2, 0.1])  # a_1..a_4 (stable: all roots inside the unit circle)
    assert np.all(np.abs(np.roots(np.r_[1, -true])) < 1)
    rng = np.random.default_rng(3)
    y = np.zeros(20000)
    e = rng.normal(size=y.size)
    for k in range(4, y.size):
        y[k] = true @ y[k - 4:k][::-1] + e[k]
    with jax.enable_x64(True):
        pred = make_predictor("ar", RATE, order=4)
        p = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), pred.default_params())
        state = pred.init(p, jnp.asarray(y[:500]))
        state = jax.jit(lambda s, zz: scan_steps(pred, p, s, zz)[0])(state, jnp.asarray(y[500:]))
        est = np.asarray(state.coef)[::-1]  # stored oldest-first: coef[n - i] = a_i
    np.testing.assert_allclose(est, true, atol=0.04)


def _ekf_run(z, sigma_r=0.05, nfft=4096, **kw):
    with jax.enable_x64(True):
        pred = make_predictor("ekf", RATE, nfft=nfft)
        p = pred.default_params()._replace(sigma_r=jnp.asarray(sigma_r),
                                           **{k: jnp.asarray(v) for k, v in kw.items()})
        p = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), p)
        state = pred.init(p, jnp.asarray(z[:280]))

        def body(s, zk):
            return pred.step(p, s, zk), (pred.predict(p, s, 1), s.x[pred.harmonics + 1])

        _, (preds, omegas) = jax.jit(lambda s, zz: jax.lax.scan(body, s, zz))(state, jnp.asarray(z[280:]))
        return np.asarray(preds), np.asarray(omegas)


def test_ekf_locks_on_noiseless_multiharmonic_signal():
    """Three harmonics at 1.13 Hz (off the 0.1 Hz FFT grid): the EKF converges to the rate and
    predicts one step ahead to within 0.02 mm RMS over the last 10 s of a 40 s run."""
    t = np.arange(int(40 * RATE)) / RATE
    w = 2 * np.pi * 1.13
    y = 2.0 + 8 * np.sin(w * t + 0.3) + 3 * np.sin(2 * w * t - 1.0) + 1.5 * np.sin(4 * w * t + 2.0)
    preds, omegas = _ekf_run(y)
    err = preds - y[280:]
    tail = slice(-int(10 * RATE), None)
    assert np.sqrt(np.mean(err[tail] ** 2)) < 0.02
    assert abs(omegas[-1] - w) < 2e-3


def test_ekf_bare_fft_grid_loses_lock_off_grid():
    """Why the rate search zero-pads: with the bare 280-point grid (0.1 Hz) the same 1.13 Hz
    signal starts 0.03 Hz off, the least-squares phases are wrong by ~1 rad at the end of the
    window and the filter does not lock (error stays above 1 mm)."""
    t = np.arange(int(40 * RATE)) / RATE
    w = 2 * np.pi * 1.13
    y = 2.0 + 8 * np.sin(w * t + 0.3) + 3 * np.sin(2 * w * t - 1.0) + 1.5 * np.sin(4 * w * t + 2.0)
    preds, _ = _ekf_run(y, nfft=0)
    assert np.sqrt(np.mean((preds - y[280:])[-int(10 * RATE):] ** 2)) > 1.0


def test_ekf_tracks_a_slow_frequency_ramp():
    """Heart rate ramping linearly from 60 to 75 bpm over 40 s (omega changes by 1.57 rad/s): over
    the last 20 s the EKF's omega stays within 10 % of that change of the true instantaneous
    rate, and within 0.05 rad/s (0.5 bpm) on average; a frozen omega would be 0.8 rad/s off."""
    t = np.arange(int(40 * RATE)) / RATE
    f_inst = 1.0 + 0.25 * t / 40.0
    phase = 2 * np.pi * np.cumsum(f_inst) / RATE
    y = 8 * np.sin(phase) + 3 * np.sin(2 * phase - 1.0) + 1.5 * np.sin(4 * phase + 2.0)
    z = y + np.random.default_rng(0).normal(0, 0.3, y.size)
    _, omegas = _ekf_run(z, sigma_r=0.3, q_omega=1e-3)
    true_w = 2 * np.pi * f_inst[280:]
    tail = slice(-int(20 * RATE), None)
    dev = np.abs(omegas[tail] - true_w[tail])
    assert dev.max() < 0.1 * (2 * np.pi * 0.25)
    assert dev.mean() < 0.05


def test_ekf_float32_stays_sound_over_10k_traces():
    """10^4 float32 traces at the highest noise of Fig. 9A: covariance symmetric and positive
    definite (smallest eigenvalue > 0) and no NaN after the 40 s run."""
    n = 10_000
    t = sample_times(40.0, RATE)
    cond = make_condition(sigma_mm=3.0, delta_bpm=8.0)
    _, z = _cardiac_batch(jax.random.split(jax.random.PRNGKey(1), n), t, default_template(), cond, 40.0, 80.0)
    pred = make_predictor("ekf", RATE)
    p = pred.default_params()._replace(sigma_r=jnp.asarray(3.0))

    def final(zz):
        return scan_steps(pred, p, pred.init(p, zz[:280]), zz[280:])[0]

    state = jax.jit(jax.vmap(final))(z)
    cov = np.asarray(state.cov, np.float64)
    assert np.isfinite(np.asarray(state.x)).all() and np.isfinite(cov).all()
    # symmetric to float32 rounding (XLA may round the (i, j) and (j, i) entries differently)
    assert np.max(np.abs(cov - cov.transpose(0, 2, 1))) <= 1e-6 * np.max(np.abs(cov))
    assert np.linalg.eigvalsh(cov).min() > 0


def test_predictors_are_differentiable():
    """jax.grad of the RMSE w.r.t. each predictor's continuous parameters is finite and matches a
    central finite difference (float64, relative tolerance 1e-4)."""
    _, z = _trace(14.0)
    y, _ = _trace(14.0)
    with jax.enable_x64(True):
        for name, key in [("fading_ar", "fading"), ("ekf", "q_omega"), ("wflc", "mu1")]:
            pred = make_predictor(name, RATE)
            p0 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), pred.default_params())

            def loss(v):
                p = p0._replace(**{key: v})
                preds = rollout(pred, p, jnp.asarray(z), 300, 1)
                return jnp.sqrt(jnp.mean((preds - jnp.asarray(y[300:])) ** 2))

            v0 = getattr(p0, key)
            g = float(jax.grad(loss)(v0))
            eps = 1e-4 * float(v0)
            fd = (float(loss(v0 + eps)) - float(loss(v0 - eps))) / (2 * eps)
            assert np.isfinite(g)
            assert g == pytest.approx(fd, rel=1e-4, abs=1e-9), name


def test_divergence_guard_flags_bad_traces():
    """A NaN measurement, or a covariance that lost positivity or symmetry, marks the trace as
    not sound; a normal trace is sound."""
    from mocomp.models.predictors import EKFState, rmse_checked, state_is_sound

    y, z = _trace(14.0, dtype=jnp.float32)
    pred = make_predictor("ekf", RATE)
    p = pred.default_params()
    zz = jnp.asarray(z, jnp.float32)
    yy = jnp.asarray(y, jnp.float32)
    r, ok = rmse_checked(pred, p, zz, yy, 300, 1)
    assert bool(ok) and np.isfinite(float(r))
    _, bad = rmse_checked(pred, p, zz.at[350].set(jnp.nan), yy, 300, 1)
    assert not bool(bad)
    eye = jnp.eye(4)
    assert bool(state_is_sound(EKFState(x=jnp.zeros(4), cov=eye)))
    assert not bool(state_is_sound(EKFState(x=jnp.zeros(4), cov=eye.at[2, 2].set(-1.0))))
    assert not bool(state_is_sound(EKFState(x=jnp.zeros(4), cov=eye.at[0, 1].set(0.5))))


@pytest.mark.parametrize("x64,tol", [(True, 1e-9), (False, 2e-3)])
def test_structured_ekf_equals_dense_ekf(x64, tol):
    """The O(n^2) structured predict equals the dense F P F^T + Q to rounding: 1e-9 mm in
    float64, 2e-3 mm in float32 over a 20 s rollout after a rate step."""
    _, z = _trace(22.0, delta_bpm=6.0)
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        out = []
        for structured in (True, False):
            pred = make_predictor("ekf", RATE, structured=structured)
            p = jax.tree.map(lambda v: jnp.asarray(v, dt), pred.default_params())
            out.append(np.asarray(jax.jit(lambda zz: rollout(pred, p, zz, 420, 1))(jnp.asarray(z, dt))))
    np.testing.assert_allclose(out[0], out[1], atol=tol, rtol=0)


# ---- robustness: no estimator returns NaN on noise-free data (recursive least squares, ar.py) ----

def _noiseless(seconds, dtype, n=1, sigma=0.0, seed=5, delta_bpm=4.0):
    t = sample_times(seconds, RATE, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    cond = make_condition(sigma_mm=sigma, delta_bpm=delta_bpm, step_time_s=seconds / 2, dtype=dtype)
    return _cardiac_batch(jax.random.split(jax.random.PRNGKey(seed), n), t, tpl, cond, seconds, 80.0)


@pytest.mark.parametrize("x64", [False, True])
@pytest.mark.parametrize("name", ["ar", "fading_ar", "ekf", "wflc", "last_cycle"])
def test_noiseless_ten_minute_trace_gives_no_nan(name, x64):
    """Cardiac template at sigma_R = 0 for 10 minutes (16,520 predictions a trace), float32 and
    float64: every prediction finite, the final state sound, and the prediction error of the
    last minute below 0.5 mm (a 20 mm motion; before the square-root RLS the fading AR returned
    NaN for ~97 % of the samples and the AR diverged to 1e8 mm in float32)."""
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        y, z = _noiseless(600.0, dt)
        pred = make_predictor(name, RATE)
        p = pred.default_params()
        if name == "ekf":
            p = p._replace(sigma_r=jnp.asarray(1e-2))          # the sweeps' floor for sigma_R = 0
        p = jax.tree.map(lambda v: jnp.asarray(v, dt), p)
        n_init = 280

        def one(zz):
            return rollout_state(pred, p, zz, n_init, 1)

        preds, state = jax.jit(jax.vmap(one))(z)
        preds = np.asarray(preds)
        assert np.isfinite(preds).all(), f"{int((~np.isfinite(preds)).sum())} of {preds.size} not finite"
        assert bool(np.all(np.asarray(jax.vmap(state_is_sound)(state))))
        err = preds[:, -int(60 * RATE):] - np.asarray(y)[:, -int(60 * RATE):]
        assert np.sqrt(np.mean(err ** 2)) < 0.5


@pytest.mark.parametrize("name", ["ar", "fading_ar"])
def test_rls_nearly_noise_free_float32_stays_finite_and_accurate(name):
    """20 float32 trials at sigma_R = 0.001 mm and a fixed rate, Fig. 9A's conditions (issue 17:
    the fading AR diverged in 20/20, the AR in 1-3/20): every trial sound and its RMSE within
    0.05 mm."""
    y, z = _noiseless(40.0, jnp.float32, n=20, sigma=1e-3, seed=11, delta_bpm=0.0)
    pred = make_predictor(name, RATE)
    p = pred.default_params()
    r, ok = jax.jit(jax.vmap(lambda zz, yy: rmse_checked(pred, p, zz, yy, 840, 1)))(z, y)
    assert np.asarray(ok).all()
    assert np.asarray(r).max() < 0.05


def _ar_started(f):
    """(predictor, float64 params, trace, state after 280 samples, P = S S^T) of the AR (f = 1)
    or the fading AR on a noisy 14 s trace; call inside ``jax.enable_x64(True)``."""
    _, z = _trace(14.0, sigma=0.3)
    pred = make_predictor("fading_ar" if f < 1 else "ar", RATE)
    p = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), pred.default_params())
    zz = jnp.asarray(z)
    state = pred.init(p, zz[:280])
    return pred, p, zz, state, np.asarray(state.sqrt_cov @ state.sqrt_cov.T)


@pytest.mark.parametrize("f", [1.0, 0.985])
def test_square_root_rls_is_the_plain_recursion_and_its_cap_is_idle_at_noise(f):
    """Potter's update of S (P = S S^T) equals the plain Sherman-Morrison update of P,
    (P - P Z^T Z P / (f + Z P Z^T)) / f, to 1e-9 relative (float64) along a noisy rollout, and
    the trace bound n / delta is never reached at sigma_R = 0.3 mm (so eqs. (2)-(3) are unchanged
    there: the NumPy reference above holds)."""
    with jax.enable_x64(True):
        pred, p, zz, state, cov = _ar_started(f)
        worst, peak = 0.0, 0.0
        for k in range(280, 380):
            zrow = np.asarray(state.window)
            pz = cov @ zrow
            cov = (cov - np.outer(pz, pz) / (f + zrow @ pz)) / f
            state = pred.step(p, state, zz[k])
            got = np.asarray(state.sqrt_cov @ state.sqrt_cov.T)
            worst = max(worst, np.max(np.abs(got - cov)) / np.max(np.abs(cov)))
            peak = max(peak, float(np.trace(got)) / float(state.trace_cap))
        assert worst < 1e-9
        assert peak < 1e-2


@pytest.mark.parametrize("f", [1.0, 0.985])
def test_trace_cap_scales_the_update_to_the_cap(f):
    """When the Sherman-Morrison update would take trace(P) above the cap, the step returns
    P' * cap / trace(P'), P' the plain NumPy update (float64, 1e-9 relative): the step's trace of
    P' comes from |S|^2 and |P Z^T|^2 / alpha in closed form, not from a second pass over S.
    Below the cap, the step is the plain update."""
    with jax.enable_x64(True):
        pred, p, zz, state, cov = _ar_started(f)
        zrow = np.asarray(state.window)
        pz = cov @ zrow
        plain = (cov - np.outer(pz, pz) / (f + zrow @ pz)) / f
        for frac, want in ((0.5, 0.5 * plain), (2.0, plain)):
            cap = frac * np.trace(plain)
            got = pred.step(p, state._replace(trace_cap=jnp.asarray(cap)), zz[280])
            got = np.asarray(got.sqrt_cov @ got.sqrt_cov.T)
            assert np.max(np.abs(got - want)) / np.max(np.abs(want)) < 1e-9, frac


@pytest.mark.parametrize("x64,tol,dp", [(True, 1e-12, 1e-9), (False, 5e-5, 1e-3)])
def test_last_cycle_running_sums_equal_the_direct_ones(x64, tol, dp):
    """The last cycle's window sums, updated a sample at a time, equal the sums computed afresh
    from the buffer at every step of a 10-minute trace (sigma_R = 0.3 mm, a 4 bpm rate step):
    relative to the largest sum, within 1e-12 in float64 and 5e-5 in float32 (measured 1.2e-14 and
    9e-6), and the cycle length chosen from them equals the one chosen from the direct sums within
    1e-9 and 1e-3 samples at every step (measured 7e-15 and 1.9e-6)."""
    dt = jnp.float64 if x64 else jnp.float32
    _, z = _trace(600.0, sigma=0.3, delta_bpm=4.0)
    with jax.enable_x64(x64):
        pred = make_predictor("last_cycle", RATE)
        p = pred.default_params()
        zz = jnp.asarray(z, dt)
        n0 = pred.min_history()

        def body(state, zk):
            state = pred.step(p, state, zk)
            direct = pred.window_sums(state.buffer)
            err = jnp.max(jnp.abs(state.sums - direct)) / jnp.max(direct)
            return state, (err, state.period - pred._period(direct, state.period0))

        _, (err, dperiod) = jax.jit(lambda z0, zs: jax.lax.scan(body, pred.init(p, z0), zs))(zz[:n0], zz[n0:])
        err, dperiod = np.asarray(err), np.abs(np.asarray(dperiod))
    assert err.size > 16000 and err.max() <= tol, err.max()
    assert dperiod.max() <= dp, dperiod.max()


@pytest.mark.parametrize("per_trace", [False, True])
def test_cpu_blocks_give_the_vmapped_numbers(per_trace):
    """On the CPU the AR's batch runs in blocks of ``cpu_traces_per_block`` traces
    (``base.blocked_vmap``, 582 for n = 30), with a remainder: every trace's RMSE equals the plain
    ``jax.vmap``'s within 1e-5 relative (float32; measured <= 1e-6: XLA's CPU code vectorises
    blocks of 582 and 136 differently from one batch of 1300) and its soundness flag exactly
    (1300 traces, per-trace parameters too)."""
    from mocomp.models.predictors.base import batch_rmse_checked, cpu_block

    pred = make_predictor("fading_ar", RATE)
    assert cpu_block(pred) == pred.cpu_traces_per_block == 582
    n = 1300
    y, z = _noiseless(14.0, jnp.float32, n=n, sigma=0.3, seed=3)
    p = pred.default_params()
    if per_trace:
        p = p._replace(fading=jnp.linspace(0.97, 1.0, n, dtype=jnp.float32))
    plain = jax.jit(lambda pp, zz, yy: jax.vmap(
        lambda a, b, c: rmse_checked(pred, a, b, c, 280, 1), in_axes=(0 if per_trace else None, 0, 0))(pp, zz, yy))

    def blocked(pp, zz, yy):
        return batch_rmse_checked(pred, pp, zz, yy, 280, 1, per_trace=per_trace)

    got, want = jax.jit(blocked)(p, z, y), plain(p, z, y)
    # the batch really runs as blocks: a top-level scan over its 2 whole blocks, then the
    # remainder's own time scan (112 steps); unblocked there is only the time scan
    jaxpr = jax.make_jaxpr(blocked)(p, z, y)
    assert [e.params["length"] for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"] == [2, 112]
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(want[0]), rtol=1e-5, atol=0)
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
    assert np.asarray(got[1]).all() and np.isfinite(np.asarray(got[0])).all()


def test_option_specs_are_declared_by_each_class():
    """One spec per option, in the predictor's class: every static option and flag is a field of
    the dataclass (or a run flag naming a backend the class offers), every param a field of its
    Params, and every param's transform keeps its range (log: lo >= 0; logit: within [0, 1])."""
    from dataclasses import fields

    from mocomp.models.predictors import PREDICTORS, option_specs

    for name, (cls, _) in PREDICTORS.items():
        specs = option_specs(name)
        pfields = set(make_predictor(name, RATE).default_params()._fields)
        dfields = {f.name for f in fields(cls)}
        for key, spec in specs.items():
            if spec.kind == "param":
                assert key in pfields, (name, key)
                if spec.transform == "log":
                    assert spec.lo >= 0, (name, key)
                if spec.transform == "logit":
                    assert 0 <= spec.lo and spec.hi <= 1, (name, key)
            elif spec.backend is not None:
                assert spec.backend in cls.backends and key not in dfields, (name, key)
            else:
                assert key in dfields, (name, key)
        assert pfields <= set(specs), (name, pfields - set(specs))
    with pytest.raises(KeyError, match="unknown predictor"):
        option_specs("kalman")


def test_make_predictor_refuses_options_outside_their_specs():
    """The Python API checks what a config would: every static option and flag against its
    ``OptionSpec`` (the range written once, in the class), and the sample rate; values at the
    specs' own bounds are accepted."""
    from mocomp.models.predictors import PREDICTORS, make_predictor, option_specs

    for name in PREDICTORS:
        for key, spec in option_specs(name).items():
            if spec.kind == "param":
                continue
            if spec.kind == "flag":
                with pytest.raises(ValueError, match=f"{name}: {key} = 1 must be true or false"):
                    make_predictor(name, 28.0, **{key: 1})
                continue
            for bad in (spec.lo - 1, spec.hi + 1, float(spec.lo)):
                with pytest.raises(ValueError, match=f"{name}: {key} = .* must be an integer in"):
                    make_predictor(name, 28.0, **{key: bad})
    make_predictor("ar", 28.0, order=option_specs("ar")["order"].hi)
    for rate in (0.0, -28.0, float("nan"), float("inf"), "28", True):
        with pytest.raises(ValueError, match="rate_hz = .* must be a finite number > 0"):
            make_predictor("ekf", rate)
