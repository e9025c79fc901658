"""``compile_pool``: programs compiled side by side equal the plain jit call; the XLA options
taken from ``MOCOMP_XLA_AUTOTUNE`` (on a GPU: autotuning off unless set) are applied or refused
by name."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.experiments import compile_pool


@pytest.mark.parametrize("level", ["", "0"])
def test_compiled_all_equals_jit(monkeypatch, level):
    monkeypatch.setenv("MOCOMP_XLA_AUTOTUNE", level)
    compile_pool.clear()
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x)) * 2.0)
    g = jax.jit(lambda x: x @ x.T)
    x = jnp.arange(12.0).reshape(3, 4)
    pf, pg = compile_pool.compiled_all([(f, (x,)), (g, (x,))])
    np.testing.assert_array_equal(np.asarray(pf(x)), np.asarray(f(x)))
    np.testing.assert_array_equal(np.asarray(pg(x)), np.asarray(g(x)))
    assert compile_pool.compiler_options("cpu") is None  # nothing passed off a GPU
    compile_pool.clear()


@pytest.mark.parametrize("level, expected", [("", 0), ("0", 0), ("3", 3), ("xla", None)])
def test_gpu_autotune_is_off_unless_set(monkeypatch, level, expected):
    monkeypatch.setenv("MOCOMP_XLA_AUTOTUNE", level)
    want = None if expected is None else {"xla_gpu_autotune_level": expected}
    assert compile_pool.compiler_options("gpu") == want


def test_bad_autotune_level_is_refused(monkeypatch):
    monkeypatch.setenv("MOCOMP_XLA_AUTOTUNE", "fast")
    for backend in ("cpu", "gpu"):
        with pytest.raises(ValueError, match=r"MOCOMP_XLA_AUTOTUNE = 'fast': allowed 0-4"):
            compile_pool.compiler_options(backend)


def test_programs_are_traced_in_the_calling_thread(monkeypatch):
    """Only XLA's compilation runs in the pool: tracing runs the programs' Python, whose lazy
    imports (numpy 2's ``numpy.fft``) are not safe to run in two threads at once."""
    import threading

    seen = []

    def traced(x):
        seen.append(threading.current_thread())
        return jnp.fft.rfft(x).real

    compile_pool.clear()
    x = jnp.arange(8.0)
    fns = [jax.jit(traced), jax.jit(lambda v: traced(v) * 2.0), jax.jit(lambda v: traced(v) + 1.0)]
    compile_pool.compiled_all([(f, (x,)) for f in fns])
    assert len(seen) == 3 and all(t is threading.current_thread() for t in seen)
    compile_pool.clear()


@pytest.fixture
def exec_cache(tmp_path, monkeypatch):
    """The cross-process executable cache on (it is on by default on GPUs only), in ``tmp_path``."""
    monkeypatch.setattr(compile_pool, "EXEC_CACHE", True)
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    compile_pool.clear()
    yield tmp_path / "mocomp-exec"
    compile_pool.clear()
    jax.config.update("jax_compilation_cache_dir", old)


def test_a_named_program_is_loaded_without_tracing_or_compiling(exec_cache, monkeypatch):
    """Second 'process' (in-memory cache cleared): the executable comes from disk -- nothing is
    lowered or compiled -- and gives the fresh program's numbers bit for bit.  An unnamed program
    is not kept."""
    from mocomp.experiments.evaluation import batch_checked_fn
    from mocomp.models.predictors import make_predictor

    pred = make_predictor("ar", 28.0, order=10)
    fn = batch_checked_fn(pred, 300, 1)
    assert "ARPredictor(order=10" in fn.stable_id
    params = pred.default_params()
    z = jnp.sin(jnp.arange(2 * 400, dtype=jnp.float32).reshape(2, 400) * 0.2)
    unnamed = jax.jit(lambda x: x * 3.0)
    fresh, _ = compile_pool.compiled_all([(fn, (params, z, z)), (unnamed, (z,))])
    assert len(list(exec_cache.glob("*.pkl"))) == 1
    want = fresh(params, z, z)
    compile_pool.clear()

    def refuse(*a, **k):
        raise AssertionError("compiled again")

    monkeypatch.setattr(compile_pool, "_compile", refuse)
    (loaded,) = compile_pool.compiled_all([(fn, (params, z, z))])
    for a, b in zip(loaded(params, z, z), want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_key_changes_with_the_source_the_shapes_and_the_environment(exec_cache, monkeypatch):
    fn = compile_pool.name_program(jax.jit(lambda x: x + 1.0), "plus_one")
    x = jnp.zeros(3)
    base = compile_pool._exec_path(fn, (x,))
    assert base is not None and compile_pool._exec_path(fn, (x,)) == base
    assert compile_pool._exec_path(fn, (jnp.zeros(4),)) != base
    assert compile_pool._exec_path(fn, (jnp.zeros(3, jnp.int32),)) != base
    monkeypatch.setenv("MOCOMP_EXAMPLE", "1")
    assert compile_pool._exec_path(fn, (x,)) != base
    monkeypatch.delenv("MOCOMP_EXAMPLE")
    monkeypatch.setattr(compile_pool, "_source_digest", lambda: "edited")
    assert compile_pool._exec_path(fn, (x,)) != base
    monkeypatch.setattr(compile_pool, "EXEC_CACHE", False)
    assert compile_pool._exec_path(fn, (x,)) is None


def test_a_broken_file_is_ignored_and_an_address_is_never_a_name(exec_cache):
    fn = compile_pool.name_program(jax.jit(lambda x: x * 2.0), "times_two")
    x = jnp.arange(3.0)
    path = compile_pool._exec_path(fn, (x,))
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a pickle")
    (p,) = compile_pool.compiled_all([(fn, (x,))])
    np.testing.assert_array_equal(np.asarray(p(x)), [0.0, 2.0, 4.0])
    unnamed = compile_pool.name_program(jax.jit(lambda x: x), object())
    assert not hasattr(unnamed, "stable_id")
