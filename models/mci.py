"""The motion compensation instrument (MCI) of Yuen et al. (2009), Section 3, in MuJoCo / MJX.

Hardware (Section 3): a voice-coil motor drives a linear ball-bearing stage (5.4 cm range, friction
below 0.009 N); a potentiometer (RMSE < 0.01 mm) reads the position; a PID loop runs at 1 kHz and is
tuned overdamped.  Reported closed-loop figures: -3 dB at 20.6 Hz, 40 dB/decade roll-off, no
overshoot, 0.009 mm RMS stationary error, 14 ms effective delay following 60 bpm mitral motion,
290 mm/s and 17.5 m/s^2 peak speed and acceleration.

Model (``models/mjcf/mci.xml``, SI units):

* plant: a slide joint with the moving mass (0.1 kg, an assumption: the paper gives no mass),
  MuJoCo's semi-implicit Euler integrator at dt = 1 ms (v += dt a; q += dt v);
* actuator: a force motor.  The stall force is m * 17.5 m/s^2 (the XML ctrlrange); a voltage-limited
  amplifier loses force with back-EMF, so the force available in the direction of motion falls
  linearly to zero at the no-load speed of 290 mm/s (``actuator_force``);
* non-idealities of the Section 3 hardware (on with ``make_servo(pot_lsb_mm=POT_LSB_MM,
  force_droop=FORCE_DROOP)``): the potentiometer read through the 12-bit DAQ card, quantised
  inside the loop (``quantize``, straight-through gradient), and the voice coil's force constant
  falling towards the stroke ends (``force_constant``, smooth); both keep the MJX model
  constraint-free;
* the target platform is a mocap body moved along the mitral trajectory;
* optional compliant contact (beyond the paper's Section 6, which servoed in free space): the
  0.5 cm foam pad of the user studies (Section 5.1: 4.5 N/mm together with the pen) as a smooth
  one-sided spring between the tool tip and the platform (``Contact``, ``contact_force``).

Differentiable variant.  ``jax.grad`` through ``mjx.step`` fails in the constraint solver's
while-loop whenever the model has constraint rows (joint limits, friction loss, contacts), active or
not.  ``load_model(differentiable=True)`` therefore disables constraints and contacts and removes
the limit and friction-loss rows; the plain-MuJoCo model keeps them for viewing and validation.
Their effect is put back as smooth forces in ``qfrc_applied`` (``passive_force``): Coulomb friction
F_c tanh(v / v_s) and a stiff spring-damper beyond each hard limit.  What this costs: no true
stiction (below v_s = 5 mm/s the friction acts as a viscous damper F_c / v_s = 1.6 N s/m, about
3 % of the loop's derivative gain; it lowers the measured -3 dB point slightly), and the end stops
are penetrable (about 1 mm at full speed) instead of rigid.  The
controller additionally clips its reference to the range.

Controller.  A 2-DOF PID with set-point weights b = c = 0 (the "I-PD" form): the reference enters
through the integral term only; proportional and (low-pass filtered) derivative act on the measured
position.  In continuous time the closed loop with the mass is T(s) = Ki (tau_d s + 1) / (m tau_d s^4 +
m s^3 + (Kp tau_d + Kd) s^2 + (Kp + Ki tau_d) s + Ki); with four real poles the reference response
is overdamped (the paper's tuning; the measured step overshoot is ~0.002 %, from the loop zeros).  The gains are
not typed in: ``fit_pid_gains`` places the poles p/1.5, p, 1.5 p and the derivative-filter pole
4 p exactly in the discrete 1 kHz loop (z = exp(-p dt)), and finds p by bisection so that this
loop has the target -3 dB frequency.
Such a loop with a 20.6 Hz bandwidth lags the 60 bpm mitral motion by only ~11 ms, so the 14 ms
effective delay needs a further transport delay: we model a command latency of whole servo periods
(reference path: trajectory hand-over to the servo thread, DAQ), fitted by ``fit_command_latency``
to the effective-delay target.  The paper's 0.23 N/mm static stiffness is not reproduced (the
integral makes the static stiffness infinite; a PD loop of 0.23 N/mm with a 20.6 Hz bandwidth would
need a moving mass of a few grams).  Saturation uses back-calculation anti-windup.

All positions are in metres inside this module; the study code converts from millimetres.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import mjx_util
from .mjx_util import mjx
from .predictors.options import OptionSpec, param

XML_PATH = Path(__file__).resolve().parent / "mjcf" / "mci.xml"
MM = 1e-3


# ---- model ------------------------------------------------------------------------------------

def load_model(differentiable: bool = True, xml_path: str | Path = XML_PATH) -> mujoco.MjModel:
    """The MCI MjModel.  ``differentiable`` removes every constraint row (see module docstring)."""
    return mjx_util.load_model(xml_path, differentiable)


put_model = mjx_util.put_model


def moving_mass(m: mujoco.MjModel) -> float:
    """Mass seen by the slide joint: the carriage subtree plus the joint armature (kg)."""
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "carriage")
    dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "slide")]
    return float(m.body_subtreemass[body] + m.dof_armature[dof])


class MCIPhysics(NamedTuple):
    """Actuator, friction, limit and sensor parameters (SI; array leaves, differentiable)."""

    stall_force: jax.Array      # N, actuator force range at rest (m * 17.5 m/s^2)
    noload_speed: jax.Array     # m/s, speed at which the amplifier's voltage is used up (0.29)
    friction: jax.Array         # N, Coulomb friction of the stage (< 0.009 N)
    friction_speed: jax.Array   # m/s, tanh smoothing speed v_s of the friction
    q_min: jax.Array            # m, hard limits (+-27 mm: 5.4 cm range)
    q_max: jax.Array
    limit_stiffness: jax.Array  # N/m, smooth end stop
    limit_damping: jax.Array    # N s/m
    pot_noise: jax.Array        # m, potentiometer noise std (paper: < 0.01 mm RMS)
    pot_lsb: jax.Array          # m, quantisation step of the potentiometer reading (0: none)
    force_droop: jax.Array      # relative loss of the voice coil's force constant at the stroke ends


def default_physics(m: mujoco.MjModel | None = None, dtype=jnp.float32) -> MCIPhysics:
    """Physics read from the plain XML model (limits, friction loss, ctrlrange) plus the
    paper's 290 mm/s no-load speed and a potentiometer noise of 0.0095 mm (< 0.01 mm; ``make_servo``
    replaces it by the value calibrated to the stationary error)."""
    m = m if m is not None else load_model(differentiable=False)
    jnt = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "slide")
    act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "voice_coil")
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return MCIPhysics(stall_force=f(m.actuator_ctrlrange[act, 1]), noload_speed=f(0.29),
                      friction=f(m.dof_frictionloss[m.jnt_dofadr[jnt]]), friction_speed=f(5e-3),
                      q_min=f(m.jnt_range[jnt, 0]), q_max=f(m.jnt_range[jnt, 1]),
                      limit_stiffness=f(1e4), limit_damping=f(20.0), pot_noise=f(0.0095 * MM),
                      pot_lsb=f(0.0), force_droop=f(0.0))


# Instrument non-idealities from the Section 3 hardware (``make_servo(nonideal=True)``):
# * the potentiometer is read by the DAQ card (PCI-6040E: 12-bit ADC); with the potentiometer's
#   output spanning the card's unipolar 0-10 V range over the 5.4 cm stroke (an assumption: the
#   paper gives no wiring), one count is 54 mm / 4096 = 0.0132 mm, inside the loop (the PID sees
#   the quantised reading; the calibrated potentiometer noise, ~0.6 count, dithers it);
# * a moving-coil voice coil has no cogging, but its force constant falls towards the ends of the
#   stroke as the coil leaves the magnet gap: 5 % at the +-27 mm ends, quadratic in between (an
#   assumed, typical value: the paper gives no motor data beyond the model number).
POT_LSB_MM = 54.0 / 4096
FORCE_DROOP = 0.05


def quantize(y: jax.Array, lsb: jax.Array) -> jax.Array:
    """The reading lsb * round(y / lsb) (y itself for lsb = 0).  Forward exact; the gradient is
    that of the identity (straight-through), so the rollout stays differentiable."""
    safe = jnp.where(lsb > 0, lsb, 1.0)
    return jnp.where(lsb > 0, y + jax.lax.stop_gradient(safe * jnp.round(y / safe) - y), y)


def force_constant(q: jax.Array, phys: MCIPhysics) -> jax.Array:
    """Force per unit command at stage position q: 1 - droop (q / q_end)^2 (smooth)."""
    half = 0.5 * (phys.q_max - phys.q_min)
    mid = 0.5 * (phys.q_max + phys.q_min)
    return 1.0 - phys.force_droop * ((q - mid) / half) ** 2


def actuator_force(u: jax.Array, v: jax.Array, phys: MCIPhysics) -> jax.Array:
    """Clip a force command to what a voltage-limited voice coil delivers at speed ``v``.

    Current (force) is limited to +-stall; back-EMF takes voltage away in the direction of motion,
    so the driving force falls linearly to zero at the no-load speed (Section 3: 290 mm/s).
    """
    hi = phys.stall_force * jnp.clip(1.0 - v / phys.noload_speed, 0.0, 1.0)
    lo = -phys.stall_force * jnp.clip(1.0 + v / phys.noload_speed, 0.0, 1.0)
    return jnp.clip(u, lo, hi)


def passive_force(q: jax.Array, v: jax.Array, phys: MCIPhysics) -> jax.Array:
    """Smooth stand-ins for the constraint rows: tanh Coulomb friction and spring-damper stops."""
    fric = -phys.friction * jnp.tanh(v / phys.friction_speed)
    over = jax.nn.relu(q - phys.q_max)
    under = jax.nn.relu(phys.q_min - q)
    engaged = (over > 0) | (under > 0)
    stop = phys.limit_stiffness * (under - over) - jnp.where(engaged, phys.limit_damping * v, 0.0)
    return fric + stop


# ---- compliant tool-target contact ----------------------------------------------------------

class Contact(NamedTuple):
    """Tool-pad contact (SI; array leaves, differentiable).  See ``contact_force``."""

    stiffness: jax.Array  # N/m, k (Section 5.1: 4.5 N/mm = 4500 N/m, pad and pen together)
    preload: jax.Array    # N, F0: the force at zero tracking error (how hard the tool is pressed)
    smoothing: jax.Array  # m, width s of the softplus that rounds the contact onset
    sign: jax.Array       # +1 / -1: side of the tool the platform is on along the slide axis
    gap0: jax.Array       # m, tip-to-face gap at q = 0 and zero target displacement (XML geometry)


def contact_geometry(m: mujoco.MjModel) -> tuple[float, float]:
    """(sign, gap0) from the XML: sign = +1 if the platform lies on the +x side of the tool tip;
    gap0 = distance from the tip to the platform's near face at q = 0, zero displacement."""
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "carriage")
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
    tgt = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "target")
    geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "platform")
    tip = float(m.body_pos[body, 0] + m.site_pos[site, 0])
    plat = float(m.body_pos[tgt, 0] + m.geom_pos[geom, 0])
    sign = 1.0 if plat > tip else -1.0
    face = plat - sign * float(m.geom_size[geom, 0])
    return sign, sign * (face - tip)


