"""Benchmark: trace-steps per second of each predictor, vmapped over a batch, compile separately.

    python -m experiments.bench [--batch 1 100 1000] [--steps 1120] [--dtype float32] [--out results/bench]

Prints a table and writes ``<out>/predictors_<device>.csv``.  One trace-step is one measurement
absorbed by one trace's filter (plus its prediction).  Times are the best of ``--repeat`` runs
after a warm-up; compile time is measured on the first call.
"""
from __future__ import annotations

import os

from experiments.xla_flags import configure_cpu_flags  # noqa: E402

configure_cpu_flags()

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pandas as pd  # noqa: E402

from mocap.sensor import sample_times  # noqa: E402
from mocap.template import default_template  # noqa: E402
from mocap.traces import cardiac_batch, make_condition  # noqa: E402
from models.predictors import PREDICTORS, make_predictor, rmse  # noqa: E402


VARIANTS = {"ekf_dense": ("ekf", {"structured": False})}  # the dense F P F^T reference


def bench_predictor(name: str, batch: int, steps: int, dtype, repeat: int = 3) -> dict:
    rate = 28.0
    seconds = steps / rate
    t = sample_times(seconds, rate, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    y, z = cardiac_batch(jax.random.split(jax.random.PRNGKey(0), batch), t, tpl,
                         make_condition(sigma_mm=1.3, dtype=dtype), seconds, 80.0)
    base, static = VARIANTS.get(name, (name, {}))
    pred = make_predictor(base, rate, **static)
    params = pred.default_params()
    if base == "ekf":
        params = params._replace(sigma_r=jnp.asarray(1.3))
    params = jax.tree.map(lambda v: jnp.asarray(v, dtype), params)
    n_init = pred.min_history()
    fn = jax.jit(jax.vmap(lambda zz, yy: rmse(pred, params, zz, yy, n_init, 1)))
    t0 = time.perf_counter()
    fn(z, y).block_until_ready()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(z, y).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    n_steps = batch * t.shape[0]  # init (FFT/LS + filtering of the history) counted as steps too
    return {"predictor": name, "batch": batch, "steps_per_trace": int(t.shape[0]),
            "dtype": jnp.dtype(dtype).name, "compile_plus_first_s": compile_s, "run_s": best,
            "trace_steps_per_s": n_steps / best}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--steps", type=int, default=1120)
    ap.add_argument("--predictors", nargs="+", default=[*PREDICTORS, *VARIANTS],
                    choices=[*PREDICTORS, *VARIANTS])
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default="results/bench")
    args = ap.parse_args(argv)
    ctx = jax.enable_x64(True) if args.dtype == "float64" else None
    if ctx:
        ctx.__enter__()
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    rows = [bench_predictor(n, b, args.steps, dtype, args.repeat) for n in args.predictors for b in args.batch]
    dev = jax.devices()[0]
    device = f"{dev.platform}:{dev.device_kind}"
    table = pd.DataFrame(rows)
    table["device"] = device
    table["machine"] = f"{platform.machine()} {os.cpu_count()} cores"
    print(f"device {device}; {platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}")
    print(table.drop(columns=["device", "machine"]).to_string(
        index=False, float_format=lambda v: f"{v:.3g}"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"predictors_{dev.platform}_{args.dtype}.csv"
    table.to_csv(path, index=False, float_format="%.6g")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
