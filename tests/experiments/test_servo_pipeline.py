"""The servo chain (experiments.servo_pipeline): the freshest-prediction W-S command against the
interpolation of exact predictions, causality of the command for every predictor (and the batched
stage equal to the per-trace one), the fused EKF option reaching the kernel."""
import math

import jax
import jax.numpy as jnp
import numpy as np

from mocomp.experiments.servo_pipeline import (_timing, batch_predictor_command, command, predictor_command,
                                               predictor_params, scored_arrivals)
from mocomp.experiments.studies.servo import parse_servo_config
from mocomp.models import interp
from mocomp.models.predictors import make_predictor

TINY_EVAL = {"init_s": 12.0, "lead_s": 0.5, "eval_s": 2.0, "trials": 2}


def test_command_is_ws_interpolation_when_predictions_are_exact():
    """If every prediction of sample i equals s[i], the command is W-S of s at t + lag."""
    fs, d_img, lag, n0, w = 28.0, 0.068, 0.014, 40, 4
    k_max = math.ceil((d_img + lag) * fs) + w
    n = 120
    s = np.sin(2 * np.pi * 1.0 * np.arange(n) / fs) + 0.3 * np.sin(2 * np.pi * 4.0 * np.arange(n) / fs)
    # table[u, k-1] = s[j + k], j = n0 - 1 + u
    j = n0 - 1 + np.arange(n - n0 - k_max)
    table = s[j[:, None] + np.arange(1, k_max + 1)[None, :]]
    t = np.arange(1.6, 3.5, 1e-3)
    got = command(jnp.asarray(table), jnp.asarray(t), fs, d_img, lag, n0, w, "lanczos")
    want = interp.interpolate(jnp.asarray(s), fs, jnp.asarray(t + lag), half_width=w, window="lanczos")
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)


def test_predictions_are_scored_where_the_arriving_measurement_is_used():
    """``scored_arrivals``: at each scored tick the command (float32 times, as the study runs it)
    is built from the measurement that has just arrived, never the one before it and never a
    measurement before its arrival (a plain float64 count of ticks and arrivals as reference);
    the tick is the first at or after the arrival.  A table entry encodes the measurement j it
    was made after and its horizon k (100 j + k), read back through a zero-order hold."""
    cfg = parse_servo_config({"name": "t"})
    tm = _timing(cfg)
    fs, d, lag, n0, w, dt = tm["fs"], tm["d_img"], tm["lag"], tm["n0"], cfg.interp.half_width, 1e-3
    n_samp = int((tm["t_end"] + 1.0) * fs)
    k_max = tm["k_max"]
    table = (100.0 * (n0 - 1 + np.arange(n_samp - n0 + 1))[:, None] + np.arange(1, k_max + 1)[None, :])
    n_sim = int(round((tm["t_end"] - tm["t_sim0"]) / dt))
    t64 = tm["t_sim0"] + dt * np.arange(n_sim)
    out = np.asarray(command(jnp.asarray(table, jnp.float32), jnp.asarray(t64, jnp.float32), fs, d, lag, n0, w,
                             "hold"), np.float64)
    j_used = np.floor(out / 100.0 + 1e-9).astype(int)
    arrived = np.floor((t64 - d) * fs + 1e-9).astype(int)  # newest measurement at each tick (float64)
    i = np.floor((t64 + lag) * fs + 1e-9).astype(int)     # the sample the hold reads
    fresh = i > arrived
    assert np.array_equal(j_used[fresh], arrived[fresh])  # the freshest, and nothing not yet arrived
    sel, arr, idx = scored_arrivals(tm, n_samp, dt)
    js = np.nonzero(sel)[0]
    assert len(js) > 500 and np.all(t64[idx] >= arr[sel] - 1e-9) and np.all(t64[idx] - arr[sel] < dt - 1e-9)
    assert np.array_equal(j_used[idx], js)