def make_contact(stiffness_n_per_mm: float = 4.5, preload_n: float = 0.5, smoothing_mm: float = 0.01,
                 m: mujoco.MjModel | None = None, dtype=jnp.float32) -> Contact:
    """The foam-pad contact of Section 5.1 with the geometry of ``m`` (default: the MCI XML)."""
    sign, gap0 = contact_geometry(m if m is not None else load_model(differentiable=False))
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Contact(stiffness=f(stiffness_n_per_mm / MM), preload=f(preload_n),
                   smoothing=f(smoothing_mm * MM), sign=f(sign), gap0=f(gap0))


def penetration(q: jax.Array, y: jax.Array, c: Contact) -> jax.Array:
    """Pad compression (m; negative: a gap) for stage position ``q`` and target displacement ``y``.

    The tip sits at x_tip0 + q and the platform face at x_face0 + y, so the tip overlaps the face
    (measured towards the platform) by sign (q - y) - gap0.  The operator holds the instrument's
    base pressed in by a further F0 / k (the preload), so that perfect tracking (q = y) compresses
    the pad by F0 / k and the pad force is F0; a tracking error e = y - q (sign = -1, the MCI XML)
    adds k e while the pad stays compressed, and the tool leaves the pad when e < -F0 / k.
    """
    return c.sign * (q - y) - c.gap0 + c.preload / c.stiffness


