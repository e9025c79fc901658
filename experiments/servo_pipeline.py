"""The computation of the 3DUS servo study (Yuen et al. 2009, Sections 5.4 and 6; Fig. 8).

Chain, per trial (all vmapped over trials; common random numbers across conditions and
predictors: one key per trial draws phase, beat-to-beat rates and the unit measurement noise):

1. true target y(t): the cycle template at ``motion.bpm`` with a random phase, and, for
   ``motion.sigma_hr_bpm`` > 0, every beat's rate drawn N(bpm, sigma_HR^2) (Section 5.4,
   ``mocap.traces``), evaluated at the 28 Hz sample times and at the 1 kHz servo times with the
   same key (so both see the same beats);
2. measurements z_k at 28 Hz, each available ``imaging_delay_ms`` after acquisition: y(t_k) +
   N(0, sigma_R^2), or with the tracker error model of ``mocap.sensor_errors`` (segmentation error
   sigma_seg inside sigma_R, white + AR(1) coloured, velocity-proportional bias, volume sweep
   smear and skew, delay jitter; the ``[sensor]`` fields, ``sensor_errors``);
3. each predictor of ``[predictors.*]`` (any of the five of ``models.predictors``; the EKF's
   sigma_r follows sigma_R unless given) is initialised on the first ``init_s`` seconds, then
   absorbs each measurement on arrival and predicts k = 1 .. h + W samples ahead,
   h = ceil((imaging delay + instrument lag) * rate) covering the delay and W more for the
   interpolation window (``prediction_table`` / ``batch_prediction_table``);
4. at every 1 kHz tick t the command is the Whittaker-Shannon interpolation (``models.interp``) of
   the freshest prediction of each 28 Hz sample, evaluated at t + lag (the instrument lag is
   compensated by leading the command; ``command``);
5. the calibrated MCI (``models.mci``: fitted PID gains, command latency, potentiometer noise)
   follows the command in MJX, in free space (Section 6) and -- with ``[contact] enabled`` --
   again pressed on the compliant pad (``models.mci.contact_force``).

``servo_setup`` builds what a study shares across conditions (instrument, fitted latency, time
grids, keys, potentiometer noise); ``servo_pieces`` computes every row of the study as one
resumable piece each (the uncompensated baselines of Fig. 8 and every (sigma_HR, sigma_R,
predictor)), with the example traces and force samples its plots use.  The functions take any
config with the fields of ``experiments.studies.servo.ServoConfig``; the tuning study
(``experiments.tune``) and the throughput benchmark (``experiments.bench_mjx``) use them too.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mocomp.mocap.sensor import sample_times
from mocomp.mocap.sensor_errors import SensorErrors, added_sigma, cardiac_measurement_batch, make_errors
from mocomp.mocap.template import default_template
from mocomp.mocap.traces import cardiac_batch, cardiac_rate_batch, make_condition
from mocomp.models import interp, mci
from mocomp.models.predictors import backend_for, batch_prediction_table, make_predictor, prediction_table
from mocomp.models.predictors.ekf import LOCK_S, LOCK_TOL, lost_lock

from .checkpoint import pack_rows, unpack_rows

# Yuen et al. (2009), printed beside the simulation (never used to compute it).  Section 6 / Figs.
# 8, 25 (EKF, 60 bpm, 82 ms): keyed by sigma_R; the Fig. 8 baseline is 75 ms injected delay.
PAPER = {
    "pred_rmse_mm": {1.30: 1.01, 3.30: 1.08, 4.30: 1.22},
    "mci_rmse_mm": {1.30: 1.15, 3.30: 1.23, 4.30: 1.28},
    "added_by_mci_mm": {1.30: 0.14, 3.30: 0.14, 4.30: 0.14},
    "baseline_rmse_mm": 4.60, "baseline_max_error_mm": 14.49,
    # Section 5.6 (user study 1, people drawing through the MCI; not a simulated quantity here)
    "force_p90_tracking_n": 8.5, "force_p90_solid_tool_n": 17.5,
}
PAPER_EKF_DELAY_MS = 82.0  # the Section 6 numbers hold for this chain delay only
FIG8_DELAY_MS = 75.0       # Fig. 8's injected measurement delay (89 ms effective with the MCI)


def _timing(cfg) -> dict:
    """Static sizes and times of the study (s, samples)."""
    fs, ev = cfg.sensor.rate_hz, cfg.eval
    d_img, lag = cfg.sensor.imaging_delay_ms * 1e-3, cfg.instrument.lag_ms * 1e-3
    w = cfg.interp.half_width
    n0 = int(math.floor(ev.init_s * fs + 1e-9))
    # Earliest 1 kHz tick with a measurement after initialisation (j >= n0 - 1) and a W-S window
    # of samples i >= n0 (all predicted after initialisation).
    t_cmd0 = max((n0 + w - 1) / fs - lag, (n0 - 1) / fs + d_img)
    t_eval0 = ev.init_s + ev.lead_s
    t_end = t_eval0 + ev.eval_s
    return {"fs": fs, "d_img": d_img, "lag": lag, "n0": n0, "t_sim0": math.ceil(t_cmd0 * 1000) / 1000,
            "t_eval0": t_eval0, "t_end": t_end, "k_max": cfg.horizon + w}


def _max_bpm(cfg) -> float:
    """Static bound on the beat rate that sizes the drawn RR series (same for every condition, so
    every sigma_HR sees the same unit draws)."""
    return cfg.motion.bpm + 10.0 + 5.0 * max(cfg.motion.sigma_hr_bpm)



# ---- the chain ----------------------------------------------------------------------------------

#: A measurement counts as arrived at a tick this close before its arrival instant, in sample
#: periods (36 us at 28 Hz): above float32's rounding of (t - d_img) fs for t below about 250 s, so a
#: tick that falls exactly on an arrival (every 7th measurement at 28 Hz, 68 ms, 1 kHz) sees it,
#: and below the spacing of ticks and arrivals otherwise (a multiple of 0.028 samples there).
ARRIVAL_TOL = 1e-3


def command(table: jax.Array, t: jax.Array, fs: float, d_img: float, lag: float, n0: int,
            half_width: int, window: str) -> jax.Array:
    """1 kHz command: W-S interpolation at t + lag of the freshest prediction of each sample.

    At tick t the newest measurement is j = floor((t - d_img) fs) (``ARRIVAL_TOL``).  Sample i > j
    is taken from the prediction made after j (k = i - j); sample i <= j from the one made after
    i - 1 (k = 1).
    """
    j = jnp.floor((t - d_img) * fs + ARRIVAL_TOL).astype(jnp.int32)
    base, offs, w = interp.kernel_weights((t + lag) * fs, half_width, window)
    i = base[:, None] + offs[None, :]
    k_max = table.shape[1]
    fresh = table[jnp.clip(j - (n0 - 1), 0, table.shape[0] - 1)[:, None], jnp.clip(i - j[:, None] - 1, 0, k_max - 1)]
    old = table[jnp.clip(i - 1 - (n0 - 1), 0, table.shape[0] - 1), 0]
    vals = jnp.where(i > j[:, None], fresh, old)
    return jnp.sum(w * vals, axis=-1)


def sim_ticks(tm: dict, dt: float) -> int:
    """Number of instrument ticks (``dt``) simulated, from ``t_sim0`` to ``t_end``."""
    return int(round((tm["t_end"] - tm["t_sim0"]) / dt))


def scored_arrivals(tm: dict, n_samples: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the 82 ms-ahead predictions are scored (Yuen et al. 2009, Section 6): (sel, arr, idx).

    ``arr`` (n_samples,) are the arrival instants t_j + d_img of the measurements, ``sel`` those
    arriving in the evaluated span, and ``idx`` for each of them the first 1 kHz tick at or after
    its arrival: the first command built from measurement j (an earlier tick still holds the
    prediction made after j - 1, 36 ms older).  The command at tick t aims at t + lag, so the
    score compares ``cmd[:, idx]`` with the target at ``t_sim[idx] + lag``."""
    arr = np.arange(n_samples) / tm["fs"] + tm["d_img"]
    tick = np.ceil((arr - tm["t_sim0"]) / dt - 1e-9).astype(int)
    sel = (arr >= tm["t_eval0"]) & (arr < tm["t_end"]) & (tick < sim_ticks(tm, dt))
    return sel, arr, tick[sel]


