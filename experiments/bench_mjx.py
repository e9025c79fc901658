"""Benchmark: throughput of the MJX rollouts, batched over traces, compile separately.

    python -m mocomp.experiments.bench_mjx [--systems mci servo arm arm_step arm_replay] [--batch 1 16 256] [--seconds 2]
                                    [--dtype float32] [--repeat 3] [--arm-fast] [--arm-ik-every 1 3]
                                    [--arm-substeps 1 4] [--compile-first]
                                    [--out results/bench]

Systems, each timed as the batched jitted function the library / study code builds:

* ``mci``   -- the MCI instrument under its 1 kHz PID in MJX following a given command (the
  noiseless mitral target, random phase per trace): ``models.mci.batch_rollout`` jitted exactly as
  ``experiments/servo_pipeline.py`` jits its free-space rollout (fitted command latency, platform target);
* ``servo`` -- the closed 3DUS loop of the servo study (``experiments/servo_pipeline.py``) for one condition (configs/
  servo_3dus.toml, first sigma_R, the EKF by default; free space): 28 Hz measurements ->
  predictor (init on ``init_s`` of history, then one step per arrival) -> freshest-prediction
  Whittaker-Shannon command at 1 kHz -> PID + MJX instrument: two jitted programs run back to
  back as the study runs them (``servo_pipeline.ServoChain``), built from ``servo_pipeline.batch_predictor_command`` and
  ``mci.batch_rollout`` (``--fused``: the EKF's table through the fused GPU kernel).  The
  predictive part alone (the jitted function the pipeline builds for it) is timed too:
  ``predictor_s`` / ``predictor_frac``;
* ``arm``   -- the 6-DOF gantry tracking a 3-D breathing-like target at 250 Hz
  (``models.arm.batch_rollout``: latency, envelope, trajectory generator, DLS IK, joint servo;
  ``--arm-fast``: ``make_arm(fast=True)``, the same equations without LAPACK / cuSolver calls;
  ``--arm-ik-every K [K ...]``: ``make_arm(ik_every=K)``, the differential IK once per
  interpolation cycle of K control periods, the servo every period -- a changed controller, see
  ``models.arm.rollout``; one row per K, variant ``<default|fast>_ik<K>`` for K > 1;
  ``--arm-substeps S [S ...]``: ``make_arm(substeps=S)``, S physics steps of 4 ms / S per control
  period under the held torque -- a finer integration of the same arm and controller, variant
  suffix ``_s<S>``, and ``arm_step`` on the same 4 ms / S model beside it);
* ``arm_step`` -- the ceiling of ``arm``: the same MJX model stepped alone (``mjx.step`` and
  nothing else, no controller) from the treatment pose plus a small random joint offset, at rest,
  under the constant torque that holds gravity at the treatment pose (``--arm-fast``: the sparse
  mass matrix of ``make_arm(fast=True)``).  Its ``tracking_rmse_mm`` is the RMS drift of the focus
  from where it started.  (Its torque is a loop constant; on an H100 it ran slightly slower than
  ``arm_replay``, so a hoisted torque does not make it the easier baseline);
* ``arm_replay`` -- the other ceiling of ``arm``: the closed loop run once, then its recorded joint
  torques replayed through ``mjx.step`` alone on the same model (``--arm-fast``,
  ``--arm-substeps`` as for ``arm``): the same physics work with inputs that change every step,
  no controller.  Its ``tracking_rmse_mm`` is the replayed path's RMS distance from the closed
  loop's (rounding while no end stop engages).

Metric: ``steps_per_s`` = batch x physics steps per trace / run seconds, i.e. instrument-steps
(1 kHz ``mjx.step`` calls) for mci and servo -- the predictor's 28 Hz steps are not counted --
and arm-steps (``mjx.step`` calls: 250 Hz, or 250 S Hz with ``--arm-substeps S``) for the arm.
``compile_plus_first_s`` is lowering + XLA compilation + the first call (``--compile-first``:
every case's program compiled side by side in threads before any is timed, then its own compile's
wall time beside the others + the first call); ``run_s`` is the best
of ``--repeat`` further calls, each ended by ``block_until_ready``.  ``xla_mem_mb`` is XLA's
estimate of the executable's arguments + outputs + temporaries (NaN where the backend gives none).  ``tracking_rmse_mm`` is a sanity
check of the simulated motion (RMS of instrument / focus minus true target over the trace; for
the servo over the evaluated span, the study's ``mci_rmse_mm``).

Prints a table naming the device and machine, and writes ``<out>/mjx_<platform>_<dtype>.csv``.
"""
from __future__ import annotations


