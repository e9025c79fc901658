"""Table 1 and Fig. 13 of Schweikard et al. (2000), "Accuracy of Motion Tracking", with the MJX
radiosurgery arm of ``models.arm`` (``kind = "robot_lag"``).

Procedure:

1. offline kinematic check of the 5 cm compensation envelope about the treatment target
   (Discussion): IK reachability, joint limits, no self/floor collision (``arm.check_envelope``);
   the simulation is refused if it fails;
2. the one fitted parameter: the trajectory generator's time constant T, fitted to the Table 1
   numbers of ``paper.fit_to`` (default: the time lag at 6 mm/s, the number T sets one-to-one --
   the ramp lag is L + T + (1 - k_ff) / Kv -- at the middle speed) on the reduced model of the
   chain (``arm.fit_generator_tau``); everything else is an input: the pipeline latency (IR frames at
   60 Hz, the robot's 12 ms command cycle), the generator's limits and inner loops, the joint
   servo's position / velocity loops (``[controller]``, ``models.arm`` "Parameters");
3. the motion-table experiment in MJX: the needle pointer (mocap target) moves back and forth
   over 20 mm at 3, 6, 10 mm/s; RMS error (Table 1 "RMS error"), time lag (shift of the target
   curve that best matches the robot curve) and phase shift 360 lag / period, beside the paper:
   the numbers T was not fitted to are predictions (five of six by default), so is the fall of
   the lag with speed; the same rollouts without the pipeline latency give the lag of the arm and
   its controller alone;
4. breathing-like motion (Lujan z0 - b cos^{2n}(pi t / tau - phi)) with the same arm: the lag
   error at samples whose target speed is 2-4 mm/s (paper: "typical respiratory velocity of
   2-4 mm/sec results in a (systematic) lag between 1 and 2 mm"), a prediction.

All runs (calibration and measurement, every speed and the breathing trace) share one jitted,
vmapped rollout (``experiments.arm_runs``); the two rollouts (the arm's own lag, then the
whole chain) are the resumable pieces.  Results: ``<name>.csv`` (Table 1 beside the paper),
``<name>_breathing.csv`` (the breathing trace at 25 Hz), ``<name>_envelope.csv`` (the envelope
check), ``<name>_claims.csv`` (the checkable claims: kind prediction / fitted / input, paper value,
ours, tolerance, holds), ``<name>_fig13.npz`` (the curves of Fig. 13), ``<name>.json`` (calibration, breathing
summary, envelope check) and ``<name>_fig13.png``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..config import ConfigError
from ..schema import NAME_DOC, Common, field_range
from ..study import Results, ResultFiles, RunContext, Study


@dataclass(frozen=True)
class MotionTableConfig:
    """The motion-table experiment (Fig. 12, 13): linear back-and-forth motion of the needle."""

    speeds_mm_s: tuple[float, ...] = field(default=(3.0, 6.0, 10.0), metadata=field_range(0.0, 50.0, False))
    stroke_mm: float = field(default=20.0, metadata=field_range(0.0, 100.0, False, doc="motion range (mm)"))
    duration_s: float = field(default=27.0, metadata=field_range(2.0, 120.0, doc="simulated time (s)"))
    settle_s: float = field(default=1.0, metadata=field_range(0.0, 60.0, doc="start-up excluded (s)"))
    direction: tuple[float, ...] = field(default=(0.0, 1.0, 0.0), metadata=field_range(-1.0, 1.0,
                                         doc="world direction of the motion (normalised)"))


@dataclass(frozen=True)
class PaperConfig:
    """Table 1 of the paper: the calibration targets (and the reference printed beside)."""

    rms_mm: tuple[float, ...] = field(default=(0.9, 1.8, 2.8), metadata=field_range(0.0, 100.0, False))
    lag_s: tuple[float, ...] = field(default=(0.33, 0.30, 0.30), metadata=field_range(0.0, 5.0, False))
    phase_deg: tuple[float, ...] = field(default=(8.9, 16.5, 25.2), metadata=field_range(0.0, 360.0))
    breathing_lag_mm: tuple[float, ...] = field(default=(1.0, 2.0), metadata=field_range(0.0, 100.0))
    fit_to: tuple[str, ...] = field(default=("lag_6",), metadata={
        "doc": "the Table 1 numbers the generator time constant T is fitted to ('rms_<speed>' / "
               "'lag_<speed>', e.g. 'lag_6'); every other number is a prediction"})


@dataclass(frozen=True)
class BreathingConfig:
    """Breathing-like target motion (Lujan shape) for the 2-4 mm/s lag check."""

    amplitude_mm: float = field(default=10.0, metadata=field_range(0.0, 50.0, False, doc="b (mm)"))
    period_s: float = field(default=4.5, metadata=field_range(1.0, 20.0, doc="tau (s)"))
    n: int = field(default=1, metadata=field_range(1, 6, doc="shape exponent (cos^(2n))"))
    phase: float = field(default=0.3, metadata=field_range(-10.0, 10.0, doc="phi (rad)"))
    speed_band_mm_s: tuple[float, ...] = field(default=(2.0, 4.0), metadata=field_range(0.0, 100.0))
    direction: tuple[float, ...] = field(default=(0.0, 1.0, 0.3), metadata=field_range(-1.0, 1.0))


@dataclass(frozen=True)
class ControllerConfig:
    """The arm's controller (``models.arm`` "Parameters"): inputs from a KR 240-class robot and the
    paper, except the generator time constant, the one parameter fitted to Table 1."""

    ir_rate_hz: float = field(default=60.0, metadata=field_range(1.0, 1000.0, doc="IR tracking frame rate (Hz)"))
    ir_processing_frames: float = field(default=1.0, metadata=field_range(0.0, 10.0,
                                        doc="frames of IR localisation / correlation processing"))
    command_cycle_s: float = field(default=0.012, metadata=field_range(0.001, 0.1,
                                   doc="robot command cycle (KUKA RSI: 0.012 IPO, 0.004 IPO_FAST)"))
    v_max_m_s: float = field(default=2.0, metadata=field_range(0.0, 10.0, False, doc="generator velocity limit"))
    a_max_m_s2: float = field(default=2.0, metadata=field_range(0.0, 100.0, False, doc="acceleration limit"))
    j_max_m_s3: float = field(default=20.0, metadata=field_range(0.0, 1e4, False, doc="jerk limit"))
    k_vel: float = field(default=20.0, metadata=field_range(0.1, 1000.0, doc="generator velocity loop (1/s)"))
    k_acc: float = field(default=80.0, metadata=field_range(0.1, 1000.0, doc="generator acceleration loop (1/s)"))
    kv_pos: float = field(default=20.0, metadata=field_range(0.1, 200.0, doc="joint position-loop gain Kv (1/s)"))
    omega_vel: float = field(default=80.0, metadata=field_range(0.1, 1000.0, doc="joint velocity loop (rad/s)"))
    k_ff: float = field(default=0.0, metadata=field_range(0.0, 1.0, doc="joint velocity feed-forward"))
    k_task: float = field(default=8.0, metadata=field_range(0.1, 100.0, doc="IK drift correction (1/s)"))
    damping_dls: float = field(default=0.05, metadata=field_range(0.0, 1.0))
    tau_bounds_s: tuple[float, ...] = field(default=(0.02, 1.0), metadata=field_range(0.001, 5.0,
                                            doc="search interval of the fitted generator time constant (s)"))


@dataclass(frozen=True)
class RobotLagConfig(Common):
    """``kind = "robot_lag"``: the motion table, the paper's Table 1, the breathing check, the
    inner-loop gains.  No random draws (``seed`` is unused)."""

    name: str = field(default="table1_robot_lag", metadata={"doc": NAME_DOC, "pattern": "name"})
    motion_table: MotionTableConfig = MotionTableConfig()
    paper: PaperConfig = PaperConfig()
    breathing: BreathingConfig = BreathingConfig()
    controller: ControllerConfig = ControllerConfig()


def table1_ids(speeds_mm_s) -> list[str]:
    """The ids of Table 1's numbers: the RMS errors, then the time lags, one per speed."""
    return [f"{q}_{v:g}" for q in ("rms", "lag") for v in speeds_mm_s]


