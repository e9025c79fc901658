"""Where the fused EKF kernel's compile time goes, and what each way of writing it costs and gives.

    python -m mocomp.experiments.bench_fused_compile [--variants NAME ...] [--batch 100000]
        [--steps 1120] [--timeout 240] [--out results/bench]

Each variant runs in a fresh process with the persistent compilation cache off (every compile is
cold): a Fig. 9A predictor, mostly the EKF (``rmse_checked_batch`` at horizon 1, sigma_R 1.3 mm, the traces of
``mocomp bench predictors``) is lowered, compiled and run; the table gives the seconds of each
phase, trace-steps/s (best of ``--repeat`` runs after the first), and the largest per-trace RMSE
difference against the XLA scan (variant ``xla``, same traces).  Variants (``VARIANTS``) change
one thing at a time against ``libdevice`` (the kernel as it shipped): how sin/cos are taken
(``trig``: libdevice's ``sinf``/``cosf``, or the branch-free polynomial ``gpu._poly_sincos``),
traces per program and warps (``block``, ``num_warps``; one trace per thread throughout), the
harmonics m (the size of the unrolled step grows as m^2), and ptxas' optimisation
(``xla_gpu_disable_gpuasm_optimizations``: -O0).  The ``xla_*`` rows compile each Fig. 9A
predictor's XLA program with XLA's autotuning as it is and off (``xla_gpu_autotune_level = 0``).  Where ``--ptx`` names a variant, its PTX is
dumped (``--xla_dump_to``) and ptxas is run on it alone (timed) for registers and spills.
``--ir`` lowers each kernel variant for CUDA without compiling it (any machine, the CPU too) and
records the size of the Triton program's time loop: its ops, extern (libdevice) calls and
loop-carried tensors (``ir_stats``); with ``--ir`` nothing is compiled or run.  ``--ir --triton-cpu``
also compiles each kernel variant for sm_90 with the ``triton`` package on the CPU (``pip install
triton``; ``triton_cpu_stats``), timing Triton's MLIR passes, and writes ``fused_triton_cpu.csv``:
how the kernel's Triton compile was found to go to the coalescing pass, without a GPU.

Writes ``<out>/fused_compile_<platform>.csv`` after every variant (a variant past ``--timeout``
is recorded as such), so an interrupted run keeps what it measured, and each variant's stderr to
``<out>/fused_compile_<variant>.log`` (with ``--timers``, XLA's compile-phase timers).  For a
``--ptx`` variant the row also says when the compile reached the end of the HLO passes and the
PTX (``dump_stages``, also after a timeout), and ptxas is timed alone on that PTX at -O3 and -O0.
Needs a CUDA GPU.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

# name -> (predictor, harmonics, trig, block, num_warps, ptxas optimisations, XLA autotuning level);
# backend "xla" is the vmapped XLA scan (every predictor), the others the EKF's fused kernel
BASE = {"predictor": "ekf", "harmonics": 8, "trig": "libdevice", "io": "block", "block": 128, "num_warps": 4,
        "ptxas_opt": True, "autotune": ""}
XLA = {**BASE, "backend": "xla"}
VARIANTS = {
    "xla": XLA,
    "xla_at0": {**XLA, "autotune": 0},
    **{f"xla_{p}{sfx}": {**XLA, "predictor": p, "autotune": at} for p in ("ar", "fading_ar", "wflc", "last_cycle")
       for sfx, at in (("", ""), ("_at0", 0))},
    "poly": {**BASE, "trig": "poly"},
    "poly_b64_w2": {**BASE, "trig": "poly", "block": 64, "num_warps": 2},
    "poly_b32_w1": {**BASE, "trig": "poly", "block": 32, "num_warps": 1},
    "poly_O0": {**BASE, "trig": "poly", "ptxas_opt": False},
    "libdevice": dict(BASE),
    "libdevice_O0": {**BASE, "ptxas_opt": False},
    "libdevice_m4": {**BASE, "harmonics": 4},
    "rows": {**BASE, "io": "rows"},                 # the state read and written row by row (as shipped before)
    "rows_m4": {**BASE, "io": "rows", "harmonics": 4},
    "block_b64_w2": {**BASE, "block": 64, "num_warps": 2},
    "block_b256_w8": {**BASE, "block": 256, "num_warps": 8},
    "poly_m4": {**BASE, "harmonics": 4, "trig": "poly"},
}
DEFAULT_ORDER = ["xla", "xla_at0", "poly", "libdevice", "poly_O0", "poly_b64_w2", "poly_b32_w1",
                 *[f"xla_{p}{sfx}" for p in ("ar", "fading_ar", "wflc", "last_cycle") for sfx in ("", "_at0")],
                 "poly_m4", "libdevice_m4", "libdevice_O0"]


def _child(spec: dict, batch: int, steps: int, repeat: int, npz: str) -> dict:
    """One variant in this (fresh) process; returns its row."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    import jax.numpy as jnp
    import numpy as np

    from ..models.predictors import batch_rmse_checked, make_predictor
    from ..models.predictors.ekf import gpu
    from .bench import RATE, bench_params, trace_maker

    dtype = jnp.float32
    kw = {"harmonics": spec["harmonics"]} if spec["predictor"] == "ekf" else {}
    ekf = make_predictor(spec["predictor"], RATE, **kw)
    params = bench_params(spec["predictor"], ekf, dtype)
    n_init = ekf.min_history()
    _, gen = trace_maker(steps, dtype)
    y, z = jax.block_until_ready(gen(jax.random.split(jax.random.PRNGKey(0), batch)))
    if spec.get("backend") == "xla":
        fn = jax.jit(lambda zz, yy: batch_rmse_checked(ekf, params, zz, yy, n_init, 1, backend="xla"))
    else:
        fn = jax.jit(lambda zz, yy: gpu.rmse_checked_batch(ekf, params, zz, yy, n_init, 1, block=spec["block"],
                                                           num_warps=spec["num_warps"], trig=spec["trig"],
                                                           io=spec["io"]))
    t0 = time.perf_counter()
    lowered = fn.lower(z, y)
    t1 = time.perf_counter()
    opts = {} if spec["ptxas_opt"] else {"xla_gpu_disable_gpuasm_optimizations": True}
    if spec["autotune"] != "":
        opts["xla_gpu_autotune_level"] = int(spec["autotune"])
    compiled = lowered.compile(opts) if opts else lowered.compile()
    t2 = time.perf_counter()
    r, ok = jax.block_until_ready(compiled(z, y))
    t3 = time.perf_counter()
    best = float("inf")
    for _ in range(repeat):
        s = time.perf_counter()
        jax.block_until_ready(compiled(z, y))
        best = min(best, time.perf_counter() - s)
    np.savez(npz, r=np.asarray(r), ok=np.asarray(ok))
    return {"lower_s": t1 - t0, "compile_s": t2 - t1, "first_run_s": t3 - t2, "run_s": best,
            "trace_steps_per_s": batch * steps / best, "sound": int(np.asarray(ok).sum()),
            "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}",
            "compute_capability": getattr(jax.devices()[0], "compute_capability", "")}