from mocomp.experiments.xla_flags import configure, configure_compile_cache  # noqa: E402

configure()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import itertools  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from mocomp.mocap.template import default_template  # noqa: E402
from mocomp.mocap.traces import cardiac_batch, make_condition  # noqa: E402
from mocomp.models import arm, mci, mjx_util  # noqa: E402
from mocomp.models.mjx_util import mjx  # noqa: E402
from mocomp.models.predictors import PREDICTORS, make_predictor  # noqa: E402

from .studies import servo as servo_study  # noqa: E402  (config + chain of the servo study)
from .bench_io import device_name, header, machine_name, report, xla_memory_mb  # noqa: E402
from .config import PredictorConfig  # noqa: E402

SYSTEMS = ("mci", "servo", "arm", "arm_step", "arm_replay")
SERVO_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "servo_3dus.toml"
COLUMNS = ["system", "batch", "unroll", "variant", "sim_steps_per_trace", "dtype", "compile_plus_first_s", "run_s",
           "steps_per_s", "xla_mem_mb", "tracking_rmse_mm", "predictor_s", "predictor_frac",
           "device", "machine"]


@dataclass
class Case:
    """One benchmark: the jitted function, its arguments and how to read its outputs."""

    system: str
    fn: Callable                    # jitted; fn(*args) -> outputs
    args: tuple
    batch: int
    steps_per_trace: int            # physics (mjx.step) steps per trace
    dtype: Any
    error_mm: Callable[[Any], float]  # tracking RMSE (mm) from fn's outputs
    stages: dict = field(default_factory=dict)  # name -> (jitted fn, args): parts timed alone
    info: dict = field(default_factory=dict)


def _f(dtype):
    return lambda v: jnp.asarray(v, dtype)


def _check_dtype(dtype) -> None:
    if jnp.dtype(dtype) == jnp.float64 and jnp.asarray(0.0).dtype != jnp.float64:  # x64 off
        raise ValueError("float64 needs x64: call inside `with jax.enable_x64(True):` (bench_* do)")


def _x64(dtype):
    return jax.enable_x64(True) if jnp.dtype(dtype) == jnp.float64 else contextlib.nullcontext()


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x)))


class Chain:
    """Two jitted stages run back to back as one timed call: ``second(a0, first(*a1), *a2...)``
    with ``(a1, a2) = split(*args)``; ``lower(*args).compile()`` AOT-compiles both (the
    interface ``time_fn`` uses) and the memory is the sum of the two executables'."""

    def __init__(self, first, second, split):
        self.first, self.second, self.split = first, second, split

    def lower(self, *args):
        return self._Lowered(self, args)

    class _Lowered:
        def __init__(self, chain, args):
            self.chain, self.args = chain, args

        def compile(self):
            c = self.chain
            a1, a2 = c.split(*self.args)
            first = c.first.lower(*a1).compile()
            mid = jax.eval_shape(c.first, *a1)
            second = c.second.lower(a2[0], mid, *a2[1:]).compile()
            return _ChainCompiled(c.split, first, second)


class _ChainCompiled:
    def __init__(self, split, first, second):
        self.split, self.first, self.second = split, first, second

    def __call__(self, *args):
        a1, a2 = self.split(*args)
        return self.second(a2[0], self.first(*a1), *a2[1:])

    def memory_analysis(self):
        ma, mb = self.first.memory_analysis(), self.second.memory_analysis()
        if ma is None or mb is None:
            return None
        return type("Mem", (), {k: getattr(ma, k) + getattr(mb, k) for k in (
            "temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes")})()


# ---- the three systems ---------------------------------------------------------------------------

