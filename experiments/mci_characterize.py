"""Closed-loop characteristics of the simulated MCI, measured from MJX rollouts (Yuen et al. 2009,
Section 3, Figs. 6 and 7).

Procedure (every number comes from a batched ``models.mci.rollout``; the linear model of the
discrete loop is only drawn for comparison in the Bode plot):

* frequency response: one sinusoidal command per frequency (0.2 mm, inside the linear range of the
  force limit), vmapped; amplitude and phase by least squares on the last second, averaged over
  ``n_rep`` runs through the instrument's potentiometer noise (as a bench measurement is: the
  noise also dithers the 12-bit reading, whose count is 0.013 mm; the response above 2 f_-3dB is
  below one count);
  -3 dB point by log-linear interpolation; roll-off = least-squares slope of |T| in dB per decade
  over two octaves above the corner (2 to 8 times f_-3dB);
* step: a 0.2 mm step (linear range), the mean of ``n_rep_step`` noisy runs (one count is 6.6 %
  of it, one run's true-position noise about 3 %): overshoot = (peak - final value) / step, the
  final value the mean of the last 100 ms (the textbook definition), and 10-90 % rise time; a
  20 mm step (force- and back-EMF-limited) for the peak speed and acceleration (paper: 290 mm/s,
  17.5 m/s^2).  The peak of a noisy mean is biased up by the noise left in it (the largest of
  ~550 noisy samples): with 16 runs that bias alone was 3 % of the step, whatever the damping.
  So ``n_rep_step`` = 2048 and the residual is reported (``step_noise_floor_pct``: the std of the
  mean response over its settled last 200 ms), so that a reader can see what the figure resolves;
* stationary error: zero command with potentiometer noise, RMS of the error the potentiometer
  reports (command - measurement, as the paper measures it) and of the true position;
* mitral tracking at 60 bpm: the lag tau minimising RMS(q(t) - r(t - tau)) (fractional lag by a
  Fourier phase shift), the "effective delay" of Fig. 7.

The -3 dB point, roll-off and overshoot are also reported without the noise (``*_no_noise``:
undithered quantisation) and for the linear loop (``*_linear``: no quantisation, no noise), so
what the 12-bit reading does to each is measured rather than argued.

Writes ``<out>/mci_characteristics.csv`` (quantity, value, unit, paper, method),
``mci_characteristics.json`` (gains, fit, environment) and ``mci_bode.png``.
"""
from __future__ import annotations


from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import json  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from mocomp.mocap.template import default_template, position  # noqa: E402
from mocomp.models import mci  # noqa: E402

from .checkpoint import atomic_write  # noqa: E402
from .runner import environment  # noqa: E402
from .plots import save_figure  # noqa: E402

# Reported in Yuen et al. (2009) Section 3, shown beside the measurement (not used to compute it).
PAPER = {"f_3db_hz": 20.6, "rolloff_db_per_decade": -40.0, "step_overshoot_pct": 0.0,
         "stationary_error_pot_mm": 0.009, "effective_delay_ms": 14.0, "peak_speed_mm_s": 290.0,
         "peak_accel_m_s2": 17.5}


def sine_response(q: np.ndarray, f_hz: float, dt: float, amp: float, n_fit: int) -> complex:
    """Complex gain of the last ``n_fit`` samples of ``q`` against amp * sin(2 pi f t)."""
    t = np.arange(q.size) * dt
    tt, qq = t[-n_fit:], q[-n_fit:]
    a = np.stack([np.sin(2 * np.pi * f_hz * tt), np.cos(2 * np.pi * f_hz * tt), np.ones_like(tt)], 1)
    (s, c, _), *_ = np.linalg.lstsq(a, qq, rcond=None)
    return complex(s, c) / amp  # q = Im{G e^{jwt}} amp  ->  G = s + j c


