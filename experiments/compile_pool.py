"""Compile several jitted programs side by side, once each.

A Fig. 9 sweep runs five predictor programs on the same batch; compiled one after the other, their
compile times add up and dominate a cold run on a GPU.  ``compiled_all`` lowers every program for
its arguments' shapes and compiles those not yet compiled in a thread pool (XLA compiles outside
the GIL), then returns the executables.  The executables are cached by (program, argument shapes
and dtypes), so later conditions and pieces of the same shape compile nothing.  The numbers are
those of the plain ``jit`` call: the same program goes through the same XLA pipeline.

``MOCOMP_PARALLEL_COMPILE=0`` compiles one after the other (for measurements).

**Executables kept across processes.**  JAX's persistent cache is keyed by the lowered program, so
a warm run still traces and lowers every program before it finds the executable.  Measured on one
H200 (results/bench/h200/lease5, warm Fig. 9A at 10^4 trials): its one piece took 2.58 s with the
executables kept and 3.15 s without, the whole process 6.61 s against 6.68 s (the rest of the
process varied by as much).  A program that names itself (``stable_id``, set by ``name_program``: the
predictor's full dataclass repr and the static arguments) is also kept here, serialized
(``jax.experimental.serialize_executable``), under ``<jax_compilation_cache_dir>/mocomp-exec``,
keyed by its name, its arguments' shapes, dtypes and shardings, and a fingerprint of everything
else that shapes the program: the source of mocomp's packages (every file of models/, mocap/,
experiments/), the JAX and jaxlib versions, the devices, ``XLA_FLAGS``, every ``MOCOMP_*``
variable, the compile options and JAX's x64 and matmul-precision settings.  A later process
loads it without tracing.  On by default where the devices are GPUs (``EXEC_CACHE``), as the
every-program persistent cache is (``xla_flags.cache_every_program``); a file that does not load
is ignored and the program compiled as usual.
XLA's GPU autotuning is off by default (``xla_gpu_autotune_level = 0`` on a GPU backend): it
tries kernel configurations of the small matrix products at compile time and costs most of a cold
run without making these programs faster.  On one H200 (``mocomp bench suite``,
results/bench/h200/lease3): the whole cold ``mocomp run`` of Fig. 9A at 10^4 trials took 9.9 s
with it off against 24.6 s with XLA's default (first condition 3.8 s against 16.3 s), with the
same results table and the same 0.11 s per later condition; the EKF program alone compiled in
3.1 s against 6.3 s at the same speed (3.61e8 vs 3.63e8 trace-steps/s, per-trace RMSEs within
6e-6 mm; results/bench/h200/lease2).  ``MOCOMP_XLA_AUTOTUNE=<level>`` sets another level (1-4;
``xla`` = XLA's own default).  Off a GPU nothing is passed.
"""
from __future__ import annotations

import functools
import hashlib
import os
import pickle
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax

_CACHE: dict = {}
_LOCK = threading.Lock()


def _key(fn, args) -> tuple:
    leaves, tree = jax.tree.flatten(args)
    return (fn, tree, tuple((getattr(x, "shape", ()), str(getattr(x, "dtype", type(x)))) for x in leaves))


DEFAULT_GPU_AUTOTUNE = "0"


def compiler_options(backend: str | None = None) -> dict | None:
    """XLA options every program here is compiled with, or None: on a GPU backend (``backend``,
    default JAX's) ``xla_gpu_autotune_level`` from ``MOCOMP_XLA_AUTOTUNE`` (unset: 0, off; "xla":
    XLA's default, nothing passed); elsewhere None.  A bad value is refused on every backend."""
    level = os.environ.get("MOCOMP_XLA_AUTOTUNE", "").strip() or DEFAULT_GPU_AUTOTUNE
    if level not in {"0", "1", "2", "3", "4", "xla"}:
        raise ValueError(f"MOCOMP_XLA_AUTOTUNE = {level!r}: allowed 0-4 (XLA's autotune levels), "
                         f"'xla' (XLA's default) or unset (0)")
    if (backend or jax.default_backend()) != "gpu" or level == "xla":
        return None
    return {"xla_gpu_autotune_level": int(level)}


def _compile(lowered, opts):
    return lowered.compile(opts) if opts else lowered.compile()


