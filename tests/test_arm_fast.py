"""The arm's evaluation options (models/arm.py: ``make_arm(jacobian=, dls_solve=, mass_mul=, fast=)``,
``spd_solve``): the same equations as the default rollout, equal up to rounding; and the
lower-rate IK ``make_arm(ik_every=K)`` (the interpolation cycle of ``arm.rollout``) and the
physics substeps ``make_arm(substeps=S)``, which change the result: they must track as the
default does (the substeps converge).  One compiled rollout per variant and dtype (~10 s
each on 2 CPU cores)."""
import functools
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from mocomp.experiments import bench_mjx
from mocomp.models import arm

import reference as ref

DT = 0.004
N_STEPS = 250  # 1 s at 250 Hz

# one xdist worker for the whole module: the ``runs`` fixture (every variant compiled, ~1 min on
# 2 cores) is module-scoped and would otherwise be computed once per worker the tests land on
pytestmark = pytest.mark.xdist_group("arm_fast_runs")


def _breathing_case(dtype, batch=2):
    """experiments/bench_mjx.py::arm_case's inputs (target, q0, gains, center): the focus moved
    sinusoidally from the treatment pose (random 3-D direction, amplitude and phase per trace)."""
    return bench_mjx.arm_case(batch, N_STEPS * DT, dtype).args[1:]


# XLA CPU backend optimisation off: the compilation takes ~2/3 of the time (same HLO, same
# equations; rounding-level differences only), and the four rollouts compile in parallel threads.
FAST_COMPILE = {"xla_backend_optimization_level": 0}
# fast = all three options at once (each piece is also checked alone below)
VARIANTS = {(jnp.float64, "default"): {}, (jnp.float64, "fast"): {"fast": True},
            (jnp.float32, "default"): {}, (jnp.float32, "fast"): {"fast": True},
            (jnp.float64, "fast_unroll5"): {"fast": True},
            # the interpolation-cycle scan at K = 1 (the default controller through arm._cycle_scan)
            (jnp.float64, "cycle1"): {},
            # the lower-rate IK: K = 3 (12 ms), 250 periods = 83 cycles + 1 (the padded last cycle)
            (jnp.float64, "ik3"): {"ik_every": 3},
            (jnp.float32, "fast_ik3"): {"fast": True, "ik_every": 3},
            # physics substeps: 2 and 4 steps of 2 / 1 ms per 4 ms control period
            (jnp.float64, "s2"): {"substeps": 2}, (jnp.float64, "s4"): {"substeps": 4}}
UNROLL = {"fast_unroll5": 5}  # control periods per scan iteration (250 = 50 x 5)


def _cycle1(a, target, q0, g, center):
    return jax.vmap(lambda tt: arm._rollout(a, tt, q0, g, center, 1, 1))(target)


def _compile_all(fns_args):
    """AOT-compile [(fn, args)] (lowering in this thread, XLA compilation in a thread pool) and run."""
    lowered = []
    for fn, args, x64 in fns_args:
        with jax.enable_x64(x64):
            lowered.append(jax.jit(fn).lower(*args))
    with ThreadPoolExecutor(len(lowered)) as ex:
        compiled = list(ex.map(lambda lo: lo.compile(FAST_COMPILE), lowered))
    out = []
    for co, (_, args, x64) in zip(compiled, fns_args):
        with jax.enable_x64(x64):
            out.append(jax.tree.map(lambda v: np.asarray(v, float), co(*args)))
    return out


@pytest.fixture(scope="module")
def runs():
    jobs, keys, targets = [], list(VARIANTS), {}
    for dtype, name in keys:
        x64 = dtype == jnp.float64
        with jax.enable_x64(x64):
            case = _breathing_case(dtype)
            targets[dtype] = np.asarray(case[0], float)
            fn = _cycle1 if name == "cycle1" else functools.partial(arm.batch_rollout, unroll=UNROLL.get(name, 1))
            jobs.append((fn, (arm.make_arm(dtype, **VARIANTS[dtype, name]),) + case, x64))
    out = dict(zip(keys, _compile_all(jobs)))
    out["target"] = targets
    return out