def contact_force(pen: jax.Array, c: Contact) -> jax.Array:
    """Pad force (N, >= 0) at compression ``pen``: F = k s softplus(pen / s).

    A one-sided linear spring k max(0, pen) with its corner rounded over the width s: for pen >> s
    the force is k pen (error below k s e^{-pen/s}), at pen = 0 it is k s ln 2, for pen << -s it
    vanishes (contact lost).  Smooth, so ``jax.grad`` flows through the rollout.
    """
    return c.stiffness * c.smoothing * jax.nn.softplus(pen / c.smoothing)


# ---- controller -------------------------------------------------------------------------------

class PIDGains(NamedTuple):
    kp: jax.Array     # N/m
    ki: jax.Array     # N/(m s)
    kd: jax.Array     # N s/m
    tau_d: jax.Array  # s, time constant of the first-order filter on the derivative


def pid_options() -> dict[str, OptionSpec]:
    """{gain: OptionSpec} of ``PIDGains``: all positive, tuned on a log scale
    (``models.tuning.spec_for("pid")``)."""
    return {"kp": param(0.0, float("inf"), False, False, "log", "proportional gain (N/m)"),
            "ki": param(0.0, float("inf"), False, False, "log", "integral gain (N/(m s))"),
            "kd": param(0.0, float("inf"), False, False, "log", "derivative gain (N s/m)"),
            "tau_d": param(0.0, float("inf"), False, False, "log", "derivative filter time constant (s)")}