def test_command_uses_only_available_measurements():
    """Perturbing predictions made after tick t's newest measurement must not change cmd(t)."""
    fs, d_img, lag, n0, w = 28.0, 0.068, 0.014, 40, 4
    k_max = math.ceil((d_img + lag) * fs) + w
    rng = np.random.default_rng(0)
    table = rng.normal(size=(60, k_max))
    t = jnp.asarray([2.0])
    j = int(math.floor((2.0 - d_img) * fs))
    base = command(jnp.asarray(table), t, fs, d_img, lag, n0, w, "rect")
    later = table.copy()
    later[j - (n0 - 1) + 1:] += 100.0  # predictions from measurements not yet available
    np.testing.assert_allclose(command(jnp.asarray(later), t, fs, d_img, lag, n0, w, "rect"), base)
    now = table.copy()
    now[j - (n0 - 1)] += 1.0  # the newest available update does matter
    assert abs(float(command(jnp.asarray(now), t, fs, d_img, lag, n0, w, "rect")[0] - base[0])) > 1e-3


def test_every_predictor_command_is_causal():
    """For each of the five predictors, the 1 kHz command at tick t is unchanged when measurements
    newer than t's freshest (j = floor((t - d_img) fs)) are perturbed, and it does change once they
    have arrived."""
    cfg = parse_servo_config({"eval": TINY_EVAL})
    tm = _timing(cfg)
    fs, d_img, n0 = tm["fs"], tm["d_img"], tm["n0"]
    t = jnp.asarray(tm["t_sim0"] + 1e-3 * np.arange(1500))
    n = int(math.ceil((float(t[-1]) + 1.0) * fs))
    tz = np.arange(n) / fs
    z = 8.0 * np.sin(2 * np.pi * tz) + 3.0 * np.sin(4 * np.pi * tz + 1.0) + np.random.default_rng(0).normal(0, 1.3, n)
    j0 = n0 + 12  # first perturbed measurement (after initialisation, inside the tick range)
    zp = z.copy()
    zp[j0:] += 5.0
    newest = np.floor((np.asarray(t) - d_img) * fs + 1e-6).astype(int)
    assert (newest < j0).any() and (newest >= j0).any()
    for pc in cfg.predictors:
        pred = make_predictor(pc.name, fs, **dict(pc.static))
        params = predictor_params(pred, pc, 1.3, jnp.float32)
        run = jax.jit(jax.vmap(lambda zz: predictor_command(pred, params, zz, t, tm, 4, "lanczos")))
        c0, c1 = np.asarray(run(jnp.asarray(np.stack([z, zp]), jnp.float32)))
        assert np.all(np.isfinite(c0)), pc.name
        np.testing.assert_array_equal(c1[newest < j0], c0[newest < j0], err_msg=pc.name)
        assert np.max(np.abs(c1 - c0)[newest >= j0]) > 0.1, pc.name
        # the batched stage the study runs (batch_prediction_table, then command) is the same numbers
        cb = jax.jit(lambda zz: batch_predictor_command(pred, params, zz, t, tm, 4, "lanczos"))(
            jnp.asarray(np.stack([z, zp]), jnp.float32))
        np.testing.assert_array_equal(np.asarray(cb), np.stack([c0, c1]), err_msg=pc.name)


def test_fused_ekf_option_reaches_the_batch_stage():
    """``fused = true`` under [predictors.ekf] selects the kernel backend of the batched stage
    (``backend_for``); its 1 kHz command equals the XLA one (float32, 1e-3 mm: the kernels' own
    numbers are tests/models/test_ekf_cpu.py and tests/models/test_ekf_kernel.py; without a compiled kernel
    it falls back to the XLA table)."""
    from mocomp.models.predictors import backend_for

    cfg = parse_servo_config({"eval": TINY_EVAL, "predictors": {"ekf": {"fused": True}}})
    (pc,) = cfg.predictors
    assert backend_for(pc.name, pc.static) == "kernel"
    assert backend_for("ekf", ()) == "xla"
    tm = _timing(cfg)
    pred = make_predictor(pc.name, tm["fs"], **dict(pc.static))
    params = predictor_params(pred, pc, 1.3, jnp.float32)
    n = int(math.ceil((tm["t_end"] + 1.0) * tm["fs"]))
    tz = np.arange(n) / tm["fs"]
    z = jnp.asarray(np.stack([8.0 * np.sin(2 * np.pi * tz + ph) for ph in (0.0, 1.0)]), jnp.float32)
    t = jnp.asarray(tm["t_sim0"] + 1e-3 * np.arange(500))
    fused = batch_predictor_command(pred, params, z, t, tm, 4, "lanczos", "kernel")
    plain = batch_predictor_command(pred, params, z, t, tm, 4, "lanczos", "xla")
    np.testing.assert_allclose(np.asarray(fused), np.asarray(plain), atol=1e-3)