@pytest.mark.parametrize("name", ["fast"])
def test_variant_rollout_matches_default_float64(runs, name):
    x0, q0, tau0 = runs[jnp.float64, "default"]
    x, q, tau = runs[jnp.float64, name]
    # the tracking itself is not vacuous: the focus moved by millimetres
    assert np.max(np.linalg.norm(x0 - x0[:, :1], axis=-1)) > 2e-3
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-6)      # measured ~2e-15 m
    np.testing.assert_allclose(q, q0, rtol=0, atol=1e-9)      # rad
    np.testing.assert_allclose(tau, tau0, rtol=0, atol=1e-6)  # N m, measured ~6e-12


def test_unrolled_scan_is_the_same_rollout(runs):
    """``unroll`` changes the schedule only: 5 control periods per scan iteration give the
    1-period rollout up to rounding (float64)."""
    x1, q1, tau1 = runs[jnp.float64, "fast"]
    x5, q5, tau5 = runs[jnp.float64, "fast_unroll5"]
    assert x5.shape == x1.shape == (2, N_STEPS, 3)
    np.testing.assert_allclose(x5, x1, rtol=0, atol=1e-9)     # m
    np.testing.assert_allclose(q5, q1, rtol=0, atol=1e-9)     # rad
    np.testing.assert_allclose(tau5, tau1, rtol=0, atol=1e-6)  # N m


def test_fast_rollout_matches_default_float32(runs):
    x0, _, tau0 = runs[jnp.float32, "default"]
    x, _, tau = runs[jnp.float32, "fast"]
    # float32 rounding of positions near 1.7 m is 1e-7 m; measured ~1e-6 m over the 250 steps
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-5)
    np.testing.assert_allclose(tau, tau0, rtol=1e-3, atol=1.0)  # N m, torques of ~1e3
    # and float32 agrees with float64 to the same level; it tracks (mm level)
    np.testing.assert_allclose(x, runs[jnp.float64, "default"][0], rtol=0, atol=1e-5)
    assert np.sqrt(np.mean(np.sum((x - runs["target"][jnp.float32]) ** 2, -1))) < 5e-3


def test_interpolation_cycle_of_one_period_is_the_default(runs):
    """The machinery of ``make_arm(ik_every=K)`` (scan over cycles, generator for the cycle at its
    start, IK at its first period, inner scan of the servo periods) at K = 1 is the default
    rollout up to rounding (float64)."""
    x0, q0, tau0 = runs[jnp.float64, "default"]
    x, q, tau = runs[jnp.float64, "cycle1"]
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-12)     # m
    np.testing.assert_allclose(q, q0, rtol=0, atol=1e-12)     # rad
    np.testing.assert_allclose(tau, tau0, rtol=0, atol=1e-8)  # N m


def test_ik_at_the_interpolation_cycle_tracks_as_the_default(runs):
    """IK every 3 periods (12 ms), servo every period, on the benchmark's 10 mm breathing motion
    (1 s, 250 periods: the last cycle is padded): the focus path differs from the default's by
    micrometres (measured 1.25e-2 mm), the RMS tracking error by less than 0.01 mm (measured
    +5.1e-3 mm of 2.63 mm: the joint velocity held over the cycle); joints by 1.5e-5 rad, torques
    by 1.1 N m of 4.6e3.  Float32 with ``fast`` (the GPU benchmark's variant) gives the float64
    path to float32 rounding (measured 5e-5 mm)."""
    x0, q0, tau0 = runs[jnp.float64, "default"]
    x, q, tau = runs[jnp.float64, "ik3"]
    tg = runs["target"][jnp.float64]
    assert x.shape == x0.shape == (2, N_STEPS, 3) and tau.shape == (2, N_STEPS, 6)
    rms = lambda y: np.sqrt(np.mean(np.sum((y - tg) ** 2, -1)))  # noqa: E731
    assert 1e-7 < np.max(np.abs(x - x0)) < 5e-5  # m: a different controller, the same path
    assert abs(rms(x) - rms(x0)) < 1e-5
    np.testing.assert_allclose(q, q0, rtol=0, atol=1e-4)  # rad
    np.testing.assert_allclose(tau, tau0, rtol=0, atol=10.0)  # N m
    # float32 + fast (GPU benchmark variant) against float64
    xf, _, _ = runs[jnp.float32, "fast_ik3"]
    np.testing.assert_allclose(xf, x, rtol=0, atol=1e-5)
    assert abs(rms(xf) - rms(x)) < 1e-5


