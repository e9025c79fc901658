"""experiments.xla_flags: XLA's CPU pool gets enough threads that jaxlib's batched LAPACK kernels
cannot wedge it (see the module docstring), and a user's own setting always wins."""
import os

from mocomp.experiments import xla_flags


def test_small_machines_get_an_eight_thread_pool_unless_the_user_set_one(monkeypatch):
    for var in ("PJRT_NPROC", "NPROC", "XLA_FLAGS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(xla_flags, "_cpus", lambda: 2)
    xla_flags.configure_cpu_flags()
    assert os.environ["PJRT_NPROC"] == str(xla_flags.MIN_CPU_THREADS)
    monkeypatch.setenv("PJRT_NPROC", "3")
    xla_flags.configure_cpu_flags()
    assert os.environ["PJRT_NPROC"] == "3"
    monkeypatch.delenv("PJRT_NPROC")
    monkeypatch.setenv("NPROC", "2")
    xla_flags.configure_cpu_flags()
    assert "PJRT_NPROC" not in os.environ
    monkeypatch.delenv("NPROC")
    monkeypatch.setattr(xla_flags, "_cpus", lambda: 64)
    xla_flags.configure_cpu_flags()
    assert "PJRT_NPROC" not in os.environ


def test_the_running_test_process_has_the_pool():
    """conftest configured this process before JAX started: XLA's pool has the threads."""
    import jax.numpy as jnp

    jnp.ones(2).block_until_ready()
    names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
    want = int(os.environ.get("PJRT_NPROC") or os.environ.get("NPROC") or 0)
    if want and "tf_XLAEigen" in names:  # the pool's thread name in jaxlib 0.10
        assert names.count("tf_XLAEigen") == want


def test_cache_keeps_every_program_on_a_gpu_only(monkeypatch):
    """``cache_every_program``: threshold 0 on a GPU backend, ``MIN_COMPILE_S`` elsewhere."""
    import jax

    from mocomp.experiments import xla_flags

    before = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", xla_flags.MIN_COMPILE_S)
        xla_flags.cache_every_program()  # the CPU here
        assert jax.config.jax_persistent_cache_min_compile_time_secs == xla_flags.MIN_COMPILE_S
        monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
        xla_flags.cache_every_program()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)


def test_gpu_memory_is_not_reserved_up_front_unless_the_user_chose(monkeypatch):
    """``configure_gpu_memory``: preallocation off by default; any allocator variable of the
    user's (preallocate, memory fraction, allocator) is left as it is and nothing is added."""
    for var in xla_flags.GPU_ALLOCATOR_VARS:
        monkeypatch.delenv(var, raising=False)
    xla_flags.configure_gpu_memory()
    assert os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    for var, value in (("XLA_PYTHON_CLIENT_PREALLOCATE", "true"), ("XLA_PYTHON_CLIENT_MEM_FRACTION", ".5"),
                       ("XLA_PYTHON_CLIENT_ALLOCATOR", "platform")):
        for v in xla_flags.GPU_ALLOCATOR_VARS:
            monkeypatch.delenv(v, raising=False)
        monkeypatch.setenv(var, value)
        xla_flags.configure()
        assert os.environ[var] == value
        assert [v for v in xla_flags.GPU_ALLOCATOR_VARS if v in os.environ] == [var]


def test_the_cli_keeps_every_program_and_the_library_the_long_ones(monkeypatch, tmp_path):
    """``mocomp`` configures the persistent cache with ``CLI_MIN_COMPILE_S`` (every program);
    ``configure_compile_cache()`` alone keeps ``MIN_COMPILE_S``.  The setting is restored."""
    import jax

    from mocomp.experiments import cli

    old = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        xla_flags.configure_compile_cache()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == xla_flags.MIN_COMPILE_S
        assert cli.main(["run", str(tmp_path / "missing.toml")]) == 2  # refused after configuring
        assert jax.config.jax_persistent_cache_min_compile_time_secs == xla_flags.CLI_MIN_COMPILE_S == 0.0
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old)
