"""What ``jax.checkpoint`` costs and saves for gradients through long filter scans.

The EKF (8 harmonics) on 40 s traces at 28 Hz: 1120 samples, 280 to start the filter, 560 filtered
before the 280 scored 3-sample-ahead predictions -- ~1100 filter steps per trace in the gradient.
For each rematerialisation mode of ``models.tuning.scan_ckpt`` (none / step / chunk of 32) and
batch size, one fresh subprocess compiles the batch value-and-gradient and reports

* ``temp_mib``: XLA's temporary buffer requirement of the compiled program
  (``compiled.memory_analysis()``: what the backward pass must hold at once);
* ``peak_rss_mib``: the subprocess's peak resident memory (compile + run, includes the Python
  and XLA runtime, ~0.4 GiB);
* ``compile_s`` and ``grad_s`` (median of ``--repeats`` runs after the first).

A configuration whose ``temp_mib`` exceeds ``--max-mib`` is compiled (to read its requirement) but
not run.  ``forward`` is the loss alone, for reference.  Prints a table and writes
``results/tune_checkpoint_bench.csv`` and ``.json``.

    python -m mocomp.experiments.bench_tuning [--batches 32 128 1000] [--repeats 2] [--max-mib 6000]
"""
from __future__ import annotations


from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

MODES = ("forward", "none", "step", "chunk")


def one(mode: str, batch: int, repeats: int, max_mib: float, chunk: int = 32) -> dict:
    """Compile (and, if it fits, run) one configuration in this process."""
    import jax
    import numpy as np

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.mocap.traces import cardiac_batch, make_condition
    from mocomp.models import tuning
    from mocomp.models.predictors import make_predictor

    t = sample_times(40.0, 28.0)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    y, z = cardiac_batch(keys, t, default_template(), make_condition(60.0), 40.0, 80.0)
    pred = make_predictor("ekf", 28.0, harmonics=8, n_init=280)
    params = pred.default_params()
    spec = tuning.spec_for("ekf")
    ls = tuning.LossSpec(n_init=840, horizon=3, checkpoint="none" if mode == "forward" else mode, chunk=chunk)
    per = tuning.predictor_loss_fn(pred, params, spec, ls)
    fn = tuning.make_value(per, 20.0) if mode == "forward" else tuning.make_value_and_grad(per, 20.0)
    theta = tuning.to_unconstrained(params, spec)
    t0 = time.perf_counter()
    compiled = fn.lower(theta, z, y).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp = float(getattr(mem, "temp_size_in_bytes", float("nan"))) / 2 ** 20
    out = {"mode": mode, "batch": batch, "filter_steps": int(z.shape[1] - 1), "chunk": chunk if mode == "chunk" else 0,
           "temp_mib": temp, "compile_s": compile_s, "grad_s": float("nan"), "ran": False}
    if temp <= max_mib:
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(theta, z, y))
            times.append(time.perf_counter() - t0)
        out["grad_s"] = float(np.median(times[1:])) if repeats else times[0]
        out["ran"] = True
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[32, 128, 1000])
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--max-mib", type=float, default=6000.0, help="do not run above this temp requirement")
    ap.add_argument("--out", default="results")
    ap.add_argument("--one", nargs=2, metavar=("MODE", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), args.repeats, args.max_mib)))
        return 0
    import pandas as pd

    from .checkpoint import atomic_write
    from .runner import environment

    rows = []
    for batch in args.batches:
        for mode in args.modes:
            cmd = [sys.executable, "-m", "mocomp.experiments.bench_tuning", "--one", mode, str(batch),
                   "--repeats", str(args.repeats), "--max-mib", str(args.max_mib)]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                rows.append({"mode": mode, "batch": batch, "error": res.stderr.strip().splitlines()[-1:]})
            else:
                rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            print(rows[-1], file=sys.stderr, flush=True)
    df = pd.DataFrame(rows)
    base = df[df["mode"] == "forward"].set_index("batch")["grad_s"] if "grad_s" in df else None
    if base is not None:
        df["x_forward"] = [r.grad_s / base.get(r.batch, float("nan")) for r in df.itertuples()]
    out = Path(args.out)
    atomic_write(out / "tune_checkpoint_bench.csv",
                 lambda p: df.to_csv(p, index=False, float_format="%.4g", lineterminator="\n"))
    atomic_write(out / "tune_checkpoint_bench.json", lambda p: p.write_text(json.dumps(
        {"command": "python -m mocomp.experiments.bench_tuning " + " ".join(argv or sys.argv[1:]),
         "environment": environment(), "rows": rows}, indent=2)))
    print(df.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
