"""Where the test suite's time goes: a pytest plugin (loaded by tests/conftest.py, off unless
asked) that sums JAX's own compile events per test.

    python -m pytest tests --jax-timing results/bench/suite_jax_timing.csv

Every test's wall time (setup, call and teardown) beside the seconds JAX reports through
``jax.monitoring`` while it ran: tracing (``jaxpr_trace_duration``), lowering to MLIR
(``jaxpr_to_mlir_module_duration``), XLA compilation (``backend_compile_duration``) and reading
the persistent compilation cache (``cache_retrieval_time_sec``). The events nest and overlap (the
arm tests compile in threads), so the columns are not parts of the wall time that add up. Under
pytest-xdist each worker writes its rows; the controlling process merges them into the one CSV
and prints the largest rows and the per-event totals. Time a test spends in a subprocess (the
kill-and-resume tests run ``mocomp`` as a process) shows in its wall time only.
"""
from __future__ import annotations

import collections
import os
import time
from pathlib import Path

import pytest

EVENTS = {
    "trace_s": "/jax/core/compile/jaxpr_trace_duration",
    "lower_s": "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "compile_s": "/jax/core/compile/backend_compile_duration",
    "cache_read_s": "/jax/compilation_cache/cache_retrieval_time_sec",
}
COLUMNS = ["test", "wall_s", *EVENTS]

_now = {"test": None}
_sums: dict = collections.defaultdict(float)
_rows: list[dict] = []


def pytest_addoption(parser):
    parser.addoption("--jax-timing", metavar="CSV", default=None,
                     help="write each test's wall time and JAX trace/lower/compile seconds to CSV")


def _out(config) -> Path | None:
    value = config.getoption("--jax-timing")
    return Path(value) if value else None


def _listen(event: str, duration: float, **_):
    if _now["test"] is not None:
        _sums[_now["test"], event] += duration


def pytest_configure(config):
    if _out(config) is None:
        return
    import jax

    jax.monitoring.register_event_duration_secs_listener(_listen)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if _out(item.config) is None:
        yield
        return
    _now["test"] = item.nodeid
    t0 = time.perf_counter()
    yield
    row = {"test": item.nodeid, "wall_s": time.perf_counter() - t0}
    row.update({col: _sums.pop((item.nodeid, ev), 0.0) for col, ev in EVENTS.items()})
    _rows.append(row)
    _now["test"] = None


def _part(out: Path, worker: str) -> Path:
    return out.with_name(f".{out.stem}.{worker}.csv")


def pytest_sessionfinish(session):
    import pandas as pd

    out = _out(session.config)
    if out is None:
        return
    worker = getattr(session.config, "workerinput", {}).get("workerid")
    out.parent.mkdir(parents=True, exist_ok=True)
    if worker is not None:  # an xdist worker: its rows, merged by the controller
        pd.DataFrame(_rows, columns=COLUMNS).to_csv(_part(out, worker), index=False)
        return
    parts = sorted(out.parent.glob(f".{out.stem}.*.csv"))
    frames = [pd.DataFrame(_rows, columns=COLUMNS)] + [pd.read_csv(p) for p in parts]
    table = pd.concat(frames, ignore_index=True).astype({c: float for c in COLUMNS[1:]})
    table = table.sort_values("wall_s", ascending=False)
    tmp = out.with_name(f".{out.name}.tmp")
    table.to_csv(tmp, index=False, float_format="%.3f")
    os.replace(tmp, out)
    for p in parts:
        p.unlink()
    totals = table[["wall_s", *EVENTS]].sum()
    lines = [f"jax timing: {len(table)} tests -> {out}",
             "totals (s): " + ", ".join(f"{k} {v:.1f}" for k, v in totals.items())]
    lines += [f"{r.wall_s:7.1f} s  trace {r.trace_s:5.1f}  lower {r.lower_s:5.1f}  compile "
              f"{r.compile_s:5.1f}  {r.test}" for r in table.head(15).itertuples()]
    session.config.pluginmanager.get_plugin("terminalreporter").write_line("\n".join(lines))
