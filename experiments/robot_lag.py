"""Table 1 and Fig. 13 of Schweikard et al. (2000), "Accuracy of Motion Tracking", with the MJX
radiosurgery arm of ``models.arm``.

Procedure (``run_table1``):

1. offline kinematic check of the 5 cm compensation envelope about the treatment target
   (Discussion): IK reachability, joint limits, no self/floor collision (``arm.check_envelope``);
   the simulation is refused if it fails;
2. calibration: (L, T) of the lag model e^{-sL} / (T s + 1) by least squares to the paper's RMS
   errors and time lags (``arm.fit_lag_model``); the arm's own lag delta (L = T = 0, measured in
   MJX on the motion-table curves) is subtracted from L to give the controller's command latency;
3. the motion-table experiment in MJX: the needle pointer (mocap target) moves back and forth
   over 20 mm at 3, 6, 10 mm/s; RMS error (Table 1 "RMS error"), time lag (shift of the target
   curve that best matches the robot curve) and phase shift 360 lag / period, beside the paper;
4. breathing-like motion (Lujan z0 - b cos^{2n}(pi t / tau - phi)) with the same calibrated arm:
   the lag error at samples whose target speed is 2-4 mm/s (paper: "typical respiratory velocity
   of 2-4 mm/sec results in a (systematic) lag between 1 and 2 mm").

All runs (calibration and measurement, every speed and the breathing trace) share one jitted,
vmapped rollout.  Writes ``<out>/table1_robot_lag.csv``, ``table1_robot_lag.json`` (calibration,
breathing summary, envelope check, environment), ``table1_robot_lag_fig13.png``,
``arm_breathing_lag.csv`` and ``arm_envelope_check.csv``.

``run_resp_tracking`` (configs/resp_tracking.toml): the same calibrated arm follows an internal
target inferred by a linear correlation model, with and without predicting the external signal the
identified lag ahead (nLMS, RLS) -- the prediction the paper leaves to future work.
"""
from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import json  # noqa: E402
import math  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from models import arm  # noqa: E402

from .config import ConfigError, parse_section, read_toml  # noqa: E402
from .sweep import atomic_write, environment  # noqa: E402


def _rng(lo, hi, lo_incl=True, hi_incl=True, doc=""):
    return {"range": (lo, hi, lo_incl, hi_incl), "doc": doc}


@dataclass(frozen=True)
class MotionTableConfig:
    """The motion-table experiment (Fig. 12, 13): linear back-and-forth motion of the needle."""

    speeds_mm_s: tuple[float, ...] = field(default=(3.0, 6.0, 10.0), metadata=_rng(0.0, 50.0, False))
    stroke_mm: float = field(default=20.0, metadata=_rng(0.0, 100.0, False, doc="motion range (mm)"))
    duration_s: float = field(default=27.0, metadata=_rng(2.0, 120.0, doc="simulated time (s)"))
    settle_s: float = field(default=1.0, metadata=_rng(0.0, 60.0, doc="start-up excluded (s)"))
    direction: tuple[float, ...] = field(default=(0.0, 1.0, 0.0), metadata=_rng(-1.0, 1.0,
                                         doc="world direction of the motion (normalised)"))


@dataclass(frozen=True)
class PaperConfig:
    """Table 1 of the paper: the calibration targets (and the reference printed beside)."""

    rms_mm: tuple[float, ...] = field(default=(0.9, 1.8, 2.8), metadata=_rng(0.0, 100.0, False))
    lag_s: tuple[float, ...] = field(default=(0.33, 0.30, 0.30), metadata=_rng(0.0, 5.0, False))
    phase_deg: tuple[float, ...] = field(default=(8.9, 16.5, 25.2), metadata=_rng(0.0, 360.0))
    breathing_lag_mm: tuple[float, ...] = field(default=(1.0, 2.0), metadata=_rng(0.0, 100.0))


@dataclass(frozen=True)
class BreathingConfig:
    """Breathing-like target motion (Lujan shape) for the 2-4 mm/s lag check."""

    amplitude_mm: float = field(default=10.0, metadata=_rng(0.0, 50.0, False, doc="b (mm)"))
    period_s: float = field(default=4.5, metadata=_rng(1.0, 20.0, doc="tau (s)"))
    n: int = field(default=1, metadata=_rng(1, 6, doc="shape exponent (cos^(2n))"))
    phase: float = field(default=0.3, metadata=_rng(-10.0, 10.0, doc="phi (rad)"))
    speed_band_mm_s: tuple[float, ...] = field(default=(2.0, 4.0), metadata=_rng(0.0, 100.0))
    direction: tuple[float, ...] = field(default=(0.0, 1.0, 0.3), metadata=_rng(-1.0, 1.0))