def _validate(cfg: RobotLagConfig) -> None:
    n = len(cfg.motion_table.speeds_mm_s)
    if n == 0:
        raise ConfigError("motion_table.speeds_mm_s must hold at least one speed")
    for key in ("rms_mm", "lag_s", "phase_deg"):
        got = len(getattr(cfg.paper, key))
        if got != n:
            raise ConfigError(f"paper.{key} has {got} value(s): it needs one value per speed of "
                              f"motion_table.speeds_mm_s ({n})")
    allowed = table1_ids(cfg.motion_table.speeds_mm_s)
    bad = [x for x in cfg.paper.fit_to if x not in allowed]
    if bad or not cfg.paper.fit_to or len(set(cfg.paper.fit_to)) != len(cfg.paper.fit_to):
        raise ConfigError(f"paper.fit_to = {list(cfg.paper.fit_to)}: allowed one or more distinct of "
                          f"{allowed} (the RMS errors and time lags of motion_table.speeds_mm_s)")
    for key, v in (("motion_table.direction", cfg.motion_table.direction),
                   ("breathing.direction", cfg.breathing.direction)):
        if len(v) != 3 or not any(v):
            raise ConfigError(f"{key} = {list(v)} must be a non-zero 3-vector")
    band = cfg.breathing.speed_band_mm_s
    if len(band) != 2 or band[0] >= band[1]:
        raise ConfigError(f"breathing.speed_band_mm_s = {list(band)} must be [lo, hi] with lo < hi")
    tb = cfg.controller.tau_bounds_s
    if len(tb) != 2 or tb[0] >= tb[1]:
        raise ConfigError(f"controller.tau_bounds_s = {list(tb)} must be [lo, hi] (s) with lo < hi")
    if cfg.controller.k_acc <= 1.0 / tb[0]:
        raise ConfigError(f"controller.k_acc = {cfg.controller.k_acc} must exceed 1 / tau_bounds_s[0] = "
                          f"{1.0 / tb[0]:g} (the generator is stable for k_acc > 1 / T)")
    if cfg.motion_table.settle_s >= cfg.motion_table.duration_s:
        raise ConfigError(f"motion_table.settle_s = {cfg.motion_table.settle_s} must be below "
                          f"motion_table.duration_s = {cfg.motion_table.duration_s}")


