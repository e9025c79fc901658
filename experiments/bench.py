"""Benchmark: trace-steps per second of each predictor over a batch of traces, compile separately.

    python -m mocomp.experiments.bench [--batch 1 100 1000] [--steps 1120] [--dtype float32] [--chunk 100000]

Prints a table and writes ``<out>/predictors_<platform>_<dtype>.csv``.  One trace-step is one
measurement absorbed by one trace's filter (plus its prediction and error).  Each predictor runs
as a sweep runs it (``models.predictors.batch_rmse_checked``: a vmapped XLA scan; ``ekf_fused`` is
the same EKF through its fused kernel (Pallas/Triton on a GPU, C++ on the CPU), ``ekf_dense`` with the dense F P F^T, ``ekf_relock`` with re-locking as in configs/fig11_rr.toml).  Times are the best of ``--repeat`` runs after the compile (lowering + compile + first
call, reported apart); batches above ``--chunk`` run chunk by chunk (e.g. 10^6 as 10 x 10^5),
timed over one pass.  Memory: ``xla_mem_mb`` is XLA's account of the executable (arguments +
outputs + temporaries), ``device_peak_mb`` the GPU allocator's peak so far in the process.
"""
from __future__ import annotations


from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from mocomp.experiments.bench_io import report, xla_memory_mb  # noqa: E402
from mocomp.experiments.xla_flags import configure_compile_cache  # noqa: E402
import pandas as pd  # noqa: E402

from mocomp.mocap.sensor import sample_times  # noqa: E402
from mocomp.mocap.template import default_template  # noqa: E402
from mocomp.mocap.traces import cardiac_batch, make_condition  # noqa: E402
from mocomp.models.predictors import PREDICTORS, backend_for, batch_rmse_checked, make_predictor  # noqa: E402
from mocomp.experiments.fig11_ablation import RELOCK  # noqa: E402  (read from configs/fig11_rr.toml)


# extra rows: the EKF through its fused kernel (GPU: Triton, CPU: C++), the dense F P F^T form, and
# the EKF with re-locking as configs/fig11_rr.toml runs it (its [predictors.ekf] relock_* keys)
VARIANTS = {"ekf_fused": ("ekf", {"fused": True}), "ekf_dense": ("ekf", {"structured": False}),
            "ekf_relock": ("ekf", dict(RELOCK))}


def device_peak_mb() -> float:
    """The device allocator's peak so far in this process (GPU), NaN where not reported."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use", float("nan")) / 1e6


RATE, SIGMA_MM, BPM = 28.0, 1.3, 80.0  # the traces every row is timed on


def trace_maker(steps: int, dtype):
    """(t, jitted keys -> (y, z)): the benchmark's cardiac traces, ``steps`` samples at ``RATE``
    (default template, ``BPM``, measurement noise ``SIGMA_MM``), one per key."""
    seconds = steps / RATE
    t = sample_times(seconds, RATE, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    return t, jax.jit(lambda k: cardiac_batch(k, t, tpl, make_condition(sigma_mm=SIGMA_MM, dtype=dtype),
                                              seconds, BPM))


def bench_params(base: str, pred, dtype):
    """``pred``'s default parameters in ``dtype``; the EKF's sigma_R set to the traces' noise."""
    params = pred.default_params()
    if base == "ekf":
        params = params._replace(sigma_r=jnp.asarray(SIGMA_MM))
    return jax.tree.map(lambda v: jnp.asarray(v, dtype), params)


def bench_predictor(name: str, batch: int, steps: int, dtype, repeat: int = 3,
                    chunk: int = 100_000) -> dict:
    """Trace-steps/s of predictor ``name`` over ``batch`` traces, as a sweep runs it
    (``batch_rmse_checked``: per-trace RMSE and divergence check).  Batches above ``chunk`` run
    chunk by chunk (fresh traces per chunk, memory bounded by one chunk); only the predictor is
    timed, each chunk's traces are made and waited for first."""
    t, gen = trace_maker(steps, dtype)
    base, static = VARIANTS.get(name, (name, {}))
    pred, backend = make_predictor(base, RATE, **static), backend_for(base, static)
    params = bench_params(base, pred, dtype)
    n_init = pred.min_history()
    size = min(batch, chunk)
    n_chunks = -(-batch // size)
    keys = jax.random.split(jax.random.PRNGKey(0), n_chunks * size).reshape(n_chunks, size, -1)
    fn = jax.jit(lambda zz, yy: batch_rmse_checked(pred, params, zz, yy, n_init, 1, backend=backend))
    y, z = jax.block_until_ready(gen(keys[0]))
    t0 = time.perf_counter()
    compiled = fn.lower(z, y).compile()
    jax.block_until_ready(compiled(z, y))
    compile_s = time.perf_counter() - t0
    if n_chunks == 1:
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(z, y))
            best = min(best, time.perf_counter() - t0)
    else:  # one pass over all chunks, each on its own traces
        best = 0.0
        for c in range(n_chunks):
            y, z = jax.block_until_ready(gen(keys[c]))
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(z, y))
            best += time.perf_counter() - t0
    n_steps = n_chunks * size * t.shape[0]  # init (FFT/LS + filtering of the history) counted too
    return {"predictor": name, "batch": n_chunks * size, "chunk": size,
            "steps_per_trace": int(t.shape[0]), "dtype": jnp.dtype(dtype).name,
            "compile_plus_first_s": compile_s, "run_s": best, "trace_steps_per_s": n_steps / best,
            "xla_mem_mb": xla_memory_mb(compiled), "device_peak_mb": device_peak_mb()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--steps", type=int, default=1120)
    ap.add_argument("--predictors", nargs="+", default=[*PREDICTORS, *VARIANTS],
                    choices=[*PREDICTORS, *VARIANTS])
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=100_000, help="largest batch run at once (default 1e5)")
    ap.add_argument("--out", default="results/bench")
    args = ap.parse_args(argv)
    configure_compile_cache()
    ctx = jax.enable_x64(True) if args.dtype == "float64" else None
    if ctx:
        ctx.__enter__()
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    rows = [bench_predictor(n, b, args.steps, dtype, args.repeat, args.chunk)
            for n in args.predictors for b in args.batch]
    report(pd.DataFrame(rows), args.out, "predictors", args.dtype)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