@dataclass(frozen=True)
class ControllerConfig:
    """Inner-loop gains (not calibrated; see ``models.arm.default_gains``)."""

    k_task: float = field(default=8.0, metadata=_rng(0.1, 100.0, doc="1/s"))
    omega_joint: float = field(default=25.0, metadata=_rng(1.0, 200.0, doc="rad/s"))
    damping_dls: float = field(default=0.05, metadata=_rng(0.0, 1.0))
    fit_x0: tuple[float, ...] = field(default=(0.2, 0.1), metadata=_rng(0.0, 2.0,
                                      doc="start of the (L, T) least squares (s)"))


@dataclass(frozen=True)
class Table1Config:
    name: str = "table1_robot_lag"
    title: str = ""
    dtype: str = "float32"
    motion_table: MotionTableConfig = MotionTableConfig()
    paper: PaperConfig = PaperConfig()
    breathing: BreathingConfig = BreathingConfig()
    controller: ControllerConfig = ControllerConfig()


_SECTIONS = {"motion_table": MotionTableConfig, "paper": PaperConfig, "breathing": BreathingConfig,
             "controller": ControllerConfig}


def load_config(path: str | Path) -> Table1Config:
    """Validated ``Table1Config`` from TOML; unknown keys and bad values raise ``ConfigError``."""
    data = read_toml(path)
    unknown = sorted(set(data) - set(_SECTIONS) - {"name", "title", "dtype"})
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}")
    kw = {k: parse_section(c, data.get(k, {}), k) for k, c in _SECTIONS.items()}
    for k in ("name", "title", "dtype"):
        if k in data:
            if not isinstance(data[k], str):
                raise ConfigError(f"{k} = {data[k]!r} must be a string")
            kw[k] = data[k]
    cfg = Table1Config(**kw)
    n = len(cfg.motion_table.speeds_mm_s)
    if not (len(cfg.paper.rms_mm) == len(cfg.paper.lag_s) == len(cfg.paper.phase_deg) == n):
        raise ConfigError("paper.rms_mm, paper.lag_s, paper.phase_deg need one value per speed")
    for key, v in (("motion_table.direction", cfg.motion_table.direction),
                   ("breathing.direction", cfg.breathing.direction)):
        if len(v) != 3 or not any(v):
            raise ConfigError(f"{key} = {list(v)} must be a non-zero 3-vector")
    if len(cfg.breathing.speed_band_mm_s) != 2 or cfg.breathing.speed_band_mm_s[0] >= cfg.breathing.speed_band_mm_s[1]:
        raise ConfigError("breathing.speed_band_mm_s must be [lo, hi] with lo < hi")
    if len(cfg.controller.fit_x0) != 2:
        raise ConfigError("controller.fit_x0 must be [L, T]")
    if cfg.dtype not in ("float32", "float64"):
        raise ConfigError(f"dtype = {cfg.dtype!r}: choose float32 or float64")
    return cfg


# ---- signals ----------------------------------------------------------------------------------

def unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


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


# ---- the experiment ---------------------------------------------------------------------------

def make_runner(a: arm.Arm, center):
    """jit(vmap) of ``arm.rollout`` over (targets (B, T, 3), gains and start poses (B, 6) with a
    leading B axis): one compilation for every run of the same shape."""
    return jax.jit(jax.vmap(lambda tt, gg, qq: arm.rollout(a, tt, qq, gg, center)))


def stack_gains(g: arm.TrackGains, b: int) -> arm.TrackGains:
    return jax.tree.map(lambda v: jnp.broadcast_to(v, (b,) + jnp.shape(v)), g)


