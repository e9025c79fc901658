"""Compile several jitted programs side by side, once each.

A Fig. 9 sweep runs five predictor programs on the same batch, made by a trace generator;
compiled one after the other, their compile times add up and dominate a cold run on a GPU.  The
sweep hands the generator and the predictors (lowered for the generator's output shapes) to one
``compiled_all`` call, so the generator's compile is not a step before theirs.  ``compiled_all`` lowers every program for
its arguments' shapes and compiles those not yet compiled in a thread pool (XLA compiles outside
the GIL), then returns the executables.  The executables are cached by (program, argument shapes
and dtypes), so later conditions and pieces of the same shape compile nothing.  The numbers are
those of the plain ``jit`` call: the same program goes through the same XLA pipeline.

``MOCOMP_PARALLEL_COMPILE=0`` compiles one after the other (for measurements).

A warm run still traces and lowers every program before JAX's persistent cache finds its
executable (the cache is keyed by the lowered program).  Keeping serialized executables under
mocomp's own keys, to skip that, was tried and removed: on one H200 it saved 0.57 s of a warm
Fig. 9A's 2.6 s piece, 0.07 s of the 6.6 s process (results/bench/h200/lease5), and on a CPU a
loaded executable crashed the process (segmentation fault) because jaxlib registers its LAPACK
custom calls only when a program using them is lowered.

XLA's GPU autotuning is off by default (``xla_gpu_autotune_level = 0`` on a GPU backend): it
tries kernel configurations of the small matrix products at compile time and costs most of a cold
run without making these programs faster.  On one H200 (``mocomp bench suite``,
results/bench/h200/lease3): the whole cold ``mocomp run`` of Fig. 9A at 10^4 trials took 9.9 s
with it off against 24.6 s with XLA's default (first condition 3.8 s against 16.3 s), with the
same results table and the same 0.11 s per later condition; the EKF program alone compiled in
3.1 s against 6.3 s at the same speed (3.61e8 vs 3.63e8 trace-steps/s, per-trace RMSEs within
6e-6 mm; results/bench/h200/lease2).  ``MOCOMP_XLA_AUTOTUNE=<level>`` sets another level (1-4;
``xla`` = XLA's own default).  Off a GPU nothing is passed.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax

_CACHE: dict = {}
_LOCK = threading.Lock()


def _key(fn, args) -> tuple:
    leaves, tree = jax.tree.flatten(args)
    return (fn, tree, tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves))


DEFAULT_GPU_AUTOTUNE = "0"


def compiler_options(backend: str | None = None) -> dict | None:
    """XLA options every program here is compiled with, or None: on a GPU backend (``backend``,
    default JAX's) ``xla_gpu_autotune_level`` from ``MOCOMP_XLA_AUTOTUNE`` (unset: 0, off; "xla":
    XLA's default, nothing passed); elsewhere None.  A bad value is refused on every backend."""
    level = os.environ.get("MOCOMP_XLA_AUTOTUNE", "").strip() or DEFAULT_GPU_AUTOTUNE
    if level not in {"0", "1", "2", "3", "4", "xla"}:
        raise ValueError(f"MOCOMP_XLA_AUTOTUNE = {level!r}: allowed 0-4 (XLA's autotune levels), "
                         f"'xla' (XLA's default) or unset (0)")
    if (backend or jax.default_backend()) != "gpu" or level == "xla":
        return None
    return {"xla_gpu_autotune_level": int(level)}


def _compile(lowered, opts):
    return lowered.compile(opts) if opts else lowered.compile()


def compiled_all(jobs: list[tuple]) -> list:
    """Executables of ``[(jitted_fn, args), ...]`` in order, compiling the missing ones in parallel.

    Tracing and lowering run here, in the calling thread, one program after the other (they hold
    the GIL anyway); only XLA's compilation runs in the pool.  Tracing in worker threads ran the
    programs' Python side by side, and lazy imports inside it could race: numpy 2 loads
    ``numpy.fft`` on first use, and two threads doing so at once recursed until Python gave up
    (seen once in a CI run of the sharded sweep)."""
    keys = [_key(fn, args) for fn, args in jobs]
    with _LOCK:
        missing = {k: job for k, job in zip(keys, jobs) if k not in _CACHE}
    if missing:
        lowered = {k: fn.lower(*args) for k, (fn, args) in missing.items()}
        opts = compiler_options()
        parallel = os.environ.get("MOCOMP_PARALLEL_COMPILE", "1") != "0" and len(missing) > 1
        if parallel:
            with ThreadPoolExecutor(max_workers=min(len(missing), os.cpu_count() or 1)) as pool:
                done = dict(zip(lowered, pool.map(lambda lo: _compile(lo, opts), lowered.values())))
        else:
            done = {k: _compile(lo, opts) for k, lo in lowered.items()}
        with _LOCK:
            _CACHE.update(done)
    with _LOCK:
        return [_CACHE[k] for k in keys]


def clear() -> None:
    with _LOCK:
        _CACHE.clear()