def mci_case(batch: int, seconds: float, dtype=jnp.float32, seed: int = 0, bpm: float = 60.0,
             unroll: int = 1) -> Case:
    """The calibrated MCI (servo.py's calibration: fitted gains, command latency, pot noise)
    following the noiseless mitral target at ``bpm`` (random phase per trace) for ``seconds``."""
    _check_dtype(dtype)
    inst = servo_study.ServoInstrument()
    tpl = default_template(dtype)
    servo, info = mci.make_servo(dtype, f3db_hz=inst.f3db_hz, stationary_mm=inst.stationary_error_mm)
    fh, wh = mci.motion_spectrum(tpl, bpm)
    latency = mci.fit_command_latency(info["mass_kg"], servo.gains, info["dt_s"],
                                      inst.effective_delay_ms * 1e-3, fh, wh)
    dt = info["dt_s"]
    n = int(round(seconds / dt))
    t = jnp.asarray(dt * np.arange(n), dtype)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    y = cardiac_batch(keys, t, tpl, make_condition(bpm, sigma_mm=0.0, dtype=dtype), seconds + 1.0,
                      bpm + 10.0)[0] * mci.MM  # (batch, n) m
    pot = servo.phys.pot_noise * jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(seed), 1),
                                                   (batch, n), jnp.float32).astype(dtype)
    # exactly servo.py's free-space rollout: jit(batch_rollout(servo, r, noise, q0, latency, target))
    fn = jax.jit(lambda s, r, nn, q0, yy: mci.batch_rollout(s, r, nn, q0, latency, yy, unroll=unroll))
    args = (servo, y, pot, y[:, 0], y)
    return Case("mci", fn, args, batch, n, dtype,
                error_mm=lambda out: _rms((out[0] - y) / mci.MM),
                info={"latency": latency, "servo": servo, "target_m": y, "noise_m": pot})


def servo_config(batch: int, seconds: float, predictor: str = "ekf", sigma_mm: float | None = None,
                 config: servo_study.ServoConfig | None = None) -> servo_study.ServoConfig:
    """servo.py's study config reduced to one condition with a 1 kHz span of ``seconds``.

    From ``config`` (default: configs/servo_3dus.toml): the first sigma_HR and (unless given)
    the first sigma_R, predictor ``predictor`` with its configured options, free space only,
    ``batch`` trials, the configured ``init_s``; the simulated span starts at the first tick with
    a command and lasts ``seconds``: ``lead_s`` (at most the configured one, at least the 0.2 s of
    settling servo.py requires) then the evaluated ``eval_s``."""
    if config is None:
        config = (servo_study.load_servo_config(SERVO_CONFIG) if SERVO_CONFIG.is_file()
                  else servo_study.ServoConfig())
    pcs = {p.name: p for p in config.predictors}
    if predictor not in PREDICTORS:
        raise ValueError(f"unknown predictor {predictor!r}; choose one of {sorted(PREDICTORS)}")
    pc = pcs.get(predictor, PredictorConfig(name=predictor))
    sigma = config.sensor.sigma_mm[0] if sigma_mm is None else float(sigma_mm)
    t_sim0 = servo_study._timing(config)["t_sim0"]  # depends on init_s, rates, delays, W only
    init_s = config.eval.init_s
    head = t_sim0 - init_s  # from the end of initialisation to the first command
    lead = max(math.ceil((head + 0.2) * 1000 + 1e-6) / 1000, min(config.eval.lead_s, seconds / 2))
    eval_s = round(seconds - (init_s + lead - t_sim0), 9)
    if eval_s <= 0:
        raise ValueError(f"seconds = {seconds}: the servo needs more than {init_s + lead - t_sim0:.3f} s "
                         f"(settling before the evaluated span)")
    cfg = dataclasses.replace(
        config, motion=dataclasses.replace(config.motion, sigma_hr_bpm=config.motion.sigma_hr_bpm[:1]),
        sensor=dataclasses.replace(config.sensor, sigma_mm=(sigma,)),
        eval=dataclasses.replace(config.eval, lead_s=lead, eval_s=eval_s, trials=int(batch)),
        contact=dataclasses.replace(config.contact, enabled=False), predictors=(pc,))
    servo_study.validate_servo(cfg)
    return cfg


