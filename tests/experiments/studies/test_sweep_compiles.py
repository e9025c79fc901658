"""A sweep compiles each predictor's program once: the swept noise level, the trial keys and the
predictor parameters are arguments of the compiled programs, not constants, so no condition after
the first compiles anything (counted through ``jax.monitoring``'s backend-compile events)."""
import jax
import pytest
from jax._src import monitoring

from mocomp.experiments import runner


@pytest.fixture
def compile_events():
    """Backend compilations, counted with the persistent cache off (a cache hit compiles nothing)."""
    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    events = []

    def listener(name, duration, **kw):
        if name.endswith("backend_compile_duration"):
            events.append(name)

    monitoring.register_event_duration_secs_listener(listener)
    yield events
    monitoring.unregister_event_duration_listener(listener)
    jax.config.update("jax_enable_compilation_cache", enabled)


def test_each_predictor_compiles_once_and_no_later_condition_compiles(tmp_path, compile_events, small_sweep):
    from mocomp.experiments import evaluation as sweep

    cfg = small_sweep("compiles", 4, 2)
    marks = []

    def log(line):
        if "condition" in line:
            marks.append((line.split("condition ")[1].split()[0], len(compile_events)))

    jax.clear_caches()
    sweep.batch_checked_fn.cache_clear()
    runner.run_study(cfg, tmp_path / "o", log=log)
    per_piece = dict(marks)  # condition -> compiles counted when its last piece finished
    first = [n for c, n in marks if c.startswith("1/")][-1]
    assert first > 0  # the first condition compiled (the counter works)
    assert per_piece["3/3"] == first, marks  # conditions 2 and 3 compiled nothing
    info = sweep.batch_checked_fn.cache_info()
    assert info.currsize == 5  # one jitted function per predictor, shared by the 3 conditions
    assert info.hits == 5 * (3 * 2 - 1)  # 3 conditions x 2 pieces, the first call a miss