def triton_ir(spec: dict, batch: int = 256, steps: int = 1120) -> str:
    """The fused kernel's Triton IR for ``spec`` as Pallas prints it (lowered for CUDA, nothing
    compiled; any machine)."""
    import contextlib
    import io

    import jax
    import jax.numpy as jnp
    from ..models.predictors import make_predictor
    from ..models.predictors.ekf import gpu
    from .bench import RATE

    ekf = make_predictor("ekf", RATE, harmonics=spec["harmonics"])
    params = ekf.default_params()
    z = jnp.zeros((batch, steps), jnp.float32)
    orig = gpu.pl.pallas_call
    gpu.pl.pallas_call = lambda *a, **k: orig(*a, debug=True, **k)  # prints the Triton IR
    try:  # the jitted function's body, traced afresh (its cached trace would lower and print nothing)
        fn = jax.jit(lambda zz, yy: gpu.rmse_checked_batch.__wrapped__(
            ekf, params, zz, yy, ekf.min_history(), 1, block=spec["block"], num_warps=spec["num_warps"],
            trig=spec["trig"], io=spec["io"]))
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            fn.trace(z, z).lower(lowering_platforms=("cuda",))
    finally:
        gpu.pl.pallas_call = orig
    return buf.getvalue()


def ir_stats(spec: dict, batch: int = 256, steps: int = 1120) -> dict:
    """Size of the fused kernel's Triton time loop for ``spec`` (``triton_ir``): ops in the
    ``scf.for`` body, ``tt.extern_elementwise`` calls among them, loop-carried tensors, and the
    kernel's loads and stores (``tt.load`` / ``tt.store``, inside the loop and out)."""
    text = triton_ir(spec, batch, steps)
    body = text[text.index("scf.for"):text.index("scf.yield")]
    carried = re.search(r"scf\.for.*?-> \((.*?)\)", text, re.S)
    return {"loop_body_ops": len(re.findall(r"= (?:arith|math|tt)\.", body)),
            "extern_calls": body.count("tt.extern_elementwise"),
            "memory_ops": len(re.findall(r"\btt\.(?:load|store)\b", text[text.index("module @"):])),
            "loop_carried": carried.group(1).count("tensor") if carried else -1}


