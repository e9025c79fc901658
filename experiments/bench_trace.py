"""Benchmark: tracing and lowering the arm's rollouts with MJX's step as a jitted call or bare.

    python -m mocomp.experiments.bench_trace [--repeat 2] [--out results/bench/cpu_mjx_trace]

``models.mjx_util.step`` / ``forward`` are ``mjx.step`` / ``mjx.forward`` under ``jax.jit``: inside
a rollout each becomes a nested call whose traced program JAX keeps by its arguments' structure,
so the rollouts of one process over models of the same structure trace MJX once.  This times
``jax.jit(arm.batch_rollout).lower`` for the arm's variants (``VARIANTS``: dtype x evaluation
option x IK rate x substeps, the models and controllers of tests/test_arm_fast.py), one after another in a fresh
process per mode (``jit``: as shipped; ``bare``: ``mjx_util.step`` / ``forward`` replaced by the
bare functions), the modes alternated ``--repeat`` times.  Compilation is not timed: XLA inlines
the calls, and the compiled rollouts are bitwise the same (tests/models/test_mci.py).

Prints a table and writes ``<out>/mjx_trace_<platform>_float32_float64.csv`` (one row per mode,
repeat and variant).
"""
from __future__ import annotations

from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

#: (dtype, name, make_arm options): the models and controllers of tests/test_arm_fast.py
VARIANTS = [("float64", "default", {}), ("float64", "fast", {"fast": True}),
            ("float32", "default", {}), ("float32", "fast", {"fast": True}),
            ("float64", "ik3", {"ik_every": 3}), ("float32", "fast_ik3", {"fast": True, "ik_every": 3}),
            ("float64", "s2", {"substeps": 2}), ("float64", "s4", {"substeps": 4})]
SECONDS, BATCH = 1.0, 2  # 250 control periods of 4 ms, as the tests


def lower_times(mode: str) -> list[dict]:
    """Seconds to trace and lower each of ``VARIANTS`` in this process, in order."""
    import jax
    import jax.numpy as jnp

    from mocomp.experiments import bench_mjx
    from mocomp.models import arm, mjx_util
    from mocomp.models.mjx_util import mjx

    if mode == "bare":
        mjx_util.step, mjx_util.forward = mjx.step, mjx.forward
    rows = []
    for dtype_name, name, opts in VARIANTS:
        dtype = getattr(jnp, dtype_name)
        with jax.enable_x64(dtype == jnp.float64):
            args = bench_mjx.arm_case(BATCH, SECONDS, dtype).args[1:]
            a = arm.make_arm(dtype, **opts)
            t0 = time.perf_counter()
            jax.jit(arm.batch_rollout).lower(a, *args)
            rows.append({"mode": mode, "dtype": dtype_name, "variant": name,
                         "lower_s": time.perf_counter() - t0})
    return rows


def main(argv=None) -> int:
    import pandas as pd

    from mocomp.experiments.bench_io import report

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="fresh processes per mode (>= 1)")
    ap.add_argument("--out", default="results/bench/cpu_mjx_trace")
    ap.add_argument("--child", choices=["jit", "bare"], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(lower_times(a.child)))
        return 0
    if a.repeat < 1:
        print(f"--repeat must be >= 1, got {a.repeat}", file=sys.stderr)
        return 2
    rows = []
    for r in range(a.repeat):
        for mode in ("bare", "jit"):
            out = subprocess.run([sys.executable, "-m", "mocomp.experiments.bench_trace", "--child", mode],
                                 check=True, capture_output=True, text=True).stdout
            rows += [dict(row, repeat=r) for row in json.loads(out.strip().splitlines()[-1])]
            print(f"repeat {r} {mode}: {sum(x['lower_s'] for x in rows if x['repeat'] == r and x['mode'] == mode):.1f} s",
                  file=sys.stderr)
    df = pd.DataFrame(rows)
    report(df, a.out, "mjx_trace", "float32_float64")
    tot = df.groupby(["mode", "repeat"])["lower_s"].sum().unstack("mode")
    print(tot.to_string(float_format="%.2f"))
    print(f"ratio bare / jit of the process totals: {(tot['bare'] / tot['jit']).round(2).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
