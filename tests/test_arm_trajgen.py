"""The arm's trajectory generator and command pipeline (models/trajgen.py; models/arm.py
``pipeline_response``, ``fit_generator_tau``): against a plain NumPy loop of the generator's
equations, its limits, closed-form ramp lags, and gradients against central differences."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.models import arm, trajgen

DT = 0.004
PRM = {"tau_s": 0.2, "k_vel": 20.0, "k_acc": 80.0, "v_max": 0.05, "a_max": 0.3, "j_max": 4.0}


def _reference_loop(r, prm, dt):
    """The generator's equations (models/trajgen.py docstring) written out scalar by scalar."""
    out = np.empty_like(r)
    for i in range(r.shape[1]):
        p, v, a = r[0, i], 0.0, 0.0
        for k in range(r.shape[0]):
            v_star = prm["v_max"] * np.tanh((r[k, i] - p) / prm["tau_s"] / prm["v_max"])
            a_star = prm["a_max"] * np.tanh(prm["k_vel"] * (v_star - v) / prm["a_max"])
            j = prm["j_max"] * np.tanh(prm["k_acc"] * (a_star - a) / prm["j_max"])
            a += dt * j
            v += dt * a
            p += dt * v
            out[k, i] = p
    return out


def _params(prm, dtype):
    return trajgen.TrajGenParams(**{k: jnp.asarray(v, dtype) for k, v in prm.items()})


def _run(r, prm, dtype):
    r = jnp.asarray(r, dtype)
    z = jnp.zeros_like(r[0])
    return trajgen.trajgen_run(r, trajgen.TrajGenState(p=r[0], v=z, a=z), _params(prm, dtype), DT)


def _targets(n=600):
    """A 30 mm step (saturates every limit of PRM), a 4 mm/s ramp, a breathing-like sine."""
    t = np.arange(n) * DT
    return np.stack([0.03 * (t > 0.2), 0.004 * t, 0.005 * np.sin(2 * np.pi * t / 1.5)], 1)


def test_generator_matches_numpy_loop_float64():
    r = _targets()
    with jax.enable_x64(True):
        s = _run(r, PRM, jnp.float64)
        got = np.asarray(s.p)
    ref = _reference_loop(r, PRM, DT)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)  # same float64 operations, reordered
    np.testing.assert_allclose(trajgen.trajgen_numpy(r, PRM, DT), ref, rtol=0, atol=1e-15)
    assert np.ptp(ref[:, 0]) > 0.029  # the step was followed (not vacuous)


def test_limits_are_respected_and_reached():
    r = _targets()
    with jax.enable_x64(True):
        s = _run(r, PRM, jnp.float64)
        j = np.diff(np.asarray(s.a), axis=0, prepend=0.0) / DT
        v, a = np.asarray(s.v), np.asarray(s.a)
    # jerk: strictly inside (tanh); acceleration: kept exactly (each step a convex move toward a*)
    assert np.max(np.abs(j)) <= PRM["j_max"] * (1 + 1e-12)
    assert np.max(np.abs(a)) <= PRM["a_max"] * (1 + 1e-12)
    # velocity: limited through v*; the lagging inner loops overshoot it by < 2 % here
    assert np.max(np.abs(v)) <= 1.02 * PRM["v_max"]
    # the 30 mm step does drive every limit (the bounds are tested where they matter)
    assert np.max(np.abs(j[:, 0])) > 0.9 * PRM["j_max"]
    assert np.max(np.abs(a[:, 0])) > 0.9 * PRM["a_max"]
    assert np.max(np.abs(v[:, 0])) > 0.9 * PRM["v_max"]


def test_ramp_lag_is_tau_in_the_linear_zone():
    """Inside the limits a ramp of speed V is followed with the error V T -- exactly
    T v_max artanh(V / v_max), the smooth limit's inverse -- (closed form); the recorded position
    is the one after the period's update, one step dt further along."""
    prm = {**PRM, "v_max": 2.0, "a_max": 2.0, "j_max": 20.0}
    n = 2000
    r = (0.006 * np.arange(n) * DT)[:, None]
    p = trajgen.trajgen_numpy(r, prm, DT)
    np.testing.assert_allclose(r[-200:, 0] - p[-200:, 0], prm["tau_s"] * prm["v_max"] * np.arctanh(0.006 / prm["v_max"]) - 0.006 * DT, rtol=1e-9)


