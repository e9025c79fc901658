"""The radiosurgery arm (models/arm.py, models/mjcf/arm6.xml): Schweikard et al. (2000),
"Accuracy of Motion Tracking" and Discussion.  Short rollouts only (one shared compilation)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mocomp.models import arm, trajgen

import reference as ref


@pytest.fixture(scope="module")
def plain():
    return arm.load_model(differentiable=False)


# ---- independent forward kinematics (NumPy product of the body frames) ------------------------

def _quat_to_mat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _axis_angle(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _fk_numpy(m, q, site):
    """World pose of ``site``: T = prod_b [body offset] [rotation about the joint axis through the
    joint anchor], composed from the model's raw body frames (no MuJoCo kinematics call)."""
    chain = []
    b = m.site_bodyid[site]
    while b != 0:
        chain.append(b)
        b = m.body_parentid[b]
    r, p = np.eye(3), np.zeros(3)
    for b in reversed(chain):
        p = p + r @ m.body_pos[b]
        r = r @ _quat_to_mat(m.body_quat[b])
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            rj = _axis_angle(m.jnt_axis[j], q[m.jnt_qposadr[j]])
            anchor = m.jnt_pos[j]
            p = p + r @ (anchor - rj @ anchor)
            r = r @ rj
    return p + r @ m.site_pos[site], r @ _quat_to_mat(m.site_quat[site])


def test_forward_kinematics_matches_numpy_product_of_transforms(plain):
    rng = np.random.default_rng(0)
    d = mujoco.MjData(plain)
    i = arm.ids(plain)
    for _ in range(20):
        q = rng.uniform(plain.jnt_range[:, 0], plain.jnt_range[:, 1])
        d.qpos[:] = q
        mujoco.mj_kinematics(plain, d)
        for s in (i.focus, i.beam):
            p, r = _fk_numpy(plain, q, s)
            np.testing.assert_allclose(d.site_xpos[s], p, atol=1e-9)
            np.testing.assert_allclose(d.site_xmat[s].reshape(3, 3), r, atol=1e-9)
    # the model is what the XML says: 160 kg LINAC, beam down at the treatment pose
    assert plain.body_mass[i.linac] == pytest.approx(160.0)
    _, r = arm.focus_pose(plain, arm.home_qpos(plain))
    np.testing.assert_allclose(r[:, 0], [0, 0, -1], atol=1e-6)


def test_mjx_step_matches_plain_mujoco():
    m = arm.load_model(differentiable=True)
    assert not m.jnt_limited.any()
    mx = arm.put_model(m)
    rng = np.random.default_rng(1)
    q0 = arm.home_qpos(m) + rng.normal(0, 0.05, m.nq)
    v0 = rng.normal(0, 0.1, m.nv)
    ctrl = rng.uniform(-0.3, 0.3, m.nu) * m.actuator_ctrlrange[:, 1]
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = q0, v0, ctrl
    n = 50
    for _ in range(n):
        mujoco.mj_step(m, d)
    assert d.nefc == 0  # constraint-free, as grad through mjx.step requires
    dx = mjx.make_data(mx, impl="jax").replace(qpos=jnp.asarray(q0, jnp.float32),
                                               qvel=jnp.asarray(v0, jnp.float32),
                                               ctrl=jnp.asarray(ctrl, jnp.float32))
    step = jax.jit(lambda dd: mjx.step(mx, dd))
    for _ in range(n):
        dx = step(dx)
    # float32 MJX vs float64 MuJoCo over 50 steps (0.2 s) of a moving heavy arm
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-5)  # measured ~1e-7
    assert np.max(np.abs(d.qpos - q0)) > 1e-2  # it did move (the comparison is not vacuous)


# ---- closed-loop rollouts: one compiled batch (static target, ramp) ----------------------------

DT = 0.004
N_STEPS = 1250  # 5 s


