"""MCI model (Yuen et al. 2009, Section 3) and W-S interpolation: checks against independent
references (plain MuJoCo, a NumPy simulation of the same equations, finite differences, closed-form
band-limited signals).  Short rollouts only; float64 where a tight tolerance is stated."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mocomp.models import interp, mci


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def _servo64():
    servo, info = mci.make_servo(jnp.float64)
    return servo, info


def test_plain_model_has_real_limits_and_friction():
    m = mci.load_model(differentiable=False)
    d = mujoco.MjData(m)
    d.ctrl[0] = m.actuator_ctrlrange[0, 1]  # full force towards +x for 0.5 s
    for _ in range(500):
        mujoco.mj_step(m, d)
    assert d.nefc >= 1  # limit / friction rows exist in the plain model
    # Hard limit at +27 mm (5.4 cm range); MuJoCo's soft constraint lets it in by < 1 mm.
    assert 0.026 < d.qpos[0] < 0.028
    mjx.put_model(m, impl="jax")  # the plain model loads in MJX too
    md = mci.load_model(differentiable=True)
    dd = mujoco.MjData(md)
    mujoco.mj_step(md, dd)
    assert dd.nefc == 0  # the differentiable variant has no constraint rows


def test_mjx_step_matches_mujoco(x64):
    """Same constraint-free model, same ctrl and applied forces: MJX vs mj_step, 300 steps."""
    m = mci.load_model(differentiable=True)
    mx = mci.put_model(m)
    rng = np.random.default_rng(1)
    ctrl = rng.uniform(-1.5, 1.5, 300)
    qfrc = rng.uniform(-0.01, 0.01, 300)
    d = mujoco.MjData(m)
    step = jax.jit(mjx.step)
    dx = mjx.make_data(mx, impl="jax")
    q_ref, q_mjx = [], []
    for c, f in zip(ctrl, qfrc):
        d.ctrl[0], d.qfrc_applied[0] = c, f
        mujoco.mj_step(m, d)
        dx = step(mx, dx.replace(ctrl=dx.ctrl.at[0].set(c), qfrc_applied=dx.qfrc_applied.at[0].set(f)))
        q_ref.append(d.qpos[0])
        q_mjx.append(float(dx.qpos[0]))
    # Tolerance: float64 round-off over 300 steps, far below the 1e-6 m (1 um) that matters here.
    np.testing.assert_allclose(q_mjx, q_ref, rtol=0, atol=1e-12)
    assert np.ptp(q_ref) > 1e-3  # the motion is not trivial


def _numpy_loop(gains, phys, mass, dt, r, noise, q0):
    """Independent NumPy simulation: mass + I-PD with filtered derivative, semi-implicit Euler."""
    kp, ki, kd, tau = (float(g) for g in gains)
    f_s, v0, fc, vs = (float(phys.stall_force), float(phys.noload_speed), float(phys.friction),
                       float(phys.friction_speed))
    qmin, qmax = float(phys.q_min), float(phys.q_max)
    lsb, droop = float(phys.pot_lsb), float(phys.force_droop)
    q, v, integ, y_prev, dfilt = q0, 0.0, kp * q0 / ki, q0, 0.0
    a_f = dt / (tau + dt)
    out = []
    for rk, nk in zip(r, noise):
        out.append(q)
        y = q + nk
        y = lsb * np.round(y / lsb) if lsb > 0 else y
        integ += dt * (min(max(rk, qmin), qmax) - y)
        dfilt += a_f * ((y - y_prev) / dt - dfilt)
        y_prev = y
        u = ki * integ - kp * y - kd * dfilt
        hi = f_s * min(max(1 - v / v0, 0.0), 1.0)
        lo = -f_s * min(max(1 + v / v0, 0.0), 1.0)
        f = min(max(u, lo), hi)
        integ += (f - u) / ki
        f *= 1.0 - droop * ((q - 0.5 * (qmax + qmin)) / (0.5 * (qmax - qmin))) ** 2
        acc = (f - fc * math.tanh(v / vs)) / mass
        v += dt * acc
        q += dt * v
    return np.array(out)


def test_closed_loop_matches_numpy(x64):
    servo, info = _servo64()
    n = 600
    t = np.arange(n) * 1e-3
    # 2 mm, 3 Hz sine plus a 1 mm step at 0.3 s: linear range and a saturating transient.
    r = 2e-3 * np.sin(2 * np.pi * 3 * t) + 1e-3 * (t >= 0.3)
    noise = float(servo.phys.pot_noise) * np.random.default_rng(2).normal(size=n)
    q, _ = jax.jit(lambda s, r, nz: mci.rollout(s, r, nz, jnp.asarray(0.0)))(
        servo, jnp.asarray(r), jnp.asarray(noise))
    q_ref = _numpy_loop(servo.gains, servo.phys, info["mass_kg"], info["dt_s"], r, noise, 0.0)
    # Same equations, different code: agreement to float64 round-off amplified by the loop gain.
    np.testing.assert_allclose(np.asarray(q), q_ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_rollout_through_the_jitted_step_is_bitwise_the_bare_one(dtype, monkeypatch):
    """``mjx_util.step`` (``mjx.step`` as a jitted call, so that rollouts share its trace) gives
    the closed loop of the bare ``mjx.step`` bit for bit: XLA inlines the call."""
    from mocomp.models import mjx_util

    with jax.enable_x64(dtype == jnp.float64):
        servo, _ = mci.make_servo(dtype)
        n = 300
        r = jnp.asarray(2e-3 * np.sin(2 * np.pi * 3 * np.arange(n) * 1e-3), dtype)
        noise = jnp.asarray(float(servo.phys.pot_noise) * np.random.default_rng(3).normal(size=n), dtype)

        def run():  # a fresh jit each time, so that it traces the step it finds now
            return jax.jit(lambda s, r, nz: mci.rollout(s, r, nz, jnp.asarray(0.0, dtype)))(servo, r, noise)

        q_jit, f_jit = run()
        monkeypatch.setattr(mjx_util, "step", mjx.step)
        q_bare, f_bare = run()
    assert np.ptp(np.asarray(q_bare)) > 1e-3  # it moved
    np.testing.assert_array_equal(np.asarray(q_jit), np.asarray(q_bare))
    np.testing.assert_array_equal(np.asarray(f_jit), np.asarray(f_bare))


def test_quantised_reading_and_force_droop_match_numpy(x64):
    """The Section 3 non-idealities in the loop: the same NumPy loop with y = lsb round(y / lsb)
    and F = u (1 - droop (q / 27 mm)^2); a 20 mm offset makes the droop 2.7 % of the force."""
    servo, info = _servo64()
    phys = servo.phys._replace(pot_lsb=jnp.asarray(mci.POT_LSB_MM * mci.MM), force_droop=jnp.asarray(0.05))
    servo = servo._replace(phys=phys)
    n = 600
    t = np.arange(n) * 1e-3
    r = 20e-3 + 2e-3 * np.sin(2 * np.pi * 3 * t)
    noise = float(phys.pot_noise) * np.random.default_rng(3).normal(size=n)
    q, _ = jax.jit(lambda s, r, nz: mci.rollout(s, r, nz, jnp.asarray(20e-3)))(
        servo, jnp.asarray(r), jnp.asarray(noise))
    q_ref = _numpy_loop(servo.gains, phys, info["mass_kg"], info["dt_s"], r, noise, 20e-3)
    np.testing.assert_allclose(np.asarray(q), q_ref, rtol=0, atol=1e-10)
    # the reading is quantised: off-grid positions are seen on the 0.0132 mm grid
    lsb = mci.POT_LSB_MM
    y = np.asarray(mci.quantize(jnp.asarray([0.4 * lsb, -0.7 * lsb, 2.2 * lsb]) * mci.MM, phys.pot_lsb)) / mci.MM
    np.testing.assert_allclose(y, [0.0, -lsb, 2 * lsb], atol=1e-9)
    # straight-through gradient: d quantize / dy = 1
    assert float(jax.grad(lambda v: mci.quantize(v, phys.pot_lsb))(jnp.asarray(1e-5))) == 1.0


def test_step_response_has_no_overshoot(x64):
    servo, _ = _servo64()
    step = 0.2e-3  # linear range of the force limit
    r = jnp.full((400,), step)
    run = jax.jit(lambda s, r: mci.rollout(s, r, jnp.zeros_like(r), jnp.asarray(0.0)))
    q = np.asarray(run(servo, r)[0]) / step
    assert abs(q[-1] - 1.0) < 1e-3  # settled
    # Overdamped design (four real discrete poles): bounded at 0.1 % of the step (0.2 um, far
    # below the potentiometer noise) to allow for the loop zeros and friction.
    assert q.max() - 1.0 < 1e-3
    # The same check does catch an underdamped loop: a third of the derivative gain overshoots.
    soft = servo._replace(gains=servo.gains._replace(kd=servo.gains.kd / 3))
    q_soft = np.asarray(run(soft, r)[0]) / step
    assert q_soft.max() - 1.0 > 5e-3  # measured ~0.9 %, well above the 0.1 % bound


def test_fitted_gains_meet_bandwidth_and_are_overdamped():
    mass, dt = 0.1, 1e-3
    g = mci.fit_pid_gains(mass, dt, f3db_hz=20.6)
    freqs = np.logspace(0, 2.5, 2000)
    f3 = mci.minus3db_hz(freqs, mci.loop_response(mass, g, dt, freqs))
    assert f3 == pytest.approx(20.6, abs=0.01)
    eig = np.linalg.eigvals(mci.loop_matrices(mass, g, dt)[0])
    # Discrete poles: all inside the unit circle; the four loop poles are real (overdamped).
    assert np.all(np.abs(eig) < 1)
    assert np.sum(np.abs(eig.imag) < 1e-9) == eig.size


def test_swept_sine_matches_linear_model(x64):
    """The MJX loop's gain at a few frequencies equals the linear discrete model's (no friction)."""
    servo, info = _servo64()
    servo = servo._replace(phys=servo.phys._replace(friction=jnp.asarray(0.0)))
    freqs = np.array([2.0, 20.0, 60.0])
    n, amp = 1500, 0.1e-3
    t = np.arange(n) * 1e-3
    r = jnp.asarray(amp * np.sin(2 * np.pi * freqs[:, None] * t))
    q, _ = jax.jit(lambda s, r: mci.batch_rollout(s, r, jnp.zeros_like(r), jnp.zeros(3)))(servo, r)
    h = mci.loop_response(info["mass_kg"], servo.gains, info["dt_s"], freqs)
    for qi, fi, hi in zip(np.asarray(q), freqs, h):
        pred = amp * np.imag(hi * np.exp(2j * np.pi * fi * t))
        np.testing.assert_allclose(qi[-500:], pred[-500:], atol=2e-3 * amp)


def test_grad_wrt_gains_matches_central_difference(x64):
    servo, _ = _servo64()
    n = 150
    t = jnp.arange(n) * 1e-3
    r = 1e-3 * jnp.sin(2 * jnp.pi * 8.0 * t)

    def loss(scale):
        g = mci.PIDGains(*(gi * si for gi, si in zip(servo.gains, scale)))
        q, _ = mci.rollout(servo._replace(gains=g), r, jnp.zeros_like(r), jnp.asarray(0.0))
        return jnp.mean(((q - r) / 1e-3) ** 2)

    s0 = jnp.ones(4)
    grad = jax.jit(jax.grad(loss))(s0)
    f = jax.jit(loss)
    eps = 1e-5
    fd = np.array([(f(s0.at[i].add(eps)) - f(s0.at[i].add(-eps))) / (2 * eps) for i in range(4)])
    assert np.all(np.isfinite(np.asarray(grad)))
    assert np.max(np.abs(fd)) > 1e-3  # the loss does depend on the gains
    # Tolerance: central-difference truncation/round-off at eps = 1e-5 in float64.
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-5, atol=1e-8 * np.max(np.abs(fd)))


def test_ws_interpolation_exact_for_sinc_pulse_train(x64):
    """A finite sum of sinc pulses on the sample grid is band-limited and reproduced exactly."""
    rate = 28.0
    coef = np.random.default_rng(3).normal(size=7)
    centres = np.arange(10, 17)
    samples = np.zeros(30)
    samples[centres] = coef
    t = np.linspace(12.0, 15.0, 97) / rate  # every window of half-width 8 covers all pulses
    truth = np.sum(coef[:, None] * np.sinc(t[None, :] * rate - centres[:, None]), axis=0)
    got = interp.interpolate(jnp.asarray(samples), rate, jnp.asarray(t), half_width=8, window="rect")
    np.testing.assert_allclose(np.asarray(got), truth, atol=1e-12)


def test_ws_interpolation_of_band_limited_sinusoids(x64):
    """Sum of sinusoids below Nyquist (14 Hz at 28 Hz): the windowed sum converges with W."""
    rate = 28.0
    n = np.arange(400)
    comps = [(8.0, 1.0, 0.3), (2.0, 2.0, 1.1), (0.7, 5.0, 2.0), (0.2, 9.0, -0.4)]

    def sig(tt):
        return sum(a * np.sin(2 * np.pi * f * tt + p) for a, f, p in comps)

    samples = jnp.asarray(sig(n / rate))
    t = np.linspace(100, 300, 5003) / rate  # far from the record's ends
    err = {w: np.max(np.abs(np.asarray(interp.interpolate(samples, rate, jnp.asarray(t), half_width=w))
                            - sig(t))) for w in (2, 8, 32)}
    assert err[8] < 0.02 * 8.0      # 2 % of the largest amplitude with 16 taps
    assert err[32] < err[8] < err[2]  # and the error shrinks with the window


def test_smooth_end_stop_of_differentiable_model_matches_plain_limit(x64):
    """Full force into the +27 mm stop for 0.3 s: the smooth spring-damper stop (MJX variant)
    holds the stage within 1.5 mm of the plain model's hard limit."""
    servo, _ = _servo64()
    model, phys = servo.model, servo.phys

    def body(d, _):
        q, v = d.qpos[0], d.qvel[0]
        f = mci.actuator_force(phys.stall_force, v, phys)
        d = d.replace(ctrl=d.ctrl.at[0].set(f),
                      qfrc_applied=d.qfrc_applied.at[0].set(mci.passive_force(q, v, phys)))
        d = mjx.step(model, d)
        return d, d.qpos[0]

    d0 = mjx.make_data(model, impl="jax")
    _, q = jax.jit(lambda d: jax.lax.scan(body, d, None, length=300))(d0)
    q = np.asarray(q)
    m = mci.load_model(differentiable=False)
    d = mujoco.MjData(m)
    for _ in range(300):
        d.ctrl[0] = m.actuator_ctrlrange[0, 1] * min(max(1 - d.qvel[0] / float(phys.noload_speed), 0), 1)
        mujoco.mj_step(m, d)
    assert q.max() < float(phys.q_max) + 1.5e-3
    assert abs(q[-1] - d.qpos[0]) < 1.5e-3
    assert q[-1] > float(phys.q_max) - 1e-3  # it did reach the stop