class PIDState(NamedTuple):
    integ: jax.Array   # integral of (r - y) (m s)
    y_prev: jax.Array  # previous measurement (m)
    d_filt: jax.Array  # filtered derivative of the measurement (m/s)


def pid_init(gains: PIDGains, q0: jax.Array) -> PIDState:
    """Bumpless start at rest at ``q0`` (the integral holds the force that cancels Kp q0)."""
    return PIDState(integ=gains.kp * q0 / gains.ki, y_prev=q0, d_filt=jnp.zeros_like(q0))


def pid_force(gains: PIDGains, state: PIDState, r: jax.Array, y: jax.Array, dt, phys: MCIPhysics):
    """One 1 kHz update of the I-PD law u = Ki int(r - y) - Kp y - Kd D,

    D the measured velocity (backward difference of y) through a first-order low-pass of time
    constant tau_d (discretised by backward Euler).  The reference is clipped to the stage range.
    Returns (force command, new state); call ``pid_antiwindup`` once the applied force is known.
    """
    r = jnp.clip(r, phys.q_min, phys.q_max)
    integ = state.integ + dt * (r - y)
    a = dt / (gains.tau_d + dt)
    d_filt = state.d_filt + a * ((y - state.y_prev) / dt - state.d_filt)
    u = gains.ki * integ - gains.kp * y - gains.kd * d_filt
    return u, PIDState(integ=integ, y_prev=y, d_filt=d_filt)


def pid_antiwindup(gains: PIDGains, state: PIDState, u: jax.Array, applied: jax.Array) -> PIDState:
    """Back-calculation anti-windup (tracking time = one period): when the actuator saturates, the
    integral is reset to the value that would have commanded the applied force.  No effect in the
    linear range (applied == u)."""
    return state._replace(integ=state.integ + (applied - u) / gains.ki)


def place_poles(mass: float, poles) -> PIDGains:
    """Continuous pole placement of the I-PD loop with derivative filter.

    With u = Ki/s (r - y) - Kp y - Kd s/(tau_d s + 1) y on the mass m s^2 y = u, the characteristic
    polynomial is m tau_d s^4 + m s^3 + (Kp tau_d + Kd) s^2 + (Kp + Ki tau_d) s + Ki; matching it to
    m tau_d prod(s + p_i) for four poles gives tau_d = 1 / sum p_i and the gains below.
    """
    p = np.asarray(poles, float)
    if p.shape != (4,) or np.any(p <= 0):
        raise ValueError(f"need four positive pole magnitudes, got {poles}")
    c = np.poly(-p)  # s^4 + c1 s^3 + c2 s^2 + c3 s + c4
    tau = 1.0 / c[1]
    ki = mass * tau * c[4]
    kp = mass * tau * c[3] - ki * tau
    kd = mass * tau * c[2] - kp * tau
    if min(kp, kd) <= 0:
        raise ValueError(f"poles {poles} need a negative gain (kp={kp:.3g}, kd={kd:.3g})")
    return PIDGains(kp=kp, ki=ki, kd=kd, tau_d=tau)