def test_generator_gradient_matches_central_difference():
    """d/dT and d/dj_max of the squared error of 1.2 s of a saturated step, float64."""
    r = _targets(300)
    with jax.enable_x64(True):
        def loss(tau, jmax):
            prm = _params({**PRM, "tau_s": 0.0, "j_max": 0.0}, jnp.float64)._replace(tau_s=tau, j_max=jmax)
            rr = jnp.asarray(r, jnp.float64)
            z = jnp.zeros(3, jnp.float64)
            s = trajgen.trajgen_run(rr, trajgen.TrajGenState(p=rr[0], v=z, a=z), prm, DT)
            return 1e6 * jnp.sum((s.p - rr) ** 2)

        vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
        x0 = (0.2, 4.0)
        _, g = vg(*map(jnp.float64, x0))
        for i, eps in ((0, 1e-6), (1, 1e-5)):
            hi = list(x0); lo = list(x0)  # noqa: E702
            hi[i] += eps
            lo[i] -= eps
            fd = (float(vg(*map(jnp.float64, hi))[0]) - float(vg(*map(jnp.float64, lo))[0])) / (2 * eps)
            assert abs(float(g[i])) > 1e-3  # both parameters matter here
            assert float(g[i]) == pytest.approx(fd, rel=1e-6)


def test_envelope_sized_step_without_overshoot_at_the_table1_time_constant():
    """KR 240-class limits (a_max 2 m/s^2, j_max 20 m/s^3) and T = 0.22 s: a 5 cm step (the whole
    compensation envelope) is reached without overshoot, although the acceleration and jerk
    limits bind on the way (the nested saturated loops stay stable for T this slow)."""
    prm = {**PRM, "tau_s": 0.22, "v_max": 2.0, "a_max": 2.0, "j_max": 20.0}
    r = np.zeros((1500, 1))
    r[10:] = 0.05
    p = trajgen.trajgen_numpy(r, prm, DT)
    acc = np.diff(p[:, 0], 2) / DT ** 2
    assert np.max(np.abs(acc)) > 0.8 * prm["a_max"]   # the smooth limit engages (measured 85 %)
    assert np.max(p) <= 0.05 * (1 + 1e-9)             # no overshoot
    assert abs(p[-1, 0] - 0.05) < 1e-9


def test_pipeline_latency_parts():
    lat = trajgen.PipelineLatency()  # 60 Hz IR, one processing frame, 12 ms command cycle
    assert lat.total_s() == pytest.approx(0.5 / 60 + 1 / 60 + 0.012 + 0.006, abs=1e-15)
    assert trajgen.PipelineLatency(ir_rate_hz=120.0, command_cycle_s=0.004).total_s() == pytest.approx(
        1.5 / 120 + 1.5 * 0.004)


def test_pipeline_ramp_lag_is_the_sum_of_its_stages():
    """On a steady ramp the reduced chain lags by L + T + (1 - k_ff) / Kv (closed form)."""
    g = arm.gain_values(0.043, 0.22)
    n = 3000
    t = np.arange(n) * DT
    x = 0.006 * t
    y = arm.pipeline_response(x, DT, g)
    total = arm.predicted_ramp_lag_s(g)["total_s"]
    assert total == pytest.approx(0.043 + 0.22 + 1 / 20.0)
    # error V * total after the transients; the servo's Euler step adds O(dt) = 4 ms at most
    np.testing.assert_allclose((x - y)[-300:] / 0.006, total, atol=0.005)
    assert arm.lag_s(y[1000:], x[1000:], DT) == pytest.approx(total, abs=0.005)


def test_fit_recovers_a_known_generator_time_constant():
    """The one-parameter fit inverts its own forward model (synthetic 'Table 1' from T = 0.15)."""
    speeds, g = [3.0, 10.0], arm.gain_values(0.043, 0.15)
    stats = arm.table1_statistics(speeds, 20.0, 8.0, 1.0, DT, g)
    fit = arm.fit_generator_tau(speeds, stats[:, 0], stats[:, 1], 20.0, 8.0, 1.0, DT, g)
    assert fit.tau_s == pytest.approx(0.15, abs=2e-3)
    assert fit.cost < 1e-4
    # fitted to one number only (the lag at the first speed), it recovers T as well; the
    # residuals cover every number, the cost only the fitted one
    one = arm.fit_generator_tau(speeds, stats[:, 0], stats[:, 1], 20.0, 8.0, 1.0, DT, g,
                                use=[False, False, True, False])
    assert one.tau_s == pytest.approx(0.15, abs=2e-3)
    assert one.residuals.shape == (4,) and one.cost == pytest.approx(one.residuals[2] ** 2)
    # a wrong target for a number that is not fitted leaves T alone
    bad_rms = stats[:, 0] * np.array([2.0, 1.0])
    assert arm.fit_generator_tau(speeds, bad_rms, stats[:, 1], 20.0, 8.0, 1.0, DT, g,
                                 use=[False, False, True, False]).tau_s == pytest.approx(one.tau_s, abs=1e-9)
    with pytest.raises(ValueError, match="at least one"):
        arm.fit_generator_tau(speeds, stats[:, 0], stats[:, 1], 20.0, 8.0, 1.0, DT, g, use=[False] * 4)


def test_gain_values_refuse_unknown_names():
    with pytest.raises(ValueError, match="kv_poss"):
        arm.gain_values(0.0, 0.2, kv_poss=3.0)
