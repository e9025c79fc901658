"""The one shape every study has, and what the run skeleton hands it.

A study module under ``experiments/studies/`` defines ``STUDY = Study(...)``: its config class
(a frozen dataclass extending ``schema.Common``), a ``run(cfg, ctx) -> Results`` that computes,
and a ``plot(files) -> [paths]`` that draws from the written result files only (so ``mocomp plot``
redraws any finished result).  It owns no parser, digest, store or writer: reading the TOML,
``--set``, validation, the content digest of its inputs, the resumable store, atomic publishing
of the whole result set, progress and plots are the skeleton's (``experiments.runner``).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd


@dataclass
class Results:
    """What a study's ``run`` returns; the skeleton writes it as ``<name><suffix>.<ext>``.

    ``tables``: suffix -> DataFrame, written as CSV (``%.6g`` floats, LF line ends); ``""`` is
    the main table (printed by the CLI and compared with the committed reference).
    ``arrays``: suffix -> {key: array}, written as NPZ.  ``meta``: extra keys of ``<name>.json``
    (beside kind, config, digest, inputs and environment, which the skeleton adds).
    ``files``: suffix with extension -> writer(path) for anything else.
    """

    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    arrays: dict[str, dict] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    files: dict[str, Callable[[Path], None]] = field(default_factory=dict)
    summary: pd.DataFrame | None = None  # what the CLI prints (default: the main table)

    @property
    def table(self) -> pd.DataFrame:
        if self.summary is not None:
            return self.summary
        return self.tables.get("", next(iter(self.tables.values()), pd.DataFrame()))


@dataclass(frozen=True)
class ResultFiles:
    """A written result set: ``<folder>/<name>*``; plots read it and write beside it."""

    folder: Path
    name: str
    out: Path | None = None  # where plots go (default: ``folder``)

    def path(self, suffix: str, ext: str) -> Path:
        return Path(self.folder) / f"{self.name}{suffix}.{ext}"

    def plot_path(self, suffix: str = "") -> Path:
        return Path(self.out or self.folder) / f"{self.name}{suffix}.png"

    def table(self, suffix: str = "") -> pd.DataFrame:
        return pd.read_csv(self.path(suffix, "csv"))

    def has(self, suffix: str, ext: str) -> bool:
        return self.path(suffix, ext).exists()

    def arrays(self, suffix: str) -> dict:
        with np.load(self.path(suffix, "npz")) as f:
            return {k: f[k] for k in f.files}

    @property
    def meta(self) -> dict:
        return json.loads(self.path("", "json").read_text())

    @property
    def title(self) -> str:
        return self.meta.get("config", {}).get("title", "")


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class RunContext:
    """What a running study gets from the skeleton.

    ``store``: the resumable piece store (``experiments.checkpoint.ChunkStore``); ``piece`` wraps
    it with a progress line (elapsed time and an estimate of what is left once ``expect`` has
    told how many pieces there are; ``first_piece`` is called after the first one's line: the
    run skeleton starts the plots' warm-up there).  ``dtype``: the jnp dtype of the run.  ``rel``: a path as it
    is recorded in results (relative to the data root or the working folder).
    """

    name: str
    store: Any
    dtype: Any
    out_dir: Path
    log: Callable[[str], None] = _stderr
    n_devices: int | None = None
    rel: Callable[[Any], str] = str
    first_piece: Callable[[], None] = lambda: None  # called once, after the first piece's line
    _total: int = 0
    _done: int = 0
    _computed: int = 0
    _compute_s: float = 0.0
    _t0: float = field(default_factory=time.perf_counter)

    def expect(self, n_pieces: int) -> None:
        """Announce how many pieces the run has (for the estimate of the time left)."""
        self._total = int(n_pieces)
        self.log(f"[{self.name}] {self._total} piece(s) to compute or reuse")

    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def progress(self, label: str, what: str = "") -> None:
        """One progress line: label, what happened, done/total, elapsed, time left."""
        self._done += 1
        parts = [f"[{self.name}] {label}" + (f": {what}" if what else "")]
        if self._total:
            parts.append(f"{self._done}/{self._total}")
        parts.append(f"elapsed {self.elapsed():.1f} s")
        left = self._total - self._done
        if self._total and self._computed and left > 0:
            parts.append(f"about {left * self._compute_s / self._computed:.0f} s left")
        self.log(parts[0] + " (" + ", ".join(parts[1:]) + ")")
        if self._done == 1:
            self.first_piece()

    def piece(self, key: str, compute: Callable[[], dict], label: str | None = None) -> dict:
        """The saved piece ``key`` or ``compute()`` saved; logs one progress line."""
        t0 = time.perf_counter()
        arrays, reused = self.store.load_or_compute(key, compute)
        if not reused:
            self._computed += 1
            self._compute_s += time.perf_counter() - t0
        self.progress(label or key, "reused" if reused else f"{time.perf_counter() - t0:.2f} s")
        return arrays


@dataclass(frozen=True)
class Study:
    """A registered study kind (``kind = "..."`` in its TOML file)."""

    kind: str
    config: type
    run: Callable[[Any, RunContext], Results]
    plot: Callable[[ResultFiles], list]
    doc: str
    trials_key: str                               # dotted key of the Monte Carlo size
    tiny: tuple[str, ...] = ()                    # --set items for a tiny run (registry test)
    validate: Callable[[Any], None] = lambda cfg: None
    inputs: Callable[[Any], list] = lambda cfg: []  # data files whose content keys the digest
    reserved: Callable[[Any], dict] = lambda cfg: {}  # key -> why --set may not change it
    shardable: bool = False                       # trials sharded over devices (--devices)

    @property
    def summary(self) -> str:
        return self.doc.strip().splitlines()[0]
