"""The Fourier-series EKF three ways, on identical traces: ours, a plain NumPy loop, dynamax.

    python -m mocomp.experiments.bench_compare [--batch 1000] [--numpy-traces 20] [--dtype float64]

(a) ``models.predictors.FourierEKF`` (structured O(n^2) predict, rank-one update), vmapped and
scanned, and on the CPU the same filter through its C++ kernel (``fused = true``,
``models/predictors/ekf/cpu.py``); (b) the plain NumPy loop of the paper's equations that the tests use as reference
(``tests/reference.py::ekf_reference``: dense F P F^T, one trace at a time); (c) dynamax's
``extended_kalman_filter`` (Jacobians by ``jacfwd``, dense products) vmapped, started from the
same FFT + least-squares initial state.  dynamax is a benchmark-only extra
(``pip install -e ".[bench]"``), not a dependency of mocomp; without it that row is skipped.

All three must give the same per-trace RMSE of the 1-step prediction (checked on the NumPy
traces; tolerance 1e-6 mm in float64, 2e-3 mm in float32) before any speed is reported.  Speed is
trace-steps per second (one measurement absorbed by one trace, init included), best of
``--repeat`` after a warm-up; the NumPy loop is timed on ``--numpy-traces`` traces (it is linear
in the batch).  Writes ``<out>/ekf_compare_<platform>_<dtype>.csv``.
"""
from __future__ import annotations

from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from mocomp.experiments.bench_io import report  # noqa: E402
from mocomp.mocap.sensor import sample_times  # noqa: E402
from mocomp.mocap.template import default_template  # noqa: E402
from mocomp.mocap.traces import cardiac_batch, make_condition  # noqa: E402
from mocomp.models.predictors import batch_rmse_checked, make_predictor, rmse  # noqa: E402

RATE, SIGMA = 28.0, 1.3
ROOT = Path(__file__).resolve().parents[1]


