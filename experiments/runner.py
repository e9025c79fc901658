"""The run skeleton, written once for every study.

``run_study(config)`` reads the TOML file, finds the study by its ``kind`` in the registry,
applies ``--set`` overrides to the raw table, parses and validates it (errors name the key and
the allowed range), keys the run by a digest of the config and of the *contents* of its input
files (recorded by their paths relative to the data root), opens the resumable piece store
(``experiments.checkpoint``), runs the study with a progress-logging context, and publishes the
whole result set -- tables, arrays, metadata and plots -- at once:

1. every file is written into ``<out>/_work/<name>/publish/`` and the plots are drawn there;
2. a journal ``publish.json`` lists the files; they are renamed into ``<out>`` (the JSON last);
3. only then are the pieces deleted.

A kill before step 2 leaves the previous result set untouched and the pieces in place
(``--resume`` recomputes nothing); a kill during step 2 is completed by the next ``--resume``.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from . import schema
from .checkpoint import (ChunkStore, RunBusy, atomic_write, chunk_store, digest, file_digest, locked,
                         save_npz)
from mocomp.mocap.io import TraceFileError

from .config import ConfigError
from .outputs import check_out_dir
from .registry import get_study
from .study import Results, ResultFiles, RunContext, Study, _stderr

DEFAULT_OUT = "runs"          # git-ignored; committed results are written with --out results
REFERENCE_DIR = "results"     # the committed reference a run is compared with


# ---- reading --------------------------------------------------------------------------------

def read_toml(path: str | Path) -> dict:
    """The TOML table in ``path``; a missing, unreadable or malformed file is a ConfigError."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config {str(path)!r} is a directory, not a TOML file")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a byte-order mark is accepted
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except PermissionError:
        raise ConfigError(f"config file {str(path)!r} cannot be read (permission denied)") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def study_of(raw: dict) -> Study:
    if not isinstance(raw, dict):
        raise ConfigError("the configuration must be a TOML table")
    return get_study(raw.get("kind"))


def apply_overrides(study: Study, raw: dict, overrides=()) -> tuple[dict, list[str]]:
    """(raw table with every ``--set key=value`` applied, the keys set)."""
    keys = []
    for item in overrides or ():
        key, raw = schema.set_key(study.config, raw, item)
        keys.append(key)
    return raw, keys


def load_config(config, overrides=()) -> tuple[Study, Any]:
    """(study, validated config) from a TOML file, a TOML table or a config object (a study's
    config dataclass), with ``--set`` overrides applied."""
    import dataclasses

    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        raw = schema.to_dict(config)
    else:
        raw = read_toml(config) if not isinstance(config, dict) else config
    study = study_of(raw)
    if not isinstance(config, dict) and not dataclasses.is_dataclass(config):
        raw = schema.resolve_paths(study.config, raw, Path(config).parent)  # against the file's folder
    raw, keys = apply_overrides(study, raw, overrides)
    cfg = schema.parse(study.config, raw)
    reserved = study.reserved(cfg)
    for key in keys:
        if key in reserved:
            raise ConfigError(f"--set {key}: {reserved[key]}")
    study.validate(cfg)
    return study, cfg


# ---- where data and results are recorded ------------------------------------------------------