# ---- signals ----------------------------------------------------------------------------------

def lujan(t: np.ndarray, b: float, period: float, n: int, phase: float) -> np.ndarray:
    """Lujan et al. breathing shape -b cos^{2n}(pi t / tau - phi) (z0 = 0), in the units of b."""
    return -b * np.cos(np.pi * np.asarray(t, float) / period - phase) ** (2 * n)


def section_speed(x: np.ndarray, dt: float, window_s: float) -> np.ndarray:
    """Mean target speed over the preceding ``window_s`` (mm/s): |x(t) - x(t - w)| / w, the speed
    of the curve section the robot lags behind (Fig. 14 "lags for various sections of the curve
    with different velocities"); the first ``window_s`` is nan."""
    n = max(1, int(round(window_s / dt)))
    v = np.full(x.shape[0], np.nan)
    v[n:] = np.linalg.norm(x[n:] - x[:-n], axis=1) / (n * dt)
    return v


def speed_band_error(y: np.ndarray, x: np.ndarray, speed: np.ndarray, band) -> dict:
    """Lag error |y - x| (mm) at the samples whose (section) speed lies in ``band`` (mm/s)."""
    e = np.linalg.norm(y - x, axis=1)
    sel = (speed >= band[0]) & (speed <= band[1])
    if not np.any(sel):
        return {"n": 0, "mean_mm": math.nan, "p05_mm": math.nan, "p95_mm": math.nan}
    return {"n": int(sel.sum()), "mean_mm": float(e[sel].mean()),
            "p05_mm": float(np.percentile(e[sel], 5)), "p95_mm": float(np.percentile(e[sel], 95))}


