"""The robotic radiosurgery gantry of Schweikard et al. (2000) in MuJoCo / MJX.

Paper ("Accuracy of Motion Tracking"): "The weight of the linear accelerator causes large
inertial forces"; following a needle pointer on a motion table (linear motion, 20 mm, 3 / 6 /
10 mm/s) the robot lags by 0.30-0.33 s and the RMS error is 0.9 / 1.8 / 2.8 mm (Table 1); on
breathing "typical respiratory velocity of 2-4 mm/sec results in a (systematic) lag between 1 and
2 mm"; "the compensating motions are limited to 5 cm.  The workspace is analyzed by an off-line
kinematic simulation program" (Discussion).

Model (``models/mjcf/arm6.xml``): a 6R industrial arm (KR 240 class) carrying a 160 kg LINAC; the
beam axis is site "beam" (+x), the aimed point is site "focus"; the target is a mocap body.

Differentiable variant.  ``jax.grad`` through ``mjx.step`` fails in the constraint solver's
while-loop whenever the model has constraint rows, active or not, so ``load_model(differentiable=
True)`` disables constraints and contacts and removes the limit rows; joint limits come back as a
stiff smooth spring beyond each limit (``limit_torque``) and the controller keeps its joint
reference inside the range with a margin.  The plain model keeps the real limits and contacts for
viewing and for the kinematic check (``check_envelope``).

Controller (one update per control period, 250 Hz = the XML's time step; ``make_arm(ik_every=K)``
runs step 4 once per interpolation cycle of K periods, ``make_arm(substeps=S)`` integrates each
period in S physics steps, ``rollout``), the chain a tracked target
goes through -- the robot's lag comes from these stages, not from a fitted lag model:

1. pipeline latency L: the generator acts on the target position of L seconds ago (fractional,
   by interpolation, ``delay_signal``), the sum of the mean latencies of the chain
   (``trajgen.PipelineLatency``: IR tracking at 60 Hz, half a frame of sample age + one frame of
   processing = 25 ms; the robot's 12 ms command cycle, one cycle of transfer + half a cycle of
   hold = 18 ms; L = 43 ms);
2. envelope clip: the command stays within 5 cm of the nominal target (``clip_envelope``);
3. online trajectory generator (``models.trajgen``): a jerk-limited third-order filter toward the
   latest command, per Cartesian axis, with smooth velocity / acceleration / jerk limits; ramp lag
   T (``TrackGains.tau_s``), the ONE parameter fitted to Table 1 (``fit_generator_tau``);
4. differential inverse kinematics: damped least squares on the focus site's 6 x 6 Jacobian J
   (``mjx.jac``) of the generator's velocity, plus a drift correction of the joint reference's own
   pose -- the focus pose FK(q_kin) plus J(q_kin) (q_ref - q_kin), the first-order Taylor
   expansion of FK(q_ref) about the configuration q_kin at which the ``mjx.Data``'s kinematics
   were computed (``kinematics_qpos``; error second order in q_ref - q_kin): the IK closes no
   loop around the servo, as a robot's IK does not; the LINAC orientation is held --, integrated
   into a joint reference;
5. joint servo: cascaded position loop Kv and velocity loop w_v through computed torque,
   tau = M w_v (Kv (q_ref - q) + k_ff qd_ref - qd) + bias + joint damping, clipped to the joint
   torque limits; with k_ff = 0 a ramp is followed with the error V / Kv.  The joint state (q, qd)
   is the current one; the kinematics and dynamics terms (J, the focus pose, M, bias) come from the
   last physics step's ``mjx.Data``, i.e. were computed at that step's start, one physics step h
   before (4 ms; 4 ms / S with ``substeps`` S): at q_kin = q - h qd (``kinematics_qpos``).

Parameters (``KR240``; every one an input except T):

* KUKA KR 240 R2900 class (the CyberKnife's arm; the paper's GM Fanuc 430 is of the same payload
  class): rated payload 240 kg (the 160 kg LINAC is within it), pose repeatability +-0.06 mm
  (ISO 9283), axis speeds about 100-200 deg/s (KR QUANTEC specification): at the focus ~1.7 m
  from A1 the joint speeds allow metres per second, so the generator's velocity limit is KRL's
  Cartesian CP limit, 2 m/s.  The datasheet gives no Cartesian acceleration or jerk limit: a_max =
  2 m/s^2, j_max = 20 m/s^3 are assumptions (reported peaks in Table 1 and breathing stay far below
  them: the limits do not shape the lag at these speeds).
* Joint servo: position-loop gain Kv = 20 1/s (a 3 Hz position loop, about a third of the ~10 Hz
  first structural mode of 200-240 kg-class arms, the usual rule for heavy industrial robots),
  velocity loop w_v = 4 Kv = 80 rad/s (critically damped pair), no velocity feed-forward
  (k_ff = 0): the classical following error V / Kv = 50 ms.  The generator's inner loops run at the
  servo's bandwidth (k_vel = Kv, k_acc = w_v).  These are class values, not KUKA-published ones.
* Latencies: IR tracking 60 Hz (the paper's IGT FlashPoint 5000 class; "60+ Hz"),
  KUKA RSI command cycle 12 ms (IPO mode; 4 ms in IPO_FAST).

The closed loop from the target to the focus is thus, on a ramp, a lag of L + T + 1 / Kv, and near
the turning points of the motion table the third-order generator and the servo turn earlier than
a pure delay would: the best-shift lag falls slightly with speed.  ``pipeline_response`` is the
reduced NumPy model of the chain (the arm's dynamics cancelled as computed torque cancels them),
on which ``fit_generator_tau`` fits T; the MJX rollouts then give the reported numbers.

Radiosurgical error: ``beam_errors`` gives the distance of a target from the beam's central axis
(what a pencil beam misses by) beside the distance from the focus (plain MuJoCo FK of the joint
angles a rollout returns).  Latency predictors for breathing beyond ``nlms_predict`` (the
wavelet-LMS) live in ``models.resp_predictors``.

Positions are in metres inside this module; experiments convert from millimetres.
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import mjx_util, trajgen
from .mjx_util import mjx

XML_PATH = Path(__file__).resolve().parent / "mjcf" / "arm6.xml"
MM = 1e-3
ENVELOPE_M = 0.05  # Discussion: "the compensating motions are limited to 5 cm"


# ---- model ------------------------------------------------------------------------------------

JACOBIANS = {"dense": mujoco.mjtJacobian.mjJAC_DENSE, "sparse": mujoco.mjtJacobian.mjJAC_SPARSE,
             "auto": mujoco.mjtJacobian.mjJAC_AUTO}


def load_model(differentiable: bool = True, xml_path: str | Path = XML_PATH,
               jacobian: str | None = None, substeps: int = 1) -> mujoco.MjModel:
    """The arm's MjModel.  ``differentiable`` removes every constraint row (module docstring).

    ``jacobian`` ("dense", "sparse", "auto"; None keeps the XML's, auto) sets ``opt.jacobian``,
    the storage of the mass matrix in MJX: with "sparse" MJX factorises and solves M (in
    ``factor_m`` / ``solve_m``, also in the Euler integrator's implicit damping) by its pure-JAX
    tree LDL^T (gathers and scatter-adds, no linear-algebra custom call) instead of a dense
    Cholesky (``jax.scipy.linalg.cho_factor`` / ``cho_solve``).  Same equations, other rounding
    (auto is dense at nv = 6 except on a TPU).

    ``substeps`` divides the time step (the physics step of ``make_arm(substeps=S)``; the control
    period stays the XML's time step)."""
    m = mjx_util.load_model(xml_path, differentiable)
    if jacobian is not None:
        m.opt.jacobian = JACOBIANS[jacobian]
    if substeps != 1:
        m.opt.timestep = m.opt.timestep / substeps
    return m


put_model = mjx_util.put_model


class Ids(NamedTuple):
    """Static indices (Python ints) of the named model elements."""

    focus: int
    beam: int
    linac: int


def ids(m: mujoco.MjModel) -> Ids:
    site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    return Ids(focus=site("focus"), beam=site("beam"), linac=body("linac"))


def home_qpos(m: mujoco.MjModel) -> np.ndarray:
    """Treatment pose (keyframe "home"): beam vertical, focus on the couch."""
    return np.array(m.key("home").qpos, float)


def focus_pose(m: mujoco.MjModel, q) -> tuple[np.ndarray, np.ndarray]:
    """(focus position, LINAC frame rotation) at joint angles ``q`` (plain MuJoCo FK)."""
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    i = ids(m)
    return d.site_xpos[i.focus].copy(), d.site_xmat[i.focus].reshape(3, 3).copy()


def gravity_torque(m: mujoco.MjModel, q) -> np.ndarray:
    """Joint torques (N m) that hold the arm at rest at ``q``: ``qfrc_bias`` at zero velocity
    (plain MuJoCo)."""
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    return d.qfrc_bias.copy()


class ArmPhysics(NamedTuple):
    """Limits read from the plain XML (array leaves)."""

    q_min: jax.Array          # rad, joint range
    q_max: jax.Array
    torque_max: jax.Array     # N m, actuator ctrlrange (symmetric)
    damping: jax.Array        # N m s/rad, joint damping (compensated by the controller)
    limit_stiffness: jax.Array  # N m/rad, smooth end stop beyond the range (MJX variant)
    limit_damping: jax.Array    # N m s/rad


def default_physics(m: mujoco.MjModel | None = None, dtype=jnp.float32) -> ArmPhysics:
    m = m if m is not None else load_model(differentiable=False)
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return ArmPhysics(q_min=f(m.jnt_range[:, 0]), q_max=f(m.jnt_range[:, 1]),
                      torque_max=f(m.actuator_ctrlrange[:, 1]), damping=f(m.dof_damping),
                      limit_stiffness=f(2e5), limit_damping=f(2e3))


def limit_torque(q: jax.Array, v: jax.Array, phys: ArmPhysics) -> jax.Array:
    """Smooth stand-in for the joint-limit rows: a stiff spring-damper beyond each limit."""
    over = jax.nn.relu(q - phys.q_max)
    under = jax.nn.relu(phys.q_min - q)
    engaged = (over > 0) | (under > 0)
    return phys.limit_stiffness * (under - over) - jnp.where(engaged, phys.limit_damping * v, 0.0)


# ---- controller -------------------------------------------------------------------------------

class TrackGains(NamedTuple):
    """Tracking controller parameters (array leaves).  Only ``tau_s`` is fitted to Table 1; the
    rest are inputs (``default_gains`` says where each comes from)."""

    latency_s: jax.Array    # L, target-to-generator pipeline latency (s; trajgen.PipelineLatency)
    tau_s: jax.Array        # T, the trajectory generator's position-loop time constant (s; fitted)
    k_vel: jax.Array        # 1/s, generator velocity loop
    k_acc: jax.Array        # 1/s, generator acceleration loop
    v_max: jax.Array        # m/s, generator velocity limit (per Cartesian axis)
    a_max: jax.Array        # m/s^2
    j_max: jax.Array        # m/s^3
    kv_pos: jax.Array       # 1/s, joint position-loop gain Kv (servo)
    omega_vel: jax.Array    # rad/s, joint velocity-loop bandwidth (servo)
    k_ff: jax.Array         # velocity feed-forward of the joint reference into the velocity loop (0-1)
    k_task: jax.Array       # 1/s, drift correction of the differential IK against its own reference
    damping_dls: jax.Array  # lambda of the damped least squares (m or rad)
    q_margin: jax.Array     # rad, the joint reference stays this far inside the range
    envelope_m: jax.Array   # m, compensation envelope about the nominal target


# Inputs of the controller (KR 240 class; module docstring "Parameters" says where they come from)
KR240 = {"v_max": 2.0, "a_max": 2.0, "j_max": 20.0, "kv_pos": 20.0, "omega_vel": 80.0, "k_ff": 0.0,
         "k_vel": 20.0, "k_acc": 80.0}


def gain_values(latency_s: float = 0.0, tau_s: float = 0.2, **kw) -> dict:
    """The ``TrackGains`` fields as floats: the KR 240-class inputs ``KR240`` (overridable by
    keyword), pipeline latency L and generator time constant T (the one parameter fitted to
    Table 1)."""
    vals = {**KR240, "k_task": 8.0, "damping_dls": 0.05, "q_margin": 0.05, "envelope_m": ENVELOPE_M, **kw,
            "latency_s": latency_s, "tau_s": tau_s}
    unknown = set(vals) - set(TrackGains._fields)
    if unknown:
        raise ValueError(f"unknown gain(s) {sorted(unknown)}; allowed: {list(TrackGains._fields)}")
    return {k: float(vals[k]) for k in TrackGains._fields}


def default_gains(latency_s: float = 0.0, tau_s: float = 0.2, dtype=jnp.float32, **kw) -> TrackGains:
    """``gain_values`` as a ``TrackGains`` of ``dtype`` arrays."""
    return TrackGains(**{k: jnp.asarray(v, dtype) for k, v in gain_values(latency_s, tau_s, **kw).items()})


def generator_params(g: TrackGains) -> trajgen.TrajGenParams:
    return trajgen.TrajGenParams(tau_s=g.tau_s, k_vel=g.k_vel, k_acc=g.k_acc, v_max=g.v_max,
                                 a_max=g.a_max, j_max=g.j_max)


class TrackState(NamedTuple):
    gen: trajgen.TrajGenState  # Cartesian reference of the trajectory generator
    q_ref: jax.Array   # (6,) joint reference (rad)
    qd_ref: jax.Array  # (6,) joint velocity reference (rad/s)


def delay_signal(x: jax.Array, dt, latency_s) -> jax.Array:
    """x(t - L) on the sample grid of ``x`` (T, ...) by linear interpolation, held at x[0] before
    the start; fractional and differentiable in L."""
    t = jnp.arange(x.shape[0], dtype=x.dtype) * dt
    tq = jnp.clip(t - latency_s, 0.0, None)
    flat = x.reshape(x.shape[0], -1)
    out = jax.vmap(lambda col: jnp.interp(tq, t, col), in_axes=1, out_axes=1)(flat)
    return out.reshape(x.shape)


def clip_envelope(p: jax.Array, center: jax.Array, radius) -> jax.Array:
    """Limit the command to a ball of ``radius`` about ``center`` (Discussion: 5 cm)."""
    d = p - center
    n = jnp.sqrt(jnp.sum(d * d) + 1e-18)
    return center + d * jnp.minimum(1.0, radius / n)


def orientation_error(r: jax.Array, r0: jax.Array) -> jax.Array:
    """Rotation vector (small-angle) taking frame ``r`` to ``r0``: 0.5 sum_i r_i x r0_i."""
    return 0.5 * jnp.sum(jnp.cross(r.T, r0.T), axis=0)


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x = a^-1 b for a symmetric positive definite ``a`` (..., n, n) and ``b`` (..., n): an LDL^T
    factorisation and the two triangular solves written out entry by entry (Python loops over the
    n (n + 1) / 2 entries of the lower triangle, n small), so that XLA compiles it to fused
    elementwise code -- no linear-algebra custom call (LU / Cholesky of cuSolver or LAPACK) for
    a tiny matrix.  Reads only the lower triangle of ``a``; no pivoting (``a`` must be SPD, as
    J J^T + lambda^2 I is).  Differentiable; vmaps."""
    n = a.shape[-1]
    el = [[None] * n for _ in range(n)]   # unit lower triangular factor, below the diagonal
    dg = [None] * n                       # the diagonal D
    for j in range(n):
        dg[j] = a[..., j, j] - sum(el[j][k] * el[j][k] * dg[k] for k in range(j))
        inv = 1.0 / dg[j]
        for i in range(j + 1, n):
            el[i][j] = (a[..., i, j] - sum(el[i][k] * el[j][k] * dg[k] for k in range(j))) * inv
    y = [None] * n                        # L y = b
    for i in range(n):
        y[i] = b[..., i] - sum(el[i][k] * y[k] for k in range(i))
    x = [None] * n                        # L^T x = D^-1 y
    for i in reversed(range(n)):
        x[i] = y[i] / dg[i] - sum(el[k][i] * x[k] for k in range(i + 1, n))
    return jnp.stack(x, axis=-1)


def dls(jac: jax.Array, v: jax.Array, lam, solve: str = "linalg") -> jax.Array:
    """Damped least squares qd = J^T (J J^T + lambda^2 I)^-1 v; ``solve``: "linalg"
    (``jnp.linalg.solve``, LU) or "spd" (``spd_solve``, the same system by unrolled LDL^T)."""
    jjt = jac @ jac.T + lam ** 2 * jnp.eye(jac.shape[0], dtype=jac.dtype)
    if solve == "spd":
        return jac.T @ spd_solve(jjt, v)
    if solve != "linalg":
        raise ValueError(f"dls solve must be 'linalg' or 'spd', not {solve!r}")
    return jac.T @ jnp.linalg.solve(jjt, v)


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class ArmOptions:
    """Compile-time choices of how ``control`` / ``rollout`` compute the controller (a static
    pytree node: no leaves, part of the tree structure, so jit retraces when they change).

    dls_solve: "linalg" (default, ``jnp.linalg.solve``) or "spd" (``spd_solve``) for the DLS
      6 x 6 system;
    mass_mul:  "full_m" (default, ``mjx.full_m(model, d) @ acc``) or "mul_m" (``mjx.mul_m(model,
      d, acc)``, no dense M built when the model is sparse) for M(q) acc of the computed torque;
    ik_every:  K >= 1 control periods per update of the differential IK (``rollout``, module
      docstring step 4: the IK at an interpolation cycle of K dt, the joint servo at every period).
      1 (default) is the original controller; K > 1 changes the result (a lower-rate IK), the
      other two options do not;
    substeps:  S >= 1 physics steps (``mjx.step``) per control period (``make_arm(substeps=S)``:
      the model's time step is the 4 ms servo period / S; ``rollout``'s "Physics substeps"): the
      servo's torque is held over them (zero-order hold), the smooth end stops act at every one.
      1 (default) is the original model; S > 1 integrates the same arm under the same 250 Hz
      controller more finely (a changed result: converges as S grows)."""

    dls_solve: str = "linalg"
    mass_mul: str = "full_m"
    ik_every: int = 1
    substeps: int = 1

    def __post_init__(self):
        if self.dls_solve not in ("linalg", "spd"):
            raise ValueError(f"dls_solve must be 'linalg' or 'spd', not {self.dls_solve!r}")
        if self.mass_mul not in ("full_m", "mul_m"):
            raise ValueError(f"mass_mul must be 'full_m' or 'mul_m', not {self.mass_mul!r}")
        for name in ("ik_every", "substeps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, not {v!r}")


def initial_state(x0: jax.Array, q0: jax.Array) -> TrackState:
    """Controller at rest: generator and reference at the focus ``x0``, joint reference ``q0``."""
    z = jnp.zeros_like(x0)
    return TrackState(gen=trajgen.TrajGenState(p=x0, v=z, a=z), q_ref=q0, qd_ref=jnp.zeros_like(q0))


def _check_kinematics_model(model) -> None:
    """``kinematics_qpos``'s assumptions, static fields of the model: hinge / slide joints only
    (qpos and qvel alike, nq = nv) and the Euler integrator (qpos_new = qpos + h qvel_new)."""
    jnt = np.asarray(model.jnt_type)
    ok_jnt = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    if not np.all(np.isin(jnt, ok_jnt)):
        raise ValueError(f"kinematics_qpos needs hinge / slide joints only (no free / ball joints: "
                         f"quaternion qpos), not joint types {jnt.tolist()}")
    if int(model.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_EULER):
        raise ValueError(f"kinematics_qpos needs the Euler integrator, not {model.opt.integrator!r}")


def kinematics_qpos(model: mjx.Model, d: mjx.Data) -> jax.Array:
    """The joint angles at which the position-dependent terms of ``d`` (site_xpos / xmat, the
    frames ``mjx.jac`` reads, M, bias) were computed.  ``mjx.step`` runs ``forward`` at the input
    qpos and then integrates: with the Euler integrator and hinge joints qpos_new = qpos + h
    qvel_new, so after a step they belong to q_kin = d.qpos - h d.qvel (h = ``model.opt.timestep``,
    the physics step: with substeps, the last substep's), exact up to round-off
    (``tests/test_arm_kinematics_point.py``).  For data straight from ``forward`` at zero
    velocity (a rollout's start) it is d.qpos; data from ``forward`` at a nonzero velocity does
    not satisfy it.  Raises for models with free / ball joints (quaternion qpos: the identity
    does not hold; the arm has hinges only) or another integrator."""
    _check_kinematics_model(model)
    return d.qpos - model.opt.timestep * d.qvel


def ik_velocity(model: mjx.Model, d: mjx.Data, st: TrackState, gen: trajgen.TrajGenState, r0: jax.Array,
                g: TrackGains, idx: Ids, opts: ArmOptions | None = None) -> jax.Array:
    """Differential IK (module docstring, step 4): the joint velocity reference (6,) that moves the
    joint reference's focus pose with the generator's velocity ``gen.v`` (``gen``: the generator
    after this period's step, ``st.gen`` before it) plus the drift correction toward the
    generator's previous position and the held orientation ``r0``; DLS on ``mjx.jac`` of ``d``.

    ``d`` is the Data after the last physics step (or from ``forward`` at rest): its focus pose
    and Jacobian are those of q_kin = ``kinematics_qpos(model, d)``, one physics step before
    d.qpos, and the joint reference's pose is linearised about that same point,
    FK(q_ref) ~ FK(q_kin) + J(q_kin) (q_ref - q_kin)."""
    opts = ArmOptions() if opts is None else opts
    x, r = d.site_xpos[idx.focus], d.site_xmat[idx.focus]
    jp, jr = mjx.jac(model, d, x, idx.linac)
    jac = jnp.concatenate([jp.T, jr.T], axis=0)  # (6, nv)
    # pose of the joint reference: the pose at q_kin (where d's kinematics were computed) plus the
    # Jacobian there times q_ref - q_kin (first order, error O(|q_ref - q_kin|^2); the servo's
    # following error mapped to the task: no loop around the servo, no drift)
    lag = jac @ (st.q_ref - kinematics_qpos(model, d))
    # (the previous reference against the previous generator position: both one period old)
    v = jnp.concatenate([gen.v + g.k_task * (st.gen.p - x - lag[:3]),
                         g.k_task * (orientation_error(r, r0) - lag[3:])])
    return dls(jac, v, g.damping_dls, opts.dls_solve)


def advance_reference(q_ref: jax.Array, qd_ik: jax.Array, g: TrackGains, phys: ArmPhysics, dt):
    """One period of the joint reference: q_ref + dt qd_ik kept ``q_margin`` inside the range;
    returns (new q_ref, the velocity it actually moved with)."""
    lo, hi = phys.q_min + g.q_margin, phys.q_max - g.q_margin
    q_new = jnp.clip(q_ref + dt * qd_ik, lo, hi)
    return q_new, (q_new - q_ref) / dt


def servo_torque(model: mjx.Model, d: mjx.Data, q_ref: jax.Array, qd_ref: jax.Array, g: TrackGains,
                 phys: ArmPhysics, opts: ArmOptions | None = None) -> jax.Array:
    """Joint servo (module docstring, step 5): computed torque of the cascaded position / velocity
    loop toward (``q_ref``, ``qd_ref``) with M(q) and the bias of ``d``, clipped to the limits."""
    opts = ArmOptions() if opts is None else opts
    q, qd = d.qpos, d.qvel
    acc = g.omega_vel * (g.kv_pos * (q_ref - q) + g.k_ff * qd_ref - qd)
    m_acc = mjx.mul_m(model, d, acc) if opts.mass_mul == "mul_m" else mjx.full_m(model, d) @ acc
    tau = m_acc + d.qfrc_bias + phys.damping * qd
    return jnp.clip(tau, -phys.torque_max, phys.torque_max)


def control(model: mjx.Model, d: mjx.Data, st: TrackState, p_cmd: jax.Array, r0: jax.Array, g: TrackGains, phys: ArmPhysics, idx: Ids, dt, opts: ArmOptions | None = None):
    """One control period (module docstring, steps 3-5): trajectory generator toward ``p_cmd``,
    DLS differential IK of the generator's reference (``ik_velocity``), joint servo through
    computed torque (``servo_torque``); ``opts`` (default ``ArmOptions()``) picks how the linear
    algebra is done (``opts.ik_every`` is ``rollout``'s: here the IK runs every period).  Returns
    (torques, new state, generator jerk)."""
    opts = ArmOptions() if opts is None else opts
    gen, jerk = trajgen.trajgen_step(st.gen, p_cmd, generator_params(g), dt)
    qd_ref = ik_velocity(model, d, st, gen, r0, g, idx, opts)
    q_ref, qd_ref = advance_reference(st.q_ref, qd_ref, g, phys, dt)
    tau = servo_torque(model, d, q_ref, qd_ref, g, phys, opts)
    return tau, TrackState(gen=gen, q_ref=q_ref, qd_ref=qd_ref), jerk


class Arm(NamedTuple):
    """What a rollout needs besides the target (pytree: MJX model + physics + static options)."""

    model: mjx.Model
    phys: ArmPhysics
    opts: ArmOptions = ArmOptions()


@functools.lru_cache(maxsize=1)
def _plain() -> mujoco.MjModel:
    return load_model(differentiable=False)


FAST = {"jacobian": "sparse", "dls_solve": "spd", "mass_mul": "mul_m"}


def make_arm(dtype=jnp.float32, *, jacobian: str | None = None, dls_solve: str = "linalg",
             mass_mul: str = "full_m", fast: bool = False, ik_every: int = 1, substeps: int = 1) -> Arm:
    """The differentiable arm for ``rollout``.  The defaults are the original computation; the
    options ``jacobian``, ``dls_solve``, ``mass_mul`` and ``fast`` change only how the same
    equations are evaluated (results equal up to rounding):

    jacobian:  MJX mass-matrix storage, "sparse" = pure-JAX LDL^T in MJX's factor_m / solve_m
               (``load_model``); None keeps the XML's (auto: dense Cholesky here);
    dls_solve: "spd" = ``spd_solve`` for the DLS system (``dls``);
    mass_mul:  "mul_m" = ``mjx.mul_m`` for M(q) acc in ``control``;
    fast:      all three (``FAST``), overriding the others: no LAPACK / cuSolver factorisation
               or triangular solve per step (for throughput on a GPU).

    ``ik_every`` = K > 1 changes the controller (not part of ``fast``): the differential IK runs
    once per interpolation cycle of K control periods, the servo every period (``rollout``).
    ``substeps`` = S > 1 changes the integration (not part of ``fast``): the model's time step
    becomes the control period (the XML's 4 ms) / S, and ``rollout`` takes S ``mjx.step`` per
    control period under the held torque."""
    if fast:
        jacobian, dls_solve, mass_mul = FAST["jacobian"], FAST["dls_solve"], FAST["mass_mul"]
    opts = ArmOptions(dls_solve, mass_mul, ik_every, substeps)
    return Arm(model=put_model(load_model(differentiable=True, jacobian=jacobian, substeps=substeps)),
               phys=default_physics(_plain(), dtype), opts=opts)


def rollout(arm: Arm, target: jax.Array, q0: jax.Array, g: TrackGains, center: jax.Array | None = None,
            unroll: int = 1):
    """Closed-loop tracking of ``target`` (T, 3) world positions (m, one per control period):
    ``lax.scan`` of ``control`` + ``mjx.step``; starts at rest at ``q0`` with the filter at the
    current focus.  ``center`` is the nominal target (default ``target[0]``) of the 5 cm envelope.
    Returns (focus position (T, 3), joint angles (T, 6), joint torques (T, 6)): q[k] the joint
    angles at the start of period k, x[k] the focus position FK(q[k]) of those angles, tau[k] the
    torque applied over period k.  x[k] is read from the first physics step of period k, whose
    ``forward`` computes the kinematics at q[k] before integrating (no extra kinematics pass); the
    controller of period k works on the ``mjx.Data`` of the last step before it (kinematics at
    q_kin, one physics step before q[k]: ``ik_velocity``).  vmap over trials; differentiable (no
    constraint rows).  ``unroll`` control periods per scan iteration (``lax.scan(unroll=...)``)
    change the schedule, not the result.

    Interpolation cycle (``arm.opts.ik_every`` = K > 1, ``make_arm(ik_every=K)``).  An industrial
    controller does not solve the inverse kinematics at its servo rate: the KR C's interpolator
    (IPO) computes the Cartesian path and its joint set-points every interpolation cycle -- 12 ms
    on the KR C2 and in RSI's IPO mode, the command cycle already in the pipeline latency L
    (``trajgen.PipelineLatency``), 4 ms on the KR C4 --, and the joint servo, faster, interpolates
    between them.  With K > 1 the scan runs over interpolation cycles of K control periods (dt
    each, an inner ``lax.scan`` with ``unroll`` periods per iteration, so that at unroll 1 the
    physics loop has one ``mjx.step`` per iteration as the default's; T need not be a multiple of
    K, the last cycle is completed with the last command and its extra outputs dropped):

    * the trajectory generator and the envelope clip still run every period on every period's
      command (the generator is an open-loop filter of the command stream; it is evaluated for the
      whole cycle at its start, which changes nothing);
    * the differential IK (``ik_velocity``: ``mjx.jac``, the pose of the joint reference, the DLS
      solve) runs at the first period of each cycle only, on that period's ``mjx.Data`` and
      generator velocity -- nothing later than the default controller would use there;
    * in between, the joint reference moves on with that joint velocity (linear fine
      interpolation of the set-point over the cycle, kept inside the range as every period);
    * the computed-torque servo (``servo_torque``: M(q), bias, damping) and the end stops run every
      period, as before.

    K = 1 is the default controller (the same operations).  With K > 1 the joint velocity is held
    for K dt; the generator's velocity changes by a K dt over that (at most a_max K dt = 24 mm/s at
    K = 3; 0.3 mm/s on a 10 mm, 4 s breathing motion), which the drift correction (k_task K dt =
    0.1 at K = 3) takes out at the next cycle; the Jacobian is up to K dt stale instead of dt.  At
    K = 3 on the benchmark's 10 mm breathing motion the focus path moves by 0.013 mm and the RMS
    tracking error by +0.005 mm of 2.6 mm (``tests/test_arm_fast.py``); the rollout stays
    differentiable (``tests/test_arm.py``).  The IK's cost per physics step falls to 1 / K; the
    generator, the servo and ``mjx.step`` cost what they did.

    Physics substeps (``arm.opts.substeps`` = S > 1, ``make_arm(substeps=S)``).  The arm is a
    continuous plant under a digital servo: the computed torque is a 250 Hz zero-order-hold
    signal, but nothing makes the arm's own motion piecewise-Euler at 4 ms.  With S > 1 the model's
    time step is 4 ms / S and each control period runs S ``mjx.step`` (an inner ``lax.scan``, one
    step per iteration) under the period's torque; the smooth end stops (``limit_torque``) are
    re-evaluated at every step as the spring they stand for is continuous.  The controller sees
    the state at the start of each period, as before, and the outputs stay one per period (x[k]
    from the period's first substep).  The
    result changes by the integration error of the 4 ms Euler step and converges with S, first
    order: on the benchmark's 10 mm breathing motion S = 1 -> 2 -> 4 -> 8 moves the focus path by
    1.7, 0.85, 0.43 um and the RMS tracking error from 2.6311 to 2.6319 mm (``tests/test_arm_fast.py``);
    the controller's cost per physics step falls to 1 / S.  The default stays S = 1, with which
    the committed results were computed."""
    k = arm.opts.ik_every
    return _rollout(arm, target, q0, g, center, unroll, None if k == 1 else k)


def _rollout(arm: Arm, target, q0, g, center, unroll: int, cycle: int | None):
    """``rollout``: the scan over control periods (``cycle`` None) or over interpolation cycles
    of ``cycle`` periods (``_cycle_scan``; at ``cycle`` = 1 the same controller, which the tests
    use to check the cycle machinery against the default scan)."""
    model, phys, opts = arm
    idx = ids(_plain())
    dt = model.opt.timestep * opts.substeps  # the control period (the physics step is model.opt.timestep)
    center = target[0] if center is None else center
    cmd = delay_signal(target, dt, g.latency_s)
    data = mjx.make_data(model, impl=mjx_util.impl())
    data = data.replace(qpos=q0.astype(data.qpos.dtype))
    data = mjx_util.forward(model, data)
    r0 = data.site_xmat[idx.focus]
    st = initial_state(data.site_xpos[idx.focus], data.qpos)

    def step(d, tau):
        # the target marker (a mocap body, no contact) is drawn by the viewer only: moving it in
        # the rollout changes no output and cost a scatter per step, so it stays where it is
        d = d.replace(ctrl=tau, qfrc_applied=limit_torque(d.qpos, d.qvel, phys))
        return mjx_util.step(model, d)

    def physics(d, tau):
        """One control period: opts.substeps physics steps under the held torque.  Returns (the
        Data after the period, the focus position FK(d.qpos) at its start): the first step's
        ``forward`` computes the kinematics at d.qpos before it integrates (Euler), so its
        site_xpos is that position -- no extra kinematics pass.  With substeps the inner scan
        returns every substep's focus and keeps the first: one ``mjx.step`` in the program (a
        first step outside the scan would compile it twice: +45 % compile time of the S = 2
        gradient test) for a 3-number output per substep."""
        if opts.substeps == 1:
            d = step(d, tau)
            return d, d.site_xpos[idx.focus]

        def sub(dd, _):
            dd = step(dd, tau)
            return dd, dd.site_xpos[idx.focus]

        d, xs = jax.lax.scan(sub, d, None, length=opts.substeps)
        return d, xs[0]

    def body(carry, p_k):
        d, s = carry
        p_k = clip_envelope(p_k, center, g.envelope_m)
        tau, s, _ = control(model, d, s, p_k, r0, g, phys, idx, dt, opts)
        q = d.qpos
        d, x = physics(d, tau)  # x = FK(q)
        return (d, s), (x, q, tau)

    if cycle is None:
        _, (x, q, tau) = jax.lax.scan(body, (data, st), cmd, unroll=unroll)
        return x, q, tau
    return _cycle_scan(model, phys, opts, cycle, physics, data, st, cmd, r0, g, center, idx, dt, unroll)


def _cycle_scan(model, phys, opts, k_ipo: int, physics, data, st, cmd, r0, g, center, idx, dt, unroll):
    """``rollout``'s scan over interpolation cycles of ``k_ipo`` periods (its docstring; any
    ``k_ipo`` >= 1: at 1 it is the default controller, which the tests use)."""
    prm = generator_params(g)

    def cycle(carry, p_c):  # one interpolation cycle (p_c: its k_ipo commands): IK once, k_ipo servo periods
        d, s = carry
        gens, gen = [], s.gen
        for i in range(k_ipo):  # the generator on every period's command
            gen, _ = trajgen.trajgen_step(gen, clip_envelope(p_c[i], center, g.envelope_m), prm, dt)
            gens.append(gen)
        qd_ik = ik_velocity(model, d, s, gens[0], r0, g, idx, opts)

        def period(c, _):  # the servo period: fine interpolation, computed torque, physics
            d, q_ref, _ = c
            q_ref, qd_ref = advance_reference(q_ref, qd_ik, g, phys, dt)
            tau = servo_torque(model, d, q_ref, qd_ref, g, phys, opts)
            q = d.qpos
            d, x = physics(d, tau)  # x = FK(q), from the period's first physics step
            return (d, q_ref, qd_ref), (x, q, tau)

        (d, q_ref, qd_ref), out = jax.lax.scan(period, (d, s.q_ref, s.qd_ref), None, length=k_ipo,
                                               unroll=min(unroll, k_ipo))
        return (d, TrackState(gen=gen, q_ref=q_ref, qd_ref=qd_ref)), out

    n = cmd.shape[0]
    n_cyc = -(-n // k_ipo)
    pad = n_cyc * k_ipo - n  # the last cycle is completed with the last command (outputs dropped)

    def blocks(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((n_cyc, k_ipo) + a.shape[1:])

    _, out = jax.lax.scan(cycle, (data, st), blocks(cmd))
    return tuple(o.reshape((n_cyc * k_ipo,) + o.shape[2:])[:n] for o in out)


def batch_rollout(arm: Arm, target: jax.Array, q0: jax.Array, g: TrackGains,
                  center: jax.Array | None = None, unroll: int = 1):
    """``rollout`` vmapped over a leading trial axis of ``target`` (B, T, 3) (``q0``, ``g``,
    ``center`` and ``unroll`` shared)."""
    return jax.vmap(lambda tt: rollout(arm, tt, q0, g, center, unroll))(target)


# ---- lag statistics and the calibration of (L, T) to Table 1 ------------------------------------

def lag_s(y: np.ndarray, x: np.ndarray, dt: float, max_lag_s: float = 1.0) -> float:
    """Time lag tau minimising the mean squared difference between the robot curve ``y`` and the
    target curve shifted by tau, x(t - tau) (linear interpolation), over the samples where the
    shifted curve exists -- the "time lag" of Table 1 (Fig. 13: the robot curve is the needle
    curve shifted in time).  Grid search (10 ms, then 0.25 ms) and a parabolic refinement."""
    y, x = np.asarray(y, float), np.asarray(x, float)
    t = np.arange(x.shape[0]) * dt
    start = int(np.ceil(max_lag_s / dt))
    x2 = x.reshape(x.shape[0], -1)
    y2 = y.reshape(y.shape[0], -1)

    def cost(tau):
        xs = np.stack([np.interp(t[start:] - tau, t, x2[:, j]) for j in range(x2.shape[1])], 1)
        return float(np.mean(np.sum((y2[start:] - xs) ** 2, axis=1)))

    coarse = np.arange(0.0, max_lag_s + 1e-9, 0.01)
    c = np.array([cost(v) for v in coarse])
    i = int(np.argmin(c))
    fine = np.linspace(max(0.0, coarse[i] - 0.01), min(max_lag_s, coarse[i] + 0.01), 81)
    c = np.array([cost(v) for v in fine])
    i = int(np.argmin(c))
    if 0 < i < fine.size - 1:
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        off = 0.5 * (c[i - 1] - c[i + 1]) / den if den > 0 else 0.0
        return float(fine[i] + off * (fine[1] - fine[0]))
    return float(fine[i])


def rms_error(y: np.ndarray, x: np.ndarray) -> float:
    """Root mean squared distance between robot and target curves (Table 1, 'RMS error')."""
    y, x = np.asarray(y, float), np.asarray(x, float)
    e = (y - x).reshape(y.shape[0], -1)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def triangle_wave(t: np.ndarray, speed: float, stroke: float) -> np.ndarray:
    """Motion table: back and forth over ``stroke`` at constant ``speed``, from -stroke/2 upward."""
    period = 2.0 * stroke / speed
    u = np.mod(np.asarray(t, float), period) / period
    return stroke * (2.0 * np.minimum(u, 1.0 - u)) - stroke / 2.0


def pipeline_response(x: np.ndarray, dt: float, g: dict) -> np.ndarray:
    """The tracking chain along one Cartesian axis, float64 NumPy, the arm's dynamics cancelled
    as computed torque cancels them: pure delay L (``delay_signal``'s interpolation), the
    trajectory generator (``trajgen.trajgen_numpy``), exact inverse kinematics, and the joint
    servo's closed loop q'' = w_v (Kv (r - q) + k_ff r' - q') on the generator's reference
    (semi-implicit Euler as ``mjx.step`` integrates it).  ``x`` (T,) or (T, k) target positions,
    ``g`` the ``TrackGains`` fields as floats.  Returns the focus positions (same shape)."""
    x = np.asarray(x, float)
    t = np.arange(x.shape[0]) * dt
    x2 = x.reshape(x.shape[0], -1)
    xd = np.stack([np.interp(np.clip(t - g["latency_s"], 0.0, None), t, c) for c in x2.T], 1)
    ref = trajgen.trajgen_numpy(xd, g, dt)
    rd = np.diff(ref, axis=0, prepend=ref[:1]) / dt
    q, qd = ref[0].copy(), np.zeros(ref.shape[1])
    y = np.empty_like(ref)
    wv, kv, kff = g["omega_vel"], g["kv_pos"], g["k_ff"]
    for k in range(ref.shape[0]):
        y[k] = q
        qd = qd + dt * wv * (kv * (ref[k] - q) + kff * rd[k] - qd)
        q = q + dt * qd
    return y.reshape(x.shape)


def predicted_ramp_lag_s(g: dict) -> dict:
    """Steady ramp lag of each stage of ``pipeline_response`` (closed form): L, T of the
    generator, (1 - k_ff) / Kv of the servo; and their sum."""
    parts = {"latency_s": g["latency_s"], "generator_s": g["tau_s"], "servo_s": (1.0 - g["k_ff"]) / g["kv_pos"]}
    return {**parts, "total_s": float(sum(parts.values()))}


def table1_statistics(speeds_mm_s, stroke_mm: float, duration_s: float, settle_s: float,
                      dt: float, g: dict) -> np.ndarray:
    """(RMS error mm, time lag s) per speed of ``pipeline_response`` on the motion-table
    experiment (triangle waves, ``rms_error`` and ``lag_s`` after ``settle_s``)."""
    t = np.arange(int(round(duration_s / dt))) * dt
    keep = t >= settle_s
    x = np.stack([triangle_wave(t, v, stroke_mm) for v in speeds_mm_s], 1) * MM  # metres
    y = pipeline_response(x, dt, g)
    return np.array([(rms_error(y[keep, k] / MM, x[keep, k] / MM), lag_s(y[keep, k], x[keep, k], dt))
                     for k in range(len(speeds_mm_s))])


class GeneratorFit(NamedTuple):
    tau_s: float           # the fitted generator time constant T
    residuals: np.ndarray  # relative residuals (RMS rows, then lag rows) at the fit
    cost: float            # sum of squared relative residuals


def fit_generator_tau(speeds_mm_s, rms_mm, lag_s_paper, stroke_mm: float, duration_s: float,
                      settle_s: float, dt: float, g: dict, bounds=(0.01, 1.0), use=None) -> GeneratorFit:
    """The one fitted parameter: T of the trajectory generator, by bounded scalar minimisation
    of the squared relative residuals of Table 1's numbers selected by ``use`` (a boolean mask
    over the RMS errors, then the time lags; all of them if None), every other parameter held at
    its input value (``g``, floats).  The statistics are those applied to the MJX arm
    (``table1_statistics`` of ``pipeline_response``); ``residuals`` are those of every number
    (the fitted ones and the predicted ones), ``cost`` the fit's own."""
    from scipy.optimize import minimize_scalar

    rms_mm, lag_p = np.asarray(rms_mm, float), np.asarray(lag_s_paper, float)
    use = np.ones(2 * rms_mm.size, bool) if use is None else np.asarray(use, bool)
    if use.shape != (2 * rms_mm.size,) or not use.any():
        raise ValueError(f"use must select at least one of the {2 * rms_mm.size} numbers (RMS errors, then lags)")

    def resid(tau):
        st = table1_statistics(speeds_mm_s, stroke_mm, duration_s, settle_s, dt, {**g, "tau_s": tau})
        return np.concatenate([(st[:, 0] - rms_mm) / rms_mm, (st[:, 1] - lag_p) / lag_p])

    sol = minimize_scalar(lambda v: float(np.sum(resid(v)[use] ** 2)), bounds=bounds, method="bounded",
                          options={"xatol": 1e-4})
    r = resid(sol.x)
    return GeneratorFit(tau_s=float(sol.x), residuals=r, cost=float(r[use] @ r[use]))


def gains_dict(g: TrackGains) -> dict:
    """``TrackGains`` as a dict of Python floats (for the NumPy pipeline model)."""
    return {k: float(np.asarray(v)) for k, v in g._asdict().items()}


# ---- offline kinematic check of the compensation envelope (plain MuJoCo) -----------------------

def ik(m: mujoco.MjModel, pos, rot, q_init, iters: int = 200, lam: float = 1e-2, tol: float = 1e-6):
    """Position + orientation IK of the focus site by damped least squares (plain MuJoCo).
    The iterate is clipped to the joint range.  Returns (q, position residual m, rotation residual
    rad)."""
    d = mujoco.MjData(m)
    i = ids(m)
    q = np.array(q_init, float)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        x, r = d.site_xpos[i.focus], d.site_xmat[i.focus].reshape(3, 3)
        e = np.concatenate([pos - x, 0.5 * np.sum(np.cross(r.T, np.asarray(rot).T), axis=0)])
        if np.linalg.norm(e) < tol:
            break
        mujoco.mj_jacSite(m, d, jp, jr, i.focus)
        jac = np.vstack([jp, jr])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + lam ** 2 * np.eye(6), e)
        q = np.clip(q + dq, m.jnt_range[:, 0], m.jnt_range[:, 1])
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    x, r = d.site_xpos[i.focus], d.site_xmat[i.focus].reshape(3, 3)
    return (q, float(np.linalg.norm(pos - x)),
            float(np.linalg.norm(0.5 * np.sum(np.cross(r.T, np.asarray(rot).T), axis=0))))


def collisions(m: mujoco.MjModel, q) -> list[tuple[str, str, float]]:
    """Penetrating contacts (geom1, geom2, distance) at configuration ``q`` (``mj_collision``):
    link-link (self-collision) and link-floor; parent-child and excluded pairs are filtered."""
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    out = []
    for c in d.contact[:d.ncon]:
        if c.dist < 0:
            out.append((m.geom(c.geom1).name, m.geom(c.geom2).name, float(c.dist)))
    return out


def envelope_points(center, radius: float = ENVELOPE_M, n_grid: int = 3, n_sphere: int = 26):
    """Sample points of the compensation envelope: a cubic grid inside the ball plus points on its
    surface (directions of the 3 x 3 x 3 cube's faces, edges and corners)."""
    c = np.asarray(center, float)
    g = np.linspace(-radius, radius, n_grid)
    grid = np.array([[a, b, e] for a in g for b in g for e in g])
    grid = grid[np.linalg.norm(grid, axis=1) <= radius + 1e-12]
    dirs = np.array([[a, b, e] for a in (-1, 0, 1) for b in (-1, 0, 1) for e in (-1, 0, 1)
                     if (a, b, e) != (0, 0, 0)], float)[:n_sphere]
    dirs = radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    return c + np.vstack([grid, dirs])


class EnvelopeCheck(NamedTuple):
    ok: bool               # every point reachable, inside the limits, collision-free
    points: np.ndarray     # (N, 3) checked target positions
    reachable: np.ndarray  # (N,) IK residual below tolerance
    in_limits: np.ndarray  # (N,) joint angles at least ``margin`` inside the range
    collision_free: np.ndarray  # (N,)
    q: np.ndarray          # (N, 6) IK solutions
    residual_m: np.ndarray


def check_envelope(m: mujoco.MjModel, q_home, points, rot=None, tol_m: float = 1e-4,
                   margin: float = 0.05) -> EnvelopeCheck:
    """Offline kinematic check before a treatment (Discussion): for every target point of the
    envelope, IK from the treatment pose with the LINAC orientation of that pose; the point passes
    if the IK residual is below ``tol_m`` (reachable), the solution lies ``margin`` rad inside
    every joint range, and ``mj_collision`` finds no penetrating link-link or link-floor contact."""
    x0, r0 = focus_pose(m, q_home)
    rot = r0 if rot is None else rot
    pts = np.atleast_2d(np.asarray(points, float))
    qs, res, reach, lim, free = [], [], [], [], []
    for p in pts:
        q, ep, er = ik(m, p, rot, q_home)
        qs.append(q)
        res.append(ep)
        reach.append(ep < tol_m and er < 1e-3)
        lim.append(bool(np.all(q > m.jnt_range[:, 0] + margin) and np.all(q < m.jnt_range[:, 1] - margin)))
        free.append(len(collisions(m, q)) == 0)
    reach, lim, free = np.array(reach), np.array(lim), np.array(free)
    return EnvelopeCheck(ok=bool(np.all(reach & lim & free)), points=pts, reachable=reach,
                         in_limits=lim, collision_free=free, q=np.array(qs), residual_m=np.array(res))


# ---- latency prediction (Discussion: "the regularity of breathing patterns may allow for such a
# prediction"; here the predicted target is commanded the arm's identified lag ahead) -----------

def nlms_predict(z: jax.Array, order: int, horizon: int, mu, eps=1e-6) -> jax.Array:
    """Direct ``horizon``-step normalised-LMS prediction of the scalar series ``z`` (N,).

    out[k] predicts z[k + horizon] from z[k - order + 1 .. k]: it is the newest sample plus a
    learnt linear function of the window's shape (differences to the newest sample) and a bias.
    When z[k] arrives, the weights are updated with the regressor of z[k - horizon]:
    w += mu e phi / (eps + |phi|^2), e = (z[k] - z[k - horizon]) - w . phi.  Before ``order +
    horizon`` samples the prediction is the newest sample (no prediction).  This is the wavelet
    LMS with no wavelet scale: ``models.resp_predictors.wlms_predict(z, 0, order, ...)``, which
    it calls."""
    from .resp_predictors import wlms_predict

    return wlms_predict(jnp.asarray(z), 0, order, horizon, mu, eps)


# ---- beam-axis error (the radiosurgical error: a pencil beam misses the target by its distance
# from the beam's central axis; an error along the axis moves only the depth of the focus) -------

def beam_errors(m: mujoco.MjModel, q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance of ``points`` (N, 3) from the beam's central axis -- the +x axis of site "beam",
    a line through the site --, distance from the focus site) in m at joint angles ``q`` (N, 6);
    plain MuJoCo FK."""
    d = mujoco.MjData(m)
    i = ids(m)
    q, points = np.atleast_2d(q), np.atleast_2d(points)
    axis, focus = np.empty(q.shape[0]), np.empty(q.shape[0])
    for k in range(q.shape[0]):
        d.qpos[:] = q[k]
        mujoco.mj_kinematics(m, d)
        b = d.site_xpos[i.beam]
        u = d.site_xmat[i.beam].reshape(3, 3)[:, 0]
        r = points[k] - b
        axis[k] = np.linalg.norm(r - (r @ u) * u)
        focus[k] = np.linalg.norm(points[k] - d.site_xpos[i.focus])
    return axis, focus


def beam_axis_distance(m: mujoco.MjModel, q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (m) of ``points`` (N, 3) from the beam's central axis at joint angles ``q``."""
    return beam_errors(m, q, points)[0]