def design_poles(p: float, spread: float, filter_ratio: float):
    """The overdamped pole set: p/spread, p, p*spread and the derivative-filter pole filter_ratio*p."""
    return (p / spread, p, p * spread, filter_ratio * p)


# ---- linear analysis of the discrete loop (NumPy, used by the fit) -----------------------------

def loop_matrices(mass: float, gains: PIDGains, dt: float):
    """(A, B, C) of the linear 1 kHz loop (no noise, friction or saturation).

    State x_k = [q_k, v_k, I_{k-1}, y_{k-1}, D_{k-1}]; input r_k; output q_k (the position at the
    step where r_k is commanded), with the same update order as ``rollout``.
    """
    kp, ki, kd, tau = (float(g) for g in gains)
    a_f = dt / (tau + dt)
    # D_k = (1 - a_f) D_{k-1} + a_f (q_k - y_{k-1}) / dt
    dd = np.array([a_f / dt, 0.0, 0.0, -a_f / dt, 1.0 - a_f])
    # u_k = ki (I_{k-1} + dt (r_k - q_k)) - kp q_k - kd D_k
    du = np.array([-ki * dt - kp, 0.0, ki, 0.0, 0.0]) - kd * dd
    bu = ki * dt
    a = np.zeros((5, 5))
    b = np.zeros(5)
    a[1] = np.array([0.0, 1.0, 0.0, 0.0, 0.0]) + dt / mass * du
    b[1] = dt / mass * bu
    a[0] = np.array([1.0, dt, 0.0, 0.0, 0.0]) + dt * dt / mass * du
    b[0] = dt * dt / mass * bu
    a[2] = np.array([-dt, 0.0, 1.0, 0.0, 0.0])
    b[2] = dt
    a[3] = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    a[4] = dd
    c = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    return a, b, c


def noise_matrix(mass: float, gains: PIDGains, dt: float) -> np.ndarray:
    """Input vector of the potentiometer noise n_k in the loop of ``loop_matrices``.

    The controller sees y_k = q_k + n_k, so n_k enters wherever q_k enters the controller.
    """
    kp, ki, kd, tau = (float(g) for g in gains)
    a_f = dt / (tau + dt)
    dn = a_f / dt
    un = -ki * dt - kp - kd * dn
    return np.array([dt * dt / mass * un, dt / mass * un, -dt, 1.0, dn])


def noise_gain(mass: float, gains: PIDGains, dt: float) -> float:
    """RMS of the true position per unit RMS of white potentiometer noise (discrete Lyapunov)."""
    a, _, c = loop_matrices(mass, gains, dt)
    bn = noise_matrix(mass, gains, dt)
    n = a.shape[0]
    sigma = np.linalg.solve(np.eye(n * n) - np.kron(a, a), np.outer(bn, bn).ravel()).reshape(n, n)
    return float(np.sqrt(c @ sigma @ c))


def calibrate_pot_noise(mass: float, gains: PIDGains, dt: float, stationary_rms: float) -> float:
    """Potentiometer noise std that makes the *measured* stationary error equal ``stationary_rms``.

    Holding still, the potentiometer reports r - y_k = -(q_k + n_k); q_k depends only on earlier
    noise, so its RMS is sigma sqrt(1 + g^2) with g = ``noise_gain``.  The paper gives the
    stationary error (0.009 mm) and only a bound on the sensor (< 0.01 mm), so sigma is taken
    from the former.
    """
    return stationary_rms / math.sqrt(1.0 + noise_gain(mass, gains, dt) ** 2)