# ---- compliant tool-target contact (foam pad of Section 5.1) -------------------------------------

def test_contact_geometry_of_the_xml():
    """The tool tip touches the platform's near face at q = 0, zero displacement; the platform is
    on the tool's -x side, so +x target motion (the template's recoil) pushes it into the tool."""
    m = mci.load_model(differentiable=False)
    sign, gap0 = mci.contact_geometry(m)
    assert sign == -1.0 and abs(gap0) < 1e-12
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    tip = d.site("tip").xpos[0]
    face = d.geom("platform").xpos[0] + float(m.geom("platform").size[0])
    assert abs(tip - face) < 1e-12


def test_contact_force_closed_form(x64):
    """Static penetration d: F = k d (d >> s), k s ln 2 at d = 0, ~0 with a gap; perfect tracking
    compresses the pad by F0 / k."""
    c = mci.make_contact(stiffness_n_per_mm=4.5, preload_n=0.5, smoothing_mm=0.01, dtype=jnp.float64)
    k, s = 4500.0, 1e-5
    d = jnp.asarray([0.5e-3, 1e-3, 2e-3])
    np.testing.assert_allclose(np.asarray(mci.contact_force(d, c)), k * np.asarray(d), rtol=1e-12)
    assert float(mci.contact_force(jnp.asarray(0.0), c)) == pytest.approx(k * s * math.log(2), rel=1e-12)
    assert float(mci.contact_force(jnp.asarray(-1e-3), c)) < 1e-30
    # penetration = (y - q) + F0 / k for this geometry
    assert float(mci.penetration(jnp.asarray(1e-3), jnp.asarray(1e-3), c)) == pytest.approx(0.5 / k, rel=1e-12)
    assert float(mci.penetration(jnp.asarray(0.0), jnp.asarray(0.3e-3), c)) == pytest.approx(0.3e-3 + 0.5 / k,
                                                                                            rel=1e-12)