def run_table1(config_path: str | Path, out_dir: str | Path = "results") -> pd.DataFrame:
    """Regenerate Table 1 beside the paper's values (module docstring); returns the table."""
    cfg = load_config(config_path)
    out_dir = Path(out_dir)
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    mt, br, pp, cc = cfg.motion_table, cfg.breathing, cfg.paper, cfg.controller
    with jax.enable_x64(cfg.dtype == "float64"):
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
            raise RuntimeError("kinematic check of the 5 cm envelope failed; see arm_envelope_check")

        # 2a. lag-model fit to Table 1
        fit = arm.fit_lag_model(mt.speeds_mm_s, pp.rms_mm, pp.lag_s, mt.stroke_mm, mt.duration_s,
                                mt.settle_s, dt, x0=cc.fit_x0)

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
        a = arm.make_arm(dtype)
        # start on the motion: the arm rests with its focus at the first target point
        q_start = []
        r_home = arm.focus_pose(mj, q_home)[1]
        for k in range(b):
            q_start.append(arm.ik(mj, np.asarray(targets[k, 0], float), r_home, q_home)[0])
        run = make_runner(a, jnp.asarray(x0, dtype))
        q_start = jnp.asarray(np.array(q_start), dtype)
        base = arm.default_gains(0.0, 0.0, dtype)._replace(
            k_task=jnp.asarray(cc.k_task, dtype), omega_joint=jnp.asarray(cc.omega_joint, dtype),
            damping_dls=jnp.asarray(cc.damping_dls, dtype))

        # 2b. the arm's own lag delta (L = T = 0) on the motion-table curves
        y0, _, _ = run(targets, stack_gains(base, b), q_start)
        y0 = np.asarray(y0, float)
        keep = t >= mt.settle_s
        proj = lambda y, k: (y[k] - x0) @ u_mt / arm.MM  # noqa: E731  (mm along the motion)
        delta = float(np.mean([arm.lag_s(proj(y0, k)[keep], s_mt[k][keep], dt)
                               for k in range(len(mt.speeds_mm_s))]))
        latency_cmd = max(0.0, fit.latency_s - delta)
        gains = base._replace(latency_s=jnp.asarray(latency_cmd, dtype), tau_s=jnp.asarray(fit.tau_s, dtype))

        # 3./4. the calibrated arm
        y, q, tau = run(targets, stack_gains(gains, b), q_start)
        y, q, tau = (np.asarray(v, float) for v in (y, q, tau))
    model_stats = arm.table1_statistics(mt.speeds_mm_s, mt.stroke_mm, mt.duration_s, mt.settle_s, dt,
                                        fit.latency_s, fit.tau_s)
    rows = []
    for k, v in enumerate(mt.speeds_mm_s):
        yk = (y[k] - x0) / arm.MM  # mm, 3-D
        xk = s_mt[k][:, None] * u_mt
        rms = arm.rms_error(yk[keep], xk[keep])
        lag = arm.lag_s(yk[keep], xk[keep], dt)
        period = 2.0 * mt.stroke_mm / v
        rows.append({
            "speed_mm_s": v, "rms_mm": rms, "rms_paper_mm": pp.rms_mm[k],
            "lag_s": lag, "lag_paper_s": pp.lag_s[k],
            "phase_deg": 360.0 * lag / period, "phase_paper_deg": pp.phase_deg[k],
            "rms_lag_model_mm": model_stats[k, 0], "lag_lag_model_s": model_stats[k, 1],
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
    summary = {
        "config": str(config_path), "dt_s": dt,
        "calibration": {"method": "least squares of (L, T) of exp(-sL)/(Ts+1) to Table 1 RMS + lag "
                                  "(relative residuals), then L_cmd = L - delta",
                        "L_s": fit.latency_s, "T_s": fit.tau_s, "L_std_s": float(fit.std[0]),
                        "T_std_s": float(fit.std[1]), "residuals_rel": fit.residuals.tolist(),
                        "arm_intrinsic_lag_delta_s": delta, "command_latency_s": latency_cmd,
                        "identified_total_lag_s": latency_cmd + delta + fit.tau_s},
        "breathing": {"section_speed": band, "instantaneous_speed": band_inst,
                      "band_mm_s": list(br.speed_band_mm_s), "section_window_s": lag_b,
                      "paper_lag_mm": list(pp.breathing_lag_mm),
                      "peak_speed_mm_s": float(vb.max()), "rms_mm": arm.rms_error(yb[keep], xb[keep]),
                      "lag_s": lag_b},
        "envelope_check": {"ok": env.ok, "n_points": int(env.points.shape[0]), "radius_m": arm.ENVELOPE_M,
                           "max_ik_residual_mm": float(env.residual_m.max() / arm.MM)},
        "environment": environment(),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "table1_robot_lag.csv", lambda p: table.to_csv(p, index=False))
    atomic_write(out_dir / "arm_breathing_lag.csv",  # every 10th period (25 Hz) keeps it small
                 lambda p: breath.iloc[::10].to_csv(p, index=False, float_format="%.5g"))
    atomic_write(out_dir / "arm_envelope_check.csv", lambda p: env_table.to_csv(p, index=False))
    atomic_write(out_dir / "table1_robot_lag.json",
                 lambda p: p.write_text(json.dumps(summary, indent=2, default=float)))
    plot_fig13(out_dir / "table1_robot_lag_fig13.png", t, s_mt, [proj(y, k) for k in range(len(mt.speeds_mm_s))],
               mt.speeds_mm_s, table, breath)
    return table


def plot_fig13(path: Path, t, targets_mm, robot_mm, speeds, table: pd.DataFrame, breath: pd.DataFrame) -> None:
    """Fig. 13: needle (motion table) and robot curves per speed, plus the breathing trace."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(speeds)
    fig, axes = plt.subplots(n + 1, 1, figsize=(9, 2.3 * (n + 1)), constrained_layout=True)
    for k, ax in enumerate(axes[:n]):
        ax.plot(t, targets_mm[k], "k-", lw=1.2, label="needle pointer (motion table)")
        ax.plot(t, robot_mm[k], "r--", lw=1.2, label="robot (beam focus)")
        r = table.iloc[k]
        ax.set_title(f"V = {speeds[k]:g} mm/s: RMS {r.rms_mm:.2f} mm (paper {r.rms_paper_mm:g}), "
                     f"lag {r.lag_s:.3f} s (paper {r.lag_paper_s:g})", fontsize=9)
        ax.set_ylabel("mm")
        ax.set_xlim(0, min(t[-1], 2 * 2 * 20.0 / speeds[k] + 1))
    axes[0].legend(fontsize=8, loc="upper right")
    ax = axes[n]
    ax.plot(breath.t_s, breath.target_mm, "k-", lw=1.2, label="breathing target")
    ax.plot(breath.t_s, breath.robot_mm, "r--", lw=1.2, label="robot")
    ax.set_xlim(0, min(breath.t_s.iloc[-1], 15))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mm")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("Lujan breathing motion, same calibrated arm", fontsize=9)
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


# ---- the arm follows a predicted internal target (configs/resp_tracking.toml) ------------------

@dataclass(frozen=True)
class SensorConfig:
    rate_hz: float = field(default=25.0, metadata=_rng(1.0, 1000.0, doc="infrared tracking rate (Hz)"))
    sigma_mm: float = field(default=0.01, metadata=_rng(0.0, 10.0, doc="infrared noise (paper: < 0.01 mm)"))
    xray_sigma_mm: float = field(default=0.3, metadata=_rng(0.0, 10.0, doc="fiducial localisation noise"))
    n_snapshots: int = field(default=5, metadata=_rng(2, 1000, doc="X-ray snapshots of the model"))


@dataclass(frozen=True)
class InternalConfig:
    """Internal target = nominal + gain * external displacement (the motion the correlation model
    must learn); mm of tumour motion per mm of external motion, per world axis."""

    gain: tuple[float, ...] = field(default=(0.2, 1.5, 0.4), metadata=_rng(-10.0, 10.0))


@dataclass(frozen=True)
class PredictionConfig:
    nlms_order: int = field(default=12, metadata=_rng(1, 500))
    nlms_mu: float = field(default=0.3, metadata=_rng(0.0, 2.0, False))
    rls_order: int = field(default=12, metadata=_rng(1, 200))
    rls_fading: float = field(default=0.995, metadata=_rng(0.0, 1.0, False))


@dataclass(frozen=True)
class RespEvalConfig:
    duration_s: float = field(default=40.0, metadata=_rng(5.0, 600.0))
    init_s: float = field(default=15.0, metadata=_rng(1.0, 600.0, doc="predictor warm-up, not scored"))
    seed: int = field(default=0, metadata=_rng(0, 2 ** 31 - 1))


@dataclass(frozen=True)
class RespTrackingConfig:
    name: str = "resp_tracking"
    title: str = ""
    table1_config: str = "configs/table1_robot_lag.toml"
    breathing: BreathingConfig = BreathingConfig()
    sensor: SensorConfig = SensorConfig()
    internal: InternalConfig = InternalConfig()
    prediction: PredictionConfig = PredictionConfig()
    eval: RespEvalConfig = RespEvalConfig()


_RESP_SECTIONS = {"breathing": BreathingConfig, "sensor": SensorConfig, "internal": InternalConfig,
                  "prediction": PredictionConfig, "eval": RespEvalConfig}


def load_resp_config(path: str | Path) -> RespTrackingConfig:
    data = read_toml(path)
    unknown = sorted(set(data) - set(_RESP_SECTIONS) - {"name", "title", "table1_config"})
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}")
    kw = {k: parse_section(c, data.get(k, {}), k) for k, c in _RESP_SECTIONS.items()}
    for k in ("name", "title", "table1_config"):
        if k in data:
            if not isinstance(data[k], str):
                raise ConfigError(f"{k} = {data[k]!r} must be a string")
            kw[k] = data[k]
    cfg = RespTrackingConfig(**kw)
    if len(cfg.internal.gain) != 3:
        raise ConfigError("internal.gain must be a 3-vector")
    if cfg.eval.init_s >= cfg.eval.duration_s:
        raise ConfigError("eval.init_s must be shorter than eval.duration_s")
    return cfg


def fit_correlation(z_snap: np.ndarray, p_snap: np.ndarray) -> np.ndarray:
    """Linear correlation model p = c0 + c1 z per axis from X-ray snapshots (least squares);
    returns (2, 3) coefficients.  (The paper's deformation model from "only a few time points".)"""
    a = np.stack([np.ones_like(z_snap), z_snap], 1)
    return np.linalg.lstsq(a, p_snap, rcond=None)[0]


def run_resp_tracking(config_path: str | Path, out_dir: str | Path = "results") -> pd.DataFrame:
    """The calibrated arm follows the internal target inferred from the external marker by the
    correlation model, (a) as is, the arm lagging by its identified L + T (the paper's system), and
    with the external signal predicted L + T ahead by (b) nLMS, (c) RLS (fading AR), plus (d) an
    oracle that commands the true future (the lower bound of the arm's own error).  Writes
    ``<out>/arm_resp_tracking.csv`` / ``.json`` / ``.png``."""
    from models.predictors import make_predictor, rollout as pred_rollout

    cfg = load_resp_config(config_path)
    t1 = load_config(cfg.table1_config)
    out_dir = Path(out_dir)
    mj = arm.load_model(differentiable=False)
    dt = float(mj.opt.timestep)
    q_home = arm.home_qpos(mj)
    x0, r_home = arm.focus_pose(mj, q_home)
    mt, pp = t1.motion_table, t1.paper
    fit = arm.fit_lag_model(mt.speeds_mm_s, pp.rms_mm, pp.lag_s, mt.stroke_mm, mt.duration_s,
                            mt.settle_s, dt, x0=t1.controller.fit_x0)
    lag_total = fit.latency_s + fit.tau_s
    br, se = cfg.breathing, cfg.sensor
    rng = np.random.default_rng(cfg.eval.seed)

    # external marker at the infrared rate; internal target on the control grid
    step = max(1, int(round(1.0 / (se.rate_hz * dt))))          # control periods per IR sample
    n_t = int(round(cfg.eval.duration_s / dt))
    t = np.arange(n_t) * dt
    ext = lujan(t, br.amplitude_mm, br.period_s, br.n, br.phase)
    ext = ext - ext[0]
    gain = np.asarray(cfg.internal.gain, float)
    internal = ext[:, None] * gain                                   # mm, true tumour displacement
    ti = t[::step]
    z = ext[::step] + rng.normal(0.0, se.sigma_mm, ti.size)          # IR measurement

    # correlation model from X-ray snapshots taken during the warm-up
    snap = rng.choice(np.nonzero(ti < cfg.eval.init_s)[0], se.n_snapshots, replace=False)
    coef = fit_correlation(z[snap], internal[::step][snap] + rng.normal(0, se.xray_sigma_mm, (snap.size, 3)))
    h = max(1, int(round(lag_total * se.rate_hz)))                   # prediction horizon (samples)
    n_init = int(round(cfg.eval.init_s * se.rate_hz))
    pr = cfg.prediction
    z_j = jnp.asarray(z, jnp.float32)
    z_nlms = np.asarray(arm.nlms_predict(z_j, pr.nlms_order, h, pr.nlms_mu), float)
    rls = make_predictor("fading_ar", se.rate_hz, order=pr.rls_order)
    params = rls.default_params()._replace(fading=jnp.float32(pr.rls_fading))
    n0 = 2 * pr.rls_order + h + 1  # first sample the RLS can predict
    preds = np.asarray(pred_rollout(rls, params, z_j, n0, h), float)  # predicts z[n0:]
    z_rls = z.copy()
    z_rls[n0 - h:z.size - h] = preds                                  # made at k, for k + h

    def to_grid(zs):  # zero-order hold of the IR-rate command onto the control grid, mapped inside
        zz = np.repeat(zs, step)[:n_t]
        return coef[0] + zz[:, None] * coef[1]

    n_lag = int(round(lag_total / dt))  # the oracle commands the true internal target L + T ahead
    cmds = {"no_prediction": to_grid(z), "nlms": to_grid(z_nlms), "rls": to_grid(z_rls),
            "oracle": np.concatenate([internal[n_lag:], np.repeat(internal[-1:], n_lag, 0)])}
    names = list(cmds)
    targets = jnp.asarray(x0 + np.stack([cmds[k] for k in names]) * arm.MM, jnp.float32)
    a = arm.make_arm(jnp.float32)
    g = arm.default_gains(fit.latency_s, fit.tau_s)._replace(
        k_task=jnp.float32(t1.controller.k_task), omega_joint=jnp.float32(t1.controller.omega_joint),
        damping_dls=jnp.float32(t1.controller.damping_dls))
    run = make_runner(a, jnp.asarray(x0, jnp.float32))
    q_start = [arm.ik(mj, np.asarray(targets[k, 0], float), r_home, q_home)[0] for k in range(len(names))]
    y, _, _ = run(targets, stack_gains(g, len(names)), jnp.asarray(np.array(q_start), jnp.float32))
    y = (np.asarray(y, float) - x0) / arm.MM
    keep = t >= cfg.eval.init_s
    rows = []
    for k, name in enumerate(names):
        e = np.linalg.norm(y[k] - internal, axis=1)
        rows.append({"method": name, "rms_error_mm": float(np.sqrt(np.mean(e[keep] ** 2))),
                     "p95_error_mm": float(np.percentile(e[keep], 95)), "max_error_mm": float(e[keep].max()),
                     "lag_s": arm.lag_s(y[k][keep], internal[keep], dt),
                     "horizon_samples": h if name in ("nlms", "rls") else 0})
    table = pd.DataFrame(rows)
    summary = {"config": str(config_path), "identified_lag_s": lag_total, "L_s": fit.latency_s,
               "T_s": fit.tau_s, "horizon_s": h / se.rate_hz, "correlation_coef": coef.tolist(),
               "internal_peak_mm": float(np.abs(internal).max()), "environment": environment()}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "arm_resp_tracking.csv", lambda p: table.to_csv(p, index=False))
    atomic_write(out_dir / "arm_resp_tracking.json",
                 lambda p: p.write_text(json.dumps(summary, indent=2, default=float)))
    _plot_resp(out_dir / "arm_resp_tracking.png", t, internal, y, names, gain)
    return table


def _plot_resp(path: Path, t, internal, y, names, gain) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = unit(gain)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), constrained_layout=True, sharex=True)
    a1.plot(t, internal @ u, "k-", lw=1.5, label="internal target")
    for k, n in enumerate(names):
        a1.plot(t, y[k] @ u, lw=1, label=f"robot, {n}")
        a2.plot(t, np.linalg.norm(y[k] - internal, axis=1), lw=1, label=n)
    a1.set_ylabel("mm (main axis)")
    a1.legend(fontsize=7, ncol=3)
    a2.set_ylabel("|error| (mm)")
    a2.set_xlabel("time (s)")
    a1.set_xlim(t[-1] - 12, t[-1])
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", nargs="?", default="configs/table1_robot_lag.toml")
    p.add_argument("--out", default="results")
    p.add_argument("--resp", action="store_true", help="config is a resp_tracking config")
    args = p.parse_args(argv)
    table = (run_resp_tracking if args.resp else run_table1)(args.config, args.out)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
