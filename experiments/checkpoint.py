"""Finished pieces of a study, saved atomically so that an interrupted run loses nothing.

One mechanism for every study kind:

    with chunk_store(out_dir, name, digest, manifest, resume) as store:
        arrays, reused = store.load_or_compute("c0001_t000000000", lambda: {...})
        ...
        write_results(...)
        store.finish()            # the results are written: drop the pieces

Pieces live in ``<out_dir>/_work/<name>/`` beside a manifest (config digest, keys, versions,
commit, device).  ``resume=True`` reuses the pieces of the same digest and refuses pieces of a
different configuration; without it a folder holding finished pieces is refused, and
``restart=True`` discards them (finished work is never dropped silently).  A second concurrent run of the
same study into the same folder is refused (``flock``, released by the kernel if the process is
killed, so a ``kill -9`` leaves no stale lock).

``store.piece(key, compute)`` is ``load_or_compute`` for the progress line every study prints per
piece (``reused`` or the seconds it took).  A long piece (an optimisation) may also keep its own
state every few steps with ``save_partial`` / ``load_partial``; it is dropped when the piece is
saved.  ``digest`` and ``file_digest`` make the configuration digest a manifest is keyed by, and
``pack_rows`` / ``unpack_rows`` store table rows (dicts of str, bool, int, float) in a piece.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import shutil
import sys
import time
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from .config import ConfigError
from .outputs import write_all


class RunBusy(ConfigError):
    """Another run of the same study holds the output folder's lock (nothing of it may be touched)."""


