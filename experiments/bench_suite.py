"""Every GPU measurement of BENCHMARKS.md in one command, so that one lease of a card suffices.

    mocomp bench suite [--out results/bench] [--trials 10000] [--arm-batch 32768] [--ekf-batch 100000]

Runs, one after the other on the same card, each in its own process (a cold process is part of
what is measured):

0. **Process start-up** (``mocomp bench startup``): importing JAX, the devices and the first
   device operation, in fresh processes, for each way JAX can take GPU memory.
1. **Fig. 9A at ``--trials`` trials per point**, the whole ``mocomp run`` (Python start-up
   included) as shipped (one condition per call, predictor programs compiled side by side,
   ``experiments.compile_pool``): **cold** (an empty persistent compilation cache), **warm** (the
   cache the cold run filled) and warm with JAX's up-front GPU memory reservation
   (``XLA_PYTHON_CLIENT_PREALLOCATE=true``; ``xla_flags.configure_gpu_memory``); then cold and warm
   with the ten noise levels packed into one call per predictor (``sweep.pack = true``,
   ``eval.chunk`` = 10 x trials; ``studies.sweep.run``) on a cache of their own; then cold with
   ``MOCOMP_PARALLEL_COMPILE=0`` (one program after the other) and cold with
   ``MOCOMP_XLA_AUTOTUNE=xla`` (XLA's own autotuning, which ``experiments.compile_pool`` switches
   off by default on a GPU), and cold and warm with ``MOCOMP_PLOT_PREWARM=0`` (the plots not
   warmed up beside the study, ``runner.PlotWarmUp``), for the A/Bs.  Every cold run starts
   as on a fresh machine, with an empty compilation cache and an empty matplotlib cache
   (``MPLCONFIGDIR``: its font list is built on first use); a warm run reuses its cold run's.
2. **The arm's closed loop against ``mjx.step`` alone**, same model and batch, in one process
   (``mocomp bench mjx --systems arm arm_step arm_replay``), default and ``--arm-fast``, with the IK at
   every period and at the 12 ms cycle, on the 4 ms model and with 4 physics substeps, every
   case's program compiled side by side before any is timed (``--compile-first``).  (On the H100
   of lease 3, compiled one after the other, each of these runs took about 170 s, mostly eight
   compiles of 14-19 s.  On one H200, ``arm`` and ``arm_step`` at 32768 traces and 4 substeps ran
   at the same rates either way, 5.12/5.17 and 5.50/5.54 x 10^7 steps/s, in 58 s serial against
   33 s side by side: BENCHMARKS.md, "A sixth H200 lease".)
3. **The fused EKF kernel**: cold compile (empty cache) and trace-steps/s beside the XLA EKF
   (``mocomp bench predictors --predictors ekf ekf_fused``).
4. **The fused kernel's variants** (``mocomp bench fused``): compile seconds,
   trace-steps/s and registers/spills for each way of writing the kernel, each in a cold process.

Writes ``suite_<platform>.csv`` (one row per measurement: what, wall seconds, the command) and
one log per step under ``--out``; the benchmarks themselves write their usual CSVs there too
(the arm's two runs under ``arm/`` and ``arm_fast/``).
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd


ROOT = Path(__file__).resolve().parents[1]  # the source tree (configs/ is under it)


def scrub(text: str, tmp: str | None = None) -> str:
    """``text`` (a command, a log) without machine paths, as the logs and the suite table record
    it: the interpreter as ``python3``, paths in the source tree relative to it, the run's
    temporary folder as ``<tmp>``."""
    text = text.replace(sys.executable, "python3").replace(f"{ROOT}{os.sep}", "")
    return text.replace(tmp, "<tmp>") if tmp else text


def _run(cmd: list[str], log: Path, env: dict | None = None, tmp: str | None = None) -> tuple[float, int]:
    t0 = time.perf_counter()
    with log.open("w") as fh:
        fh.write(f"# {shlex.join(cmd)}\n")
        fh.flush()
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env).returncode
    wall = time.perf_counter() - t0
    log.write_text(scrub(log.read_text(errors="replace"), tmp))  # the command line and the run's own lines
    return wall, rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--arm-batch", type=int, default=32768)
    ap.add_argument("--ekf-batch", type=int, default=100000)
    ap.add_argument("--skip", nargs="*", default=[], choices=["startup", "fig9a", "arm", "ekf", "fused"])
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mocomp = [sys.executable, "-m", "mocomp.experiments.cli"]
    rows = []

    def step(what: str, cmd: list[str], log: str, **env_over):
        env = {**os.environ, **env_over}
        wall, rc = _run(cmd, out / log, env, tmp)
        rows.append({"what": what, "wall_s": round(wall, 2), "rc": rc, "log": log, "command": scrub(shlex.join(cmd), tmp),
                     "env": " ".join(f"{k}={v}" for k, v in env_over.items()
                                        if k not in ("JAX_COMPILATION_CACHE_DIR", "MPLCONFIGDIR"))})
        print(f"{what}: {wall:.1f} s (exit {rc})", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        config = ROOT / "configs" / "fig9a_noise.toml"  # from any folder
        import tomllib

        n_values = len(tomllib.loads(config.read_text())["sweep"]["values"])

        def fig9a(chunk: int, *sets: str) -> list[str]:
            return [*mocomp, "run", str(config), "--set", f"eval.trials={args.trials}", "--set", f"eval.chunk={chunk}",
                    *(a for kv in sets for a in ("--set", kv)), "--out", str(Path(tmp) / "f9")]

        run_f9 = fig9a(args.trials)  # the default: one condition per call
        # a piece of every noise level's trials: the conditions packed into one call per predictor
        packed = fig9a(args.trials * n_values, "sweep.pack=true")
        if "startup" not in args.skip:
            step("process start-up per GPU allocator", [*mocomp, "bench", "startup", "--out", str(out)],
                 "suite_startup.log")
        if "fig9a" not in args.skip:
            # the default (one condition per call): cold, warm on the cache it filled, warm with
            # JAX's memory reservation; then packed, cold and warm on a cache of its own (its
            # programs have other shapes); then the compile A/Bs, each on an empty cache
            # every cold run as on a fresh machine: an empty compilation cache and an empty
            # matplotlib cache (its font list is built on first use); a warm run reuses its cold run's
            def fresh(name: str) -> dict:
                return {"JAX_COMPILATION_CACHE_DIR": str(Path(tmp) / f"cache_{name}"),
                        "MPLCONFIGDIR": str(Path(tmp) / f"mpl_{name}")}
            step("fig9a cold (parallel compile)", run_f9, "suite_fig9a_cold.log", **fresh("parallel"))
            step("fig9a warm (persistent cache)", run_f9, "suite_fig9a_warm.log", **fresh("parallel"))
            step("fig9a warm, GPU memory preallocated (JAX's default)", run_f9, "suite_fig9a_warm_prealloc.log",
                 **fresh("parallel"), XLA_PYTHON_CLIENT_PREALLOCATE="true")
            step("fig9a cold, plots not warmed up beside the study", run_f9, "suite_fig9a_cold_no_plot_warm_up.log",
                 **fresh("no_plot_warm_up"), MOCOMP_PLOT_PREWARM="0")
            step("fig9a warm, plots not warmed up beside the study", run_f9, "suite_fig9a_warm_no_plot_warm_up.log",
                 **fresh("no_plot_warm_up"), MOCOMP_PLOT_PREWARM="0")
            step("fig9a cold, packed (sweep.pack = true)", packed, "suite_fig9a_cold_packed.log", **fresh("packed"))
            step("fig9a warm, packed (sweep.pack = true)", packed, "suite_fig9a_warm_packed.log", **fresh("packed"))
            step("fig9a cold (serial compile)", run_f9, "suite_fig9a_cold_serial.log",
                 **fresh("serial"), MOCOMP_PARALLEL_COMPILE="0")
            step("fig9a cold (XLA's default autotuning)", run_f9, "suite_fig9a_cold_xla_autotune.log",
                 **fresh("xla_autotune"), MOCOMP_XLA_AUTOTUNE="xla")
        if "arm" not in args.skip:
            arm = [*mocomp, "bench", "mjx", "--systems", "arm", "arm_step", "arm_replay", "--batch", str(args.arm_batch),
                   "--seconds", "1", "--repeat", "2", "--arm-ik-every", "1", "3", "--arm-substeps", "1", "4",
                   "--compile-first"]
            # each run's CSV in a folder of its own (one name per platform: the second would replace the first)
            step("arm + arm_step (default)", [*arm, "--out", str(out / "arm")], "suite_arm.log")
            step("arm + arm_step (--arm-fast)", [*arm, "--arm-fast", "--out", str(out / "arm_fast")],
                 "suite_arm_fast.log")
        if "ekf" not in args.skip:
            step("EKF XLA vs fused kernel, cold compile",
                 [*mocomp, "bench", "predictors", "--predictors", "ekf", "ekf_fused", "--batch",
                  str(args.ekf_batch), "--repeat", "2", "--out", str(out)], "suite_ekf.log",
                 JAX_COMPILATION_CACHE_DIR=str(Path(tmp) / "cache_ekf"))
        if "fused" not in args.skip:
            step("fused EKF kernel variants, each cold",
                 [*mocomp, "bench", "fused", "--batch", str(args.ekf_batch), "--out", str(out)], "suite_fused_compile.log")
    import jax

    table = pd.DataFrame(rows)
    table["device"] = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    path = out / f"suite_{jax.devices()[0].platform}.csv"
    table.to_csv(path, index=False)
    print(table[["what", "wall_s", "rc"]].to_string(index=False))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