def predictor_command(pred, params, z: jax.Array, t: jax.Array, tm: dict, half_width: int,
                      window: str) -> jax.Array:
    """The whole predictive part of the chain for one trace: measurements z (28 Hz) -> 1 kHz
    command at ticks ``t`` (``prediction_table`` then ``command``)."""
    table = prediction_table(pred, params, z, tm["n0"], tm["k_max"])
    return command(table, t, tm["fs"], tm["d_img"], tm["lag"], tm["n0"], half_width, window)


def batch_predictor_command(pred, params, z: jax.Array, t: jax.Array, tm: dict, half_width: int,
                            window: str, backend: str = "xla") -> jax.Array:
    """``predictor_command`` for every trace of ``z`` (B, T): (B, len(t)).  The tables come from
    ``batch_prediction_table`` with ``backend`` ("kernel": the EKF's fused kernel, ``fused = true``)."""
    table = batch_prediction_table(pred, params, z, tm["n0"], tm["k_max"], backend=backend)
    return jax.vmap(lambda tab: command(tab, t, tm["fs"], tm["d_img"], tm["lag"], tm["n0"], half_width,
                                        window))(table)


def predictor_params(pred, pc, sigma_mm: float, dtype):
    """Default params of ``pred`` with the config's values; the EKF's sigma_r = sigma_R unless set."""
    values = dict(pc.params)
    if pc.name == "ekf" and "sigma_r" not in values:
        values["sigma_r"] = max(sigma_mm, 1e-2)
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), pred.default_params()._replace(**values))


