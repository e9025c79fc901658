"""The plots' warm-up thread of the run skeleton (``runner.PlotWarmUp``): it runs
``plots.warm_up`` in a thread started after a study's first piece, leaves the result set's plots
as they are without it, and never raises into the run."""
from __future__ import annotations

import threading
from pathlib import Path

import pandas as pd
import pytest

from mocomp.experiments import plots, runner
from mocomp.experiments.checkpoint import ChunkStore
from mocomp.experiments.study import RunContext

REFERENCE = Path(__file__).resolve().parents[2] / "results" / "fig9a_noise.csv"


def test_warm_up_runs_in_a_thread_and_leaves_the_plot_unchanged(tmp_path, monkeypatch):
    table = pd.read_csv(REFERENCE)
    plots.plot_sweep(table, tmp_path / "plain.png")
    seen = []
    original = plots.warm_up

    def recording():
        seen.append(threading.current_thread().name)
        original()
    monkeypatch.setattr(plots, "warm_up", recording)
    monkeypatch.delenv("MOCOMP_PLOT_PREWARM", raising=False)
    with runner.PlotWarmUp() as warm:
        warm.start()
        warm.start()  # once
        warm.wait()
        plots.plot_sweep(table, tmp_path / "warmed.png")
    assert seen == ["mocomp-plot-warm-up"]
    assert (tmp_path / "warmed.png").read_bytes() == (tmp_path / "plain.png").read_bytes()


def test_started_after_the_first_piece(tmp_path, monkeypatch):
    """The run context calls ``first_piece`` once, after the first piece (not before it, when a
    study traces and lowers its programs), whatever the number of pieces."""
    order = []
    ctx = RunContext(name="t", store=ChunkStore(None), dtype=None, out_dir=tmp_path, log=lambda m: None,
                     first_piece=lambda: order.append("warm-up"))
    for k in range(3):
        ctx.piece(f"p{k}", lambda k=k: (order.append(f"piece {k}"), {})[1])
    assert order == ["piece 0", "warm-up", "piece 1", "piece 2"]


def test_warm_up_off_and_its_failure_kept_out_of_the_run(monkeypatch):
    calls = []
    monkeypatch.setattr(plots, "warm_up", lambda: calls.append(1))
    monkeypatch.setenv("MOCOMP_PLOT_PREWARM", "0")
    with runner.PlotWarmUp() as warm:
        warm.start()
    assert calls == []

    def broken():
        calls.append(2)
        raise RuntimeError("no fonts")
    monkeypatch.setattr(plots, "warm_up", broken)
    monkeypatch.setenv("MOCOMP_PLOT_PREWARM", "1")
    with runner.PlotWarmUp() as warm:
        warm.start()
        warm.wait()
    assert calls == [2]


def test_a_study_that_fails_waits_for_the_warm_up(monkeypatch):
    done = threading.Event()

    def slow():
        done.wait(0.2)
        done.set()
    monkeypatch.setattr(plots, "warm_up", slow)
    monkeypatch.delenv("MOCOMP_PLOT_PREWARM", raising=False)
    with pytest.raises(ValueError):
        with runner.PlotWarmUp() as warm:
            warm.start()
            raise ValueError("study failed")
    assert done.is_set()  # joined before the error left the block: no thread outlives the run