def lag_s(y: np.ndarray, r: np.ndarray, dt: float, max_lag_s: float = 0.05) -> float:
    """Fractional lag tau minimising sum |q - r(t - tau)|^2, by Fourier phase shift (periodic)."""
    f = np.fft.rfftfreq(y.size, dt)
    yf, rf = np.fft.rfft(y), np.fft.rfft(r)
    taus = np.linspace(0.0, max_lag_s, 5001)
    cost = [np.sum(np.abs(yf - rf * np.exp(-2j * np.pi * f * tau)) ** 2) for tau in taus]
    return float(taus[int(np.argmin(cost))])


def frequency_response(run, servo, freqs: np.ndarray, dt: float, key, n_rep: int,
                       amp: float = 0.2 * mci.MM, n_steps: int = 2000, n_fit: int = 1000) -> np.ndarray:
    """Complex closed-loop gain at ``freqs`` from sinusoidal commands of amplitude ``amp``: LS fit
    of the last ``n_fit`` samples, averaged over ``n_rep`` runs with independent potentiometer
    noise (``key``; None: one run without noise)."""
    t = np.arange(n_steps) * dt
    r = jnp.asarray(amp * np.sin(2 * np.pi * freqs[:, None] * t[None, :]), jnp.float32)
    reps = 1 if key is None else n_rep
    g = np.zeros(freqs.size, complex)
    for k in range(reps):
        noise = (jnp.zeros_like(r) if key is None else
                 servo.phys.pot_noise * jax.random.normal(jax.random.fold_in(key, k), r.shape, jnp.float32))
        q, _ = run(servo, r, noise, jnp.zeros((freqs.size,), jnp.float32))
        g += np.array([sine_response(np.asarray(qi, float), fi, dt, amp, n_fit) for qi, fi in zip(q, freqs)])
    return g / reps


def overshoot_pct(y: np.ndarray, tail: int = 100) -> float:
    """Percent overshoot of a step response normalised to a unit step: (peak - final) / step,
    the final value the mean of the last ``tail`` samples (0 where the peak is the final value)."""
    y = np.asarray(y, float)
    return max(0.0, float(y.max() - y[-tail:].mean()) * 100)


def step_responses(run, servo, steps: np.ndarray, key, n_rep: int, n_step: int = 600,
                   at: int = 50) -> np.ndarray:
    """Mean true-position response to each step of ``steps`` (m) applied at sample ``at``, over
    ``n_rep`` runs with independent potentiometer noise (``key``; None: one run without noise)."""
    reps = 1 if key is None else n_rep
    r = jnp.asarray(np.where(np.arange(n_step)[None, :] >= at, steps[:, None], 0.0), jnp.float32)
    r = jnp.tile(r, (reps, 1))
    noise = (jnp.zeros_like(r) if key is None else
             servo.phys.pot_noise * jax.random.normal(key, r.shape, jnp.float32))
    q, _ = run(servo, r, noise, jnp.zeros((r.shape[0],), jnp.float32))
    return np.asarray(q, float).reshape(reps, steps.size, n_step).mean(0)