def loop_response(mass: float, gains: PIDGains, dt: float, freqs_hz, latency: int = 0):
    """Complex frequency response q/r of the discrete loop at ``freqs_hz`` (with command latency)."""
    a, b, c = loop_matrices(mass, gains, dt)
    zs = np.exp(2j * np.pi * np.asarray(freqs_hz, float) * dt)
    eye = np.eye(a.shape[0])
    h = np.array([c @ np.linalg.solve(z * eye - a, b) for z in zs])
    return h * zs ** (-latency)


def minus3db_hz(freqs_hz, h) -> float:
    """First frequency where |h| crosses -3 dB (log-linear interpolation); nan if none."""
    mag = 20 * np.log10(np.abs(h))
    below = np.nonzero(mag < -3.0)[0]
    if below.size == 0 or below[0] == 0:
        return float("nan")
    i = below[0]
    lf = np.log10(np.asarray(freqs_hz, float))
    w = (-3.0 - mag[i - 1]) / (mag[i] - mag[i - 1])
    return float(10 ** (lf[i - 1] + w * (lf[i] - lf[i - 1])))


def effective_delay_s(freqs_hz, h, weights) -> float:
    """Delay tau that best explains the response on a spectrum: argmin sum w |h - e^{-j w tau}|^2.

    ``weights`` are the squared harmonic amplitudes of the tracked motion, so this is the lag that
    minimises the RMS difference between the output and the delayed input (Section 3, Fig. 7).
    """
    w = 2 * np.pi * np.asarray(freqs_hz, float)
    taus = np.linspace(0.0, 0.1, 10001)
    cost = (np.abs(h[None, :] - np.exp(-1j * np.outer(taus, w))) ** 2) @ np.asarray(weights, float)
    return float(taus[int(np.argmin(cost))])


def place_poles_discrete(mass: float, dt: float, poles, max_iter: int = 50) -> PIDGains:
    """Exact pole placement of the 1 kHz loop: the discrete closed-loop poles are exp(-p_i dt).

    The loop of ``loop_matrices`` has five states; one pole sits at z = 0 for every gain (the
    stored measurement), the other four are set by (Kp, Ki, Kd, tau_d).  Newton's method on the
    characteristic-polynomial coefficients, in log-gains, started from the continuous design
    ``place_poles`` (which at p dt ~ 0.5 would leave complex discrete poles: underdamped).
    """
    target = np.poly(np.concatenate([[0.0], np.exp(-np.asarray(poles, float) * dt)]))[1:5]

    def resid(theta):
        g = PIDGains(*np.exp(theta))
        return np.real(np.poly(loop_matrices(mass, g, dt)[0]))[1:5] - target

    theta = np.log(np.asarray(place_poles(mass, poles), float))
    for _ in range(max_iter):
        res = resid(theta)
        if np.max(np.abs(res)) < 1e-12:
            break
        jac = np.empty((4, 4))
        for j in range(4):
            d = np.zeros(4)
            d[j] = 1e-7
            jac[:, j] = (resid(theta + d) - resid(theta - d)) / 2e-7
        step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        theta = theta + np.clip(step, -0.5, 0.5)
    else:
        raise ValueError(f"discrete pole placement for {poles} did not converge (residual {res})")
    return PIDGains(*(float(v) for v in np.exp(theta)))


