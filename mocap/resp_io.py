"""Loaders of real respiratory traces, with errors that name the file and the line.

Two public formats (see ../shared/data/README.md; data are never copied into the project):

* ExtMarker (Krilavicius et al. 2013/2015): one external marker per CSV, ``;`` separator,
  DECIMAL COMMA, header ``Frame;Timestamp;x;y;z`` (names may be quoted), timestamp in ms
  (~10 Hz), positions in mm (z = superior-inferior), last row ``0;0;0;0;0`` as terminator
  (present in 9 of the 18 distributed files; optional unless ``require_terminator``).
  The recorded files contain a few corrupted time stamps (e.g. ``25,6`` between 12600 and 12800):
  the camera frame counter is intact and runs on a fixed clock (60 frames/s), so by default a
  time stamp that disagrees with the frame clock by more than half a frame is replaced by the
  frame-clock time and the line is reported in ``repaired_lines``; ``timestamps="strict"``
  refuses such a file instead.
* IntERAct / LARK liver SABR (Image-X Institute): PAIRED internal tumour trajectories
  ``<name>.txt`` (``t LR SI AP rot1 rot2 rot3``; s, mm, deg) and simultaneous external
  respiratory signal ``<name>_resp.txt`` (``t displacement_mm``), whitespace text, no header,
  uniformly sampled at 5 Hz.  These are the real internal/external pairs on which the
  deformation model of Schweikard et al. (2000) is validated.
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .io import TraceFileError, number_row, read_columns

EXTMARKER_HEADER = ("Frame", "Timestamp", "x", "y", "z")


class ExtMarkerTrace(NamedTuple):
    path: Path
    frame: np.ndarray            # (N,) camera frame numbers
    t: np.ndarray                # (N,) time (s) from the first row
    xyz: np.ndarray              # (N, 3) marker position (mm); z = superior-inferior
    repaired_lines: tuple[int, ...]  # lines whose time stamp was replaced by the frame clock


class InteractTrace(NamedTuple):
    name: str
    t: np.ndarray         # (N,) s
    internal: np.ndarray  # (N, 3) tumour LR, SI, AP (mm)
    rotation: np.ndarray  # (N, 3) deg
    external: np.ndarray  # (N,) external respiratory displacement (mm)


def _decimal_comma(path: Path, lineno: int, name: str, text: str) -> float:
    text = text.strip()
    if "." in text:
        raise TraceFileError(f"{path}, line {lineno}: column {name!r} = {text!r} has a decimal point; "
                             f"this format uses a decimal comma (e.g. '64,7')")
    try:
        v = float(text.replace(",", "."))
    except ValueError:
        raise TraceFileError(f"{path}, line {lineno}: column {name!r} = {text!r} is not a number") from None
    if not math.isfinite(v):
        raise TraceFileError(f"{path}, line {lineno}: column {name!r} = {text!r} is not finite")
    return v


def read_extmarker(path: str | Path, timestamps: str = "repair", min_rows: int = 10,
                   frame_tolerance: float = 0.5, require_terminator: bool = False) -> ExtMarkerTrace:
    """One ExtMarker CSV.  Refuses a wrong header, a wrong field count, non-numeric fields or a
    decimal point, rows after the ``0;0;0;0;0`` terminator (and, with ``require_terminator``,
    its absence: 9 of the 18 distributed files lack it), non-increasing frame numbers and
    (strict) time stamps off the frame clock by more than ``frame_tolerance`` frames."""
    path = Path(path)
    if timestamps not in ("repair", "strict"):
        raise ValueError(f"timestamps must be 'repair' or 'strict', got {timestamps!r}")
    if not path.is_file():
        raise TraceFileError(f"{path}: no such file")
    lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    if not lines:
        raise TraceFileError(f"{path}: the file is empty")
    header = tuple(h.strip().strip('"').strip() for h in lines[0].split(";"))
    if header != EXTMARKER_HEADER:
        raise TraceFileError(f"{path}, line 1: header {list(header)} is not {list(EXTMARKER_HEADER)} "
                             f"(';'-separated)")
    rows, line_of, terminated = [], [], False
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        if terminated:
            raise TraceFileError(f"{path}, line {lineno}: data after the '0;0;0;0;0' terminator")
        fields = line.split(";")
        if len(fields) != 5:
            raise TraceFileError(f"{path}, line {lineno}: {len(fields)} fields, the header has 5 "
                                 f"(is the separator ';'?)")
        vals = [_decimal_comma(path, lineno, n, f) for n, f in zip(EXTMARKER_HEADER, fields)]
        if all(v == 0.0 for v in vals) and rows:
            terminated = True
            continue
        if rows and vals[0] <= rows[-1][0]:
            raise TraceFileError(f"{path}, line {lineno}: frame {vals[0]:g} does not increase "
                                 f"(previous {rows[-1][0]:g})")
        rows.append(vals)
        line_of.append(lineno)
    if require_terminator and not terminated:
        raise TraceFileError(f"{path}, line {len(lines)}: no '0;0;0;0;0' terminator row; "
                             f"the file looks truncated")
    if len(rows) < min_rows:
        raise TraceFileError(f"{path}: {len(rows)} data rows, at least {min_rows} needed")
    data = np.asarray(rows, float)
    frame, ts = data[:, 0], data[:, 1]
    # Frame clock: ms per frame from the successive differences (robust median), offset likewise.
    ms_per_frame = float(np.median(np.diff(ts) / np.diff(frame)))
    if not ms_per_frame > 0:
        raise TraceFileError(f"{path}: time stamps do not increase with the frame number")
    clock = frame * ms_per_frame
    clock += float(np.median(ts - clock))
    bad = np.nonzero(np.abs(ts - clock) > frame_tolerance * ms_per_frame)[0]
    if bad.size and timestamps == "strict":
        k = int(bad[0])
        raise TraceFileError(f"{path}, line {line_of[k]}: time stamp {ts[k]:g} ms is off the frame "
                             f"clock ({clock[k]:.1f} ms at frame {frame[k]:g}); {bad.size} such row(s)")
    ts = np.where(np.abs(ts - clock) > frame_tolerance * ms_per_frame, clock, ts)
    if np.any(np.diff(ts) <= 0):
        k = int(np.nonzero(np.diff(ts) <= 0)[0][0]) + 1
        raise TraceFileError(f"{path}, line {line_of[k]}: time {ts[k]:g} ms does not increase")
    return ExtMarkerTrace(path, frame, (ts - ts[0]) * 1e-3, data[:, 2:5],
                          tuple(line_of[int(k)] for k in bad))


def extmarker_sessions(folder: str | Path) -> dict[str, list[Path]]:
    """ExtMarker files of ``folder`` grouped by session (the shared time-stamp prefix)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TraceFileError(f"{folder}: no such folder")
    out: dict[str, list[Path]] = {}
    for p in sorted(folder.glob("*.csv")):
        out.setdefault(p.name.split("-")[0], []).append(p)
    return out