@pytest.fixture(scope="module")
def rollouts(plain):
    """Static 2 cm target step (no latency) and a 6 mm/s ramp through the whole
    chain (pipeline latency, the Table 1 generator time constant, the KR 240-class servo)."""
    q0 = arm.home_qpos(plain)
    x0, _ = arm.focus_pose(plain, q0)
    t = np.arange(N_STEPS) * DT
    tg = np.zeros((2, N_STEPS, 3)) + x0
    tg[0, :, 0] += 0.015
    tg[0, :, 1] -= 0.010
    v = 6e-3
    tg[1, :, 1] += v * np.clip(t - 0.5, 0.0, None)
    g_step = arm.gain_values(0.0, 0.22)
    g_ramp = arm.gain_values(trajgen.PipelineLatency().total_s(), 0.22)
    gains = arm.TrackGains(**{k: jnp.asarray([g_step[k], g_ramp[k]], jnp.float32) for k in g_step})
    a = arm.make_arm()
    run = jax.jit(jax.vmap(lambda tt, gg: arm.rollout(a, tt, jnp.asarray(q0, jnp.float32), gg,
                                                      jnp.asarray(x0, jnp.float32))))
    x, q, tau = run(jnp.asarray(tg, jnp.float32), gains)
    return {"g_ramp": g_ramp, "t": t, "target": tg, "x": np.asarray(x, float), "q": np.asarray(q, float),
            "tau": np.asarray(tau, float), "v": v, "torque_max": np.asarray(a.phys.torque_max)}


def test_static_target_is_reached(rollouts):
    x, tg = rollouts["x"][0], rollouts["target"][0]
    e = np.linalg.norm(x - tg, axis=1)
    assert e[0] > 0.017  # started 18 mm away
    # after 2 s the error is at the controller's own (float32) resolution: < 0.02 mm
    assert np.max(e[500:]) < 2e-5
    assert np.all(np.abs(rollouts["tau"][0]) <= rollouts["torque_max"] + 1e-3)


def test_ramp_lag_is_the_chain_of_latency_generator_and_servo(rollouts):
    """MJX arm on a 6 mm/s ramp against the closed-form ramp lag L + T + 1 / Kv of its stages and
    against the reduced NumPy model of the chain (arm.pipeline_response, dynamics cancelled)."""
    g, x, tg, t, v = rollouts["g_ramp"], rollouts["x"][1], rollouts["target"][1], rollouts["t"], rollouts["v"]
    total = arm.predicted_ramp_lag_s(g)["total_s"]
    keep = t > 0.5 + 6 * total  # steady ramp
    lag = arm.lag_s(x[keep, 1], tg[keep, 1], DT)
    # the arm's own dynamics (computed torque on 4 ms stale terms, float32) add < 5 ms
    assert lag == pytest.approx(total, abs=0.005)
    assert np.mean(tg[keep, 1] - x[keep, 1]) == pytest.approx(v * total, rel=0.03)
    y = arm.pipeline_response(tg[:, 1] - tg[0, 1], DT, g) + tg[0, 1]
    assert np.max(np.abs(y[keep] - x[keep, 1])) < 2e-5  # 0.02 mm
    # off-axis (orientation / other axes) the error stays below 0.05 mm
    assert np.max(np.abs(x[keep][:, [0, 2]] - tg[keep][:, [0, 2]])) < 5e-5


def test_rollout_focus_is_the_forward_kinematics_of_its_joint_angles(rollouts, plain):
    """x[k] = FK(q[k]) (plain MuJoCo C ``mj_kinematics``) at every period of both float32
    rollouts: float32 rounding, tolerance 2e-6 m (a focus one 4 ms period stale would be off by
    v dt = 24 um on the ramp; every arm variant is checked in test_arm_fast.py)."""
    fk = ref.site_positions(plain, arm.ids(plain).focus, rollouts["q"])
    assert np.max(np.linalg.norm(rollouts["x"] - fk, axis=-1)) < 2e-6


# ---- offline kinematic check ------------------------------------------------------------------

def test_envelope_check_passes_at_treatment_pose_and_flags_bad_targets(plain):
    q0 = arm.home_qpos(plain)
    x0, _ = arm.focus_pose(plain, q0)
    ok = arm.check_envelope(plain, q0, arm.envelope_points(x0, arm.ENVELOPE_M))
    assert ok.ok and ok.points.shape[0] > 20
    far = arm.check_envelope(plain, q0, [x0 + np.array([3.0, 0.0, 0.0])])  # beyond the reach
    assert not far.ok and not far.reachable[0] and far.residual_m[0] > 0.1
    floor = arm.check_envelope(plain, q0, [x0 * np.array([1.0, 1.0, 0.0]) + [0, 0, -0.25]])
    # focus 25 cm under the floor: reachable by IK, but the LINAC then penetrates the floor
    assert floor.reachable[0] and not floor.collision_free[0] and not floor.ok