#: Keep named programs' executables across processes: None = where the default backend is a GPU.
EXEC_CACHE: bool | None = None


def name_program(fn, *parts):
    """Give the jitted ``fn`` a name that identifies its program across processes (``parts``:
    reprs of everything static it closes over).  Nothing is named where a repr shows an object
    address (it would differ between processes, or could hide a difference)."""
    sid = repr(parts)
    if " object at 0x" not in sid:
        fn.stable_id = sid
    return fn


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in ("models", "mocap", "experiments"):
        for f in sorted((root / pkg).rglob("*")):
            if f.is_file() and "__pycache__" not in f.parts and f.suffix != ".pyc":
                h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _exec_path(fn, args) -> Path | None:
    """Where ``fn``'s executable for ``args`` is kept, or None (unnamed program, cache off)."""
    sid = getattr(fn, "stable_id", None)
    folder = jax.config.jax_compilation_cache_dir
    on = EXEC_CACHE if EXEC_CACHE is not None else jax.default_backend() == "gpu"
    if sid is None or not folder or not on or not jax.config.jax_enable_compilation_cache:
        return None
    import jaxlib

    leaves, tree = jax.tree.flatten(args)
    parts = [sid, str(tree), _source_digest(), jax.__version__, jaxlib.__version__,
             repr([(d.platform, d.device_kind, d.id) for d in jax.devices()]), str(jax.process_count()),
             os.environ.get("XLA_FLAGS", ""), repr(sorted((k, v) for k, v in os.environ.items() if k.startswith("MOCOMP_"))),
             repr(compiler_options()), str(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision)]
    parts += [f"{getattr(x, 'shape', ())}/{getattr(x, 'dtype', type(x))}/{getattr(x, 'sharding', '')}" for x in leaves]
    return Path(folder) / "mocomp-exec" / (hashlib.sha256("\n".join(parts).encode()).hexdigest() + ".pkl")


def _load_exec(path: Path | None):
    if path is None or not path.exists():
        return None
    from jax.experimental import serialize_executable

    try:
        blob, in_tree, out_tree = pickle.loads(path.read_bytes())
        return serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:  # written by another version, truncated, ...: compile as usual
        return None


def _store_exec(path: Path | None, compiled) -> None:
    if path is None:
        return
    from jax.experimental import serialize_executable

    try:
        data = pickle.dumps(serialize_executable.serialize(compiled))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    except Exception:  # not serializable (closed-over constants, ...) or a read-only folder
        pass


def compiled_all(jobs: list[tuple]) -> list:
    """Executables of ``[(jitted_fn, args), ...]`` in order, compiling the missing ones in parallel.

    Tracing and lowering run here, in the calling thread, one program after the other (they hold
    the GIL anyway); only XLA's compilation runs in the pool.  Tracing in worker threads ran the
    programs' Python side by side, and lazy imports inside it could race: numpy 2 loads
    ``numpy.fft`` on first use, and two threads doing so at once recursed until Python gave up
    (seen once in a CI run of the sharded sweep)."""
    keys = [_key(fn, args) for fn, args in jobs]
    with _LOCK:
        missing = {k: job for k, job in zip(keys, jobs) if k not in _CACHE}
    paths = {k: _exec_path(fn, args) for k, (fn, args) in missing.items()}
    for k in list(missing):
        loaded = _load_exec(paths[k])
        if loaded is not None:
            with _LOCK:
                _CACHE[k] = loaded
            del missing[k]
    if missing:
        lowered = {k: fn.lower(*args) for k, (fn, args) in missing.items()}
        opts = compiler_options()
        parallel = os.environ.get("MOCOMP_PARALLEL_COMPILE", "1") != "0" and len(missing) > 1
        if parallel:
            with ThreadPoolExecutor(max_workers=min(len(missing), os.cpu_count() or 1)) as pool:
                done = dict(zip(lowered, pool.map(lambda lo: _compile(lo, opts), lowered.values())))
        else:
            done = {k: _compile(lo, opts) for k, lo in lowered.items()}
        for k, compiled in done.items():
            _store_exec(paths[k], compiled)
        with _LOCK:
            _CACHE.update(done)
    with _LOCK:
        return [_CACHE[k] for k in keys]


def clear() -> None:
    with _LOCK:
        _CACHE.clear()