def _rms(x, axis=-1):
    return jnp.sqrt(jnp.mean(x * x, axis=axis))


def _std(v: np.ndarray) -> float:
    return float(v.std(ddof=1)) if v.size > 1 else float("nan")


def _paper(key: str, name: str, sigma: float, sigma_hr: float, delay_ms: float) -> float:
    """The paper's Section 6 number for an EKF row of the same condition, else nan."""
    if name != "ekf" or sigma_hr != 0.0 or abs(delay_ms - PAPER_EKF_DELAY_MS) > 1e-6:
        return float("nan")
    return PAPER.get(key, {}).get(round(sigma, 2), float("nan"))


def sensor_errors(sensor, dtype=jnp.float32) -> SensorErrors:
    """The ``mocap.sensor_errors`` parameters of a ``[sensor]`` table; the sweep lasts 1 / rate."""
    return make_errors(sensor.segmentation_sigma_mm, sensor.coloured_frac, sensor.corr_time_s,
                       sensor.velocity_gain_ms, 1e3 / sensor.rate_hz, sensor.sweep_position,
                       sensor.smear_frac, sensor.jitter_ms, dtype=dtype)


def measurements(cfg, keys, t_samp, tpl, cond, duration: float, max_bpm: float, sigma: float, dtype):
    """(y, z) at the 28 Hz instants for the noise label ``sigma`` (sigma_R) under ``cfg.sensor``:
    the Gaussian added to the segmented positions is ``added_sigma(sigma, sigma_seg, combine)``."""
    sc = cfg.sensor
    add = added_sigma(sigma, sc.segmentation_sigma_mm, sc.combine)
    return cardiac_measurement_batch(keys, t_samp, tpl, cond, duration, max_bpm, sensor_errors(sc, dtype),
                                     jnp.asarray(add, dtype), sc.rate_hz, cfg.motion.random_phase,
                                     sc.sweep_subsamples)


class ServoSetup(NamedTuple):
    """Everything one servo study shares across its conditions (``servo_setup``)."""
    tm: dict            # timing (``_timing``)
    tpl: object         # mitral template
    servo: mci.Servo    # MJX instrument + fitted PID
    info: dict          # mass, dt, fit of the PID
    latency: int        # command latency (1 kHz samples) fitted to the effective delay
    contact: object     # pad contact law, or None
    t_sim: jax.Array    # 1 kHz simulation instants
    eval_mask: np.ndarray  # which of them are evaluated
    t_samp: jax.Array   # 28 Hz measurement instants
    keys: jax.Array     # trial keys
    pot: jax.Array      # potentiometer noise (trials, n_sim)
    duration: float
    max_bpm: float
    dtype: object