def test_mul_m_on_the_dense_model_is_the_default_computation():
    """Dense model: mjx.mul_m is M @ acc, the very operation of mjx.full_m(m, d) @ acc, so the
    control period's jaxpr is the same (the sparse mul_m is checked against full_m below)."""
    m = arm.load_model()
    idx = arm.ids(m)
    a, b = arm.make_arm(), arm.make_arm(mass_mul="mul_m")
    d = jax.jit(lambda: mjx.forward(a.model, mjx.make_data(a.model, impl="jax").replace(
        qpos=jnp.asarray(arm.home_qpos(m)))))()
    st = arm.initial_state(d.site_xpos[idx.focus], d.qpos)
    g = arm.default_gains()

    def jaxpr(arm_):
        f = lambda dd, ss: arm.control(arm_.model, dd, ss, ss.gen.p + 0.01, dd.site_xmat[idx.focus],  # noqa: E731
                                       g, arm_.phys, idx, DT, arm_.opts)
        return str(jax.make_jaxpr(f)(d, st))

    assert jaxpr(a) == jaxpr(b)
    assert jaxpr(a) != jaxpr(arm.make_arm(dls_solve="spd"))  # (the comparison can tell)


# ---- the pieces ---------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-10), (np.float32, 1e-4)])
def test_spd_solve_matches_numpy(dtype, rtol):
    rng = np.random.default_rng(3)
    n, batch = 6, 200
    a = rng.normal(size=(batch, n, n))
    # SPD with condition numbers up to ~1e3 (J J^T + lambda^2 I of the arm: ~1e2)
    spd = a @ np.swapaxes(a, 1, 2) + np.logspace(-2, 0, batch)[:, None, None] * np.eye(n)
    b = rng.normal(size=(batch, n))
    ref = np.linalg.solve(spd, b[..., None])[..., 0]
    with jax.enable_x64(dtype == np.float64):
        x = np.asarray(jax.jit(arm.spd_solve)(jnp.asarray(spd, dtype), jnp.asarray(b, dtype)), float)
        x1 = np.asarray(arm.spd_solve(jnp.asarray(spd[0], dtype), jnp.asarray(b[0], dtype)), float)
    cond = np.linalg.cond(spd)
    err = np.linalg.norm(x - ref, axis=1) / np.linalg.norm(ref, axis=1)
    # relative error, scaled by the condition number beyond 10 (backward-stable LDL^T)
    assert np.all(err < rtol * np.maximum(1.0, cond / 10.0)), float(np.max(err / np.maximum(1.0, cond / 10.0)))
    np.testing.assert_allclose(x1, x[0], rtol=10 * rtol)  # unbatched call


def test_spd_solve_gradient_matches_linalg_solve():
    rng = np.random.default_rng(4)
    with jax.enable_x64(True):
        a = rng.normal(size=(6, 6))
        spd = jnp.asarray(a @ a.T + 0.1 * np.eye(6))
        b = jnp.asarray(rng.normal(size=6))
        w = jnp.asarray(rng.normal(size=6))
        f = lambda fn: lambda m, v: w @ fn(m + m.T, v)  # noqa: E731 (a symmetric matrix of m)
        g1 = jax.grad(f(arm.spd_solve), argnums=(0, 1))(spd / 2, b)
        g2 = jax.grad(f(jnp.linalg.solve), argnums=(0, 1))(spd / 2, b)
    for u, v in zip(g1, g2):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-9, atol=1e-12)


def test_sparse_model_mass_matrix_and_step_match_dense():
    """factor_m / solve_m (forward acceleration), the Euler integrator's implicit damping,
    full_m and mul_m of the sparse model against the dense one, float64."""
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        md = arm.put_model(arm.load_model(differentiable=True))
        ms = arm.put_model(arm.load_model(differentiable=True, jacobian="sparse"))
        assert not mjx.is_sparse(md) and mjx.is_sparse(ms)
        m = arm.load_model()
        q = jnp.asarray(arm.home_qpos(m) + rng.normal(0, 0.2, 6))
        v = jnp.asarray(rng.normal(0, 0.3, 6))
        ctrl = jnp.asarray(rng.uniform(-0.3, 0.3, 6) * m.actuator_ctrlrange[:, 1])
        acc = jnp.asarray(rng.normal(size=6))

        def run(mx):
            d = mjx.make_data(mx, impl="jax").replace(qpos=q, qvel=v, ctrl=ctrl)
            d = mjx.forward(mx, d)
            return (mjx.full_m(mx, d), mjx.full_m(mx, d) @ acc, mjx.mul_m(mx, d, acc), d.qacc,
                    mjx.step(mx, d).qvel)

        dense, sparse = (jax.tree.map(np.asarray, jax.jit(lambda mx=mx: run(mx))()) for mx in (md, ms))
    assert sparse[0].shape == (6, 6) and dense[0].shape == (6, 6)
    for a, b in zip(dense, sparse):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(sparse[2], sparse[1], rtol=1e-12, atol=1e-9)
    assert np.max(np.abs(dense[3])) > 0.1  # a real acceleration


