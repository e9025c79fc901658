"""What the two gradient-tuning studies share (``studies/tune_predictor.py``,
``studies/tune_servo.py``): the optimiser section of their configs, the ``[predictors.<name>]``
/ ``[predictor]`` table with its ``tune = [...]`` list, one optimisation as a resumable piece
(``optimize_piece``: the optimizer state is saved every ``optim.save_every`` steps and an
interrupted run continues from it), trace keys, the hand-tuned starting params, the held-out
evaluation and summary of per-trace RMSEs, and the loss-curve plot.

Yuen et al. (2009) set the noise terms of their predictors "through experimentation"; here they
are tuned by optax on the k-step prediction RMSE (Section 4.2's figure of merit) of training
traces and scored on held-out ones (``models.tuning`` holds the transforms, losses and the loop).
"""
from __future__ import annotations

import functools
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

# One OpenBLAS thread: measured, a run of this study hung for good (every thread idle, the main one
# waiting on a LAPACK-using AR evaluation) with OpenBLAS's own thread pool beside XLA's.  Set on
# import, before JAX first loads a LAPACK.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from mocomp.models import tuning  # noqa: E402

from .config import ConfigError, PredictorConfig, field_choices, field_range, parse_predictor  # noqa: E402


# ---- configuration ------------------------------------------------------------------------------

@dataclass(frozen=True)
class TuneOptim:
    """The optimiser and the loss (``models.tuning``); lr in unconstrained (log / logit) units."""

    optimizer: str = field(default="adam", metadata=field_choices(*tuning.OPTIMIZERS))
    lr: float = field(default=0.05, metadata=field_range(0.0, 10.0, False, True, doc="learning rate (unconstrained units)"))
    steps: int = field(default=60, metadata=field_range(0, 100000, doc="optimizer updates"))
    schedule: str = field(default="cosine", metadata=field_choices(*tuning.SCHEDULES))
    decay: float = field(default=0.1, metadata=field_range(0.0, 1.0, doc="final lr / lr of the schedule"))
    clip: float = field(default=1.0, metadata=field_range(0.0, 1e6, doc="global-norm gradient clip (0: none)"))
    loss: str = field(default="rmse", metadata=field_choices(*tuning.LOSSES))
    checkpoint: str = field(default="chunk", metadata=field_choices(*tuning.CHECKPOINT))
    chunk: int = field(default=32, metadata=field_range(1, 100000, doc="steps per checkpointed chunk"))
    penalty: float = field(default=20.0, metadata=field_range(0.0, 1e6, doc="loss of a diverged trace (mm)"))
    trace_clip: float = field(default=3.0, metadata=field_range(
        0.0, 1e6, doc="per-trace gradient norm bound, in batch-median norms (0: none)"))
    log_every: int = field(default=10, metadata=field_range(1, 100000))
    save_every: int = field(default=10, metadata=field_range(0, 100000, doc=(
        "optimizer steps between saved optimizer states (0: none); a resumed run continues from "
        "the last one (it does not change the result, but a resumed run must use the same value)")))


@dataclass(frozen=True)
class TunePredictor:
    """One predictor to tune: its options (``experiments.config.parse_predictor``) and the
    fields tuned (``tune``; default every tunable field of ``models.tuning.spec_for``)."""

    config: PredictorConfig
    tune: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.config.name


def tunable(group: str) -> list[str] | None:
    """The tunable fields of ``group`` (a predictor name or "pid"), or None if it has none."""
    try:
        return list(tuning.spec_for(group))
    except KeyError:
        return None


def tune_list(path: str, group: str, value) -> tuple[str, ...]:
    """The ``tune`` list at ``path`` checked against the tunable fields of ``group``."""
    full = tunable(group) or []
    if value is None:
        return tuple(full)
    if isinstance(value, tuple):
        value = list(value)
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{path} = {value!r} must be a non-empty list of names from {full}")
    bad = [v for v in value if v not in full]
    if bad:
        raise ConfigError(f"{path} = {value!r}: {bad} not tunable; choose from {full}")
    return tuple(value)