def test_self_collision_is_detected(plain):
    q = arm.home_qpos(plain)
    assert arm.collisions(plain, q) == []
    q[1], q[2] = 0.0, 2.0  # elbow folded: the forearm swings into the upper arm
    pairs = {frozenset(c[:2]) for c in arm.collisions(plain, q)}
    assert frozenset(("upper_arm", "forearm")) in pairs


# ---- latency prediction and config validation --------------------------------------------------

@pytest.mark.parametrize("n_shape, ratio", [(1, 0.05), (2, 0.3)])
def test_nlms_removes_most_of_the_lag_on_breathing_motion(n_shape, ratio):
    """Lujan shape -b cos^(2n)(pi t / tau - phi): n = 1 is one sinusoid (exactly predictable by a
    linear filter), n = 2 has three harmonics (nLMS converges more slowly: a weaker bound)."""
    rate, h = 25.0, 8  # 0.32 s ahead at 25 Hz
    t = np.arange(1000) / rate
    z = -10.0 * np.cos(np.pi * t / 4.5 - 0.3) ** (2 * n_shape)
    p = np.asarray(arm.nlms_predict(jnp.asarray(z, jnp.float32), 12, h, 0.3), float)
    e_pred = p[500:-h] - z[500 + h:]
    e_hold = z[500:-h] - z[500 + h:]  # no prediction: the newest sample
    assert np.sqrt(np.mean(e_pred ** 2)) < ratio * np.sqrt(np.mean(e_hold ** 2))


# ---- differentiability, beam-axis error ------------------------------------------------------

@pytest.mark.parametrize("ik_every, substeps", [(1, 1), (3, 1), (1, 2)])
def test_grad_through_rollout_matches_central_difference(plain, ik_every, substeps):
    """d/dT of the squared tracking error of a 25-step (0.1 s) rollout, batch 1, float64:
    reverse mode through lax.scan of control + mjx.step against a central difference of the same
    compiled function (one compilation, backend optimisation off).  ``ik_every`` = 3: the IK at
    the 12 ms interpolation cycle (``arm.rollout``; 25 periods = 8 cycles + a padded one), the
    scan over cycles with the servo periods' inner scan differentiated the same way.  ``substeps``
    = 2: two physics steps of 2 ms per period (the inner scan of ``make_arm(substeps=2)``)."""
    q0 = arm.home_qpos(plain)
    x0, _ = arm.focus_pose(plain, q0)
    t = np.arange(25) * DT
    with jax.enable_x64(True):
        a = arm.make_arm(jnp.float64, ik_every=ik_every, substeps=substeps)
        tg = jnp.asarray(x0 + np.stack([0.01 * t + 0.002, 0.02 * t, 0.0 * t], 1), jnp.float64)
        qj = jnp.asarray(q0, jnp.float64)

        def loss(tau):
            g = arm.default_gains(0.02, 0.1, jnp.float64)._replace(tau_s=tau)
            x, _, _ = arm.rollout(a, tg, qj, g)
            return 1e6 * jnp.sum((x - tg) ** 2)  # mm^2

        tau0, eps = 0.1, 1e-4
        # XLA CPU backend optimisation off: same HLO and equations, a fraction of the compile time
        vg = jax.jit(jax.value_and_grad(loss)).lower(jnp.float64(tau0)).compile(
            {"xla_backend_optimization_level": 0})
        _, grad = vg(jnp.float64(tau0))
        fd = (float(vg(jnp.float64(tau0 + eps))[0]) - float(vg(jnp.float64(tau0 - eps))[0])) / (2 * eps)
    assert abs(float(grad)) > 10.0  # the filter matters (not a vacuous zero gradient)
    # central difference error O(eps^2 f''') + round-off 1e-16 f / eps: measured agreement ~1e-7
    assert float(grad) == pytest.approx(fd, rel=1e-5)


def test_beam_axis_distance_ignores_depth(plain):
    q0 = arm.home_qpos(plain)
    x0, r = arm.focus_pose(plain, q0)
    u = r[:, 0]  # beam direction (straight down at the treatment pose)
    perp = np.cross(u, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    pts = np.stack([x0, x0 + 0.02 * u, x0 - 0.03 * u, x0 + 0.004 * perp, x0 + 0.004 * perp + 0.01 * u])
    d = arm.beam_axis_distance(plain, np.repeat(q0[None], 5, 0), pts)
    np.testing.assert_allclose(d, [0.0, 0.0, 0.0, 0.004, 0.004], atol=1e-9)
