"""Output folders and the small result sets written outside the run skeleton (``validate-rr``,
``reproduce``, ``plot``): checks made before anything is computed, and all-or-nothing writes.

(The run skeleton, ``experiments.runner``, stages and publishes its own result sets.)
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

from .config import ConfigError


def check_out_dir(out_dir: str | Path, option: str = "--out") -> Path:
    """Create the output folder ``out_dir`` and prove it writable, before computing anything;
    refuse a file, a folder that cannot be created and one that cannot be written.

    Writability is asked of ``os.access`` and then tried with a temporary file (made, then
    removed): ``os.access`` says yes to root everywhere, read-only file systems included.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{option} {str(out)!r} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{option} {str(out)!r} cannot be created ({e.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {str(out)!r} is not writable")
    try:
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write_probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(f"{option} {str(out)!r} is not writable ({e.strerror})") from None
    return out


def check_targets(paths, option: str = "--out") -> None:
    """Refuse, up front, a file of a result set whose path is taken by a folder (it cannot be
    replaced: the set would be written in part)."""
    for p in paths:
        if Path(p).is_dir():
            raise ConfigError(f"{option}: {str(p)!r} is a folder, where a result file goes; "
                              f"move it away or choose another {option}")


def write_all(writes: dict[Path, Callable[[Path], None]], option: str = "--out") -> None:
    """Write a result set, {path: writer(path)}: every file through a temporary beside it (flushed
    to disk), then all renamed; a writer that fails leaves none of them (never a partial set)."""
    check_targets(writes, option)
    tmps: dict[Path, Path] = {}
    try:
        for path, write in writes.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmps[path] = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            write(tmps[path])
            with tmps[path].open("rb") as fh:
                os.fsync(fh.fileno())
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    finally:
        for tmp in tmps.values():
            if tmp.exists():
                tmp.unlink()