def generator_peaks(cmd: np.ndarray, dt: float, g: dict) -> list[dict]:
    """Peak |v|, |a|, |j| (per axis) of the trajectory generator on each command trace (B, T, 3)
    (``trajgen.trajgen_numpy``, the generator's own equations; finite differences of its output)."""
    from mocomp.models import trajgen

    out = []
    for c in cmd:
        p = trajgen.trajgen_numpy(c, g, dt)
        v = np.diff(p, axis=0) / dt
        acc = np.diff(v, axis=0) / dt
        out.append({"v": float(np.abs(v).max()), "a": float(np.abs(acc).max()),
                    "j": float(np.abs(np.diff(acc, axis=0) / dt).max())})
    return out


def claims_table(table: pd.DataFrame, meta: dict, pp: PaperConfig) -> pd.DataFrame:
    """Table 1's checkable claims (id, claim, kind, paper value, ours, tolerance, holds): RMS and
    lag per speed (predictions within 15 %), the lag falling with speed, the breathing lag error
    at 2-4 mm/s within the paper's 1-2 mm, and the fitted parameter.  The numbers T was fitted to
    (``paper.fit_to``) are of kind "fitted", the others predictions."""
    def kind(rid: str) -> str:
        return "fitted" if rid in pp.fit_to else "prediction"

    rows = []
    for _, r in table.iterrows():
        v = f"{r.speed_mm_s:g}"
        rows.append({"id": f"table1_rms_{v}", "claim": f"RMS error at {v} mm/s (mm)", "kind": kind(f"rms_{v}"),
                     "paper_value": r.rms_paper_mm, "ours": r.rms_mm, "tolerance": "15 %",
                     "holds": bool(abs(r.rms_miss_rel) <= 0.15)})
    for _, r in table.iterrows():
        v = f"{r.speed_mm_s:g}"
        rows.append({"id": f"table1_lag_{v}", "claim": f"time lag at {v} mm/s (s)", "kind": kind(f"lag_{v}"),
                     "paper_value": r.lag_paper_s, "ours": r.lag_s, "tolerance": "15 %",
                     "holds": bool(abs(r.lag_miss_rel) <= 0.15)})
    lo, hi = table.iloc[0], table.iloc[-1]
    rows.append({"id": "table1_lag_falls", "claim": f"lag at {hi.speed_mm_s:g} mm/s below lag at "
                 f"{lo.speed_mm_s:g} mm/s (s difference)", "kind": "prediction",
                 "paper_value": hi.lag_paper_s - lo.lag_paper_s, "ours": hi.lag_s - lo.lag_s,
                 "tolerance": "< 0", "holds": bool(hi.lag_s < lo.lag_s)})
    b = meta["breathing"]["section_speed"]
    blo, bhi = pp.breathing_lag_mm
    rows.append({"id": "breathing_lag_error", "claim": "lag error at 2-4 mm/s breathing sections (mm, mean)",
                 "kind": "prediction", "paper_value": f"{blo:g}-{bhi:g}", "ours": b["mean_mm"],
                 "tolerance": f"within [{blo:g}, {bhi:g}]", "holds": bool(blo <= b["mean_mm"] <= bhi)})
    cal = meta["calibration"]
    rows.append({"id": "generator_tau", "claim": "trajectory generator time constant T (s)", "kind": "fitted",
                 "paper_value": "", "ours": cal["T_s"], "tolerance": "", "holds": ""})
    rows.append({"id": "pipeline_latency", "claim": "pipeline latency: IR frames + command cycle (s)",
                 "kind": "input", "paper_value": "", "ours": cal["pipeline_latency_s"], "tolerance": "",
                 "holds": ""})
    return pd.DataFrame(rows)