def _read_table(path: Path, n_cols: int, what: str, rate_tol: float = 0.01) -> np.ndarray:
    if not path.is_file():
        raise TraceFileError(f"{path}: no such file")
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != n_cols:
            raise TraceFileError(f"{path}, line {lineno}: {len(fields)} fields, {what} needs {n_cols}")
        vals = number_row(path, lineno, fields, [f"field {j + 1}" for j in range(n_cols)],
                          rows[-1] if rows else None)
        rows.append(vals)
    if len(rows) < 4:
        raise TraceFileError(f"{path}: {len(rows)} data rows, at least 4 needed")
    data = np.asarray(rows, float)
    dt = np.diff(data[:, 0])
    med = float(np.median(dt))
    bad = np.nonzero(np.abs(dt - med) > rate_tol * med)[0]
    if bad.size:
        k = int(bad[0])
        raise TraceFileError(f"{path}, line {k + 2}: sample spacing {dt[k]:.6g} s differs from the "
                             f"median {med:.6g} s by more than {rate_tol:.0%}; the file must be uniformly sampled")
    return data


def read_interact(internal_path: str | Path, external_path: str | Path | None = None) -> InteractTrace:
    """One IntERAct pair: ``<name>.txt`` (internal) and ``<name>_resp.txt`` (external).

    Both files must share their time stamps (to 1 ms); the first mismatch is refused by line."""
    ip = Path(internal_path)
    ep = Path(external_path) if external_path is not None else ip.with_name(ip.stem + "_resp.txt")
    internal = _read_table(ip, 7, "an internal trace (t LR SI AP rot1 rot2 rot3)")
    external = _read_table(ep, 2, "an external trace (t displacement_mm)")
    if internal.shape[0] != external.shape[0]:
        n = min(internal.shape[0], external.shape[0])
        raise TraceFileError(f"{ep}: {external.shape[0]} rows but {ip} has {internal.shape[0]}; the "
                             f"pair must be simultaneous (first unmatched line {n + 1})")
    off = np.nonzero(np.abs(internal[:, 0] - external[:, 0]) > 1e-3)[0]
    if off.size:
        k = int(off[0])
        raise TraceFileError(f"{ep}, line {k + 1}: time {external[k, 0]:g} s differs from {ip} line "
                             f"{k + 1} ({internal[k, 0]:g} s); the pair must share time stamps")
    return InteractTrace(ip.stem, internal[:, 0], internal[:, 1:4], internal[:, 4:7], external[:, 1])


