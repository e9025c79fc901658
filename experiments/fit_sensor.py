"""Fit of the 3DUS tracker error model (``mocap.sensor_errors``) to Yuen et al. (2009), Section 6.

What is fitted, to what (``python -m mocomp.experiments.fit_sensor``):

* data: the paper's EKF prediction RMSE, 82 ms ahead, at the noise levels ``FIT_SIGMAS``
  (sigma_R = 1.30 and 4.30 mm: 1.01 and 1.22 mm); sigma_R = 3.30 mm is held out and reported as a
  prediction, as are the three MCI synchronisation errors (the instrument is never fitted here);
* parameters (``FIT_PARAMS``): ``coloured_frac``, the share of the tracker's 1.30 mm segmentation
  variance that is AR(1) coloured, and ``jitter_ms``, the std of the imaging delay around 68 ms;
* held fixed (set from the paper or by a stated assumption, in the config): the segmentation RMS
  1.30 mm (Section 6.2), the linear reading of sigma_R (Section 6: "1.3 + 2.0 = 3.3"), the sweep
  time 1/28 s, the correlation time, the smear, skew and velocity bias (``configs/servo_3dus.toml``).

Model evaluated: the servo study's chain up to the prediction (``experiments.servo_pipeline``:
the study's measurements, the EKF of ``[predictors.ekf]``, the W-S command at the first 1 kHz tick at or
after each arrival, ``servo_pipeline.scored_arrivals``), on the same trial keys as the study, ``FIT_TRIALS`` trials.  The objective is the sum
of squared relative errors; it is minimised by a coarse grid over the two parameters followed by
Nelder-Mead (scipy) from the best grid point.  Writes ``results/sensor_fit.json``: the fitted
values, the data fitted, the held-out level and the model's value at every level.
"""
from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "servo_3dus.toml"
FIT_SIGMAS = (1.30, 4.30)
HELD_OUT = (3.30,)
FIT_PARAMS = ("coloured_frac", "jitter_ms")
BOUNDS = {"coloured_frac": (0.0, 1.0), "jitter_ms": (0.0, 40.0)}
GRID = {"coloured_frac": (0.0, 0.25, 0.5, 0.75, 1.0), "jitter_ms": (0.0, 10.0, 20.0, 30.0)}
FIT_TRIALS = 10