def _numpy_reference():
    path = ROOT / "tests" / "reference.py"
    spec = importlib.util.spec_from_file_location("mocomp_reference", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.ekf_reference


def traces(batch: int, steps: int, dtype):
    t = sample_times(steps / RATE, RATE, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    return cardiac_batch(jax.random.split(jax.random.PRNGKey(0), batch), t, tpl,
                         make_condition(sigma_mm=SIGMA, dtype=dtype), steps / RATE, 80.0)


def ours_fn(ekf, params):
    n0 = ekf.min_history()
    return jax.jit(jax.vmap(lambda z, y: rmse(ekf, params, z, y, n0, 1)))


def ours_kernel_fn(ekf, params):
    """The same EKF through the CPU kernel (``fused = true``: models/predictors/ekf/cpu.py); None
    off the CPU or where the kernel is unavailable (no C++ compiler)."""
    from mocomp.models.predictors import ekf_cpu

    if jax.default_backend() != "cpu" or not ekf_cpu.available():
        return None
    n0 = ekf.min_history()                         # as a sweep runs it with fused = true
    return lambda z, y: batch_rmse_checked(ekf, params, z, y, n0, 1, backend="kernel")[0]


def dynamax_fn(ekf, params):
    """dynamax's EKF on the same model; None when dynamax is not installed."""
    try:
        from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter
    except ImportError:
        return None
    n0 = ekf.min_history()

    def one(z, y):
        dtype = z.dtype
        s0 = ekf.init_from_samples(params, z[:n0])
        f_mat = ekf.transition(dtype)
        q = jnp.diag(ekf.process_noise(params, dtype))
        h = lambda x: jnp.atleast_1d(ekf.measurement(x)[0])  # noqa: E731
        p = ParamsNLGSSM(initial_mean=f_mat @ s0.x, initial_covariance=f_mat @ s0.cov @ f_mat.T + q,
                         dynamics_function=lambda x: f_mat @ x, dynamics_covariance=q,
                         emission_function=h,
                         emission_covariance=jnp.reshape(params.sigma_r ** 2, (1, 1)).astype(dtype))
        post = extended_kalman_filter(p, z[n0:, None], output_fields=["predicted_means"])
        # predicted_means[t] is the prior of emission t + 1; the first prior is initial_mean
        priors = jnp.concatenate([p.initial_mean[None], post.predicted_means[:-1]])
        preds = jax.vmap(lambda x: h(x)[0])(priors)
        err = preds - y[n0:]
        return jnp.sqrt(jnp.mean(err * err))

    return jax.jit(jax.vmap(one))


def numpy_rmse(ref, ekf, params, z: np.ndarray, y: np.ndarray) -> np.ndarray:
    n0 = ekf.min_history()
    p = {k: float(v) for k, v in params._asdict().items()}
    out = []
    for zz, yy in zip(z, y):
        preds, _ = ref(zz, n0, 1, ekf.harmonics, n0, RATE, p["sigma_r"], p["sigma1_sq"],
                       p["sigma_omega_sq"], p["q_omega"], q=p["q_c"], p_theta=p["p_theta"])
        out.append(np.sqrt(np.mean((preds - yy[n0:]) ** 2)))
    return np.asarray(out)


def _time(fn, repeat: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return first, best


def compare(batch: int = 1000, numpy_traces: int = 20, steps: int = 1120, dtype=jnp.float64,
            repeat: int = 3) -> pd.DataFrame:
    """One row per implementation: speed, and the largest RMSE difference from ours."""
    ekf = make_predictor("ekf", RATE)
    params = ekf.default_params()._replace(sigma_r=jnp.asarray(SIGMA))
    params = jax.tree.map(lambda v: jnp.asarray(v, dtype), params)
    if not (params.q_c == params.q_r == params.q_theta):
        raise ValueError("the NumPy reference takes one process noise for c, r_i and theta_i")
    y, z = traces(max(batch, numpy_traces), steps, dtype)
    y, z = y[:batch], z[:batch]
    zn, yn = np.asarray(z[:numpy_traces], np.float64), np.asarray(y[:numpy_traces], np.float64)
    tol = 1e-6 if dtype == jnp.float64 else 2e-3

    fns = {"mocomp (JAX, structured)": ours_fn(ekf, params)}
    kern = ours_kernel_fn(ekf, params)
    if kern is not None:
        fns["mocomp (CPU kernel, fused = true)"] = kern
    dx = dynamax_fn(ekf, params)
    if dx is not None:
        fns["dynamax extended_kalman_filter (vmapped)"] = dx
    ref = _numpy_reference()
    r_np = numpy_rmse(ref, ekf, params, zn, yn)
    rows = []
    r_ours_small = None
    for name, fn in fns.items():
        r_small = np.asarray(fn(z[:numpy_traces], y[:numpy_traces]), np.float64)
        r_ours_small = r_small if r_ours_small is None else r_ours_small
        diff = float(np.max(np.abs(r_small - r_np)))
        if diff > tol:
            raise AssertionError(f"{name}: RMSE differs from the NumPy loop by {diff:.3g} mm > {tol:g} mm")
        first, best = _time(lambda: fn(z, y).block_until_ready(), repeat)
        rows.append({"implementation": name, "batch": batch, "compile_plus_first_s": first,
                     "run_s": best, "trace_steps_per_s": batch * steps / best,
                     "max_rmse_diff_vs_numpy_mm": diff, "mean_rmse_mm": float(r_small.mean())})
    first, best = _time(lambda: numpy_rmse(ref, ekf, params, zn, yn), max(1, repeat - 2))
    rows.append({"implementation": "NumPy loop (per trace, dense)", "batch": numpy_traces,
                 "compile_plus_first_s": float("nan"), "run_s": best,
                 "trace_steps_per_s": numpy_traces * steps / best, "max_rmse_diff_vs_numpy_mm": 0.0,
                 "mean_rmse_mm": float(r_np.mean())})
    table = pd.DataFrame(rows)
    ours = table.loc[table["implementation"].str.startswith("mocomp"), "trace_steps_per_s"].max()
    table["ours_speedup"] = ours / table["trace_steps_per_s"]  # our fastest row over each row
    table["steps_per_trace"] = steps
    table["dtype"] = jnp.dtype(dtype).name
    return table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--numpy-traces", type=int, default=20)
    ap.add_argument("--steps", type=int, default=1120)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float64")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default="results/bench")
    args = ap.parse_args(argv)
    with jax.enable_x64(args.dtype == "float64"):
        dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
        table = compare(args.batch, args.numpy_traces, args.steps, dtype, args.repeat)
    report(table, args.out, "ekf_compare", args.dtype)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