def test_gradient_flows_through_fast_variant():
    """Reverse mode through one control period + mjx.step of the fast variant (sparse LDL^T in
    factor_m / solve_m and the implicit damping, spd_solve, mul_m): d/d(Kv, q) against central
    differences of the same compiled function, float64 (the default variant's rollout gradient
    is checked in test_arm.py)."""
    m = arm.load_model()
    idx = arm.ids(m)
    rng = np.random.default_rng(6)
    with jax.enable_x64(True):
        a = arm.make_arm(jnp.float64, fast=True)
        q_home = jnp.asarray(arm.home_qpos(m))
        v0 = jnp.asarray(rng.normal(0, 0.1, 6))
        d0 = jax.jit(lambda: mjx.forward(a.model, mjx.make_data(a.model, impl="jax").replace(qpos=q_home, qvel=v0)))()
        p_cmd = d0.site_xpos[idx.focus] + jnp.asarray([0.01, -0.005, 0.003])
        st = arm.initial_state(d0.site_xpos[idx.focus], q_home)

        def loss(kv, dq):  # the servo's position-loop gain acts within the one period
            g = arm.default_gains(0.0, 0.2, jnp.float64)._replace(kv_pos=kv)
            d = d0.replace(qpos=d0.qpos + dq)  # M(q), bias(q) of the step depend on dq
            tau, _, _ = arm.control(a.model, d, st, p_cmd, d0.site_xmat[idx.focus], g, a.phys, idx, DT, a.opts)
            d = mjx.step(a.model, d.replace(ctrl=tau))
            return 1e3 * (jnp.sum(d.qvel ** 2) + jnp.sum(d.qpos ** 2))

        args = (jnp.float64(20.0), jnp.asarray(rng.normal(0, 0.001, 6)))  # torques inside their limits
        vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1))).lower(*args).compile(FAST_COMPILE)
        _, (g_tau, g_q) = vg(*args)
        eps = 1e-5
        fd_tau = (vg(args[0] + eps, args[1])[0] - vg(args[0] - eps, args[1])[0]) / (2 * eps)
        e = jnp.eye(6)[2] * eps
        fd_q = (vg(args[0], args[1] + e)[0] - vg(args[0], args[1] - e)[0]) / (2 * eps)
        g_tau, g_q, fd_tau, fd_q = (float(v) for v in (g_tau, g_q[2], fd_tau, fd_q))
    assert abs(g_tau) > 1e-2 and abs(g_q) > 1e-2  # not vacuous
    assert g_tau == pytest.approx(fd_tau, rel=1e-5)
    assert g_q == pytest.approx(fd_q, rel=1e-5)


def test_options_are_validated_and_default_unchanged():
    a = arm.make_arm()
    assert a.opts == arm.ArmOptions() and a.opts.dls_solve == "linalg" and a.opts.mass_mul == "full_m"
    assert int(arm.load_model().opt.jacobian) == int(arm.JACOBIANS["auto"])  # the XML's
    f = arm.make_arm(fast=True)
    assert f.opts == arm.ArmOptions("spd", "mul_m")
    assert jax.tree.structure(a) != jax.tree.structure(f)  # static: jit retraces
    with pytest.raises(ValueError, match="dls_solve"):
        arm.ArmOptions(dls_solve="qr")
    # the lower-rate IK is its own choice, never part of fast; K = 1 is the default options
    assert a.opts.ik_every == 1 and f.opts.ik_every == 1 and arm.make_arm(ik_every=1).opts == a.opts
    k3 = arm.make_arm(fast=True, ik_every=3)
    assert k3.opts == arm.ArmOptions("spd", "mul_m", 3) and jax.tree.structure(k3) != jax.tree.structure(f)
    for bad in (0, -2, 1.5, True, "3"):
        with pytest.raises(ValueError, match="ik_every"):
            arm.ArmOptions(ik_every=bad)
        with pytest.raises(ValueError, match="substeps"):
            arm.ArmOptions(substeps=bad)
    with pytest.raises(KeyError):
        arm.load_model(jacobian="banded")


