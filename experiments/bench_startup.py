"""Start-up of a process on this machine: importing JAX, finding the devices and the first
device operation, for each way JAX can take GPU memory (``xla_flags.configure_gpu_memory``).

    mocomp bench startup [--out results/bench] [--repeat 2] [--variants ...]

Every measurement is a fresh Python process (what a ``mocomp run`` pays before its study starts);
the allocator variables of the calling environment are removed and the variant's set.  Writes
``startup_<platform>.csv`` (one row per process) under ``--out`` and prints the table.  Off a GPU
the variants do not differ (the variables are not read there).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

from .xla_flags import GPU_ALLOCATOR_VARS

PROBE = r"""
import json, time
t0 = time.perf_counter()
import jax
t1 = time.perf_counter()
d = jax.devices()
t2 = time.perf_counter()
import jax.numpy as jnp
jnp.ones(3).block_until_ready()
t3 = time.perf_counter()
print(json.dumps({"import_jax_s": t1 - t0, "devices_s": t2 - t1, "first_op_s": t3 - t2,
                  "device": f"{d[0].platform}:{d[0].device_kind}"}))
"""

VARIANTS = {
    "no_preallocation": {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"},  # mocomp's default
    "jax_default": {},                                                # 75 % reserved up front
    "fraction_0.05": {"XLA_PYTHON_CLIENT_MEM_FRACTION": ".05"},
    "platform_allocator": {"XLA_PYTHON_CLIENT_ALLOCATOR": "platform"},
}


def probe(variant: str) -> dict:
    """One fresh process under ``variant``: its phase times (s) and device."""
    env = {k: v for k, v in os.environ.items() if k not in GPU_ALLOCATOR_VARS}
    env.update(VARIANTS[variant])
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return {"variant": variant, **json.loads(out.stdout.strip().splitlines()[-1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    if args.repeat < 1:
        print(f"--repeat must be >= 1, got {args.repeat}", file=sys.stderr)
        return 2
    rows = [{**probe(v), "run": i} for v in args.variants for i in range(args.repeat)]
    table = pd.DataFrame(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"startup_{table['device'].iloc[0].split(':')[0]}.csv"
    table.round(3).to_csv(path, index=False)
    print(table.round(3).to_string(index=False))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