def servo_setup(cfg, dtype=jnp.float32) -> ServoSetup:
    """Instrument, fitted latency, time grids, keys and potentiometer noise of ``cfg`` (used by
    ``servo_pieces`` and by the throughput benchmark ``experiments.bench_mjx``)."""
    tm = _timing(cfg)
    tpl = default_template(dtype)
    servo, info = mci.make_servo(dtype, f3db_hz=cfg.instrument.f3db_hz,
                                 stationary_mm=cfg.instrument.stationary_error_mm,
                                 pot_lsb_mm=getattr(cfg.instrument, "pot_lsb_mm", 0.0),
                                 force_droop=getattr(cfg.instrument, "force_droop", 0.0))
    fh, wh = mci.motion_spectrum(tpl, cfg.motion.bpm)
    latency = mci.fit_command_latency(info["mass_kg"], servo.gains, info["dt_s"],
                                      cfg.instrument.effective_delay_ms * 1e-3, fh, wh)
    cc = cfg.contact
    contact = (mci.make_contact(cc.stiffness_n_per_mm, cc.preload_n, cc.smoothing_mm, dtype=dtype)
               if cc.enabled else None)
    dt = info["dt_s"]
    n_sim = sim_ticks(tm, dt)
    t_sim = jnp.asarray(tm["t_sim0"] + dt * np.arange(n_sim), dtype)
    eval_mask = np.asarray(t_sim) >= tm["t_eval0"]
    t_samp = sample_times(tm["t_end"] + 1.0, tm["fs"], dtype)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.eval.trials)
    k_pot = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1)
    pot = servo.phys.pot_noise * jax.random.normal(k_pot, (cfg.eval.trials, n_sim), jnp.float32).astype(dtype)
    duration = float(t_samp.shape[0]) / tm["fs"]
    return ServoSetup(tm, tpl, servo, info, latency, contact, t_sim, eval_mask, t_samp, keys, pot,
                      duration, _max_bpm(cfg), dtype)




class ServoChain(NamedTuple):
    """The jitted stages of one study (``servo_chain``) and the evaluation indices they share."""
    free: Callable           # (servo, cmd m, pot, q0, target m) -> (q m, ...) in free space
    force_metrics: Callable  # (cmd, y_sim, q_free) mm -> (force columns, forces (trials, n_eval) | None)
    predict: dict            # predictor name -> (predictor, jitted (params, z) -> 1 kHz command mm)
    idx: np.ndarray          # first 1 kHz tick at or after each arrival in the evaluated span
    n_lag: int               # instrument lag in 1 kHz ticks
    lock: dict               # predictor name -> jitted (params, z, w) -> lost-lock flags (trials,),
                             # for the rate-estimating predictors (the EKF's ``rate_track``)


def servo_chain(cfg, su: ServoSetup) -> ServoChain:
    """The jitted predictive stage of every predictor, the free and the pad-pressed MCI rollouts,
    and where the 82 ms-ahead predictions are scored (``scored_arrivals``: the first tick at or
    after each arrival instant t_j + d_img, whose command aims at that tick + lag)."""
    tm, servo, latency, contact, t_sim = su.tm, su.servo, su.latency, su.contact, su.t_sim
    eval_mask, pot, t_samp = su.eval_mask, su.pot, su.t_samp
    fs, lag, dt = tm["fs"], tm["lag"], su.info["dt_s"]
    cc = cfg.contact
    free = jax.jit(lambda s, r, n, q0, y: mci.batch_rollout(s, r, n, q0, latency, y))
    pressed = jax.jit(lambda s, c, r, n, q0, y: mci.batch_rollout(s, r, n, q0, latency, y, contact=c))
    hw, win = cfg.interp.half_width, cfg.interp.window
    sel, arr, idx = scored_arrivals(tm, t_samp.shape[0], dt)
    n_lag = int(round(lag / dt))
    predict, lock = {}, {}
    # the rate estimate after each measurement that arrives in the evaluated span (j0 <= j < j1)
    j0, j1 = int(np.argmax(sel)), int(len(sel) - np.argmax(sel[::-1]))
    for pc in cfg.predictors:
        pred = make_predictor(pc.name, fs, **dict(pc.static))
        predict[pc.name] = (pred, jax.jit(  # fused = true: the EKF's kernel (models.predictors.backend_for)
            lambda p, z, pred=pred, be=backend_for(pc.name, pc.static):
            batch_predictor_command(pred, p, z, t_sim, tm, hw, win, be)))
        if hasattr(pred, "rate_track"):
            lock[pc.name] = jax.jit(jax.vmap(
                lambda p, z, w, pred=pred: lost_lock(pred.rate_track(p, z, tm["n0"])[j0 - tm["n0"]:j1 - tm["n0"]],
                                                     w[j0:j1], fs, LOCK_TOL, LOCK_S), in_axes=(None, 0, 0)))

    def force_metrics(cmd, y_sim, q_free):
        """Rollout pressed on the pad; metrics over the evaluated span.  Also the force the pad
        law gives for the free-space trajectory ``q_free`` (mm): the tool held on its path
        whatever the force (a stage that never yields), for comparison."""
        if contact is None:
            return {}, None
        pen = mci.penetration(q_free[:, eval_mask] * mci.MM, y_sim[:, eval_mask] * mci.MM, contact)
        rigid = np.asarray(mci.contact_force(pen, contact))
        # start in equilibrium on the pad: at the target, the integral holding the preload
        q, _, fc = pressed(servo, contact, cmd * mci.MM, pot, y_sim[:, 0] * mci.MM, y_sim * mci.MM)
        fe, err = np.asarray(fc)[:, eval_mask], np.asarray(q / mci.MM - y_sim)[:, eval_mask]
        peak = fe.max(axis=1)
        loss = (fe < 1e-3 * max(cc.preload_n, 1e-3)).mean(axis=1)
        out = {"force_p_n": float(np.percentile(fe, cc.percentile)), "force_mean_n": float(fe.mean()),
               "force_peak_n": float(peak.mean()), "force_peak_std_n": _std(peak),
               "contact_lost_frac": float(loss.mean()),
               "mci_rmse_contact_mm": float(np.sqrt(np.mean(err ** 2))),
               "force_rigid_p_n": float(np.percentile(rigid, cc.percentile)),
               "force_rigid_peak_n": float(rigid.max(axis=1).mean())}
        return out, fe

    return ServoChain(free, force_metrics, predict, idx, n_lag, lock)


