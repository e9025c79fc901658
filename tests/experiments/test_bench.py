"""Benchmarks compute what they time (no timing is asserted: speed lives in results/bench/).

The side-by-side EKF benchmark refuses to report a speed unless our EKF, the plain NumPy loop of
the paper's equations and (when installed) dynamax's EKF give the same per-trace RMSE: 1e-6 mm
in float64.  ``mocomp bench`` writes its table with the documented columns.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.bench_compare import compare
from mocomp.experiments.cli import main


def test_ekf_three_ways_agree():
    with jax.enable_x64(True):
        table = compare(batch=4, numpy_traces=3, steps=420, dtype=jnp.float64, repeat=1)
    names = list(table["implementation"])
    assert names[0].startswith("mocomp") and names[-1].startswith("NumPy")
    if importlib.util.find_spec("dynamax") is not None:
        assert any(n.startswith("dynamax") for n in names)
    from mocomp.models.predictors import ekf_cpu

    if ekf_cpu.available():                      # the C++ kernel row, checked like the others
        assert any("CPU kernel" in n for n in names)
    assert (table["max_rmse_diff_vs_numpy_mm"] <= 1e-6).all()
    assert np.all(np.isfinite(table["trace_steps_per_s"])) and (table["trace_steps_per_s"] > 0).all()
    assert np.allclose(table["mean_rmse_mm"], table["mean_rmse_mm"].iloc[-1], atol=1e-6)


def test_mocomp_bench_predictors_writes_table(tmp_path, capsys):
    rc = main(["bench", "predictors", "--batch", "3", "--chunk", "2", "--steps", "420",
               "--predictors", "ar", "ekf", "--repeat", "1", "--out", str(tmp_path)])
    assert rc == 0
    t = pd.read_csv(tmp_path / "predictors_cpu_float32.csv")
    assert list(t["predictor"]) == ["ar", "ekf"]
    assert (t["batch"] == 4).all() and (t["chunk"] == 2).all()  # 3 traces round up to 2 chunks of 2
    assert (t["trace_steps_per_s"] > 0).all() and (t["steps_per_trace"] == 420).all()
    assert {"compile_plus_first_s", "run_s", "xla_mem_mb", "device", "machine"} <= set(t.columns)
    assert "trace_steps_per_s" in capsys.readouterr().out


def test_bench_suite_runs_from_any_folder(tmp_path, monkeypatch):
    """``mocomp bench suite`` names its Fig. 9A config by an absolute path inside the package, so
    it runs from any working folder (a GPU machine runs it outside the checkout); every step and
    its command land in the suite table.  The steps are recorded, not run."""
    from mocomp.experiments import bench_suite

    seen, envs = [], []
    monkeypatch.setattr(bench_suite, "_run",
                        lambda cmd, log, env=None, tmp=None: (seen.append(cmd), envs.append(env), (0.0, 0))[2])
    monkeypatch.chdir(tmp_path)
    assert bench_suite.main(["--out", str(tmp_path / "b"), "--trials", "10"]) == 0
    assert seen[0][-4:-2] == ["bench", "startup"]
    seen, envs = seen[1:], envs[1:]
    config = seen[0][seen[0].index("run") + 1]
    assert Path(config).is_absolute() and Path(config).is_file() and Path(config).name == "fig9a_noise.toml"
    table = pd.read_csv(next((tmp_path / "b").glob("suite_*.csv")))
    assert len(table) == len(seen) + 1 == 14 and (table.rc == 0).all()
    # the recorded commands hold no machine path: python3, configs/..., <tmp>/...
    assert all(c.startswith("python3 -m mocomp") and str(bench_suite.ROOT) not in c for c in table.command)
    assert all("run configs/fig9a_noise.toml" in c and "<tmp>/f9" in c
               for c in table[table.what.str.startswith("fig9a")].command)
    # the default first (one condition per call: chunk = trials), cold, warm, warm preallocated,
    # then cold and warm without the plots' warm-up
    assert all("eval.chunk=10" in c and "eval.chunk=100" not in c and "sweep.pack=true" not in c for c in seen[:5])
    assert [e.get("MOCOMP_PLOT_PREWARM") for e in envs[:5]] == [None, None, None, "0", "0"]
    # then packed, cold and warm on a cache of their own: 10 noise levels x 10 trials per piece
    assert all("eval.chunk=100" in c and "sweep.pack=true" in c for c in seen[5:7])
    # each cold run on empty caches (compilation and matplotlib), each warm one on its cold run's
    fig9a = [(e["JAX_COMPILATION_CACHE_DIR"], e["MPLCONFIGDIR"]) for e in envs[:9]]
    assert fig9a[0] == fig9a[1] == fig9a[2] and fig9a[3] == fig9a[4] and fig9a[5] == fig9a[6]
    assert len({fig9a[i] for i in (0, 3, 5, 7, 8)}) == 5
    # the arm's two runs: programs compiled side by side, each run's CSV in a folder of its own
    arm = [c for c in seen if "mjx" in c]
    assert len(arm) == 2 and all("--compile-first" in c for c in arm)
    assert [Path(c[c.index("--out") + 1]).name for c in arm] == ["arm", "arm_fast"]


def test_fused_kernel_ir_size_counts_the_state_and_the_calls():
    """``mocomp bench fused --ir``'s ``ir_stats`` (lowered for CUDA on any machine): the Triton time
    loop carries the state (n = 2m + 2), the covariance's upper triangle and the error sum, n +
    n(n+1)/2 + 1 tensors; its extern calls are 3 per harmonic (libdevice: sin, cos and the wrap's
    floor; poly: two floors in the reduction and the wrap's); the polynomial adds ops; reading the
    state by block keeps the kernel's loads and stores at a handful."""
    from mocomp.experiments.bench_fused_compile import BASE, ir_stats

    m, n = 2, 6
    lib = ir_stats({**BASE, "harmonics": m}, batch=128, steps=300)
    poly = ir_stats({**BASE, "harmonics": m, "trig": "poly"}, batch=128, steps=300)
    assert lib["loop_carried"] == poly["loop_carried"] == n + n * (n + 1) // 2 + 1
    assert lib["extern_calls"] == poly["extern_calls"] == 3 * m
    assert poly["loop_body_ops"] > lib["loop_body_ops"] > 0
    # the state is read and written in one load / store per array (io="block"): the memory ops are
    # those plus par, z and y and the error sum; row by row ("rows") at least two per state entry
    rows = ir_stats({**BASE, "harmonics": m, "io": "rows"}, batch=128, steps=300)
    assert lib["memory_ops"] <= 16
    assert rows["memory_ops"] >= 2 * (n + n * (n + 1) // 2) + lib["memory_ops"] - 4
    assert rows["loop_body_ops"] == lib["loop_body_ops"]


def test_fused_dump_stages_and_ptx_stats_read_what_a_timed_out_compile_left(tmp_path, monkeypatch):
    """``dump_stages`` times the stages from the dump's file times (files not holding the kernel
    are ignored); ``ptx_stats`` says why it measured nothing rather than failing."""
    import os

    from mocomp.experiments import bench_fused_compile as bf

    start = 1_000_000.0
    for name, body, at in (("m.after_optimizations.txt", "HloModule", 5.0), ("m.ptx", "._rmse_kernel(", 42.0),
                           ("other.ptx", "unrelated", 99.0)):
        f = tmp_path / name
        f.write_text(body)
        os.utime(f, (start + at, start + at))
    stages = bf.dump_stages(tmp_path, start)
    assert stages == {"hlo_done_s": pytest.approx(5.0), "ptx_done_s": pytest.approx(42.0)}
    assert bf.dump_stages(tmp_path / "missing", start) == {}
    assert bf.ptx_stats(tmp_path / "missing", "90", 1.0) == {"ptx_note": "no PTX dumped"}
    monkeypatch.setattr(bf, "_ptxas", lambda: None)
    assert bf.ptx_stats(tmp_path, "90", 1.0) == {"ptx_note": "no ptxas found"}


def test_triton_cpu_compile_of_the_kernel_or_a_reason(monkeypatch):
    """``mocomp bench fused --ir --triton-cpu``: ``ttir_module`` strips Pallas' debug locations so
    that the ``triton`` package parses the kernel; with triton installed (an optional package, not
    a dependency) a small kernel compiles for sm_90 on the CPU and its slowest pass is named;
    without it the row says why."""
    import sys

    from mocomp.experiments.bench_fused_compile import BASE, triton_cpu_stats, triton_ir, ttir_module

    spec = {**BASE, "harmonics": 1}
    mod = ttir_module(triton_ir(spec, batch=128, steps=300))
    assert mod.startswith("module @_rmse_kernel") and mod.rstrip().endswith("}")
    assert "[unknown]" not in mod and "#loc" not in mod and "scf.for" in mod
    if importlib.util.find_spec("triton") is not None:
        row = triton_cpu_stats(spec, timeout=240)
        assert row["triton_cpu_s"] > 0 and row["ptx_chars"] > 0 and row["top_pass_s"] > 0, row
    monkeypatch.setitem(sys.modules, "triton", None)  # import fails as if not installed
    assert "not installed" in triton_cpu_stats(spec, timeout=1)["triton_note"]


def test_bench_trace_times_each_variant_and_refuses_no_repeat(monkeypatch, tmp_path):
    """``mocomp bench trace``: one positive lowering time per variant in a process, in either
    mode; the bare mode puts the bare MJX functions in place (restored here after the test)."""
    from mujoco import mjx

    from mocomp.experiments import bench_trace
    from mocomp.models import mjx_util

    monkeypatch.setattr(bench_trace, "VARIANTS", [("float32", "default", {})])
    monkeypatch.setattr(mjx_util, "step", mjx_util.step)  # restored after the bare mode
    monkeypatch.setattr(mjx_util, "forward", mjx_util.forward)
    for mode in ("jit", "bare"):
        (row,) = bench_trace.lower_times(mode)
        assert row["mode"] == mode and row["variant"] == "default" and row["lower_s"] > 0
    assert mjx_util.step is mjx.step
    assert bench_trace.main(["--out", str(tmp_path), "--repeat", "0"]) == 2
    assert not list(tmp_path.iterdir())


def test_bench_startup_writes_one_row_per_process(tmp_path):
    """``mocomp bench startup``: a fresh process per variant and repeat, its phase times positive."""
    from mocomp.experiments import bench_startup

    assert bench_startup.main(["--out", str(tmp_path), "--repeat", "1", "--variants", "no_preallocation"]) == 0
    table = pd.read_csv(tmp_path / "startup_cpu.csv")
    assert list(table["variant"]) == ["no_preallocation"]
    assert (table[["import_jax_s", "devices_s", "first_op_s"]] > 0).all().all()
    assert bench_startup.main(["--out", str(tmp_path), "--repeat", "0"]) == 2