def data_root() -> Path:
    """The folder real recordings are read from: ``$MOCOMP_DATA`` (or ``$MOCOMP_SHARED_DATA``),
    else ``shared/data`` beside the source tree."""
    env = os.environ.get("MOCOMP_DATA") or os.environ.get("MOCOMP_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def rel(path) -> str:
    """``path`` as recorded in results: relative to the data root, else to the working folder,
    else its file name (results never carry a machine's absolute paths)."""
    p = Path(path)
    if not p.is_absolute():
        return p.as_posix()
    p = p.resolve()
    for root in (data_root(), Path.cwd()):
        with contextlib.suppress(ValueError, OSError):
            return p.relative_to(root.resolve()).as_posix()
    return p.name


def input_digests(paths) -> dict:
    """{recorded path: sha256 of the file's bytes}: inputs are keyed by content."""
    out = {}
    for p in paths:
        try:
            out[rel(p)] = file_digest(p)
        except OSError as e:
            raise ConfigError(f"input file {str(p)!r} cannot be read ({e.strerror})") from None
    return out


def output_digests(folder: Path) -> dict:
    """{file name: sha256} of the result files in ``folder`` (what ``mocomp plot`` checks a
    failing plot's inputs against: changed since the run, or as written)."""
    return {p.name: file_digest(p)
            for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}


def environment() -> dict:
    """Package versions, git commit and device, recorded beside every result."""
    import importlib.metadata as md

    import jax

    versions = {}
    for pkg in ("mocomp", "jax", "jaxlib", "numpy", "optax", "pandas", "mujoco", "mujoco-mjx"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    dev = jax.devices()[0]
    return {"versions": versions, "git_commit": commit, "python": sys.version.split()[0],
            "platform": platform.platform(), "device": f"{dev.platform}:{dev.device_kind}",
            "device_count": jax.device_count()}


def precision(dtype: str):
    """Context in which arrays default to ``dtype`` ('float32' or 'float64')."""
    import jax

    return jax.enable_x64(True) if dtype == "float64" else contextlib.nullcontext()


def jnp_dtype(dtype: str):
    import jax.numpy as jnp

    return jnp.float64 if dtype == "float64" else jnp.float32


# ---- running ----------------------------------------------------------------------------------

def run_study(config, out_dir: str | Path = DEFAULT_OUT, resume: bool = False,
              overrides=(), n_devices: int | None = None, restart: bool = False,
              log: Callable[[str], None] | None = None) -> tuple[Study, Results]:
    """Validate and run the study of ``config`` (a TOML file, table or config object); publish
    its result set under ``out_dir``.

    Returns (study, results).  ``resume=True`` reuses the finished pieces of an interrupted run
    of the same digest (config + input contents) and refuses pieces of another; without it, a
    folder holding finished pieces is refused, and ``restart=True`` discards them.  ``n_devices``
    limits the devices a shardable study's trials are sharded over (default: all).
    """
    import jax

    from .xla_flags import cache_every_program

    log = log or _stderr
    study, cfg = load_config(config, overrides)
    if not str(out_dir).strip():
        raise ConfigError("--out is empty: name the folder to write into")
    out_dir = Path(out_dir)
    if n_devices is not None and not study.shardable:
        raise ConfigError(f"--devices applies to studies whose trials are sharded; "
                          f"a {study.kind!r} study is not")
    if jax.process_count() > 1 and not study.shardable:
        raise ConfigError(f"--distributed applies to studies whose trials are sharded; "
                          f"a {study.kind!r} study is not")
    if n_devices is not None and not 1 <= n_devices <= jax.device_count():
        raise ConfigError(f"--devices = {n_devices} is outside [1, {jax.device_count()}] "
                          f"(the devices JAX sees)")
    cache_every_program()
    if resume and restart:
        raise ConfigError("--resume and --restart exclude each other: reuse the pieces of an "
                          "interrupted run, or discard them")
    if resume and jax.process_count() > 1:
        raise ConfigError("--resume is not supported with several processes; resume the pieces "
                          "written by process 0 with a single-process run (same numbers)")
    inputs, config_dict, dig = _keyed(study, cfg)
    writer = jax.process_index() == 0
    ctx = RunContext(name=cfg.name, store=ChunkStore(None), dtype=jnp_dtype(cfg.dtype), out_dir=out_dir,
                     log=log, n_devices=n_devices, rel=rel)
    if not writer:
        with precision(cfg.dtype):
            return study, study.run(cfg, ctx)
    created = not out_dir.exists()
    check_out_dir(out_dir)
    manifest = {"kind": study.kind, "config": config_dict, "inputs": inputs,
                "environment": environment()}
    try:
        return study, _run_in_store(study, cfg, ctx, out_dir, dig, manifest, resume, restart, log)
    except RunBusy:  # another run's folder: touch nothing of it
        raise
    except (ConfigError, TraceFileError):
        _clean_refused(out_dir, cfg.name, created)  # refused input: leave nothing behind
        raise


def _warm_plotting() -> None:
    try:
        from . import plots
        plots.warm_up()
    except Exception:  # only a head start: the result set's own plots raise what is wrong
        pass


class PlotWarmUp:
    """``plots.warm_up`` in a thread of its own, started by ``start`` (once), waited for by
    ``wait`` (before drawing: pyplot is not thread-safe) and when the ``with`` block ends.

    A process's first plot pays for importing matplotlib, its font list (built on a machine's
    first use), glyphs and the mathtext parser: 0.8-2.4 s of a Fig. 9A run on one H100.  The run
    skeleton starts it after a study's first piece: not during the study's set-up, tracing and
    lowering, which hold the interpreter as the warm-up does (started with the study, a warm
    Fig. 9A on one H200 took 0.4-1.0 s longer).  Where the later pieces leave the interpreter free
    (XLA on a CPU) it is a head start: a cold Fig. 9A on the 2-core CPU took 23.2 s against 26.9 s;
    on one H200, whose later pieces are host-bound too, a wash (BENCHMARKS.md, eighth and ninth
    H200 leases).  ``MOCOMP_PLOT_PREWARM=0`` turns it off (for measurements)."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self.enabled = os.environ.get("MOCOMP_PLOT_PREWARM", "1") != "0"

    def start(self) -> None:
        if self.enabled and self._thread is None:
            self._thread = threading.Thread(target=_warm_plotting, name="mocomp-plot-warm-up", daemon=True)
            self._thread.start()

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> "PlotWarmUp":
        return self

    def __exit__(self, *exc) -> None:
        self.wait()  # also on an error: no thread outlives the run


def _run_in_store(study, cfg, ctx, out_dir, dig, manifest, resume, restart, log) -> Results:
    with chunk_store(out_dir, cfg.name, dig, manifest, resume, restart) as store, PlotWarmUp() as warm:
        work = store.work
        if resume and _finish_publish(work, out_dir):
            log(f"[{cfg.name}] completed the publication of an interrupted run")
            results = Results(tables={"": pd.read_csv(out_dir / f"{cfg.name}.csv")})
        else:
            ctx.store = store
            ctx.first_piece = warm.start
            t0 = time.perf_counter()
            with precision(cfg.dtype):
                results = study.run(cfg, ctx)
            t1 = time.perf_counter()
            meta = {"kind": study.kind, "config": manifest["config"], "digest": dig,
                    "inputs": manifest["inputs"], "environment": manifest["environment"], **results.meta}
            warm.wait()
            plot_s = _stage(study, cfg.name, results, meta, work / "publish")
            _publish(work, out_dir)
            log(f"[{cfg.name}] computed in {t1 - t0:.1f} s; written in {time.perf_counter() - t1:.1f} s "
                f"(plots {plot_s:.1f} s)")
        store.finish()
    return results


def _clean_refused(out_dir: Path, name: str, created: bool) -> None:
    """Remove what a refused run made: its work folder when it holds no piece, its lock, and the
    output folder if this run created it and it is empty.  Done holding the lock, so that a run
    that started meanwhile keeps everything."""
    import shutil

    work = out_dir / "_work" / name
    try:
        with locked(out_dir, name) as lock:
            if work.exists() and not any(work.glob("*.npz")):
                shutil.rmtree(work, ignore_errors=True)
            if not work.exists():
                lock.unlink()
    except RunBusy:
        return
    for folder in (out_dir / "_work", out_dir if created else None):
        if folder is not None and folder.exists() and not any(folder.iterdir()):
            folder.rmdir()


def _keyed(study: Study, cfg) -> tuple[dict, dict, str]:
    """(input digests, canonical config, digest of both): what a run is keyed by."""
    inputs = input_digests(study.inputs(cfg))
    config_dict = schema.to_dict(cfg)
    return inputs, config_dict, digest({"config": config_dict, "inputs": inputs})


def is_current(config, out_dir: str | Path, overrides=()) -> bool:
    """Whether ``out_dir`` holds the published result set of exactly this config and inputs."""
    study, cfg = load_config(config, overrides)
    meta = Path(out_dir) / f"{cfg.name}.json"
    if not meta.exists():
        return False
    try:
        return json.loads(meta.read_text()).get("digest") == _keyed(study, cfg)[2]
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False


def _write_csv(df: pd.DataFrame, p: Path) -> None:
    df.to_csv(p, index=False, float_format="%.6g", lineterminator="\n")


def _stage(study: Study, name: str, results: Results, meta: dict, stage: Path) -> float:
    """Write the whole result set and its plots into ``stage``; returns the plots' seconds."""
    import shutil

    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    for suffix, df in results.tables.items():
        _write_csv(df, stage / f"{name}{suffix}.csv")
    for suffix, arrays in results.arrays.items():
        save_npz(stage / f"{name}{suffix}.npz", arrays)
    for fname, write in results.files.items():
        write(stage / f"{name}{fname}")
    meta = {**meta, "outputs": output_digests(stage)}
    (stage / f"{name}.json").write_text(json.dumps(meta, indent=2, default=str))
    t0 = time.perf_counter()
    study.plot(ResultFiles(stage, name))
    return time.perf_counter() - t0


def _publish(work: Path, out_dir: Path) -> None:
    """Rename the staged files into ``out_dir``, the JSON last, through a journal."""
    stage = work / "publish"
    main_json = f"{work.name}.json"  # the set's index: renamed last
    files = sorted((p.name for p in stage.iterdir() if not p.name.startswith(".")),
                   key=lambda n: (n == main_json, n))
    atomic_write(work / "publish.json", lambda p: p.write_text(json.dumps(files)))
    _finish_publish(work, out_dir)


def _finish_publish(work: Path, out_dir: Path) -> bool:
    """Move what a journal lists and is still staged; True if a journal was found."""
    journal = work / "publish.json"
    if not journal.exists():
        return False
    for fname in json.loads(journal.read_text()):
        src = work / "publish" / fname
        if src.exists():
            os.replace(src, out_dir / fname)
    journal.unlink()
    return True


# ---- plots and comparisons of finished results -------------------------------------------------

def result_files(result: str | Path, out: str | Path | None = None) -> tuple[Study, ResultFiles]:
    """(study, files) of a written result set, from any of its files (CSV, JSON, ...)."""
    p = Path(result)
    if not p.exists():
        raise ConfigError(f"result {str(p)!r} does not exist")
    folder = p.parent
    candidates = [folder / f"{p.stem}.json"]
    stem = p.stem
    while "_" in stem:  # <name>_trials.npz, <name>_subjects.csv, ... -> <name>.json
        stem = stem.rsplit("_", 1)[0]
        candidates.append(folder / f"{stem}.json")
    for meta_path in candidates:
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise ConfigError(f"{meta_path}: not a mocomp result (unreadable JSON)") from None
            kind = meta.get("kind") if isinstance(meta, dict) else None
            if kind:
                name = meta_path.stem
                return get_study(kind), ResultFiles(folder, name, Path(out) if out else None)
    raise ConfigError(f"{p}: no mocomp result metadata (<name>.json with a 'kind') beside it")


def plot_result(result: str | Path, out: str | Path | None = None) -> list[Path]:
    """Redraw the plots of a finished result set (``mocomp plot``)."""
    study, files = result_files(result, out)
    if files.out:
        Path(files.out).mkdir(parents=True, exist_ok=True)
    return study.plot(files)


def compare_with_reference(out_dir: str | Path, name: str,
                           reference_dir: str | Path = REFERENCE_DIR) -> str | None:
    """A line saying how ``<out_dir>/<name>.csv`` compares with the committed reference, or None
    when there is none (or it is the same file)."""
    new, ref = Path(out_dir) / f"{name}.csv", Path(reference_dir) / f"{name}.csv"
    if not (new.exists() and ref.exists()) or new.resolve() == ref.resolve():
        return None
    if new.read_bytes() == ref.read_bytes():
        return f"identical to the committed reference {ref.as_posix()}"
    note = ""
    with contextlib.suppress(OSError, ValueError, KeyError):
        d_new = json.loads(new.with_suffix(".json").read_text())["config"]
        meta_ref = json.loads(ref.with_suffix(".json").read_text())
        d_ref = meta_ref["config"]
        with contextlib.suppress(ConfigError, TypeError):  # keys added since hold their defaults
            d_ref = schema.to_dict(schema.parse(get_study(meta_ref["kind"]).config, d_ref))
        changed = sorted(_diff_keys(d_new, d_ref))
        if changed:
            note = f" (made with other settings: {', '.join(changed[:6])})"
    a, b = pd.read_csv(new), pd.read_csv(ref)
    if a.shape != b.shape or list(a.columns) != list(b.columns):
        return (f"differs in shape from the committed reference {ref.as_posix()} "
                f"({a.shape} vs {b.shape}){note}")
    worst, where, worst_rel = 0.0, None, 0.0
    for col in a.columns:
        if pd.api.types.is_numeric_dtype(a[col]) and pd.api.types.is_numeric_dtype(b[col]):
            x, y = a[col].to_numpy(float), b[col].to_numpy(float)
            d = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y))
            d = np.where(np.isnan(d), np.inf, d)            # NaN on one side only
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.where(d == 0, 0.0, d / np.abs(y))
            worst_rel = max(worst_rel, float(rel.max(initial=0.0)))
            if d.size and d.max() > worst:
                worst, where = float(d.max()), (col, int(d.argmax()))
        elif not a[col].astype(str).equals(b[col].astype(str)):
            return f"column {col!r} differs from the committed reference {ref.as_posix()}"
    if where is None:
        return f"same values as the committed reference {ref.as_posix()} (formatting differs)"
    col, row = where
    rel_here = worst / abs(float(b[col].iloc[row])) if float(b[col].iloc[row]) else math.inf
    verdict = (f"; every value within {ROUNDING_REL:g} relative: floating-point rounding (another "
               f"CPU or library build orders the arithmetic differently)") if worst_rel <= ROUNDING_REL else ""
    return (f"largest difference from the committed reference {ref.as_posix()}: {worst:.3g} in "
            f"{col} (row {row + 2} of the CSV, {rel_here:.2g} relative){verdict}{note}")


#: Relative difference from a committed reference that ``compare_with_reference`` calls rounding:
#: float32 Monte Carlo means recomputed on another CPU agree to ~1e-5 (the EKF's at sigma_R =
#: 1.2 mm in Fig. 9A, on a 2-core x86 CPU against results/fig9a_noise.csv: 2.4e-5); a change of
#: the model moves them by far more.
ROUNDING_REL = 1e-4


def _diff_keys(a, b, prefix: str = "") -> set:
    """Dotted keys whose values differ between two config dicts."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = set()
        for k in set(a) | set(b):
            out |= _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return set() if a == b else {prefix.rstrip(".")}
