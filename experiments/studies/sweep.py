"""Predictor sweeps (Yuen et al. 2009, Section 4.2, Fig. 9): RMSE against one swept condition.

For every value of the sweep axis (a condition) the same trial keys generate the traces --
common random numbers, so differences between conditions and predictors are not masked by
sampling noise -- and every predictor runs, vmapped, on identical measurements.  Trials are
computed in pieces of ``eval.chunk`` trials (resumable); keys are split once for all trials, so
the numbers depend neither on the chunk size nor on the device count (``experiments.sharding``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..config import (ConfigError, EvalConfig, MotionConfig, SensorConfig, SweepConfig, conditions,
                      predictor_table, validate_study)
from ..schema import Common
from ..study import Results, ResultFiles, RunContext, Study

RESULT_COLUMNS = [
    "study", "predictor", "param", "value", "bpm", "delta_bpm", "sigma_hr_bpm", "sigma_mm",
    "delay_ms", "horizon", "rmse_mean_mm", "rmse_std_mm", "rmse_sem_mm", "n", "n_diverged",
    "seed", "dtype",
]


@dataclass(frozen=True)
class SweepStudyConfig(Common):
    """``kind = "sweep"``: template (or recorded) motion, one sensor, five predictors, one axis."""

    kind: str = "sweep"
    motion: MotionConfig = MotionConfig()
    sensor: SensorConfig = SensorConfig()
    eval: EvalConfig = EvalConfig()
    sweep: SweepConfig = SweepConfig()
    predictors: tuple = field(default=(), metadata=predictor_table())

    @property
    def total_horizon(self) -> int:
        """Samples ahead of the newest measurement: the sensor delay plus ``eval.horizon``."""
        from mocomp.mocap.sensor import delay_samples

        return delay_samples(self.sensor.delay_ms, self.sensor.rate_hz) + self.eval.horizon


def key_record(cfg) -> dict:
    """How the trial keys were made (the same for every condition and predictor)."""
    return {"seed": cfg.seed, "trials": cfg.eval.trials, "chunk": cfg.eval.chunk,
            "derivation": "jax.random.split(jax.random.PRNGKey(seed), trials); trial i uses key i "
                          "in every condition; draws are float32, cast to the run's dtype"}


def summarise(cfg, cond, value, name: str, r: np.ndarray) -> dict:
    """One result row: mean, std and s.e.m. of the finite per-trial RMSEs; NaN ones counted."""
    ok = np.isfinite(r)
    good = r[ok].astype(np.float64)
    n = int(good.size)
    std = float(good.std(ddof=1)) if n > 1 else float("nan")
    return {
        "study": cfg.name, "predictor": name, "param": cfg.sweep.param, "value": float(value),
        "bpm": cond.motion.bpm, "delta_bpm": cond.motion.delta_bpm,
        "sigma_hr_bpm": cond.motion.sigma_hr_bpm, "sigma_mm": cond.sensor.sigma_mm,
        "delay_ms": cond.sensor.delay_ms, "horizon": cond.total_horizon,
        "rmse_mean_mm": float(good.mean()) if n else float("nan"), "rmse_std_mm": std,
        "rmse_sem_mm": std / math.sqrt(n) if n > 1 else float("nan"), "n": n,
        "n_diverged": int((~ok).sum()), "seed": cfg.seed, "dtype": cfg.dtype,
    }


def condition_packs(signatures: list, per_piece: int, chunk: int, pack: bool) -> list[list[int]]:
    """Indices of the conditions computed together, in order of their first condition: conditions
    of equal ``signatures`` (the same predictor programs), ``chunk // per_piece`` of them at a time
    (a piece then holds at most ``chunk`` traces); one each where ``pack`` is False."""
    k = max(1, chunk // per_piece) if pack else 1
    groups: dict = {}
    for ci, sig in enumerate(signatures):
        groups.setdefault(sig, []).append(ci)
    return sorted(g[i:i + k] for g in groups.values() for i in range(0, len(g), k))


def _same_params(plist: list) -> bool:
    """Whether every condition of a pack gives the predictor the same parameters."""
    import jax

    first = [np.asarray(x) for x in jax.tree.leaves(plist[0])]
    return all(len(first) == len(leaves) and all(np.array_equal(a, np.asarray(b)) for a, b in zip(first, leaves))
               for leaves in (jax.tree.leaves(p) for p in plist[1:]))


def _pack_label(cfg, cis: list[int], n_conds: int) -> str:
    vals = [cfg.sweep.values[ci] for ci in cis]
    if len(cis) == 1:
        return f"condition {cis[0] + 1}/{n_conds} {cfg.sweep.param}={vals[0]:g}"
    which = (f"{cis[0] + 1}-{cis[-1] + 1}" if cis == list(range(cis[0], cis[-1] + 1))
             else ",".join(str(ci + 1) for ci in cis))
    return f"conditions {which}/{n_conds} {cfg.sweep.param}={','.join(f'{v:g}' for v in vals)}"


def _stacked(avals, mesh):
    """The shape of the conditions' batches ``avals`` concatenated on the trial axis, laid out
    over ``mesh`` as ``shard_trials`` lays out trials."""
    import jax

    from ..sharding import trial_sharding

    rows = sum(a.shape[0] for a in avals)
    return jax.ShapeDtypeStruct((rows,) + avals[0].shape[1:], avals[0].dtype, sharding=trial_sharding(mesh))


def run(cfg: SweepStudyConfig, ctx: RunContext) -> Results:
    """Every condition x predictor of ``cfg``; per-trial RMSEs kept in ``_trials``.

    ``sweep.pack = true`` (off by default): on GPUs a call of 10^4 traces leaves most of the card
    idle and its cost is mostly the fixed cost of the scan's steps, so conditions that share their
    programs (the same trace length, initialisation, horizon, predictors and backends: all of
    Fig. 9A's noise levels) are then packed, up to ``eval.chunk`` traces per piece, into one call
    per predictor: the unpacked program where every condition gives the predictor the same
    parameters (in Fig. 9A all but the EKF, whose sigma_R follows the sensor), else one parameter
    set per trace (``batch_rmse_checked(per_trace=True)``; the fused EKF kernel, which takes one
    set, then still runs once per condition).  Per trace the arithmetic is that of the unpacked
    call; the numbers agree to float32 rounding (tested on the CPU).  Off by default because it
    loses cold: on one H100 (results/bench/h100/lease3) a cold packed Fig. 9A at 10^4 trials took
    13.8 s against 9.95 s unpacked (the per-trace EKF program compiles slower), and warm 6.73 s,
    at most 0.6 s less than unpacked (BENCHMARKS.md, third H100 lease).

    The trace generator of each condition is compiled in the same ``compiled_all`` pool as the
    predictors (which are lowered for its output shapes), and a block's predictor calls are all
    dispatched before the first result is waited for.
    """
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.models.predictors import backend_for

    from ..compile_pool import compiled_all
    from ..sharding import gather_trials, place_trials, shard_trials, trial_blocks, trial_mesh
    from ..evaluation import TraceSource, batch_checked_fn, predictor_setup

    mesh = trial_mesh(ctx.n_devices)
    source = TraceSource(cfg, ctx.dtype)  # reads and checks any motion file first
    conds = conditions(cfg)
    ev = cfg.eval
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), ev.trials)
    n_chunks = math.ceil(ev.trials / ev.chunk)
    times = [sample_times(c.eval.init_s + c.eval.eval_s, c.sensor.rate_hz, ctx.dtype) for c in conds]
    n_inits = [int(math.floor(c.eval.init_s * c.sensor.rate_hz + 1e-9)) for c in conds]
    setups = [[predictor_setup(p, c, ctx.dtype) for p in c.predictors] for c in conds]
    backends = [[backend_for(p.name, p.static) for p in c.predictors] for c in conds]  # fused: "kernel"
    sigs = [(int(t.shape[0]), n, c.total_horizon, tuple(pred for pred, _ in s), tuple(b))
            for t, n, c, s, b in zip(times, n_inits, conds, setups, backends)]
    packs = condition_packs(sigs, min(ev.chunk, ev.trials), ev.chunk, cfg.sweep.pack and jax.process_count() == 1)
    ctx.expect(len(packs) * n_chunks)

    def call_modes(cis):
        """Per predictor, how a pack is computed: "shared" (one call of the unpacked program: the
        conditions give it the same parameters), "per_trace" (one call, a parameter set per
        trace) or "each" (a call per condition: a single condition, or a kernel backend)."""
        if len(cis) == 1:
            return ["each"] * len(cfg.predictors)
        return ["shared" if _same_params([setups[ci][j][1] for ci in cis])
                else "per_trace" if backends[cis[0]][j] == "xla" else "each"
                for j in range(len(cfg.predictors))]

    def compute(cis, modes, lo, hi):
        c0 = cis[0]
        parts = {(ci, pc.name): [] for ci in cis for pc in cfg.predictors}
        for blo, bhi in trial_blocks(hi - lo, mesh):
            block_keys, n = shard_trials(keys[lo + blo:lo + bhi], mesh)
            npad = block_keys.shape[0]
            # the trace generators are compiled beside the predictors (one pool, ``compiled_all``):
            # the predictors are lowered for the generators' output shapes, not their values
            sources = [source.job(block_keys, conds[ci], times[ci]) for ci in cis]
            avals = [tuple(_stacked([a], mesh) for a in jax.eval_shape(fn, *args)) for fn, args in sources]
            if any(m != "each" for m in modes):  # the packed batch: the conditions one after the other
                avals.append(tuple(_stacked(a, mesh) for a in zip(*avals)))  # (y, z) per condition, then all
            calls = []  # (predictor, conditions, jitted fn, params, index of its (y, z) in avals)
            for j, (pc, mode) in enumerate(zip(cfg.predictors, modes)):
                fn = batch_checked_fn(setups[c0][j][0], n_inits[c0], conds[c0].total_horizon, mesh,
                                      backends[c0][j], per_trace=mode == "per_trace")
                plist = [setups[ci][j][1] for ci in cis]
                if mode == "shared":
                    calls.append((pc.name, cis, fn, plist[0], -1))
                elif mode == "per_trace":
                    params = jax.tree.map(
                        lambda *xs: jnp.concatenate([jnp.broadcast_to(x, (npad,) + jnp.shape(x)) for x in xs]),
                        *plist)
                    calls.append((pc.name, cis, fn, params, -1))
                else:
                    calls.extend((pc.name, [ci], fn, params, i) for i, (ci, params) in enumerate(zip(cis, plist)))
            programs = compiled_all(sources + [(fn, (params, avals[i][1], avals[i][0]))
                                               for _, _, fn, params, i in calls])
            traces = [tuple(place_trials(x, mesh) for x in program(*args)) for program, (_, args) in zip(programs, sources)]
            if len(avals) > len(traces):
                traces.append(tuple(place_trials(jnp.concatenate(parts), mesh) for parts in zip(*traces)))
            # every call is dispatched before the first result is waited for (JAX runs them
            # asynchronously): the device is not left idle while Python dispatches the next one
            outs = [program(params, traces[i][1], traces[i][0])
                    for (_, _, _, params, i), program in zip(calls, programs[len(sources):])]
            for (name, cs, _, _, _), (r, sound) in zip(calls, outs):
                r, sound = gather_trials(r, npad * len(cs)), gather_trials(sound, npad * len(cs))
                for k, ci in enumerate(cs):
                    rows_k = slice(k * npad, k * npad + n)
                    # a diverged trace is stored as NaN: counted, never averaged in
                    parts[(ci, name)].append(np.where(sound[rows_k], r[rows_k], np.nan))
        return {f"{name}/{ci}": np.concatenate(v) for (ci, name), v in parts.items()}

    per_cond = {(ci, pc.name): [] for ci in range(len(conds)) for pc in cfg.predictors}
    for cis in packs:
        key, modes = "c" + "-".join(f"{ci:04d}" for ci in cis), call_modes(cis)
        for k in range(n_chunks):
            lo, hi = k * ev.chunk, min(ev.trials, (k + 1) * ev.chunk)
            chunk = ctx.piece(f"{key}_t{lo:09d}", lambda: compute(cis, modes, lo, hi),
                              f"{_pack_label(cfg, cis, len(conds))} trials {lo}-{hi - 1}")
            for ci in cis:
                for pc in cfg.predictors:
                    per_cond[(ci, pc.name)].append(chunk[f"{pc.name}/{ci}"])
    rows, trials = [], {}
    for ci, (value, cond) in enumerate(zip(cfg.sweep.values, conds)):
        for pc in cfg.predictors:
            r = np.concatenate(per_cond[(ci, pc.name)])
            trials[f"{pc.name}/{ci}"] = r
            rows.append(summarise(cfg, cond, value, pc.name, r))
    table = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    return Results(tables={"": table}, arrays={"_trials": trials},
                   meta={"keys": key_record(cfg), "columns": RESULT_COLUMNS},
                   summary=table[["predictor", "value", "rmse_mean_mm", "rmse_std_mm", "n", "n_diverged"]])


def plot(files: ResultFiles) -> list:
    from ..plots import plot_sweep

    return [plot_sweep(files.table(), files.plot_path(), title=files.title)]


def _validate(cfg: SweepStudyConfig) -> None:
    if not cfg.predictors:
        raise ConfigError("predictors must hold at least one predictor table, e.g. [predictors.ekf]")
    validate_study(cfg)


def _reserved(cfg: SweepStudyConfig) -> dict:
    return {cfg.sweep.param: f"this study sweeps {cfg.sweep.param} (sweep.param); "
                             f"set sweep.values instead, e.g. --set 'sweep.values=[1.0, 2.0]'"}


def _inputs(cfg: SweepStudyConfig) -> list:
    return [cfg.motion.csv] if cfg.motion.source != "template" else []


STUDY = Study(
    kind="sweep",
    config=SweepStudyConfig,
    run=run,
    plot=plot,
    doc="Predictor RMSE against one swept condition (Yuen et al. 2009, Fig. 9A/9B).",
    trials_key="eval.trials",
    tiny=("eval.trials=2", "eval.chunk=2", "eval.init_s=12", "eval.eval_s=2"),
    validate=_validate,
    inputs=_inputs,
    reserved=_reserved,
    shardable=True,
)