def ttir_module(text: str) -> str:
    """The ``module @_rmse_kernel { ... }`` of ``triton_ir``'s text, without Pallas' debug
    locations (``[unknown]``, ``"name"(#loc)``), parseable by the ``triton`` package."""
    start = text.index("module @_rmse_kernel")
    end = text.index("\n}", start) + 2
    mod = text[start:end]
    mod = re.sub(r' "[^"\n]*"\((?:#loc\d*|\[unknown\])\)', "", mod)
    return re.sub(r" \[unknown\]", "", mod)


_TRITON_CHILD = """
import sys, time, triton
from triton.backends.compiler import GPUTarget
t0 = time.perf_counter()
k = triton.compile(sys.argv[1], target=GPUTarget("cuda", int(sys.argv[2]), 32),
                   options={"num_warps": int(sys.argv[3]), "num_stages": 1})
print("TRITON", time.perf_counter() - t0, len(k.asm["ptx"]), triton.__version__)
"""


def triton_cpu_stats(spec: dict, timeout: float, arch: int = 90) -> dict:
    """Compile ``spec``'s kernel with the ``triton`` package on this machine's CPU, for a CUDA
    target (sm_``arch``; no GPU needed: Triton's passes, LLVM and ptxas run on the CPU): seconds,
    PTX size, and the MLIR pass that took longest with its share (``MLIR_ENABLE_TIMING``).
    Triton's version is the installed package's, not the one inside the GPU's XLA, so the
    seconds are a proxy for where XLA's Triton compile goes, not its time."""
    try:
        import triton  # noqa: F401
    except ImportError:
        return {"triton_note": "the triton package is not installed (pip install triton)"}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "kernel.ttir"
        path.write_text(ttir_module(triton_ir(spec)))
        env = {**os.environ, "MLIR_ENABLE_TIMING": "1", "TRITON_DEFAULT_FP_FUSION": "1",
               "TRITON_CACHE_DIR": str(Path(tmp) / "cache")}  # cold: Triton's own cache would skip every pass
        try:
            res = subprocess.run([sys.executable, "-c", _TRITON_CHILD, str(path), str(arch), str(spec["num_warps"])],
                                 capture_output=True, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            return {"triton_cpu_s": float("nan"), "triton_note": f"past {timeout:.0f} s"}
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("TRITON ")]
    if res.returncode or not line:
        return {"triton_note": f"exit {res.returncode}: {res.stderr.strip()[-200:]}"}
    _, secs, ptx, version = line[-1].split()
    passes = [(float(m.group(1)), m.group(2).strip()) for m in
              re.finditer(r"^\s+([0-9.]+) \(\s*[0-9.]+%\)\s+(\S.*)$", res.stderr, re.M)
              if m.group(2).strip() not in ("Total", "Rest")]
    pipeline = sum(float(m.group(1)) for m in re.finditer(r"^\s+([0-9.]+) \(100\.0%\)\s+Total$", res.stderr, re.M))
    row = {"triton_cpu_s": float(secs), "ptx_chars": int(ptx), "triton_version": version, "mlir_passes_s": pipeline}
    if passes:
        top = max(passes)
        row.update(top_pass=top[1], top_pass_s=top[0])
    return row