def test_physics_substeps_converge_and_track_as_the_default(runs):
    """``make_arm(substeps=S)``: S Euler steps of 4 ms / S per control period under the held
    torque.  The integration error of the 4 ms step is first order in the step h, so the focus
    path's change from S = 2 to 4 is about half that from 1 to 2 (asserted <= 0.7 of it); the
    tracking error (RMS over the 10 mm breathing motion) moves by far less than it is.  Measured
    (float64, 1 s): S 1 -> 2 -> 4 -> 8 moves the path by 1.7, 0.85, 0.43 um, the RMS from 2.6311
    to 2.6316, 2.6318, 2.6319 mm (the 4 ms step's own error ~3.4 um, extrapolated).  (Before x[k]
    was made FK(q[k]) the returned focus lagged by one physics step, 4 ms / S, which the
    differences between S included: 7.3, 3.6, 1.8 um.)"""
    x1, _, _ = runs[jnp.float64, "default"]
    x2, _, _ = runs[jnp.float64, "s2"]
    x4, q4, tau4 = runs[jnp.float64, "s4"]
    tg = runs["target"][jnp.float64]
    assert x4.shape == x1.shape == (2, N_STEPS, 3) and tau4.shape == (2, N_STEPS, 6)
    d12, d24 = np.max(np.abs(x2 - x1)), np.max(np.abs(x4 - x2))
    assert 0 < d24 <= 0.7 * d12
    rms = lambda y: np.sqrt(np.mean(np.sum((y - tg) ** 2, -1)))  # noqa: E731
    assert abs(rms(x4) - rms(x1)) < 0.05 * rms(x1)
    a = arm.make_arm(substeps=4)
    assert a.opts.substeps == 4 and float(a.model.opt.timestep) == pytest.approx(DT / 4)
    assert float(arm.make_arm().model.opt.timestep) == pytest.approx(DT)


# ---- the returned state: x[k] is the focus of q[k] ------------------------------------------------

@pytest.fixture(scope="module")
def plain_fk():
    """Focus positions by plain MuJoCo C forward kinematics (float64) of joint angles (..., 6)."""
    m = arm.load_model(differentiable=False)
    return functools.partial(ref.site_positions, m, arm.ids(m).focus)


# float64: MJX's and MuJoCo's FK of the same angles agree to round-off (measured 7e-16 m);
# float32: float32 kinematics of positions ~1.7 m from the base (eps 1.2e-7 relative), measured
# 5.5e-7 m.  A focus one physics step stale is off by |v| h: up to 50 um per 4 ms on this 10 mm
# breathing motion (measured before the fix: 50 / 25 / 12.5 um at S = 1 / 2 / 4).
FK_TOL = {jnp.float64: 1e-9, jnp.float32: 2e-6}  # m


@pytest.mark.parametrize("key", list(VARIANTS), ids=lambda k: f"{jnp.dtype(k[0]).name}-{k[1]}")
def test_returned_focus_is_the_forward_kinematics_of_the_returned_angles(runs, plain_fk, key):
    """Every variant's rollout (default, fast, unrolled, the interpolation-cycle scan at K = 1 and
    3, physics substeps 2 and 4; float64 and float32): x[b, k] equals the focus position of
    q[b, k] by plain MuJoCo C (``mj_kinematics``) for every trial b and period k, not that of the
    configuration one physics step earlier."""
    x, q, _ = runs[key]
    assert x.shape == (2, N_STEPS, 3) and q.shape == (2, N_STEPS, 6)
    err = np.max(np.linalg.norm(x - plain_fk(q), axis=-1))
    assert err < FK_TOL[key[0]], err
    # the check can tell: the arm moves by more than the tolerance per period
    assert np.max(np.linalg.norm(np.diff(x, axis=1), axis=-1)) > 10 * FK_TOL[key[0]]
