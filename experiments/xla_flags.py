"""XLA flags set before JAX starts (import this, and call ``configure``, before importing jax).

``--xla_cpu_use_fusion_emitters=false`` was measured here to speed up scanned filters and MJX
rollouts on the CPU by one to two orders of magnitude with jaxlib 0.10 (a 6-DOF MJX arm: 2.8e3 ->
2.9e5 steps/s at batch 256, compile 98 s -> 5 s).  jaxlib 0.11 no longer knows the flag and
aborts at start-up if it is given, so it is only set for jaxlib <= 0.10, and never over a value
the user set.

XLA's CPU thread pool gets at least ``MIN_CPU_THREADS`` threads (``PJRT_NPROC``; never over a value
the user set, ``PJRT_NPROC`` or ``NPROC``).  jaxlib 0.10's CPU LAPACK kernels (the batched
``solve`` / ``inv`` / ``cholesky`` of a vmapped AR predictor, for one) split their batch over that
pool and block a pool thread until the parts are done; when as many of them run at once as the
pool has threads -- two on a 2-core machine -- every thread waits for work no thread is left to
run, and the process stalls for good with all threads idle (gdb: both ``tf_XLAEigen`` threads in
``jax::ParallelBatchMap`` -> ``BlockingCounter::Wait``).  Measured on the 2-core machine, the
sweep's checked RMSE of the fading AR (300 traces in chunks of 100, a second JAX job beside it)
stalled in 5 of 6 45-s runs with the default pool and in none of 10 with 8 threads, at the same
speed; the results do not depend on the pool size.  ``--xla_cpu_multi_thread_eigen=false`` does
not help (4 of 4 stalled).

On a GPU, JAX's default reserves 75 % of the card's memory when the backend starts
(``XLA_PYTHON_CLIENT_PREALLOCATE``), and that reservation is a large part of a short run's
start-up.  Measured on one H200 (141 GB; ``mocomp bench startup``, results/bench/h200/lease5):
the first device operation of a process took 1.91-2.03 s with it and 0.17 s with
``XLA_PYTHON_CLIENT_PREALLOCATE=false`` (0.31-0.32 s with ``XLA_PYTHON_CLIENT_MEM_FRACTION=.05``);
a warm packed ``mocomp run`` of Fig. 9A at 10^4 trials took 7.10 s with it and 6.61 s without (the
first large call then pays about 0.9 s growing the pool, so the net gain is 0.5 s), and the EKF
and arm benchmarks ran at the same rates (3.64e8 and 5.65e9 trace-steps/s, 5.2e7 arm-steps/s).
So ``configure`` turns preallocation off unless the user chose how JAX allocates (any of
``XLA_PYTHON_CLIENT_PREALLOCATE``, ``_MEM_FRACTION``, ``_ALLOCATOR`` set); memory is then taken
as the programs need it, from the same BFC allocator.  Off a GPU the variable is not read.
"""
from __future__ import annotations

import os
from importlib.metadata import PackageNotFoundError, version

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
MIN_CPU_THREADS = 8


def cpu_flags() -> str:
    """The flags suited to the installed jaxlib ('' when none apply)."""
    try:
        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return ""
    return CPU_FLAG if (major, minor) <= (0, 10) else ""


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def configure_cpu_flags() -> None:
    if "XLA_FLAGS" not in os.environ and cpu_flags():
        os.environ["XLA_FLAGS"] = cpu_flags()
    if not ({"PJRT_NPROC", "NPROC"} & set(os.environ)) and _cpus() < MIN_CPU_THREADS:
        os.environ["PJRT_NPROC"] = str(MIN_CPU_THREADS)


GPU_ALLOCATOR_VARS = ("XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION",
                      "XLA_PYTHON_CLIENT_ALLOCATOR")


def configure_gpu_memory() -> None:
    """No up-front reservation of GPU memory unless the user set how JAX allocates (see above)."""
    if not any(v in os.environ for v in GPU_ALLOCATOR_VARS):
        os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"


def configure() -> None:
    """Everything set before JAX starts its backends: ``configure_cpu_flags`` and
    ``configure_gpu_memory``.  A value the user set is never changed."""
    configure_cpu_flags()
    configure_gpu_memory()


def configure_compile_cache(path: str | None = None, min_compile_s: float | None = None) -> None:
    """Keep compiled executables on disk (JAX's persistent compilation cache), so a second run of
    a study skips long compiles (the fused EKF kernel's Triton compile takes ~2 min on an H100).
    Default folder ``~/.cache/mocomp/jax``; ``JAX_COMPILATION_CACHE_DIR`` wins if set.

    Programs are kept from ``min_compile_s`` seconds of compile (default ``MIN_COMPILE_S``; the
    CLI passes ``CLI_MIN_COMPILE_S``); ``cache_every_program`` lowers that to 0 once the backend is
    known to be a GPU (``runner.run_study``)."""
    import jax

    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      MIN_COMPILE_S if min_compile_s is None else min_compile_s)
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    folder = path or os.path.join(os.path.expanduser("~"), ".cache", "mocomp", "jax")
    try:
        os.makedirs(folder, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", folder)
    except OSError:  # read-only home: run without the cache
        pass


#: Shortest compile (s) whose program the persistent cache keeps on a CPU, where the tiny programs
#: compile in milliseconds (with every program kept, one run of the test suite wrote 7,400 cache
#: entries, 216 MB, and was not faster).
MIN_COMPILE_S = 2.0

#: The CLI keeps every program, on a CPU too: a study run from the command line compiles a dozen
#: or two programs of 0.1-1 s, which a second run of it would compile again.  Measured on the
#: 2-core CPU, ``mocomp run configs/fig9a_noise.toml`` (the README's first command) run again took
#: 5.15-5.32 s instead of 6.27-6.77 s (its first condition 1.07-1.10 s instead of 2.44-2.72 s; BENCHMARKS.md), for 18 cache
#: entries, 1.9 MB.  The tests and library calls keep ``MIN_COMPILE_S``.
CLI_MIN_COMPILE_S = 0.0


def cache_every_program() -> None:
    """On a GPU, keep every program in the persistent cache, however short its compile: a Fig. 9A
    run compiles a dozen programs of 0.1-2 s besides the predictors, which a warm run otherwise
    compiles again (one H200: warm run 15.7 s before, 8.0 s with this and the registry change,
    BENCHMARKS.md).  Call after the backend is initialised (it asks for it)."""
    import jax

    if jax.default_backend() == "gpu":
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