def _ptxas() -> str | None:
    found = shutil.which("ptxas")
    if found:
        return found
    for pattern in [os.path.join(p, "nvidia", "cuda_nvcc", "bin", "ptxas") for p in sys.path if p] + \
                   ["/usr/local/cuda*/bin/ptxas"]:
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[-1]
    return None


def _gpu_arch() -> str:
    """The first GPU's compute capability as ptxas names it ("90"), from nvidia-smi; "" if none."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=compute_cap", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return ""
    return out[0].replace(".", "") if out else ""


def dump_stages(dump: Path, start: float) -> dict:
    """When the compile reached each stage, from the XLA dump's file times (seconds after the
    child started): the last optimised HLO (end of the HLO passes) and the PTX holding the kernel
    (end of Triton and LLVM; ptxas runs after it).  Read also when the child ran past its timeout."""
    row = {}
    hlo = [f for f in dump.rglob("*after_optimizations*") if f.suffix == ".txt"] if dump.exists() else []
    ptx = [f for f in dump.rglob("*.ptx") if "_rmse_kernel" in f.read_text(errors="ignore")] if dump.exists() else []
    if hlo:
        row["hlo_done_s"] = max(f.stat().st_mtime for f in hlo) - start
    if ptx:
        row["ptx_done_s"] = max(f.stat().st_mtime for f in ptx) - start
    return row


def ptx_stats(dump: Path, arch: str, timeout: float, levels=("O3", "O0")) -> dict:
    """ptxas -v alone on the dumped PTX holding the kernel, once per optimisation level (timed,
    each at most ``timeout`` s): seconds, and registers and spill bytes at the first level."""
    files = [f for f in sorted(dump.rglob("*.ptx")) if "_rmse_kernel" in f.read_text(errors="ignore")]
    exe = _ptxas()
    if not files or not exe or not arch:
        return {"ptx_note": "no PTX dumped" if not files else "no ptxas found" if not exe else "no GPU arch"}
    row = {"ptx_lines": sum(1 for _ in files[-1].open())}
    for i, level in enumerate(levels):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            try:
                res = subprocess.run([exe, f"-arch=sm_{arch}", f"-{level}", "-v", str(files[-1]), "-o",
                                      str(Path(tmp) / "k.cubin")], capture_output=True, text=True, timeout=timeout)
            except subprocess.TimeoutExpired:
                row[f"ptxas_{level}_s"] = float("nan")
                row["ptx_note"] = f"ptxas -{level} past {timeout:.0f} s"
                continue
            row[f"ptxas_{level}_s"] = time.perf_counter() - t0
        text = res.stdout + res.stderr
        if res.returncode:
            row["ptx_note"] = f"ptxas -{level} exit {res.returncode}: {text.strip()[-200:]}"
        if i == 0:
            block = text[text.find("_rmse_kernel"):] if "_rmse_kernel" in text else text
            if m := re.search(r"Used (\d+) registers", block):
                row["registers"] = int(m.group(1))
            if m := re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", block):
                row["spill_store_bytes"], row["spill_load_bytes"] = int(m.group(1)), int(m.group(2))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=DEFAULT_ORDER, choices=list(VARIANTS))
    ap.add_argument("--ptx", nargs="*", default=["libdevice", "poly"], choices=list(VARIANTS),
                    help="variants whose PTX is dumped and run through ptxas alone")
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=1120)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds per variant")
    ap.add_argument("--ptxas-timeout", type=float, default=120.0, help="seconds per ptxas run of --ptx")
    ap.add_argument("--timers", action="store_true",
                    help="log XLA's compile-phase timers (TF_CPP_VMODULE) into each variant's log")
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--ir", action="store_true", help="only the Triton loop's size per kernel variant (no GPU needed)")
    ap.add_argument("--triton-cpu", action="store_true",
                    help="with --ir: also compile each kernel variant with the triton package on the CPU (no GPU "
                         "needed; pip install triton), timing Triton's passes")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--npz", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print("ROW " + json.dumps(_child(VARIANTS[args.one], args.batch, args.steps, args.repeat, args.npz)))
        return 0
    import numpy as np

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.ir:
        keys, rows = ("harmonics", "trig", "io", "block", "num_warps"), []
        for n in args.variants:  # one row per distinct kernel (ptxas and autotune options lower alike)
            shape = {k: VARIANTS[n][k] for k in keys}
            if VARIANTS[n].get("backend") != "xla" and all({k: r[k] for k in keys} != shape for r in rows):
                rows.append({"variant": n, **shape, **ir_stats(VARIANTS[n])})
                if args.triton_cpu:
                    rows[-1].update(triton_cpu_stats(VARIANTS[n], args.timeout))
                print(json.dumps(rows[-1]), flush=True)
        table = pd.DataFrame(rows)
        table.to_csv(out / ("fused_triton_cpu.csv" if args.triton_cpu else "fused_ir_size.csv"), index=False)
        print(table.to_string(index=False))
        return 0
    rows, ref = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants:
            spec = VARIANTS[name]
            env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
            dump = Path(tmp) / f"dump_{name}"
            if name in args.ptx:
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_dump_to={dump}").strip()
            npz = str(Path(tmp) / f"{name}.npz")
            cmd = [sys.executable, "-m", "mocomp.experiments.bench_fused_compile", "--one", name, "--npz", npz,
                   "--batch", str(args.batch), "--steps", str(args.steps), "--repeat", str(args.repeat)]
            row = {"variant": name, **{k: spec.get(k, "") for k in ("backend", *BASE)}}
            if args.timers:
                env.update(TF_CPP_MIN_LOG_LEVEL="0", TF_CPP_VMODULE="gpu_compiler=1,nvptx_compiler=1")
            log = out / f"fused_compile_{name}.log"
            t0, wall0 = time.perf_counter(), time.time()
            with open(log, "w") as err:   # the child's stderr, kept also when it runs past --timeout
                try:
                    res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                         timeout=args.timeout, env=env)
                    line = [ln for ln in res.stdout.splitlines() if ln.startswith("ROW ")]
                    if res.returncode or not line:
                        row["note"] = f"exit {res.returncode}: see {log.name}"
                    else:
                        row.update(json.loads(line[-1][4:]))
                        r = np.load(npz)["r"]
                        if name == "xla":
                            ref = r
                        elif ref is not None and spec["predictor"] == "ekf" and spec["harmonics"] == XLA["harmonics"]:
                            row["max_abs_diff_vs_xla_mm"] = float(np.nanmax(np.abs(r - ref)))
                except subprocess.TimeoutExpired:
                    row["note"] = f"past --timeout {args.timeout:.0f} s"
            row["process_s"] = time.perf_counter() - t0
            if name in args.ptx:
                row.update(dump_stages(dump, wall0))
                arch = str(row.get("compute_capability", "")).replace(".", "") or _gpu_arch()
                row.update(ptx_stats(dump, arch, args.ptxas_timeout))
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
            table = pd.DataFrame(rows)
            platform = str(row.get("device", "gpu")).split(":")[0] or "gpu"
            table.to_csv(out / f"fused_compile_{platform}.csv", index=False)
    print(pd.DataFrame(rows).drop(columns=["device"], errors="ignore").to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