class CorruptPiece(Exception):
    """A saved piece that cannot be read back (a file cut short by a crash or a full disk)."""


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same folder, flush it to disk, then rename (never a
    partial file, also after a power cut): ``outputs.write_all`` of one file."""
    write_all({Path(path): write})


def save_npz(path: Path, arrays: dict) -> None:
    with Path(path).open("wb") as fh:
        np.savez(fh, **arrays)


def load_npz(path: Path) -> dict:
    """Every array of a saved piece; ``CorruptPiece`` if the file cannot be read back whole."""
    try:
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
        raise CorruptPiece(f"the saved piece {path} is unreadable ({type(e).__name__}: {e})") from None


def digest(obj) -> str:
    """16 hex digits of the sha256 of the canonical JSON of ``obj`` (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def file_digest(path) -> str:
    """The sha256 of the bytes of the file ``path`` (hex): what a run's input files are keyed by
    and what a result JSON records of its own files."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


_ROW_TYPES = {bool: bool, int: np.int64, float: np.float64, str: str}


def _row_value(v):
    if isinstance(v, np.generic):
        v = v.item()
    if type(v) not in _ROW_TYPES:
        raise TypeError(f"a table cell of type {type(v).__name__} ({v!r}) cannot be stored in a piece")
    return v


def pack_rows(rows: list[dict], prefix: str = "rows") -> dict:
    """Table rows as arrays: one array per column (``<prefix>/<column>``) when every row has the
    column with one type, else one 0-d array per cell (``<prefix>/<column>/<row>``).  Column and row
    order are kept; ``unpack_rows`` gives the rows back with the same Python types."""
    out = {f"{prefix}#": np.asarray(len(rows), np.int64)}
    for col in dict.fromkeys(k for r in rows for k in r):
        vals = [_row_value(r[col]) for r in rows if col in r]
        kinds = {type(v) for v in vals}
        if len(vals) == len(rows) and len(kinds) == 1:
            out[f"{prefix}/{col}"] = np.asarray(vals, dtype=_ROW_TYPES[kinds.pop()])
        else:
            for i, r in enumerate(rows):
                if col in r:
                    out[f"{prefix}/{col}/{i}"] = np.asarray(_row_value(r[col]))
    return out


def unpack_rows(arrays: dict, prefix: str = "rows") -> list[dict]:
    rows = [{} for _ in range(int(arrays[f"{prefix}#"]))]
    head = f"{prefix}/"
    for key, a in arrays.items():
        if not key.startswith(head):
            continue
        col, _, i = key[len(head):].partition("/")
        if i:
            rows[int(i)][col] = a.item()
        else:
            for r, v in zip(rows, a.tolist()):
                r[col] = v
    return rows


class ChunkStore:
    """The pieces of one study in the folder ``work``; ``ChunkStore(None)`` keeps nothing (every
    piece is computed, nothing saved), for a study function called outside ``chunk_store``."""

    def __init__(self, work: Path | None):
        self.work = work

    def load_or_compute(self, key: str, compute: Callable[[], dict]) -> tuple[dict, bool]:
        """(arrays, reused): the saved piece ``key`` if there is one, else ``compute()`` saved."""
        if self.work is None:
            return {k: np.asarray(v) for k, v in compute().items()}, False
        path = self.work / f"{key}.npz"
        if path.exists():
            try:
                return load_npz(path), True
            except CorruptPiece as e:  # cut short by a crash: computed again
                print(f"warning: {e}; computing it again", file=sys.stderr)
                path.unlink()
        arrays = {k: np.asarray(v) for k, v in compute().items()}
        atomic_write(path, lambda p: save_npz(p, arrays))
        partial = self.work / f"{key}.partial.npz"
        if partial.exists():
            partial.unlink()
        return arrays, False

    def piece(self, key: str, compute: Callable[[], dict]) -> tuple[dict, str]:
        """``load_or_compute`` for a progress line: (arrays, ``'reused'`` or ``'1.23 s'``)."""
        t0 = time.perf_counter()
        arrays, reused = self.load_or_compute(key, compute)
        return arrays, "reused" if reused else f"{time.perf_counter() - t0:.2f} s"

    def save_partial(self, key: str, arrays: dict) -> None:
        """Keep the state of the unfinished piece ``key`` (replaced by each call)."""
        if self.work is None:
            return
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        atomic_write(self.work / f"{key}.partial.npz", lambda p: save_npz(p, arrays))

    def load_partial(self, key: str) -> dict | None:
        if self.work is None:
            return None
        path = self.work / f"{key}.partial.npz"
        if not path.exists():
            return None
        try:
            return load_npz(path)
        except CorruptPiece as e:
            print(f"warning: {e}; starting the piece over", file=sys.stderr)
            path.unlink()
            return None

    def finish(self) -> None:
        if self.work is not None:
            shutil.rmtree(self.work, ignore_errors=True)


@contextlib.contextmanager
def locked(out_dir: str | Path, name: str):
    """Hold the lock of study ``name`` in ``out_dir`` (``RunBusy`` if another run holds it)."""
    out_dir = Path(out_dir)
    lock_path = out_dir / "_work" / f"{name}.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with lock_path.open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunBusy(f"another run of study {name!r} is writing into {out_dir}; "
                          "wait for it or use --out to write elsewhere") from None
        try:
            yield lock_path
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _old_manifest(mpath: Path) -> dict | None:
    if not mpath.exists():
        return None
    try:
        return json.loads(mpath.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise ConfigError(f"the manifest {mpath} of an interrupted run is unreadable ({e}); "
                          "--restart discards that run's pieces and starts over") from None


def _continues(work: Path, digest: str, resume: bool) -> bool:
    """Whether this run continues in the existing ``work`` folder (True: ``resume`` of the same
    digest) or may start it over (False); refuses, rather than drop, finished pieces it may not."""
    old = _old_manifest(work / "manifest.json")
    n = len(list(work.glob("*.npz")))
    same = old is not None and old.get("digest") == digest
    if resume and old is not None and not same:
        raise ConfigError(
            f"cannot resume: {work} holds pieces of a different configuration (digest "
            f"{old.get('digest')} != {digest}); --restart discards them and starts over")
    if not resume and n:
        which = "this same configuration" if same else "another configuration"
        hint = "--resume reuses them (the same numbers)" if same else "use another --out to keep them"
        raise ConfigError(f"{work} holds {n} finished piece(s) of an interrupted run of {which}; "
                          f"{hint}, --restart discards them and starts over")
    return resume and old is not None


@contextlib.contextmanager
def chunk_store(out_dir: str | Path, name: str, digest: str, manifest: dict, resume: bool,
                restart: bool = False):
    """The store of study ``name`` under ``out_dir``, locked for this run.

    Finished pieces of an interrupted run are never discarded silently: ``resume`` reuses them
    when their digest is this run's and refuses them otherwise; without ``resume`` a folder that
    holds pieces is refused (``--resume`` or ``--restart``); ``restart`` discards them."""
    out_dir = Path(out_dir)
    with locked(out_dir, name):
        work = out_dir / "_work" / name
        mpath = work / "manifest.json"
        if work.exists():
            if not restart and _continues(work, digest, resume):
                for stale in work.glob(".*.tmp"):  # a write cut off by a kill: recomputed
                    stale.unlink()
            else:
                shutil.rmtree(work)
        if not mpath.exists():
            atomic_write(mpath, lambda p: p.write_text(json.dumps({"digest": digest, **manifest},
                                                                   indent=2, default=str)))
        yield ChunkStore(work)