def prediction_model(cfg, trials: int):
    """f(sensor, sigma) -> mean EKF prediction RMSE (mm) over ``trials`` trials of the servo
    study's chain (measurements -> EKF -> W-S command at the first tick at or after each arrival,
    scored against the target at that tick + lag, as the study's ``pred_rmse_mm``)."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.mocap.traces import cardiac_batch, make_condition
    from mocomp.models.predictors import make_predictor

    from mocomp.models import mci

    from .servo_pipeline import (_max_bpm, _timing, batch_predictor_command, measurements, predictor_params,
                                 scored_arrivals)

    dtype = jnp.float32
    tm = _timing(cfg)
    fs, lag = tm["fs"], tm["lag"]
    tpl = default_template(dtype)
    t_samp = sample_times(tm["t_end"] + 1.0, fs, dtype)
    duration, max_bpm = float(t_samp.shape[0]) / fs, _max_bpm(cfg)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), trials)
    dt = float(mci.load_model().opt.timestep)  # the instrument's 1 kHz ticks, as the study scores
    _, _, idx = scored_arrivals(tm, t_samp.shape[0], dt)
    t_arr = jnp.asarray(tm["t_sim0"] + dt * idx, dtype)  # the first tick at or after each arrival
    (pc,) = [p for p in cfg.predictors if p.name == "ekf"]
    pred = make_predictor("ekf", fs, **dict(pc.static))
    cond = make_condition(cfg.motion.bpm, sigma_hr_bpm=0.0, sigma_mm=0.0, dtype=dtype)
    y_at = cardiac_batch(keys, t_arr + lag, tpl, cond, duration, max_bpm, cfg.motion.random_phase)[0]
    run_cmd = jax.jit(lambda p, z: batch_predictor_command(pred, p, z, t_arr, tm, cfg.interp.half_width,
                                                           cfg.interp.window))

    def f(sensor, sigma: float) -> float:
        c = replace(cfg, sensor=sensor)
        _, z = measurements(c, keys, t_samp, tpl, cond, duration, max_bpm, sigma, dtype)
        cmd = run_cmd(predictor_params(pred, pc, sigma, dtype), z)
        return float(jnp.mean(jnp.sqrt(jnp.mean((cmd - y_at) ** 2, axis=-1))))

    return f


def fit(config: str | Path = CONFIG, trials: int = FIT_TRIALS, log=print) -> dict:
    """Fit ``FIT_PARAMS`` to the paper's EKF prediction RMSE at ``FIT_SIGMAS`` (module docstring)."""
    from scipy.optimize import minimize

    from .runner import load_config
    from .servo_pipeline import PAPER

    _, cfg = load_config(config)
    cfg = replace(cfg, predictors=tuple(p for p in cfg.predictors if p.name == "ekf"))
    model = prediction_model(cfg, trials)
    target = {s: PAPER["pred_rmse_mm"][s] for s in FIT_SIGMAS}

    def sensor_of(theta):
        vals = {k: float(np.clip(v, *BOUNDS[k])) for k, v in zip(FIT_PARAMS, theta)}
        return replace(cfg.sensor, **vals), vals

    def loss(theta):
        sensor, _ = sensor_of(theta)
        return float(sum((model(sensor, s) / p - 1.0) ** 2 for s, p in target.items()))

    grid = [(loss(th), th) for th in itertools.product(*(GRID[k] for k in FIT_PARAMS))]
    best0 = min(grid, key=lambda g: g[0])
    log(f"grid: best {dict(zip(FIT_PARAMS, best0[1]))} loss {best0[0]:.4g}")
    res = minimize(loss, np.asarray(best0[1], float), method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-6, "maxfev": 60,
                            "initial_simplex": _simplex(best0[1])})
    sensor, fitted = sensor_of(res.x)
    levels = sorted(PAPER["pred_rmse_mm"])
    model_vals = {f"{s:.2f}": model(sensor, s) for s in levels}
    log(f"fitted {fitted}: " + ", ".join(f"sigma_R {k}: {v:.3f}" for k, v in model_vals.items()))
    return {
        "config": str(Path(config).name), "trials": trials, "fitted": fitted,
        "fitted_to": {"quantity": "EKF prediction RMSE 82 ms ahead (mm), Yuen et al. 2009 Sec. 6",
                      "data": {f"{s:.2f}": p for s, p in target.items()}},
        "held_out": {f"{s:.2f}": PAPER["pred_rmse_mm"][s] for s in HELD_OUT},
        "model_pred_rmse_mm": model_vals,
        "fixed": {k: v for k, v in vars(cfg.sensor).items() if k not in FIT_PARAMS},
        "objective": "sum of squared relative errors", "loss": float(res.fun),
        "grid": {k: list(GRID[k]) for k in FIT_PARAMS}, "evaluations": int(res.nfev) + len(grid),
    }


def _simplex(x0):
    """Nelder-Mead start: the grid point and one step per parameter (0.1 of coloured_frac, 3 ms)."""
    x0 = np.asarray(x0, float)
    steps = [{"coloured_frac": 0.1, "jitter_ms": 3.0}[k] for k in FIT_PARAMS]
    pts = [x0] + [x0 + np.eye(len(x0))[i] * steps[i] for i in range(len(x0))]
    return np.asarray(pts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--trials", type=int, default=FIT_TRIALS)
    ap.add_argument("--out", default="results")
    a = ap.parse_args(argv)
    from .checkpoint import atomic_write

    out = fit(a.config, a.trials)
    path = Path(a.out) / "sensor_fit.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: Path(p).write_text(json.dumps(out, indent=2) + "\n"))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