def n_pieces(cfg) -> int:
    """Pieces of a study: per sigma_HR, one per baseline delay and one per (sigma_R, predictor)."""
    return len(cfg.motion.sigma_hr_bpm) * (len(cfg.baseline.uncompensated_delay_ms)
                                           + len(cfg.sensor.sigma_mm) * len(cfg.predictors))


def baseline_label(delay_ms: float, effective_ms: float) -> str:
    return f"delayed {delay_ms:g} ms + MCI = {effective_ms:g} ms, no noise"


def compensated_label(sigma: float) -> str:
    return f"EKF-compensated, sigma_R {sigma:g} mm"



def servo_pieces(cfg, su: ServoSetup, chain: ServoChain, piece: Callable, log: Callable[[str], None]):
    """Every baseline and every (sigma_HR, sigma_R, predictor) row, one saved piece each (keys
    ``h<i>_b<j>`` and ``h<i>_s<j>_<predictor>``): the row, and the force samples and example
    traces the plots use.  ``piece(key, compute, label)`` returns the saved piece or computes and
    saves it (``RunContext.piece``).  Returns (rows, examples, forces): examples["fig8"] one dict,
    examples["fig24"] a list of dicts (trial 0 traces), forces {label: samples (N)}."""
    tm, keys, tpl, dtype, duration, max_bpm = su.tm, su.keys, su.tpl, su.dtype, su.duration, su.max_bpm
    t_sim, t_samp, eval_mask, servo, pot = su.t_sim, su.t_samp, su.eval_mask, su.servo, su.pot
    free, force_metrics, predict = chain.free, chain.force_metrics, chain.predict
    idx, n_lag = chain.idx, chain.n_lag
    rp = cfg.motion.random_phase
    d_img, lag = tm["d_img"], tm["lag"]
    cc = cfg.contact
    first_shr, last_shr = cfg.motion.sigma_hr_bpm[0], cfg.motion.sigma_hr_bpm[-1]
    sl = slice(int(np.argmax(eval_mask)), int(np.argmax(eval_mask)) + 3000)
    fig24_pred = "ekf" if "ekf" in predict else cfg.predictors[0].name
    force_msg = lambda row: f", F{cc.percentile:g} {row['force_p_n']:.2f} N" if "force_p_n" in row else ""  # noqa: E731
    rows, examples, forces = [], {}, {}
    for hi, shr in enumerate(cfg.motion.sigma_hr_bpm):
        def truth(t, shr=shr):
            cond = make_condition(cfg.motion.bpm, sigma_hr_bpm=shr, sigma_mm=0.0, dtype=dtype)
            return cardiac_batch(keys, t, tpl, cond, duration, max_bpm, rp)[0]

        memo: dict = {}

        def targets(truth=truth, memo=memo):
            """(y_sim, y_lead), made once per sigma_HR and only if a piece is computed."""
            if not memo:
                memo["y"] = (truth(t_sim),  # (trials, n_sim) mm
                             truth(t_sim + lag))  # what the command aims at
            return memo["y"]

        # Baselines (Fig. 8): the noiseless target delayed, no prediction.
        for bi, delay_ms in enumerate(cfg.baseline.uncompensated_delay_ms):
            fig8 = abs(delay_ms - FIG8_DELAY_MS) < 1e-9 and shr == 0.0

            def baseline(delay_ms=delay_ms, fig8=fig8, truth=truth, targets=targets):
                y_sim = targets()[0]
                cmd_b = truth(t_sim - delay_ms * 1e-3)
                q_b, _ = free(servo, cmd_b * mci.MM, pot, cmd_b[:, 0] * mci.MM, y_sim * mci.MM)
                q_b = q_b / mci.MM
                err_b = (q_b - y_sim)[:, eval_mask]
                b_rmse, b_max = np.asarray(_rms(err_b)), np.asarray(jnp.max(jnp.abs(err_b), axis=-1))
                row = {"study": cfg.name, "predictor": "none", "condition": "uncompensated_noiseless",
                       "sigma_hr_bpm": shr, "sigma_mm": 0.0, "measurement_delay_ms": delay_ms,
                       "effective_delay_ms": delay_ms + cfg.instrument.effective_delay_ms, "horizon": 0,
                       "n": cfg.eval.trials, "mci_rmse_mm": float(b_rmse.mean()), "mci_rmse_std_mm": _std(b_rmse),
                       "paper_mci_rmse_mm": PAPER["baseline_rmse_mm"] if fig8 else float("nan"),
                       "max_error_mm": float(b_max.mean()), "max_error_std_mm": _std(b_max),
                       "paper_max_error_mm": PAPER["baseline_max_error_mm"] if fig8 else float("nan")}
                fm, fe = force_metrics(cmd_b, y_sim, q_b)
                row.update(fm)
                out = pack_rows([row])
                if fe is not None and shr == first_shr:
                    out["force"] = fe.ravel()
                if fig8 or shr == first_shr:
                    out.update({"ex/t": np.asarray(t_sim[sl]), "ex/y": np.asarray(y_sim[0, sl]),
                                "ex/q": np.asarray(q_b[0, sl]), "ex/rmse": b_rmse[0], "ex/max": b_max[0]})
                return out

            got = piece(f"h{hi:02d}_b{bi:02d}", baseline, f"sigma_HR={shr:g}: baseline {delay_ms:g} ms")
            row = unpack_rows(got)[0]
            rows.append(row)
            if "force" in got:
                forces[baseline_label(delay_ms, row["effective_delay_ms"])] = got["force"]
            if fig8 or ("fig8" not in examples and shr == first_shr):
                examples["fig8"] = {"t": got["ex/t"], "y": got["ex/y"], "q": got["ex/q"], "delay_ms": delay_ms,
                                    "sigma_hr": shr, "rmse": float(got["ex/rmse"]), "max": float(got["ex/max"])}
            log(f"[{cfg.name}] sigma_HR={shr:g}: baseline {delay_ms:g} ms: RMS {row['mci_rmse_mm']:.2f}, "
                f"max {row['max_error_mm']:.2f} mm" + force_msg(row))

        for ri, sigma in enumerate(cfg.sensor.sigma_mm):
            samples: dict = {}

            def measured(sigma=sigma, samples=samples):
                if not samples:
                    cond = make_condition(cfg.motion.bpm, sigma_hr_bpm=shr, sigma_mm=sigma, dtype=dtype)
                    samples["yz"] = measurements(cfg, keys, t_samp, tpl, cond, duration, max_bpm, sigma, dtype)
                return samples["yz"]

            for pc in cfg.predictors:
                def compensated(pc=pc, sigma=sigma, targets=targets, measured=measured):
                    y_sim, y_lead = targets()
                    y_s, z_s = measured()
                    meas_rmse = np.asarray(_rms(z_s - y_s))
                    pred, run_cmd = predict[pc.name]
                    params = predictor_params(pred, pc, sigma, dtype)
                    cmd = run_cmd(params, z_s)
                    q, _ = free(servo, cmd * mci.MM, pot, cmd[:, 0] * mci.MM, y_sim * mci.MM)
                    q = q / mci.MM
                    pred_rmse = np.asarray(_rms(cmd[:, idx] - y_lead[:, idx]))  # at the arrivals' ticks
                    cmd_rmse = np.asarray(_rms((cmd - y_lead)[:, eval_mask]))
                    mci_rmse = np.asarray(_rms((q - y_sim)[:, eval_mask]))
                    added = mci_rmse - pred_rmse
                    follow = (q[:, n_lag:] - cmd[:, :q.shape[1] - n_lag])[:, eval_mask[n_lag:]]
                    follow_rmse = np.asarray(_rms(follow))
                    err_max = np.asarray(jnp.max(jnp.abs((q - y_sim)[:, eval_mask]), axis=-1))
                    delay_ms = (d_img + lag) * 1e3
                    row = {"study": cfg.name, "predictor": pc.name, "condition": "compensated",
                           "sigma_hr_bpm": shr, "sigma_mm": sigma, "measurement_delay_ms": d_img * 1e3,
                           "effective_delay_ms": d_img * 1e3 + cfg.instrument.effective_delay_ms,
                           "horizon": cfg.horizon, "n": cfg.eval.trials}
                    for key, v in (("meas_rmse_mm", meas_rmse), ("pred_rmse_mm", pred_rmse),
                                   ("command_rmse_mm", cmd_rmse), ("mci_rmse_mm", mci_rmse),
                                   ("added_by_mci_mm", added), ("mci_follow_rmse_mm", follow_rmse),
                                   ("max_error_mm", err_max)):
                        row[key] = float(v.mean())
                        row[key.replace("_mm", "_std_mm")] = _std(v)
                        row[f"paper_{key}"] = _paper(key, pc.name, sigma, shr, delay_ms)
                    if pc.name in chain.lock:  # Section 5.4 / Fig. 13: does the rate stay in phase?
                        cond = make_condition(cfg.motion.bpm, sigma_hr_bpm=shr, sigma_mm=sigma, dtype=dtype)
                        w = cardiac_rate_batch(keys, t_samp, cond, duration, max_bpm, rp)
                        lost = np.asarray(chain.lock[pc.name](params, z_s, w))
                        row["lost_lock_n"] = int(lost.sum())
                        row["lost_lock_rate"] = float(lost.mean())
                    fm, fe = force_metrics(cmd, y_sim, q)
                    row.update(fm)
                    out = pack_rows([row])
                    if fe is not None and pc.name == "ekf" and sigma == cfg.sensor.sigma_mm[0] and shr == first_shr:
                        out["force"] = fe.ravel()
                    if pc.name == fig24_pred and shr == last_shr:
                        ts = np.asarray(t_samp)
                        zsel = (ts >= float(t_sim[sl][0])) & (ts <= float(t_sim[sl][-1]))
                        out.update({"ex/t": np.asarray(t_sim[sl]), "ex/y": np.asarray(y_sim[0, sl]),
                                    "ex/cmd": np.asarray(cmd[0, sl]), "ex/q": np.asarray(q[0, sl]),
                                    "ex/tz": ts[zsel], "ex/z": np.asarray(z_s[0])[zsel]})
                    return out

                got = piece(f"h{hi:02d}_s{ri:02d}_{pc.name}", compensated,
                            f"sigma_HR={shr:g} sigma_R={sigma:g} {pc.name}")
                row = unpack_rows(got)[0]
                rows.append(row)
                if "force" in got:
                    forces[compensated_label(sigma)] = got["force"]
                lock_msg = (f", lost lock {int(row['lost_lock_n'])}/{int(row['n'])}"
                            if row.get("lost_lock_n") is not None else "")
                log(f"[{cfg.name}] sigma_HR={shr:g} sigma_R={sigma:g} {pc.name}: pred {row['pred_rmse_mm']:.3f}, "
                    f"MCI {row['mci_rmse_mm']:.3f} mm" + force_msg(row) + lock_msg)
                if "ex/cmd" in got:
                    examples.setdefault("fig24", []).append(
                        {"t": got["ex/t"], "y": got["ex/y"], "cmd": got["ex/cmd"], "q": got["ex/q"],
                         "tz": got["ex/tz"], "z": got["ex/z"], "sigma": sigma, "sigma_hr": shr,
                         "predictor": pc.name, "lag": lag, "d_img": d_img})
    return rows, examples, forces