# ---- the experiment ---------------------------------------------------------------------------

def run(cfg: RobotLagConfig, ctx: RunContext) -> Results:
    """Table 1 beside the paper's values, the breathing check and the envelope check (module
    docstring)."""
    import jax.numpy as jnp

    from mocomp.models import arm

    from ..arm_runs import arm_runner, controller_gains, controller_values, fit_table1, latency, stack_gains, unit

    dtype = ctx.dtype
    mt, br, pp, cc = cfg.motion_table, cfg.breathing, cfg.paper, cfg.controller
    mj = arm.load_model(differentiable=False)
    dt = float(mj.opt.timestep)
    q_home = arm.home_qpos(mj)
    x0, _ = arm.focus_pose(mj, q_home)

    # 1. offline kinematic check of the envelope (refuse to simulate if it fails)
    env = arm.check_envelope(mj, q_home, arm.envelope_points(x0, arm.ENVELOPE_M))
    env_table = pd.DataFrame({
        "dx_mm": (env.points[:, 0] - x0[0]) / arm.MM, "dy_mm": (env.points[:, 1] - x0[1]) / arm.MM,
        "dz_mm": (env.points[:, 2] - x0[2]) / arm.MM, "reachable": env.reachable,
        "in_limits": env.in_limits, "collision_free": env.collision_free,
        "ik_residual_mm": env.residual_m / arm.MM,
        **{f"q{j + 1}_rad": env.q[:, j] for j in range(env.q.shape[1])}})
    if not env.ok:
        bad = env_table[~(env_table.reachable & env_table.in_limits & env_table.collision_free)]
        raise RuntimeError(f"kinematic check of the 5 cm envelope failed at {len(bad)} of "
                           f"{len(env_table)} points:\n{bad.to_string(index=False)}")

    # 2. the one fitted parameter: the generator time constant T (reduced model, no MJX)
    fit, ramp = fit_table1(cfg, dt)
    lat = latency(cc)

    # targets: every speed, then the breathing trace (metres, world frame)
    n_t = int(round(mt.duration_s / dt))
    t = np.arange(n_t) * dt
    u_mt, u_br = unit(mt.direction), unit(br.direction)
    s_mt = np.stack([arm.triangle_wave(t, v, mt.stroke_mm) for v in mt.speeds_mm_s])  # mm
    s_br = lujan(t, br.amplitude_mm, br.period_s, br.n, br.phase)
    s_br = s_br - s_br[0]
    disp = np.concatenate([s_mt[:, :, None] * u_mt, (s_br[:, None] * u_br)[None]], 0) * arm.MM
    targets = jnp.asarray(x0 + disp, dtype)
    b = targets.shape[0]
    a, roll = arm_runner(dtype, x0)
    # start on the motion: the arm rests with its focus at the first target point
    r_home = arm.focus_pose(mj, q_home)[1]
    q_start = jnp.asarray(np.array([arm.ik(mj, np.asarray(targets[k, 0], float), r_home, q_home)[0]
                                    for k in range(b)]), dtype)
    gains = controller_gains(cc, fit.tau_s, dtype)
    alone = controller_gains(cc, fit.tau_s, dtype, latency_s=0.0)

    ctx.expect(2)
    # 3a. the arm and its controller alone (no pipeline latency) on the same targets
    got = ctx.piece("arm_alone", lambda: {"y": roll(targets, stack_gains(alone, b), q_start)[0]},
                    "rollouts of the arm and its controller, no pipeline latency")
    y0 = np.asarray(got["y"], float)
    keep = t >= mt.settle_s
    proj = lambda y, k: (y[k] - x0) @ u_mt / arm.MM  # noqa: E731  (mm along the motion)
    lag_alone = [arm.lag_s(proj(y0, k)[keep], s_mt[k][keep], dt) for k in range(len(mt.speeds_mm_s))]

    # 3b./4. the whole chain: pipeline latency, generator, servo, arm
    got = ctx.piece("pipeline", lambda: dict(zip("yqt", roll(targets, stack_gains(gains, b), q_start))),
                    "rollouts of the whole tracking chain")
    y, tau = (np.asarray(got[k], float) for k in "yt")
    g_fit = controller_values(cc, fit.tau_s)
    model_stats = arm.table1_statistics(mt.speeds_mm_s, mt.stroke_mm, mt.duration_s, mt.settle_s, dt, g_fit)
    # the generator's own states on the delayed commands (same equations, float64): limit use
    cmd = np.stack([np.asarray(arm.delay_signal(jnp.asarray(d), dt, lat.total_s()), float) for d in disp])
    peaks = generator_peaks(cmd, dt, g_fit)
    rows = []
    for k, v in enumerate(mt.speeds_mm_s):
        yk = (y[k] - x0) / arm.MM  # mm, 3-D
        xk = s_mt[k][:, None] * u_mt
        lag = arm.lag_s(yk[keep], xk[keep], dt)
        rms = arm.rms_error(yk[keep], xk[keep])
        rows.append({
            "speed_mm_s": v, "rms_mm": rms, "rms_paper_mm": pp.rms_mm[k],
            "rms_miss_rel": rms / pp.rms_mm[k] - 1.0,
            "lag_s": lag, "lag_paper_s": pp.lag_s[k], "lag_miss_rel": lag / pp.lag_s[k] - 1.0,
            "phase_deg": 360.0 * lag / (2.0 * mt.stroke_mm / v), "phase_paper_deg": pp.phase_deg[k],
            "lag_arm_alone_s": lag_alone[k],
            "rms_reduced_model_mm": model_stats[k, 0], "lag_reduced_model_s": model_stats[k, 1],
            "peak_gen_speed_m_s": peaks[k]["v"], "peak_gen_acc_m_s2": peaks[k]["a"],
            "peak_gen_jerk_m_s3": peaks[k]["j"],
            "max_torque_frac": float(np.max(np.abs(tau[k]) / np.asarray(a.phys.torque_max))),
            "max_offaxis_mm": float(np.max(np.abs(yk - (yk @ u_mt)[:, None] * u_mt))),
        })
    table = pd.DataFrame(rows)

    yb = (y[-1] - x0) / arm.MM
    xb = s_br[:, None] * u_br
    vb = np.linalg.norm(np.gradient(xb, dt, axis=0), axis=1)
    lag_b = arm.lag_s(yb[keep], xb[keep], dt)
    vs = section_speed(xb, dt, lag_b)
    band = speed_band_error(yb[keep], xb[keep], vs[keep], br.speed_band_mm_s)
    band_inst = speed_band_error(yb[keep], xb[keep], vb[keep], br.speed_band_mm_s)
    breath = pd.DataFrame({"t_s": t, "target_mm": xb @ u_br, "robot_mm": yb @ u_br,
                           "speed_mm_s": vb, "section_speed_mm_s": vs,
                           "error_mm": np.linalg.norm(yb - xb, axis=1)})
    meta = {
        "dt_s": dt,
        "calibration": {"fitted_parameter": "controller generator time constant T (tau_s)",
                        "method": "bounded scalar least squares of T (relative residuals) to the Table 1 "
                                  "numbers of fitted_to on the reduced model of the chain (arm.pipeline_"
                                  "response); every other parameter an input, every other number a prediction",
                        "fitted_to": list(pp.fit_to), "residuals_order": table1_ids(mt.speeds_mm_s),
                        "T_s": fit.tau_s, "residuals_rel": fit.residuals.tolist(),
                        "pipeline_latency_s": lat.total_s(), "pipeline_latency_parts_s": lat.parts(),
                        "predicted_ramp_lag_s": ramp,
                        "inputs": {k: g_fit[k] for k in ("v_max", "a_max", "j_max", "k_vel", "k_acc",
                                                         "kv_pos", "omega_vel", "k_ff", "k_task")}},
        "lag_falls_with_speed": bool(table.lag_s.iloc[-1] < table.lag_s.iloc[0]),
        "generator_limits_hit": bool(any(pk[q] > 0.5 * g_fit[m] for pk in peaks
                                         for q, m in (("v", "v_max"), ("a", "a_max"), ("j", "j_max")))),
        "breathing": {"section_speed": band, "instantaneous_speed": band_inst,
                      "band_mm_s": list(br.speed_band_mm_s), "section_window_s": lag_b,
                      "paper_lag_mm": list(pp.breathing_lag_mm),
                      "peak_speed_mm_s": float(vb.max()), "rms_mm": arm.rms_error(yb[keep], xb[keep]),
                      "lag_s": lag_b},
        "envelope_check": {"ok": bool(env.ok), "n_points": int(env.points.shape[0]),
                           "radius_m": arm.ENVELOPE_M,
                           "max_ik_residual_mm": float(env.residual_m.max() / arm.MM)},
    }
    claims = claims_table(table, meta, pp)
    fig13 = {"t_s": t, "speeds_mm_s": np.asarray(mt.speeds_mm_s, float), "target_mm": s_mt,
             "robot_mm": np.stack([proj(y, k) for k in range(len(mt.speeds_mm_s))]),
             "breathing_target_mm": breath.target_mm.to_numpy(),
             "breathing_robot_mm": breath.robot_mm.to_numpy()}
    return Results(tables={"": table, "_breathing": breath.iloc[::10],  # every 10th period: 25 Hz
                           "_envelope": env_table, "_claims": claims},
                   arrays={"_fig13": fig13}, meta=meta)


