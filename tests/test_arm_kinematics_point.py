"""The configuration at which an ``mjx.Data``'s kinematics were computed (models/arm.py:
``kinematics_qpos``, used by ``ik_velocity``): ``mjx.step`` runs ``forward`` at the input qpos and
then integrates, so after a step site_xpos / xmat are those of q_kin = qpos - h qvel (Euler, hinge
joints), not of qpos.  Checked against plain MuJoCo C forward kinematics, float64.  (That a
rollout's returned focus x[k] is FK(q[k]) is checked for every arm variant in
tests/test_arm_fast.py.)"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mocomp.models import arm, trajgen

DT = 0.004


@pytest.fixture(scope="module")
def plain():
    return arm.load_model(differentiable=False)


def _fk(m, q):
    """Plain MuJoCo C kinematics at ``q``: (site_xpos, site_xmat, xpos, xmat), float64."""
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, float)
    mujoco.mj_kinematics(m, d)
    return d.site_xpos.copy(), d.site_xmat.copy(), d.xpos.copy(), d.xmat.copy()


def _period(model, phys, d, n):
    """``n`` physics steps as ``rollout``'s control period takes them (the torque d.ctrl held, the
    smooth end stops at every step)."""
    def one(_, dd):
        return mjx.step(model, dd.replace(qfrc_applied=arm.limit_torque(dd.qpos, dd.qvel, phys)))
    return jax.lax.fori_loop(0, n, one, d)


@pytest.fixture(scope="module")
def stepped(plain):
    """{S: (arm, data after one control period of ``make_arm(substeps=S)``'s physics)} for S = 1, 4
    from a moving start, float64: one compilation (the step count is an argument; XLA backend
    optimisation off, same HLO)."""
    rng = np.random.default_rng(0)
    q0 = arm.home_qpos(plain) + rng.normal(0, 0.05, 6)
    v0 = rng.normal(0, 0.3, 6)  # rad/s: the focus moves ~0.5 m/s, 2 mm per 4 ms
    tau = arm.gravity_torque(plain, q0) + rng.uniform(-0.2, 0.2, 6) * plain.actuator_ctrlrange[:, 1]
    out = {}
    with jax.enable_x64(True):
        arms = {s: arm.make_arm(jnp.float64, substeps=s) for s in (1, 4)}
        d = mjx.make_data(arms[1].model, impl="jax").replace(qpos=jnp.asarray(q0), qvel=jnp.asarray(v0),
                                                             ctrl=jnp.asarray(tau))
        run = jax.jit(_period).lower(arms[1].model, arms[1].phys, d, 1).compile(
            {"xla_backend_optimization_level": 0})
        for s, a in arms.items():
            out[s] = (a, run(a.model, a.phys, d, s))
    return out


@pytest.mark.parametrize("substeps", [1, 4])
def test_kinematics_of_a_stepped_data_are_those_of_qpos_minus_h_qvel(plain, stepped, substeps):
    """After ``mjx.step`` (S = 1: one 4 ms step; S = 4: the fourth 1 ms step of a period)
    site_xpos, site_xmat, xpos, xmat equal plain MuJoCo's FK at q_kin = qpos - h qvel (h the
    physics step) to float64 round-off (tolerance 1e-12 m / 1e-12; measured 2.2e-16), and differ
    from FK(qpos) by the step's motion (focus 2.1 / 0.52 mm at S = 1 / 4: the check can tell).
    (At a rollout's start, data from ``forward`` at rest, q_kin = qpos - h 0 = qpos.)"""
    with jax.enable_x64(True):
        a, d = stepped[substeps]
        assert float(a.model.opt.timestep) == pytest.approx(DT / substeps)
        q_kin = np.asarray(arm.kinematics_qpos(a.model, d))
        got = [np.asarray(v) for v in (d.site_xpos, d.site_xmat, d.xpos, d.xmat)]
        qpos = np.asarray(d.qpos)
    for g, r in zip(got, _fk(plain, q_kin)):
        np.testing.assert_allclose(g, r.reshape(g.shape), rtol=0, atol=1e-12)
    focus = arm.ids(plain).focus
    stale = np.linalg.norm(got[0][focus] - _fk(plain, qpos)[0][focus])
    assert stale > 1e-4 / substeps  # m: FK(qpos) is the next configuration, not this one


@pytest.mark.parametrize("substeps", [1, 4])
def test_ik_linearises_the_reference_pose_where_the_kinematics_are(plain, stepped, substeps):
    """``ik_velocity`` after a step, the generator at rest at the joint reference's own pose
    (position and orientation of FK(q_ref), plain MuJoCo): the drift correction sees the pose of
    q_ref to second order in q_ref - q_kin (|q_ref - q_kin| ~ 1e-3 rad: measured |qd| 0.9e-5 /
    1.6e-5 rad/s at S = 1 / 4), not the first-order error J (qpos - q_kin) = J h qvel that
    linearising about qpos with the kinematics of q_kin left (what it would command: 2.2e-2 /
    5.5e-3 rad/s; asserted |qd| below 2 % of it, measured 0.04 % / 0.3 %)."""
    rng = np.random.default_rng(10 + substeps)
    idx = arm.ids(plain)
    with jax.enable_x64(True):
        a, d = stepped[substeps]
        q_kin = arm.kinematics_qpos(a.model, d)
        q_ref = q_kin + jnp.asarray(rng.normal(0, 5e-4, 6))
        xr, rr, _, _ = _fk(plain, np.asarray(q_ref))
        g = arm.default_gains(dtype=jnp.float64)
        z = jnp.zeros(3)
        st = arm.TrackState(gen=trajgen.TrajGenState(p=jnp.asarray(xr[idx.focus]), v=z, a=z),
                            q_ref=q_ref, qd_ref=jnp.zeros(6))
        r0 = jnp.asarray(rr[idx.focus].reshape(3, 3))
        qd = np.asarray(arm.ik_velocity(a.model, d, st, st.gen, r0, g, idx, a.opts))
        # what the first-order error of the old linearisation point (qpos) would command
        jp, jr = mjx.jac(a.model, d, d.site_xpos[idx.focus], idx.linac)
        jac = jnp.concatenate([jp.T, jr.T], axis=0)
        qd_old_err = np.asarray(arm.dls(jac, g.k_task * (jac @ (d.qpos - q_kin)), g.damping_dls))
    assert np.linalg.norm(qd_old_err) > 1e-3 / substeps  # rad/s (the test can tell)
    assert np.linalg.norm(qd) < 0.02 * np.linalg.norm(qd_old_err)


def test_kinematics_qpos_refuses_quaternion_joints_and_other_integrators():
    """The identity needs qpos_new = qpos + h qvel_new: hinge / slide joints (the arm has six
    hinges) and the Euler integrator."""
    assert np.all(arm.load_model().jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    free = mujoco.MjModel.from_xml_string(
        '<mujoco><option integrator="Euler"/><worldbody><body><freejoint/>'
        '<geom size="0.1"/></body></worldbody></mujoco>')
    rk4 = mujoco.MjModel.from_xml_string(
        '<mujoco><option integrator="RK4"/><worldbody><body><joint type="hinge"/>'
        '<geom size="0.1" pos="0.2 0 0"/></body></worldbody></mujoco>')
    for m, what in ((free, "hinge"), (rk4, "Euler")):
        mx = mjx.put_model(m, impl="jax")
        with pytest.raises(ValueError, match=what):
            arm.kinematics_qpos(mx, mjx.make_data(mx, impl="jax"))
