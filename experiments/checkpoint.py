"""Finished pieces of a study, saved atomically so that an interrupted run loses nothing.

One mechanism for every study kind:

    with chunk_store(out_dir, name, digest, manifest, resume) as store:
        arrays, reused = store.load_or_compute("c0001_t000000000", lambda: {...})
        ...
        write_results(...)
        store.finish()            # the results are written: drop the pieces

Pieces live in ``<out_dir>/_work/<name>/`` beside a manifest (config digest, keys, versions,
commit, device).  ``resume=True`` reuses the pieces of the same digest and refuses pieces of a
different configuration; without it, old pieces are discarded.  A second concurrent run of the
same study into the same folder is refused (``flock``, released by the kernel if the process is
killed, so a ``kill -9`` leaves no stale lock).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

from .config import ConfigError


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file in the same folder, then rename (never a partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_npz(path: Path, arrays: dict) -> None:
    with Path(path).open("wb") as fh:
        np.savez(fh, **arrays)


class ChunkStore:
    def __init__(self, work: Path):
        self.work = work

    def load_or_compute(self, key: str, compute: Callable[[], dict]) -> tuple[dict, bool]:
        """(arrays, reused): the saved piece ``key`` if there is one, else ``compute()`` saved."""
        path = self.work / f"{key}.npz"
        if path.exists():
            with np.load(path) as f:
                return {k: f[k] for k in f.files}, True
        arrays = {k: np.asarray(v) for k, v in compute().items()}
        atomic_write(path, lambda p: save_npz(p, arrays))
        return arrays, False

    def finish(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)


@contextlib.contextmanager
def chunk_store(out_dir: str | Path, name: str, digest: str, manifest: dict, resume: bool):
    out_dir = Path(out_dir)
    lock_path = out_dir / "_work" / f"{name}.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with lock_path.open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"another run of study {name!r} is writing into {out_dir}; "
                              "wait for it or use --out to write elsewhere") from None
        try:
            work = out_dir / "_work" / name
            mpath = work / "manifest.json"
            if resume and mpath.exists():
                old = json.loads(mpath.read_text())
                if old.get("digest") != digest:
                    raise ConfigError(
                        f"cannot resume: {work} holds pieces of a different configuration (digest "
                        f"{old.get('digest')} != {digest}); run without --resume to start over")
                for stale in work.glob(".*.tmp"):  # a write cut off by a kill: recomputed
                    stale.unlink()
            elif work.exists():
                shutil.rmtree(work)
            if not mpath.exists():
                atomic_write(mpath, lambda p: p.write_text(json.dumps({"digest": digest, **manifest},
                                                                       indent=2, default=str)))
            yield ChunkStore(work)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