def fit_pid_gains(mass: float, dt: float = 1e-3, f3db_hz: float = 20.6, spread: float = 1.5,
                  filter_ratio: float = 4.0, tol_hz: float = 1e-4) -> PIDGains:
    """Gains of the overdamped loop whose *discrete* -3 dB frequency is ``f3db_hz`` (Section 3).

    Calibration procedure: four distinct real closed-loop poles ``design_poles(p, spread,
    filter_ratio)`` (overdamped), placed exactly in the 1 kHz loop by ``place_poles_discrete``; the
    -3 dB frequency of that loop (``loop_response``) rises monotonically with p, so p is found by
    bisection.  Defaults: spread 1.5 (strictly overdamped), filter pole at 4 p: a compromise
    between the roll-off just above the corner (a slower filter pole steepens it beyond the
    paper's 40 dB/decade) and the potentiometer noise passed to the force (a faster one).
    """
    if spread < 1.0 or filter_ratio <= 0:
        raise ValueError(f"need spread >= 1 and filter_ratio > 0, got {spread}, {filter_ratio}")
    freqs = np.logspace(-1, math.log10(0.45 / dt), 600)

    def gains(p):
        return place_poles_discrete(mass, dt, design_poles(p, spread, filter_ratio))

    def f3(p):
        return minus3db_hz(freqs, loop_response(mass, gains(p), dt, freqs))

    lo, hi = 2 * np.pi * f3db_hz * 0.5, 2 * np.pi * f3db_hz * 4.0
    if not (f3(lo) < f3db_hz < f3(hi)):
        raise ValueError(f"-3 dB target {f3db_hz} Hz not reachable at dt = {dt}")
    while hi - lo > 1e-9 * hi:
        mid = 0.5 * (lo + hi)
        f_mid = f3(mid)
        if f_mid < f3db_hz:
            lo = mid
        else:
            hi = mid
        if abs(f_mid - f3db_hz) < tol_hz:
            break
    return gains(0.5 * (lo + hi))


def motion_spectrum(tpl, bpm: float):
    """(harmonic frequencies in Hz, squared amplitudes) of a cycle template at ``bpm``."""
    amp = np.asarray(tpl.amp, float)
    return np.arange(1, amp.size + 1) * bpm / 60.0, amp ** 2


def fit_command_latency(mass: float, gains: PIDGains, dt: float, delay_target_s: float,
                        freqs_hz, weights) -> int:
    """Whole servo periods of command latency that bring the effective delay closest to target."""
    h = loop_response(mass, gains, dt, freqs_hz)
    tau_loop = effective_delay_s(freqs_hz, h, weights)
    return max(0, int(round((delay_target_s - tau_loop) / dt)))


# ---- MJX rollout ------------------------------------------------------------------------------

class Servo(NamedTuple):
    """Everything a rollout needs besides the reference: model, gains, physics (a pytree)."""

    model: mjx.Model
    gains: PIDGains
    phys: MCIPhysics


def delay_command(r: jax.Array, latency: int) -> jax.Array:
    """The reference as the servo loop sees it, ``latency`` periods late (held at r[0] first)."""
    if latency == 0:
        return r
    return jnp.concatenate([jnp.full((latency,), r[0], r.dtype), r[:-latency]])


def rollout(servo: Servo, r: jax.Array, noise: jax.Array, q0: jax.Array,
            target: jax.Array | None = None, latency: int = 0, contact: Contact | None = None,
            unroll: int = 1):
    """Closed-loop MCI over the reference ``r`` (m, one value per 1 kHz step): ``lax.scan`` of
    ``mjx.step``.  ``noise`` (m, same length) is the potentiometer noise; ``target`` (m, optional,
    default the reference) drives the mocap platform.  Starts at rest at ``q0``.

    Without ``contact`` the platform is display only (free-space servoing, Section 6) and the
    result is (q_k, force_k): the true position at the start of step k and the actuator force
    applied during it.  With ``contact`` the tool presses on the compliant pad: the pad force
    F_k = ``contact_force(penetration(q_k, target_k))`` pushes the carriage away from the platform
    (an extra ``qfrc_applied``, unknown to the PID: a disturbance it rejects through its
    integral), and the result is (q_k, force_k, F_k).  The rollout should then start where the pad
    is in equilibrium with the preload (``q0`` = target, the integral already holding F0).
    vmap over trials; differentiable w.r.t. gains, physics and contact parameters.  ``unroll``
    steps per scan iteration (``lax.scan(unroll=...)``) change the schedule, not the result.
    """
    model, gains, phys = servo
    dt = model.opt.timestep  # traced when the model is a jit argument
    r = delay_command(r, latency)
    target = r if target is None else target
    data = mjx.make_data(model, impl=mjx_util.impl())
    data = data.replace(qpos=data.qpos.at[0].set(q0))
    ctl = pid_init(gains, q0 + jnp.zeros((), r.dtype))
    if contact is not None:  # the integral holds the preload at rest (bumpless start in contact)
        f_rest = contact_force(penetration(q0, target[0], contact), contact)
        ctl = ctl._replace(integ=ctl.integ + contact.sign * f_rest / gains.ki)
    tip0 = data.mocap_pos[0]  # rest position of the target platform

    def body(carry, inp):
        d, c = carry
        r_k, n_k, tgt_k = inp
        q, v = d.qpos[0], d.qvel[0]
        u, c = pid_force(gains, c, r_k, quantize(q + n_k, phys.pot_lsb), dt, phys)
        f = actuator_force(u, v, phys)
        c = pid_antiwindup(gains, c, u, f)
        f = f * force_constant(q, phys)
        ext = passive_force(q, v, phys)
        if contact is None:
            fc = jnp.zeros_like(q)
        else:
            fc = contact_force(penetration(q, tgt_k, contact), contact)
            ext = ext - contact.sign * fc  # the pad pushes the tool away from the platform
        d = d.replace(ctrl=d.ctrl.at[0].set(f),
                      qfrc_applied=d.qfrc_applied.at[0].set(ext),
                      mocap_pos=d.mocap_pos.at[0].set(tip0.at[0].add(tgt_k)))
        d = mjx_util.step(model, d)
        return (d, c), (q, f, fc)

    _, (q, f, fc) = jax.lax.scan(body, (data, ctl), (r, noise, target), unroll=unroll)
    return (q, f) if contact is None else (q, f, fc)