def parse_tune_predictor(name: str, data, path: str) -> TunePredictor:
    """A ``TunePredictor`` from the options table ``data`` of predictor ``name`` at ``path``."""
    from mocomp.models.predictors import PREDICTORS

    if name not in PREDICTORS or tunable(name) is None:
        groups = sorted(g for g in PREDICTORS if tunable(g) is not None)
        raise ConfigError(f"{path}: {name!r} has nothing to tune; choose from {groups}")
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must be a table of options, got {data!r}")
    data = dict(data)
    tune = tune_list(f"{path}.tune", name, data.pop("tune", None))
    try:
        config = parse_predictor(name, data)
    except ConfigError as e:  # parse_predictor names predictors.<name>; the servo table is [predictor]
        raise ConfigError(str(e).replace(f"predictors.{name}", path)) from None
    return TunePredictor(config=config, tune=tune)


def dump_tune_predictor(tp: TunePredictor) -> dict:
    return {**dict(tp.config.static), **dict(tp.config.params), "tune": list(tp.tune)}


# ---- one optimisation, resumable ------------------------------------------------------------------

def _flat(tree: dict, prefix: str) -> dict:
    """{'<prefix>/<key>[/<key>]': array} of a (nested) dict of arrays."""
    out = {}
    for k, v in tree.items():
        out.update(_flat(v, f"{prefix}/{k}") if isinstance(v, dict) else {f"{prefix}/{k}": np.asarray(v)})
    return out


def _unflat(arrays: dict, prefix: str) -> dict:
    """The nested dict of ``_flat`` back (leaves as jnp arrays)."""
    import jax.numpy as jnp

    root: dict = {}
    for key, a in arrays.items():
        if key.startswith(prefix + "/"):
            *path, leaf = key[len(prefix) + 1:].split("/")
            node = root
            for p in path:
                node = node.setdefault(p, {})
            node[leaf] = jnp.asarray(a)
    return root


def optimize_piece(ctx, key: str, value_and_grad, theta0: dict, optimizer, steps: int,
                   batch: Callable[[], tuple], opt: TuneOptim,
                   label: str | None = None) -> tuple[dict, tuning.TuneResult, float]:
    """One optimisation (``models.tuning.optimize`` on the data ``batch()``, made only if it runs)
    as the piece ``key`` of the run context ``ctx`` (best iterate, loss curve, seconds).  Its
    optimizer state is saved every ``opt.save_every`` steps (``ctx.store.save_partial``) and an
    interrupted run continues from the last one, to the result of an uninterrupted run.
    Returns (theta, result, seconds the optimisation took)."""
    store = ctx.store

    def compute():
        t0 = time.perf_counter()
        res = tuning.optimize(value_and_grad, theta0, optimizer, steps, batch(), log=ctx.log,
                              log_every=opt.log_every, save=lambda st: store.save_partial(key, st),
                              save_every=opt.save_every, state=store.load_partial(key))
        return {**_flat(res.theta, "theta"), "losses": res.losses, "grad_norms": res.grad_norms,
                "n_bad": res.n_bad, "best_step": res.best_step, "seconds": time.perf_counter() - t0}

    got = ctx.piece(key, compute, label)
    theta = _unflat(got, "theta")
    res = tuning.TuneResult(theta=theta, losses=got["losses"], grad_norms=got["grad_norms"],
                            n_bad=got["n_bad"], best_step=int(got["best_step"]), thetas=[])
    return theta, res, float(got["seconds"])


def make_optimizer(opt: TuneOptim, lr: float, steps: int):
    return tuning.make_optimizer(opt.optimizer, lr, steps, opt.schedule, opt.clip, opt.decay)


def curve_rows(group: str, train_set: str, res: tuning.TuneResult) -> list[dict]:
    """Rows of the ``_loss`` table: loss, gradient norm and diverged traces at every step."""
    return [{"predictor": group, "train_set": train_set, "step": i, "loss": loss, "grad_norm": gn,
             "n_diverged": nb} for i, (loss, gn, nb) in enumerate(zip(res.losses, res.grad_norms, res.n_bad))]


# ---- traces ---------------------------------------------------------------------------------

def stream_keys(seed: int, stream: int, index: int, n: int):
    """``n`` keys of stream ``stream`` (0: training, 1: evaluation, 2: mixed set) for condition
    ``index``."""
    import jax

    base = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), stream), index)
    return jax.random.split(base, n)