def servo_case(batch: int, seconds: float, dtype=jnp.float32, predictor: str = "ekf",
               sigma_mm: float | None = None, config: servo_study.ServoConfig | None = None,
               unroll: int = 1, fused: bool = False) -> Case:
    """The closed loop of the servo study (``experiments/servo_pipeline.servo_chain``, compensated
    free-space row) for one condition (``servo_config``), set up as that function does."""
    _check_dtype(dtype)
    cfg = servo_config(batch, seconds, predictor, sigma_mm, config)
    pc, sigma = cfg.predictors[0], cfg.sensor.sigma_mm[0]
    su = servo_study.servo_setup(cfg, dtype)
    tm, tpl, servo, latency, t_sim, eval_mask = su.tm, su.tpl, su.servo, su.latency, su.t_sim, su.eval_mask
    t_samp, keys, pot, duration, max_bpm, n_sim = su.t_samp, su.keys, su.pot, su.duration, su.max_bpm, su.t_sim.shape[0]
    fs = tm["fs"]
    rp, shr = cfg.motion.random_phase, cfg.motion.sigma_hr_bpm[0]
    y_sim = cardiac_batch(keys, t_sim, tpl, make_condition(cfg.motion.bpm, sigma_hr_bpm=shr, sigma_mm=0.0,
                                                           dtype=dtype), duration, max_bpm, rp)[0]
    _, z_s = cardiac_batch(keys, t_samp, tpl, make_condition(cfg.motion.bpm, sigma_hr_bpm=shr, sigma_mm=sigma,
                                                             dtype=dtype), duration, max_bpm, rp)
    if fused and pc.name != "ekf":
        raise ValueError(f"fused: only the EKF has a fused kernel, not {pc.name!r}")
    pred = make_predictor(pc.name, fs, **dict(pc.static))
    backend = "kernel" if fused else "xla"
    params = servo_study.predictor_params(pred, pc, sigma, dtype)
    hw, win = cfg.interp.half_width, cfg.interp.window

    def cmds(p, z):
        return servo_study.batch_predictor_command(pred, p, z, t_sim, tm, hw, win, backend)

    # servo.py's predictive stage (its `chain` entry) ...
    chain = jax.jit(cmds)

    # ... then servo.py's `free` rollout on its output: two programs, as servo.py runs them (the
    # fused kernel's Triton compile is paid once, shared with the stage's own timing)
    def follow(s, cmd, noise, y):
        q, _ = mci.batch_rollout(s, cmd * mci.MM, noise, cmd[:, 0] * mci.MM, latency, y * mci.MM,
                                 unroll=unroll)
        return cmd, q / mci.MM

    fn = Chain(chain, jax.jit(follow), split=lambda s, p, z, noise, y: ((p, z), (s, noise, y)))
    args = (servo, params, z_s, pot, y_sim)
    err = lambda out: float(np.mean(np.sqrt(np.mean(  # noqa: E731  (servo.py's mci_rmse_mm)
        (np.asarray(out[1], float) - np.asarray(y_sim, float))[:, eval_mask] ** 2, axis=-1))))
    return Case("servo", fn, args, batch, n_sim, dtype, error_mm=err,
                stages={"predictor": (chain, (params, z_s))},
                info={"config": cfg, "latency": latency, "servo": servo, "params": params, "z": z_s,
                      "noise_m": pot, "y_sim_mm": y_sim, "eval_mask": eval_mask, "t_sim": t_sim,
                      "timing": tm, "predictor": pred})