def test_static_penetration_in_closed_loop(x64):
    """The platform steps 0.1 mm into the held tool: the integral brings the stage back to its
    reference, so the pad settles at F = k (0.1 mm + F0 / k) = 0.95 N, the voice coil pushing
    back with the same force; d F / d F0 = 1 and d F / d k = 0.1 mm (closed form, through jax.grad)."""
    servo, _ = _servo64()
    n, delta = 800, 0.1e-3
    r = jnp.zeros(n)
    y = jnp.where(jnp.arange(n) >= 100, delta, 0.0)

    def final(k_f0):
        c = mci.make_contact(4.5, 0.5, 0.01, dtype=jnp.float64)._replace(stiffness=k_f0[0], preload=k_f0[1])
        q, f, fc = mci.rollout(servo, r, jnp.zeros(n), jnp.asarray(0.0), y, contact=c)
        return fc[-1], (q, f, fc)

    def exact(pen):  # k s softplus(pen / s); = k pen up to k s e^{-pen/s} (1.4e-6 relative here)
        return 4500.0 * 1e-5 * np.logaddexp(0.0, pen / 1e-5)

    p0 = jnp.asarray([4500.0, 0.5])
    (f_end, (q, f, fc)), jac = jax.jit(lambda p: (final(p), jax.jacfwd(lambda pp: final(pp)[0])(p)))(p0)
    assert float(fc[50]) == pytest.approx(exact(0.5 / 4500.0), rel=1e-9)  # preload held before the step
    assert exact(0.5 / 4500.0) == pytest.approx(0.5, rel=2e-6)
    # Settled: q -> 0 (tolerance: the slowest loop pole, 185 rad/s, has decayed e^-130 by now)
    assert float(f_end) == pytest.approx(exact(delta + 0.5 / 4500.0), rel=1e-9)
    assert abs(float(q[-1])) < 1e-8                               # stage back on its reference
    assert float(f[-1]) == pytest.approx(-float(fc[-1]), rel=1e-5)  # actuator balances the pad
    assert float(jnp.max(fc)) > float(f_end)                      # the step was felt dynamically
    np.testing.assert_allclose(np.asarray(jac), [delta, 1.0], rtol=1e-4)


@pytest.mark.parametrize("window, pick", [("hold", np.floor), ("hold_centred", lambda u: np.floor(u + 0.5))])
def test_hold_windows_are_zero_order_holds(window, pick):
    """The two holds of the command-path ablation pick sample floor(u) / round(u) (NumPy index)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=80).astype(np.float32)
    t = np.sort(rng.uniform(5.0, 30.0, size=200))
    got = np.asarray(interp.interpolate(jnp.asarray(x), 2.0, jnp.asarray(t), half_width=3, window=window))
    np.testing.assert_array_equal(got, x[pick(t * 2.0).astype(int)])