def condition_traces(keys, cond, t, tpl, dtype):
    """(y, z) of one condition (``bpm``, ``delta_bpm``, ``step_time_s``, ``sigma_hr_bpm``,
    ``sigma_mm``, ``rr_synthetic``) for ``keys``: the template warped by the rate model
    (Yuen et al. Sections 2, 4.2), or, with ``rr_synthetic``, modulated by the RR series of a
    fresh synthetic subject per trace (Fig. 11; ``mocap.rr_synth``)."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.rr_synth import synthetic_rr
    from mocomp.mocap.rr_traces import rr_trace
    from mocomp.mocap.traces import cardiac_batch, make_condition

    duration = float(t[-1]) + 1.0  # static bound on the span the beats must cover
    if cond.rr_synthetic:
        dur = duration + 1.0

        def one(key):
            k_rr, k_tr = jax.random.split(key)
            rr = synthetic_rr(k_rr, dur, dtype=dtype)
            return rr_trace(k_tr, t, tpl, rr, jnp.asarray(cond.sigma_mm, dtype))

        return jax.jit(jax.vmap(one))(keys)
    hc = make_condition(cond.bpm, cond.delta_bpm, cond.step_time_s, cond.sigma_hr_bpm, cond.sigma_mm,
                        dtype=dtype)
    max_bpm = cond.bpm + max(0.0, cond.delta_bpm) + 6 * cond.sigma_hr_bpm + 10.0
    return jax.jit(lambda k: cardiac_batch(k, t, tpl, hc, duration, max_bpm))(keys)


def mixed_set(sets: list, n: int):
    """``n`` traces taken in equal shares (first ones) from each (y, z) set of ``sets``."""
    import jax.numpy as jnp

    shares = [n // len(sets) + (1 if i < n % len(sets) else 0) for i in range(len(sets))]
    y = jnp.concatenate([s[0][:k] for s, k in zip(sets, shares)])
    z = jnp.concatenate([s[1][:k] for s, k in zip(sets, shares)])
    return y, z


# ---- params and evaluation -----------------------------------------------------------------------

def hand_params(pred, pc: PredictorConfig, sigma_mm: float, dtype):
    """The config's (paper) values; the EKF's sigma_r = the condition's sigma_R unless given."""
    import jax
    import jax.numpy as jnp

    values = dict(pc.params)
    if pc.name == "ekf" and "sigma_r" not in values:
        values["sigma_r"] = max(sigma_mm, 1e-2)
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), pred.default_params()._replace(**values))


@functools.lru_cache(maxsize=None)
def _eval_fn(pred, n_init: int, horizon: int):
    """Jitted per-trace (RMSE, finite) over a batch.  Soundness is judged by finiteness of the
    error and the final state only: ``rmse_checked``'s Cholesky test of the AR covariance, batched
    over 300 traces, hung this study for good twice (every XLA thread idle)."""
    import jax
    import jax.numpy as jnp

    def one(params, z, y):
        preds, state = tuning.rollout_ckpt(pred, params, z, n_init, horizon, "none")
        err = preds - y[n_init:]
        r = jnp.sqrt(jnp.mean(err * err))
        ok = jnp.isfinite(r)
        for leaf in jax.tree.leaves(state):
            ok = ok & jnp.all(jnp.isfinite(leaf))
        return r, ok

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def evaluate(pred, params, y, z, n_init: int, horizon: int, chunk: int) -> np.ndarray:
    """Per-trace RMSE of the ``horizon``-step prediction on held-out traces, in batches of
    ``chunk`` (NaN where the filter diverged)."""
    fn = _eval_fn(pred, n_init, horizon)
    out = []
    for lo in range(0, z.shape[0], chunk):
        r, ok = fn(params, z[lo:lo + chunk], y[lo:lo + chunk])
        out.append(np.where(np.asarray(ok), np.asarray(r), np.nan))
    return np.concatenate(out)


def summary(r: np.ndarray) -> dict:
    """Mean, std and s.e.m. of the finite per-trace RMSEs; ``n`` all traces, NaNs counted."""
    good = r[np.isfinite(r)]
    n = good.size
    return {"rmse_mean_mm": float(good.mean()) if n else float("nan"),
            "rmse_std_mm": float(good.std(ddof=1)) if n > 1 else float("nan"),
            "rmse_sem_mm": float(good.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan"),
            "n": int(r.size), "n_diverged": int(r.size - n)}


# ---- plot ---------------------------------------------------------------------------------------

def plot_curves(curves, out, title: str):
    """Loss against optimizer step, one panel per predictor (or stage), one line per training set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import save_figure

    groups = list(dict.fromkeys(curves["predictor"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.6), squeeze=False)
    for ax, g in zip(axes[0], groups):
        sub = curves[curves["predictor"] == g]
        for ts, c in sub.groupby("train_set", sort=False):
            ax.plot(c["step"], c["loss"], lw=1.2, label=ts)
        ax.set_title(g, fontsize=9)
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("training loss (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110)