def characterize(out_dir: str | Path = "results", f3db_hz: float = 20.6, delay_ms: float = 14.0,
                 bpm: float = 60.0, seed: int = 0, n_freqs: int = 36, n_rep: int = 16,
                 n_rep_step: int = 2048, pot_lsb_mm: float = mci.POT_LSB_MM, force_droop: float = mci.FORCE_DROOP) -> pd.DataFrame:
    """Fit the MCI servo (gains + command latency), measure it in MJX, write the results.  The
    instrument carries the Section 3 non-idealities (quantised potentiometer reading, force-constant
    droop; ``models.mci``) unless ``pot_lsb_mm`` / ``force_droop`` are 0."""
    from .schema import Common, check_field
    from .outputs import check_out_dir

    seed = check_field(Common, "seed", "--seed", seed)  # the range of every config's seed
    out_dir = check_out_dir(out_dir)
    servo, info = mci.make_servo(jnp.float32, f3db_hz=f3db_hz, pot_lsb_mm=pot_lsb_mm, force_droop=force_droop)
    dt, mass = info["dt_s"], info["mass_kg"]
    tpl = default_template()
    fh, wh = mci.motion_spectrum(tpl, bpm)
    latency = mci.fit_command_latency(mass, servo.gains, dt, delay_ms * 1e-3, fh, wh)
    run = jax.jit(lambda s, r, n, q0: mci.batch_rollout(s, r, n, q0, latency=latency))
    key = jax.random.PRNGKey(seed)
    rows = []

    def add(q, v, unit, method):
        rows.append({"quantity": q, "value": v, "unit": unit, "paper": PAPER.get(q, float("nan")),
                     "method": method})

    # Frequency response (Fig. 6) and steps (Fig. 7), measured as on the bench: through the
    # instrument's own potentiometer noise, averaged over repetitions.  Two diagnostic readings
    # beside them: the same without the noise (the quantiser then acts on sub-count signals
    # undithered) and the linear loop (no quantisation, no noise).
    k_fr, k_step, k_noise, k_mitral = jax.random.split(key, 4)
    freqs = np.unique(np.concatenate([np.logspace(0, math.log10(300.0), n_freqs),
                                      np.linspace(0.7, 1.4, 15) * f3db_hz]))  # dense at the corner
    linear = servo._replace(phys=servo.phys._replace(pot_lsb=jnp.zeros_like(servo.phys.pot_lsb)))
    readings = {"": (servo, k_fr, k_step, f"pot noise, mean of {n_rep}"),
                "_no_noise": (servo, None, None, "no pot noise"),
                "_linear": (linear, None, None, "no quantisation, no noise")}
    gains = {}
    for suffix, (sv, kf, ks, how) in readings.items():
        g = gains[suffix] = frequency_response(run, sv, freqs, dt, kf, n_rep)
        f3 = mci.minus3db_hz(freqs, g)
        band = (freqs >= 2 * f3) & (freqs <= 8 * f3)
        slope = float(np.polyfit(np.log10(freqs[band]), 20 * np.log10(np.abs(g[band])), 1)[0])
        add(f"f_3db_hz{suffix}", f3, "Hz", f"swept sine 0.2 mm, LS gain, log-linear interpolation; {how}")
        add(f"rolloff_db_per_decade{suffix}", slope, "dB/decade", f"LS slope of |T| over [2, 8] x f_-3dB; {how}")
        small, big = step_responses(run, sv, np.array([0.2, 20.0]) * mci.MM, ks, n_rep_step)
        small = small[50:] / (0.2 * mci.MM)
        overshoot = overshoot_pct(small)
        how_step = how.replace(f"mean of {n_rep}", f"mean of {n_rep_step}")
        add(f"step_overshoot_pct{suffix}", overshoot, "%",
            f"0.2 mm step, (peak - final) / step, final = mean of the last 100 ms; {how_step}")
        if not suffix:
            add("step_noise_floor_pct", float(small[-200:].std() * 100), "%",
                f"0.2 mm step, std of the mean response over its last 200 ms; {how_step}")
            rise = (np.argmax(small >= 0.9) - np.argmax(small >= 0.1)) * dt
            vel, acc = np.diff(big) / dt, np.diff(big, 2) / dt ** 2
            add("step_rise_10_90_ms", rise * 1e3, "ms", f"0.2 mm step; {how_step}")
            add("peak_speed_mm_s", float(np.abs(vel).max() / mci.MM), "mm/s",
                f"20 mm step (force/back-EMF limited); {how_step}")
            add("peak_accel_m_s2", float(np.abs(acc).max()), "m/s^2", f"20 mm step (force limited); {how_step}")
    g = gains[""]
    f3 = mci.minus3db_hz(freqs, g)

    # Stationary error with potentiometer noise.
    n_trials, n_hold, settle = 8, 3000, 500
    noise = servo.phys.pot_noise * jax.random.normal(k_noise, (n_trials, n_hold), jnp.float32)
    r = jnp.zeros((n_trials, n_hold), jnp.float32)
    q, _ = run(servo, r, noise, jnp.zeros((n_trials,), jnp.float32))
    q, noise = np.asarray(q, float)[:, settle:], np.asarray(noise, float)[:, settle:]
    y_pot = np.asarray(mci.quantize(jnp.asarray(q + noise, jnp.float32), servo.phys.pot_lsb), float)
    add("stationary_error_pot_mm", float(np.sqrt(np.mean(y_pot ** 2)) / mci.MM), "mm",
        f"hold at 0 with {float(servo.phys.pot_noise) / mci.MM:.4f} mm pot noise, "
        f"{float(servo.phys.pot_lsb) / mci.MM:.4f} mm counts; RMS(r - y_pot)")
    add("stationary_error_true_mm", float(np.sqrt(np.mean(q ** 2)) / mci.MM), "mm", "same; RMS of true q")

    # Mitral tracking at 60 bpm (Fig. 7).
    n_m, skip = 6000, 2000
    tm = jnp.arange(n_m, dtype=jnp.float32) * dt
    ref = position(tpl, 2 * jnp.pi * bpm / 60.0 * tm) * mci.MM
    noise = servo.phys.pot_noise * jax.random.normal(k_mitral, (1, n_m), jnp.float32)
    q, f = run(servo, ref[None], noise, ref[:1])
    qm, rm = np.asarray(q[0], float)[skip:], np.asarray(ref, float)[skip:]
    n_per = int(round(60.0 / bpm / dt))
    span = (qm.size // n_per) * n_per  # whole cycles for the periodic phase shift
    tau = lag_s(qm[:span], rm[:span], dt)
    add("effective_delay_ms", tau * 1e3, "ms", f"{bpm:g} bpm mitral template, argmin RMS(q - r(t - tau))")
    add("mitral_rms_error_mm", float(np.sqrt(np.mean((qm - rm) ** 2)) / mci.MM), "mm", "RMS(q - r), no delay removed")
    add("mitral_peak_force_n", float(np.abs(np.asarray(f)).max()), "N", "")

    table = pd.DataFrame(rows)
    h_lin = mci.loop_response(mass, servo.gains, dt, freqs, latency)
    f_fine = np.logspace(0, math.log10(300.0), 2000)
    f3_lin = mci.minus3db_hz(f_fine, mci.loop_response(mass, servo.gains, dt, f_fine))
    meta = {"gains": {k: float(v) for k, v in servo.gains._asdict().items()},
            "physics": {k: float(v) for k, v in servo.phys._asdict().items()},
            "command_latency_steps": latency, "fit": {**info, "f3db_target_hz": f3db_hz,
                                                      "delay_target_ms": delay_ms, "bpm": bpm},
            "linear_model_f3db_hz": f3_lin, "environment": environment()}
    atomic_write(out_dir / "mci_characteristics.csv",
                 lambda p: table.to_csv(p, index=False, float_format="%.6g", lineterminator="\n"))
    atomic_write(out_dir / "mci_characteristics.json", lambda p: p.write_text(json.dumps(meta, indent=2)))
    plot_bode(freqs, g, h_lin, f3, out_dir / "mci_bode.png")
    return table


def plot_bode(freqs, g, h_lin, f3, out: Path) -> Path:
    """Fig. 6 style: |T| and phase, MJX measurement (markers) and linear discrete model (line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.0, 5.6), sharex=True)
    a1.semilogx(freqs, 20 * np.log10(np.abs(h_lin)), "k-", lw=1, label="linear 1 kHz loop model")
    a1.semilogx(freqs, 20 * np.log10(np.abs(g)), "o", ms=4, color="tab:blue", label="MJX swept sine")
    a1.axhline(-3, color="gray", ls=":", lw=1)
    a1.axvline(f3, color="tab:red", ls="--", lw=1, label=f"-3 dB at {f3:.1f} Hz")
    a1.set_ylabel("Magnitude (dB)")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3, which="both")
    a2.semilogx(freqs, np.degrees(np.unwrap(np.angle(h_lin))), "k-", lw=1)
    a2.semilogx(freqs, np.degrees(np.unwrap(np.angle(g))), "o", ms=4, color="tab:blue")
    a2.set_ylabel("Phase (deg)")
    a2.set_xlabel("Frequency (Hz)")
    a2.grid(alpha=0.3, which="both")
    fig.suptitle("Simulated MCI closed loop (command latency included)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out)


if __name__ == "__main__":
    print(characterize().to_string(index=False))