def batch_rollout(servo: Servo, r: jax.Array, noise: jax.Array, q0: jax.Array, latency: int = 0,
                  target: jax.Array | None = None, contact: Contact | None = None, unroll: int = 1):
    """``rollout`` vmapped over a leading trial axis of ``r``, ``noise``, ``q0`` (and ``target``;
    required with ``contact``, which is shared by all trials)."""
    if target is None:
        if contact is not None:
            raise ValueError("contact needs the target trajectory")
        return jax.vmap(lambda rr, nn, qq: rollout(servo, rr, nn, qq, latency=latency, unroll=unroll))(
            r, noise, q0)
    return jax.vmap(lambda rr, nn, qq, tt: rollout(servo, rr, nn, qq, tt, latency, contact, unroll))(
        r, noise, q0, target)


def make_servo(dtype=jnp.float32, f3db_hz: float = 20.6, spread: float = 1.5,
               filter_ratio: float = 4.0, stationary_mm: float = 0.009, pot_lsb_mm: float = 0.0,
               force_droop: float = 0.0) -> tuple[Servo, dict]:
    """The calibrated MCI: differentiable MJX model, fitted gains, default physics.

    ``pot_lsb_mm`` and ``force_droop`` switch on the quantised potentiometer reading and the
    force-constant droop (``POT_LSB_MM``, ``FORCE_DROOP``: the Section 3 hardware).  The
    potentiometer noise is calibrated to the stationary error ``stationary_mm``
    (``calibrate_pot_noise``), the quantisation counted as white noise of variance lsb^2 / 12
    (floored at zero).  Returns (servo, info) with info = {"mass_kg", "dt_s",
    "slowest_pole_rad_s"}; the command latency
    is fitted separately by ``fit_command_latency`` (it needs the tracked motion's spectrum).
    """
    mj = load_model(differentiable=True)
    mass, dt = moving_mass(mj), float(mj.opt.timestep)
    gains = fit_pid_gains(mass, dt, f3db_hz, spread, filter_ratio)
    total = calibrate_pot_noise(mass, gains, dt, stationary_mm * MM)
    sigma = math.sqrt(max(total ** 2 - (pot_lsb_mm * MM) ** 2 / 12.0, 0.0))
    phys = default_physics(load_model(differentiable=False), dtype)._replace(
        pot_noise=jnp.asarray(sigma, dtype), pot_lsb=jnp.asarray(pot_lsb_mm * MM, dtype),
        force_droop=jnp.asarray(force_droop, dtype))
    servo = Servo(model=put_model(mj), gains=PIDGains(*(jnp.asarray(g, dtype) for g in gains)),
                  phys=phys)
    eig = np.linalg.eigvals(loop_matrices(mass, gains, dt)[0])
    pole = float(-np.log(np.max(np.abs(eig))) / dt)  # slowest closed-loop pole (rad/s)
    return servo, {"mass_kg": mass, "dt_s": dt, "slowest_pole_rad_s": pole}