def plot(files: ResultFiles) -> list:
    """Fig. 13: needle (motion table) and robot curves per speed, plus the breathing trace."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table, c = files.table(), files.arrays("_fig13")
    t, speeds = c["t_s"], c["speeds_mm_s"]
    n = len(speeds)
    fig, axes = plt.subplots(n + 1, 1, figsize=(9, 2.3 * (n + 1)), constrained_layout=True)
    for k, ax in enumerate(axes[:n]):
        ax.plot(t, c["target_mm"][k], "k-", lw=1.2, label="needle pointer (motion table)")
        ax.plot(t, c["robot_mm"][k], "r--", lw=1.2, label="robot (beam focus)")
        r = table.iloc[k]
        ax.set_title(f"V = {speeds[k]:g} mm/s: RMS {r.rms_mm:.2f} mm (paper {r.rms_paper_mm:g}), "
                     f"lag {r.lag_s:.3f} s (paper {r.lag_paper_s:g})", fontsize=9)
        ax.set_ylabel("mm")
        ax.set_xlim(0, min(t[-1], 2 * 2 * 20.0 / speeds[k] + 1))
    axes[0].legend(fontsize=8, loc="upper right")
    ax = axes[n]
    ax.plot(t, c["breathing_target_mm"], "k-", lw=1.2, label="breathing target")
    ax.plot(t, c["breathing_robot_mm"], "r--", lw=1.2, label="robot")
    ax.set_xlim(0, min(t[-1], 15))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mm")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("Lujan breathing motion, same arm and controller", fontsize=9)
    path = files.plot_path("_fig13")
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
    return [path]


STUDY = Study(
    kind="robot_lag",
    config=RobotLagConfig,
    run=run,
    plot=plot,
    doc="Robot-arm lag on a motion table (Schweikard et al. 2000, Table 1, Fig. 13), MJX arm.",
    # no Monte Carlo: the size of a run is the simulated time of its batch of rollouts
    trials_key="motion_table.duration_s",
    tiny=("motion_table.duration_s=3.0",),
    validate=_validate,
)