def interact_pairs(folder: str | Path, dedupe: bool = True) -> list[Path]:
    """Internal-trace paths of ``folder`` that have a ``_resp.txt`` partner, sorted by name.

    ``dedupe`` drops a pair whose internal file is byte-identical to an earlier one (the
    repository ships ``Test_motion_113`` as a copy of ``5.Mean_complexity_high_motion_113``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TraceFileError(f"{folder}: no such folder")
    out, seen = [], set()
    for p in sorted(folder.glob("*.txt")):
        if p.stem.endswith("_resp") or not p.with_name(p.stem + "_resp.txt").is_file():
            continue
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        if dedupe and digest in seen:
            continue
        seen.add(digest)
        out.append(p)
    return out


class PairedRecording(NamedTuple):
    """A user's paired recording: time, external and internal columns (names without prefix)."""

    path: Path
    t: np.ndarray              # (N,) s, strictly increasing
    external: np.ndarray       # (N, E) external columns ``ext_*``
    internal: np.ndarray       # (N, I) internal columns ``int_*``
    ext_names: tuple[str, ...]
    int_names: tuple[str, ...]


def read_paired_csv(path: str | Path, min_rows: int = 4) -> PairedRecording:
    """A CSV with a header: ``t``, external columns named ``ext_*`` and internal ones ``int_*``
    (other columns are ignored).  Refuses, naming file and line, a missing ``t``/``ext_*``/
    ``int_*`` column, a row with the wrong field count, NaN/inf/non-numeric fields and
    non-increasing time (``mocap.io.read_columns``)."""
    import csv

    path = Path(path)
    if not path.is_file():
        raise TraceFileError(f"{path}: no such file")
    with path.open(newline="") as fh:
        try:
            header = [h.strip() for h in next(csv.reader(fh))]
        except StopIteration:
            raise TraceFileError(f"{path}: the file is empty") from None
    ext = tuple(h for h in header if h.startswith("ext_"))
    intl = tuple(h for h in header if h.startswith("int_"))
    if "t" not in header or not ext or not intl:
        raise TraceFileError(f"{path}, line 1: header {header} needs a column 't', at least one "
                             f"'ext_*' (external) and at least one 'int_*' (internal) column")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise TraceFileError(f"{path}, line 1: duplicated column(s) {dup}")
    cols = read_columns(path, ("t", *ext, *intl), min_rows=min_rows)
    return PairedRecording(path, cols["t"], np.stack([cols[c] for c in ext], 1),
                           np.stack([cols[c] for c in intl], 1), ext, intl)
