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