def arm_case(batch: int, seconds: float, dtype=jnp.float32, seed: int = 0, amplitude_mm: float = 10.0,
             period_s: float = 4.0, latency_s: float = 0.043, tau_s: float = 0.223, fast: bool = False,
             unroll: int = 1, ik_every: int = 1, substeps: int = 1) -> Case:
    """The 6-DOF gantry from its treatment pose tracking a breathing-like target: the focus
    moved sinusoidally (``period_s``, amplitude up to ``amplitude_mm``, random 3-D direction and
    phase per trace, zero displacement at t = 0) at the 250 Hz control rate for ``seconds``.
    L (pipeline latency) and T (generator time constant) default to results/table1_robot_lag.json;
    the cost does not depend on them.  ``fast``, ``ik_every``, ``substeps``: ``arm.make_arm``'s
    options (``substeps`` S: S physics steps per control period, all counted)."""
    _check_dtype(dtype)
    mj = arm.load_model(differentiable=False)
    a = arm.make_arm(dtype, fast=fast, ik_every=ik_every, substeps=substeps)
    dt = float(mj.opt.timestep)
    n = int(round(seconds / dt))
    q_home = arm.home_qpos(mj)
    x0 = arm.focus_pose(mj, q_home)[0]
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(batch, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    amp = amplitude_mm * rng.uniform(0.5, 1.0, size=(batch, 1))
    phase = rng.uniform(0.0, 2 * np.pi, size=(batch, 1))
    t = np.arange(n) * dt
    s = amp * (np.sin(2 * np.pi * t / period_s + phase) - np.sin(phase))  # (batch, n) mm
    target = jnp.asarray(x0 + s[:, :, None] * u[:, None, :] * arm.MM, dtype)
    g = arm.default_gains(latency_s, tau_s, dtype)
    q0 = jnp.asarray(q_home, dtype)
    center = jnp.asarray(x0, dtype)
    fn = jax.jit(functools.partial(arm.batch_rollout, unroll=unroll))  # the library function, jitted
    args = (a, target, q0, g, center)
    return Case("arm", fn, args, batch, n * substeps, dtype,
                error_mm=lambda out: _rms(np.linalg.norm(np.asarray(out[0], float) - np.asarray(target, float),
                                                         axis=-1) / arm.MM),
                info={"arm": a, "target_m": target, "q0": q0, "gains": g, "center": center})


def _focus_path(model: mjx.Model, q: jax.Array, ctrl: jax.Array, us: jax.Array | None, n: int | None,
                unroll: int) -> jax.Array:
    """``mjx.step`` alone from ``q`` at rest: under ``ctrl`` fixed (``us`` None, ``n`` steps) or
    with ``us[k]`` as the control of step k; the focus positions FK(q_k) of the joint angles
    before each step, as ``arm.rollout`` returns them: read from the stepped Data, whose
    ``forward`` computed the kinematics at q_k before integrating (the Data before the step holds
    those of the step before)."""
    focus = arm.ids(arm.load_model(differentiable=False)).focus
    d = mjx_util.forward(model, mjx.make_data(model, impl=mjx_util.impl()).replace(qpos=q, ctrl=ctrl))
    if us is None:
        def body(dd, _):
            dd = mjx_util.step(model, dd)
            return dd, dd.site_xpos[focus]
    else:
        def body(dd, u):
            dd = mjx_util.step(model, dd.replace(ctrl=u))
            return dd, dd.site_xpos[focus]
    return jax.lax.scan(body, d, us, length=n, unroll=unroll)[1]


def arm_step_rollout(model: mjx.Model, q0: jax.Array, ctrl: jax.Array, n: int, unroll: int = 1) -> jax.Array:
    """``mjx.step`` alone, ``n`` steps from each row of ``q0`` (B, 6) at rest, ``ctrl`` (6,)
    fixed; returns the focus positions (B, n, 3) before each step."""
    return jax.vmap(lambda q: _focus_path(model, q, ctrl, None, n, unroll))(q0)


def arm_step_case(batch: int, seconds: float, dtype=jnp.float32, seed: int = 0, fast: bool = False,
                  unroll: int = 1, offset_rad: float = 0.02, substeps: int = 1) -> Case:
    """``arm_step`` (module docstring): the arm's MJX step without its controller, from the
    treatment pose offset by N(0, ``offset_rad``) per joint, under the torque that holds gravity
    at the treatment pose itself (so the arm sags slowly from the offset start).  ``substeps`` S:
    the model of ``make_arm(substeps=S)`` (time step 4 ms / S), S times as many steps."""
    _check_dtype(dtype)
    mj = arm.load_model(differentiable=False)
    model = arm.make_arm(dtype, fast=fast, substeps=substeps).model
    n = int(round(seconds / float(mj.opt.timestep))) * substeps
    rng = np.random.default_rng(seed)
    q_home = arm.home_qpos(mj)
    q0 = jnp.asarray(q_home + rng.normal(0.0, offset_rad, (batch, mj.nv)), dtype)
    ctrl = jnp.asarray(arm.gravity_torque(mj, q_home), dtype)
    fn = jax.jit(functools.partial(arm_step_rollout, n=n, unroll=unroll))

    def drift_mm(out):
        x = np.asarray(out, float)
        return _rms(np.linalg.norm(x - x[:, :1], axis=-1) / arm.MM)

    return Case("arm_step", fn, (model, q0, ctrl), batch, n, dtype, error_mm=drift_mm,
                info={"model": model, "q0": q0, "ctrl": ctrl})


def arm_replay_rollout(model: mjx.Model, q0: jax.Array, tau: jax.Array, substeps: int = 1,
                       unroll: int = 1) -> jax.Array:
    """``mjx.step`` alone under a recorded torque sequence ``tau`` (B, T, 6), one torque per control
    period held for ``substeps`` steps, from ``q0`` (6,) at rest; returns the focus positions (B,
    T substeps, 3) before each step."""
    return jax.vmap(lambda tt: _focus_path(model, q0, tt[0], jnp.repeat(tt, substeps, axis=0), None, unroll))(tau)


def arm_replay_case(batch: int, seconds: float, dtype=jnp.float32, seed: int = 0, fast: bool = False,
                    unroll: int = 1, substeps: int = 1) -> Case:
    """``arm_replay`` (module docstring): the closed loop of ``arm_case`` run once, then its joint
    torques replayed through ``mjx.step`` alone on the same model -- the same physics work, state
    and inputs changing every step, no controller.  Its ``tracking_rmse_mm`` is the RMS distance
    of the replayed focus path from the closed loop's (zero up to rounding while no end stop
    engages: the end-stop torque is the closed loop's only other input)."""
    loop = arm_case(batch, seconds, dtype, seed=seed, fast=fast, unroll=unroll, substeps=substeps)
    x_loop, _, tau = jax.block_until_ready(loop.fn(*loop.args))
    model = loop.info["arm"].model
    fn = jax.jit(functools.partial(arm_replay_rollout, substeps=substeps, unroll=unroll))

    def gap_mm(out):
        x = np.asarray(out, float)[:, ::substeps]
        return _rms(np.linalg.norm(x - np.asarray(x_loop, float), axis=-1) / arm.MM)

    return Case("arm_replay", fn, (model, loop.info["q0"], tau), batch, loop.steps_per_trace, dtype,
                error_mm=gap_mm, info={"model": model, "tau": tau, "x_loop": x_loop})


CASES = {"mci": mci_case, "servo": servo_case, "arm": arm_case, "arm_step": arm_step_case,
         "arm_replay": arm_replay_case}


# ---- timing --------------------------------------------------------------------------------------

def time_fn(fn, args, repeat: int, compiled=None, compile_s: float = 0.0):
    """(compile + first call s, best run s, outputs, compiled): AOT-compile ``fn`` for ``args``
    (or take ``compiled``, which took ``compile_s``), call once, then the best of ``repeat`` calls,
    each until the outputs are ready."""
    t0 = time.perf_counter()
    if compiled is None:
        compiled = fn.lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    first = compile_s + time.perf_counter() - t0
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out, compiled


def compile_side_by_side(cases: list[Case]) -> list[tuple]:
    """(executable, compile seconds) of each case's program, compiled in a thread pool (XLA
    compiles outside the GIL; lowering stays in this thread), or (None, 0) for a ``Chain``, which
    lowers its second stage only when it compiles.  Each case's seconds are its own compile's wall
    time while the others compiled beside it."""
    def compile_one(lowered):
        t0 = time.perf_counter()
        return lowered.compile(), time.perf_counter() - t0

    lowered = {i: c.fn.lower(*c.args) for i, c in enumerate(cases) if not isinstance(c.fn, Chain)}
    done = [(None, 0.0)] * len(cases)
    if lowered:
        with ThreadPoolExecutor(max_workers=min(len(lowered), os.cpu_count() or 1)) as pool:
            for i, result in zip(lowered, pool.map(compile_one, lowered.values())):
                done[i] = result
    return done


def run_case(case: Case, repeat: int = 3, compiled=None, compile_s: float = 0.0) -> dict:
    """Time ``case`` (``compiled``: its executable, compiled in ``compile_s``); the row of the
    table (also keeps the outputs under the key '_out')."""
    first, best, out, compiled = time_fn(case.fn, case.args, repeat, compiled, compile_s)
    row = {"system": case.system, "batch": case.batch, "sim_steps_per_trace": case.steps_per_trace,
           "dtype": jnp.dtype(case.dtype).name, "compile_plus_first_s": first, "run_s": best,
           "steps_per_s": case.batch * case.steps_per_trace / best, "xla_mem_mb": xla_memory_mb(compiled),
           "tracking_rmse_mm": case.error_mm(out), "predictor_s": float("nan"),
           "predictor_frac": float("nan"), "device": device_name(), "machine": machine_name()}
    if "predictor" in case.stages:
        sfn, sargs = case.stages["predictor"]
        _, s_best, _, _ = time_fn(sfn, sargs, repeat)
        row["predictor_s"] = s_best
        row["predictor_frac"] = s_best / best
    row["_out"] = out
    return row


def _bench(system: str, batch: int, seconds: float, dtype, repeat: int, **kw) -> dict:
    with _x64(dtype):
        row = run_case(CASES[system](batch, seconds, dtype, **kw), repeat)
    row.pop("_out")
    return row


def bench_mci(batch: int, seconds: float = 2.0, dtype=jnp.float32, repeat: int = 3, **kw) -> dict:
    """Instrument-steps/s of the MCI rollout (``mci_case``)."""
    return _bench("mci", batch, seconds, dtype, repeat, **kw)


def bench_servo(batch: int, seconds: float = 2.0, dtype=jnp.float32, repeat: int = 3, **kw) -> dict:
    """Instrument-steps/s of the closed servo loop (``servo_case``), and its predictor share."""
    return _bench("servo", batch, seconds, dtype, repeat, **kw)


def bench_arm(batch: int, seconds: float = 2.0, dtype=jnp.float32, repeat: int = 3, **kw) -> dict:
    """Arm-steps/s of the 6-DOF tracking rollout (``arm_case``)."""
    return _bench("arm", batch, seconds, dtype, repeat, **kw)


def bench_arm_step(batch: int, seconds: float = 2.0, dtype=jnp.float32, repeat: int = 3, **kw) -> dict:
    """Arm-steps/s of ``mjx.step`` alone on the arm's model (``arm_step_case``)."""
    return _bench("arm_step", batch, seconds, dtype, repeat, **kw)


def bench_arm_replay(batch: int, seconds: float = 2.0, dtype=jnp.float32, repeat: int = 3, **kw) -> dict:
    """Arm-steps/s of ``mjx.step`` alone under the closed loop's recorded torques (``arm_replay_case``)."""
    return _bench("arm_replay", batch, seconds, dtype, repeat, **kw)


BENCHES = {"mci": bench_mci, "servo": bench_servo, "arm": bench_arm, "arm_step": bench_arm_step,
           "arm_replay": bench_arm_replay}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16, 256],
                    help="traces per batch (GPU: e.g. 1 100 1000 10000 32768 100000)")
    ap.add_argument("--seconds", type=float, default=2.0,
                    help="simulated seconds per trace (servo: the 1 kHz span after the predictor's init)")
    ap.add_argument("--predictor", default="ekf", choices=sorted(PREDICTORS), help="servo's predictor")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--unroll", type=int, nargs="+", default=[1],
                    help="MJX steps per scan iteration of the rollout, e.g. 1 4 10")
    ap.add_argument("--fused", action="store_true",
                    help="servo: the EKF's prediction table through the fused GPU kernel (XLA off a GPU)")
    ap.add_argument("--arm-fast", action="store_true",
                    help="arm: models.arm.make_arm(fast=True) (same equations, no LAPACK/cuSolver calls)")
    ap.add_argument("--arm-ik-every", type=int, nargs="+", default=[1], metavar="K",
                    help="arm: models.arm.make_arm(ik_every=K), the IK once per K control periods (a lower-rate "
                         "IK, e.g. 3 = the 12 ms interpolation cycle; 1 = the default controller); one row per K")
    ap.add_argument("--arm-substeps", type=int, nargs="+", default=[1], metavar="S",
                    help="arm and arm_step: models.arm.make_arm(substeps=S), S physics steps (time step 4 ms / S) "
                         "per 250 Hz control period; one row per S (variant suffix _s<S>), each beside its arm_step")
    ap.add_argument("--compile-first", action="store_true",
                    help="compile every case's program side by side in threads before timing any (the timed runs "
                         "stay one after the other; compile_plus_first_s is then each program's compile beside the "
                         "others plus its first call). On a GPU, XLA's autotuning then times kernels on a shared "
                         "card: compare its rates with a serial run before relying on them")
    ap.add_argument("--out", default="results/bench")
    args = ap.parse_args(argv)
    if any(b < 1 for b in args.batch + args.unroll + args.arm_ik_every + args.arm_substeps) or args.seconds <= 0 \
            or args.repeat < 1:
        ap.error("--batch, --unroll, --arm-ik-every, --arm-substeps, --seconds and --repeat must be positive")
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    configure_compile_cache()
    print(header(), flush=True)
    specs = []  # (system, batch, kw, variant, printed name)
    for system in args.systems:
        arm_like = system in ("arm", "arm_step", "arm_replay")
        for unroll, substeps, ik_every in itertools.product(
                args.unroll, args.arm_substeps if arm_like else [1], args.arm_ik_every if system == "arm" else [1]):
            if system == "servo":
                kw, variant = {"predictor": args.predictor, "fused": args.fused}, ("fused" if args.fused else "xla")
            elif arm_like:
                kw, variant = {"fast": args.arm_fast}, ("fast" if args.arm_fast else "default")
            else:
                kw, variant = {}, ""
            if system == "arm" and ik_every > 1:
                kw["ik_every"], variant = ik_every, f"{variant}_ik{ik_every}"
            if arm_like and substeps > 1:
                kw["substeps"], variant = substeps, f"{variant}_s{substeps}"
            kw["unroll"] = unroll
            name = f"{system} {variant}" if ik_every > 1 or substeps > 1 else system
            specs.extend((system, b, kw, variant, name) for b in args.batch)
    rows = [None] * len(specs)

    def record(i, row):
        system, b, kw, variant, name = specs[i]
        row.pop("_out", None)
        rows[i] = dict(row, unroll=kw["unroll"], variant=variant)
        print(f"  {name} batch {b} unroll {kw['unroll']}: {row['steps_per_s']:.3g} steps/s "
              f"(compile+first {row['compile_plus_first_s']:.1f} s)", flush=True)

    if not args.compile_first:
        for i, (system, b, kw, _, _) in enumerate(specs):
            record(i, BENCHES[system](b, args.seconds, dtype, args.repeat, **kw))
    else:
        # two waves: arm_replay replays the closed loop's torques, so its cases are built after
        # the loop's programs are compiled (the persistent cache then holds them)
        waves = [[i for i, sp in enumerate(specs) if sp[0] != "arm_replay"],
                 [i for i, sp in enumerate(specs) if sp[0] == "arm_replay"]]
        with _x64(dtype):
            for wave in filter(None, waves):
                cases = [CASES[specs[i][0]](specs[i][1], args.seconds, dtype, **specs[i][2]) for i in wave]
                for i, case, (ex, secs) in zip(wave, cases, compile_side_by_side(cases)):
                    record(i, run_case(case, args.repeat, ex, secs))
    report(pd.DataFrame(rows).reindex(columns=COLUMNS), args.out, "mjx", args.dtype)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
