"""Loaders of real respiratory traces, with errors that name the file and the line.

Two public formats (see ../shared/data/README.md; data are never copied into the project):

* ExtMarker (Krilavicius et al. 2013/2015): one external marker per CSV, ``;`` separator,
  DECIMAL COMMA, header ``Frame;Timestamp;x;y;z`` (names may be quoted), timestamp in ms
  (~10 Hz), positions in mm (z = superior-inferior), last row ``0;0;0;0;0`` as terminator
  (present in 9 of the 18 distributed files; optional unless ``require_terminator``).
  The recorded files contain a few corrupted time stamps (e.g. ``25,6`` between 12600 and 12800):
  the camera frame counter is intact and runs on a fixed clock (60 frames/s), so by default a
  time stamp that disagrees with the frame clock by more than half a frame is replaced by the
  frame-clock time, the line is reported in ``repaired_lines`` and a ``TraceWarning`` says how
  many were replaced; ``timestamps="strict"`` refuses such a file instead.
* IntERAct / LARK liver SABR (Image-X Institute): PAIRED internal tumour trajectories
  ``<name>.txt`` (``t LR SI AP rot1 rot2 rot3``; s, mm, deg) and simultaneous external
  respiratory signal ``<name>_resp.txt`` (``t displacement_mm``), whitespace text, no header
  (one leading line of column names is accepted), uniformly sampled at 5 Hz.  An internal file
  of 4 columns (``t LR SI AP``, no rotations) is accepted too; a dropped sample or two is filled
  in (``mocap.io.fill_dropouts``: at most ``MAX_MISSING`` in a row, marked in
  ``InteractTrace.measured``, said in a ``TraceWarning``).  These are the real
  internal/external pairs on which the deformation model of Schweikard et al. (2000) is
  validated.  The two streams are aligned by their time stamps (``align_pair``): the internal
  stream is the reference grid, both are cut to their common span, and the external one is
  linearly interpolated onto the internal times where the grids differ; what was trimmed or
  resampled is returned in ``InteractTrace.alignment`` and said in a ``TraceWarning``.

Every reader accepts a UTF-8 byte-order mark, comment lines (``#``), quoted header names,
blank lines and CRLF, and refuses binary data, rows of only separators and physically impossible
values (positions beyond 1000 mm, ``mocap.io.POSITION``; rotations beyond 360 deg; ExtMarker
camera coordinates beyond 10 m) with file and line (``mocap.io``).
"""
from __future__ import annotations

import hashlib
import math
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .io import (ANGLE, CAMERA, MAX_MISSING, POSITION, Regular, TraceFileError, TraceWarning,
                 check_span, fill_dropouts, is_comment, number_row, read_lines, read_table,
                 split_fields, table_columns)

EXTMARKER_HEADER = ("Frame", "Timestamp", "x", "y", "z")


class ExtMarkerTrace(NamedTuple):
    path: Path
    frame: np.ndarray            # (N,) camera frame numbers
    t: np.ndarray                # (N,) time (s) from the first row
    xyz: np.ndarray              # (N, 3) marker position (mm); z = superior-inferior
    repaired_lines: tuple[int, ...]  # lines whose time stamp was replaced by the frame clock


class PairAlignment(NamedTuple):
    """How the two streams of a pair were put on one time grid (``align_pair``)."""

    reference: str                    # the stream whose time stamps are the output grid
    span_s: tuple[float, float]       # common span of the two streams (s)
    internal_trimmed: int             # internal samples outside the common span, dropped
    external_trimmed: int             # external samples outside the common span, dropped
    #                                   (an interpolation may still use one as the end neighbour)
    external_resampled: int           # output samples whose external value is interpolated
    reason: str                       # one line: what was done and why ("" if nothing)

    @property
    def changed(self) -> bool:
        return bool(self.internal_trimmed or self.external_trimmed or self.external_resampled)

    def as_dict(self) -> dict:
        return {"reference": self.reference, "span_s": [float(v) for v in self.span_s],
                "internal_trimmed": int(self.internal_trimmed),
                "external_trimmed": int(self.external_trimmed),
                "external_resampled": int(self.external_resampled), "reason": self.reason}


class InteractTrace(NamedTuple):
    name: str
    t: np.ndarray         # (N,) s, the internal stream's time stamps inside the common span
    internal: np.ndarray  # (N, 3) tumour LR, SI, AP (mm)
    rotation: np.ndarray  # (N, 3) deg; NaN when the internal file has no rotation columns
    external: np.ndarray  # (N,) external respiratory displacement (mm), on the internal grid
    alignment: PairAlignment | None = None
    measured: np.ndarray | None = None  # (N,) bool: False at an internal sample filled in
    #                                     (a dropped frame, ``fill_dropouts``); None: all recorded


def _decimal_comma(path: Path, lineno: int, name: str, text: str, limit=None) -> float:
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
    if limit is not None and abs(v) > limit.bound:
        raise TraceFileError(f"{path}, line {lineno}: column {name!r} = {text!r} is beyond "
                             f"±{limit.bound:g} {limit.unit}; {limit.why}")
    return v


def read_extmarker(path: str | Path, timestamps: str = "repair", min_rows: int = 10,
                   frame_tolerance: float = 0.5, require_terminator: bool = False) -> ExtMarkerTrace:
    """One ExtMarker CSV.  Refuses a wrong header, a wrong field count, non-numeric fields or a
    decimal point, rows after the ``0;0;0;0;0`` terminator (and, with ``require_terminator``,
    its absence: 9 of the 18 distributed files lack it), non-increasing frame numbers, camera
    coordinates beyond ±10 m (``mocap.io.CAMERA``) and (strict) time stamps off the frame clock
    by more than ``frame_tolerance`` frames.  Accepts a byte-order mark, comment lines and a
    trailing ``;``."""
    path = Path(path)
    if timestamps not in ("repair", "strict"):
        raise ValueError(f"timestamps must be 'repair' or 'strict', got {timestamps!r}")
    lines = read_lines(path)
    body = [(n, line) for n, line in enumerate(lines, start=1) if line.strip() and not is_comment(line)]
    if not body:
        raise TraceFileError(f"{path}: the file is empty")
    (head_no, head), body = body[0], body[1:]
    header = split_fields(head, ";")
    if len(header) == 6 and header[-1] == "":
        header = header[:-1]
    if tuple(header) != EXTMARKER_HEADER:
        raise TraceFileError(f"{path}, line {head_no}: header {header} is not {list(EXTMARKER_HEADER)} "
                             f"(';'-separated)")
    limits = (None, None, CAMERA, CAMERA, CAMERA)
    rows, line_of, terminated, last = [], [], False, head_no
    for lineno, line in body:
        last = lineno
        if terminated:
            raise TraceFileError(f"{path}, line {lineno}: data after the '0;0;0;0;0' terminator")
        fields = split_fields(line, ";")
        if all(f == "" for f in fields):
            raise TraceFileError(f"{path}, line {lineno}: {line.strip()!r} is a row of only "
                                 f"separators, no values; remove it")
        if len(fields) == 6 and fields[-1] == "":
            fields = fields[:-1]
        if len(fields) != 5:
            raise TraceFileError(f"{path}, line {lineno}: {len(fields)} fields, the header has 5 "
                                 f"(is the separator ';'?)")
        vals = [_decimal_comma(path, lineno, n, f, lim) for n, f, lim in zip(EXTMARKER_HEADER, fields, limits)]
        if all(v == 0.0 for v in vals) and rows:
            terminated = True
            continue
        if rows and vals[0] <= rows[-1][0]:
            raise TraceFileError(f"{path}, line {lineno}: frame {vals[0]:g} does not increase "
                                 f"(previous {rows[-1][0]:g})")
        rows.append(vals)
        line_of.append(lineno)
    if require_terminator and not terminated:
        raise TraceFileError(f"{path}, line {last}: no '0;0;0;0;0' terminator row; "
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
    check_span(path, ts, line_of, scale_s=1e-3)
    repaired = tuple(line_of[int(k)] for k in bad)
    if repaired:
        shown = ", ".join(str(n) for n in repaired[:5]) + (", ..." if len(repaired) > 5 else "")
        warnings.warn(f"{path}: {len(repaired)} time stamp(s) off the camera frame clock replaced by "
                      f"the frame-clock time (line(s) {shown}); timestamps='strict' refuses them",
                      TraceWarning, stacklevel=2)
    return ExtMarkerTrace(path, frame, (ts - ts[0]) * 1e-3, data[:, 2:5], repaired)


def extmarker_sessions(folder: str | Path) -> dict[str, list[Path]]:
    """ExtMarker files of ``folder`` grouped by session (the shared time-stamp prefix)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TraceFileError(f"{folder}: no such folder")
    out: dict[str, list[Path]] = {}
    for p in sorted(folder.glob("*.csv")):
        out.setdefault(p.name.split("-")[0], []).append(p)
    return out


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_table(path: Path, limits: tuple, what: str, n_optional: int = 0,
                max_missing: int = MAX_MISSING) -> tuple[Regular, list[int]]:
    """(the table on its sample clock, file line of each recorded row) of a whitespace table of
    ``len(limits)`` columns, of which the last ``n_optional`` may be absent (NaN then).

    One leading line of names (no field a number, quotes allowed) is taken as a header.  Dropped
    samples (at most ``max_missing`` in a row) are filled in (``mocap.io.fill_dropouts``)."""
    n_cols = len(limits)
    rows, lines, header_seen, width = [], [], False, None
    for lineno, line in enumerate(read_lines(path), start=1):
        if is_comment(line):
            continue
        fields = [f.strip('"') for f in line.split()]
        if not fields:
            continue
        if not rows and not header_seen and not any(_is_float(f) for f in fields):
            header_seen = True  # one line of column names before the data
            continue
        allowed = (n_cols - n_optional, n_cols) if n_optional else (n_cols,)
        if len(fields) not in allowed or (width is not None and len(fields) != width):
            hint = " (this format is whitespace-separated)" if ("," in line or ";" in line) else ""
            need = " or ".join(str(a) for a in allowed) if width is None else f"{width}, as line {lines[0]}"
            raise TraceFileError(f"{path}, line {lineno}: {len(fields)} fields, {what} needs "
                                 f"{need}{hint}")
        width = len(fields)
        vals = number_row(path, lineno, fields, [f"field {j + 1}" for j in range(width)],
                          rows[-1] if rows else None, limits[:width])
        rows.append(vals + [math.nan] * (n_cols - width))
        lines.append(lineno)
    if len(rows) < 4:
        raise TraceFileError(f"{path}: {len(rows)} data rows, at least 4 needed")
    data = np.asarray(rows, float)
    check_span(path, data[:, 0], lines)
    check_rate(path, data[:, 0])
    return fill_dropouts(path, data[:, 0], data[:, 1:], lines, max_missing), lines


#: Sample rates of a respiratory trace (Hz): at least one sample a second to resolve breathing
#: (~0.2-0.5 Hz); above 10 kHz no tracker records (a time column in other units shows up so).
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 10000.0


def check_rate(path, t: np.ndarray) -> None:
    """Refuse a respiratory trace whose median sample rate lies outside [MIN_RATE_HZ, MAX_RATE_HZ]."""
    med = float(np.median(np.diff(t)))
    if not MIN_RATE_HZ <= 1.0 / med <= MAX_RATE_HZ:
        raise TraceFileError(f"{path}: time stamps {med:.6g} s apart (median) give a sample rate of "
                             f"{1.0 / med:.6g} Hz; allowed {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz to "
                             f"resolve breathing -- is the time column in seconds?")


#: How much sparser than the internal stream the external one may be and still be interpolated
#: onto its times (the IntERAct pairs share one grid; a gross mismatch is a unit error).
MAX_UPSAMPLING = 2.0


def align_pair(t_int: np.ndarray, t_ext: np.ndarray, ext: np.ndarray, internal_path, external_path,
               lines_int=None, lines_ext=None, tol_s: float = 1e-3, min_samples: int = 4):
    """Put an external stream onto the internal stream's time grid.

    The internal stream is the reference (its samples are the measured truth; only the external
    signal is resampled).  Both are cut to their common span [max(starts), min(ends)] (time
    stamps within ``tol_s`` of an end count as inside); where the external time stamps equal the
    internal ones (to ``tol_s``) the values are used as they are, otherwise the external signal
    is linearly interpolated at the internal times.  Returns (mask of the kept internal samples,
    external values on them (n_kept, ...), ``PairAlignment``).  Refuses, naming both files and
    their first/last lines, streams that do not overlap over ``min_samples`` internal samples, and
    an external stream more than ``MAX_UPSAMPLING`` times sparser than the internal one in the
    common span (a time unit error, such as milliseconds, shows up so).
    Both time arrays must already be finite and strictly increasing (the readers check that)."""
    t_int, t_ext = np.asarray(t_int, float), np.asarray(t_ext, float)
    lines_int = list(range(1, t_int.size + 1)) if lines_int is None else list(lines_int)
    lines_ext = list(range(1, t_ext.size + 1)) if lines_ext is None else list(lines_ext)
    lo, hi = max(t_int[0], t_ext[0]), min(t_int[-1], t_ext[-1])
    keep = (t_int >= lo - tol_s) & (t_int <= hi + tol_s)
    if hi < lo or keep.sum() < min_samples:
        raise TraceFileError(
            f"{external_path}, lines {lines_ext[0]}-{lines_ext[-1]}: times {t_ext[0]:g} to "
            f"{t_ext[-1]:g} s and {internal_path}, lines {lines_int[0]}-{lines_int[-1]}: times "
            f"{t_int[0]:g} to {t_int[-1]:g} s overlap in {int(keep.sum())} internal sample(s); "
            f"at least {min_samples} needed: the pair must be simultaneous")
    keep_e = (t_ext >= lo - tol_s) & (t_ext <= hi + tol_s)
    ti, te, ve = t_int[keep], t_ext[keep_e], ext[keep_e]
    same = te.size == ti.size and bool(np.all(np.abs(te - ti) <= tol_s))
    n_trim_i, n_trim_e = int((~keep).sum()), int((~keep_e).sum())
    if same:
        on_grid, n_res = ve, 0
    elif te.size < max(min_samples, ti.size / MAX_UPSAMPLING):
        med = lambda t: float(np.median(np.diff(t))) if t.size > 1 else float("nan")  # noqa: E731
        raise TraceFileError(
            f"{external_path}, lines {lines_ext[0]}-{lines_ext[-1]}: {te.size} external sample(s) "
            f"(median spacing {med(t_ext):.6g} s) in the common span {lo:g} to {hi:g} s against "
            f"{ti.size} internal ones (median spacing {med(t_int):.6g} s, {internal_path}); the "
            f"external stream may be at most {MAX_UPSAMPLING:g}x sparser than the internal one to "
            f"be interpolated onto it (are both files' times in seconds?)")
    else:  # every kept internal time lies inside the external range: interpolation, never extrapolation
        flat = np.asarray(ext, float).reshape(t_ext.size, -1)
        on_grid = np.stack([np.interp(ti, t_ext, flat[:, j]) for j in range(flat.shape[1])], 1)
        on_grid = on_grid.reshape((ti.size,) + np.shape(ext)[1:])
        n_res = int(ti.size)
    parts = []
    if n_trim_i or n_trim_e:
        parts.append(f"common span {lo:g} to {hi:g} s: {n_trim_i} internal and {n_trim_e} external "
                     f"sample(s) outside it dropped")
    if n_res:
        parts.append(f"time stamps differ: the external signal is linearly interpolated at the "
                     f"{n_res} internal time stamps (internal = reference grid)")
    reason = "; ".join(parts)
    return keep, on_grid, PairAlignment("internal", (float(lo), float(hi)), n_trim_i, n_trim_e,
                                        n_res, reason)


def read_interact(internal_path: str | Path, external_path: str | Path | None = None,
                  max_missing: int = MAX_MISSING) -> InteractTrace:
    """One IntERAct pair: ``<name>.txt`` (internal) and ``<name>_resp.txt`` (external).

    Each file is checked on its own (field count, finite numbers, increasing time on a uniform
    clock from 1 Hz to 10 kHz, dropped samples at most ``MAX_MISSING`` in a row -- filled in and,
    for the internal stream, marked ``measured = False`` --, positions within ±1000 mm and
    rotations within ±360 deg); the pair is then aligned by time
    stamp (``align_pair``: internal = reference grid, common span, external linearly
    interpolated where the grids differ).  What was trimmed or resampled is in ``alignment`` and
    in a ``TraceWarning`` naming both files; streams that do not overlap are refused."""
    ip = Path(internal_path)
    ep = Path(external_path) if external_path is not None else ip.with_name(ip.stem + "_resp.txt")
    internal, li = _read_table(ip, (None, POSITION, POSITION, POSITION, ANGLE, ANGLE, ANGLE),
                               "an internal trace (t LR SI AP [rot1 rot2 rot3])", n_optional=3,
                               max_missing=max_missing)
    external, le = _read_table(ep, (None, POSITION), "an external trace (t displacement_mm)",
                               max_missing=max_missing)
    for p, reg in ((ip, internal), (ep, external)):
        if reg.reason:
            warnings.warn(f"{p}: {reg.reason}", TraceWarning, stacklevel=2)
    keep, ext, al = align_pair(internal.t, external.t, external.values[:, 0], ip, ep,
                               internal.clock_lines(li), external.clock_lines(le))
    if al.changed:
        warnings.warn(f"{ep} with {ip}: {al.reason}", TraceWarning, stacklevel=2)
    vals = internal.values[keep]
    return InteractTrace(ip.stem, internal.t[keep], vals[:, 0:3], vals[:, 3:6], ext, al,
                         internal.measured[keep])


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
    measured: np.ndarray | None = None  # (N,) bool: False at a sample filled in (a dropped frame)


def read_paired_csv(path: str | Path, min_rows: int = 4, max_missing: int = MAX_MISSING) -> PairedRecording:
    """A CSV with a header: ``t``, external columns named ``ext_*`` and internal ones ``int_*``
    (other columns are ignored).  Refuses, naming file and line, a missing ``t``/``ext_*``/
    ``int_*`` column, a row with the wrong field count, NaN/inf/non-numeric fields, positions
    beyond ±1000 mm, a sample rate outside 1 Hz to 10 kHz (``check_rate``), non-increasing or
    non-uniform time (the models count the IR samples in
    seconds, so a gap would stretch them; ``mocap.io.fill_dropouts`` fills in at most
    ``max_missing`` dropped samples in a row, marked in ``measured`` and said in a
    ``TraceWarning``); accepts what
    ``mocap.io.read_table`` accepts (byte-order mark, comments, quoted names, trailing comma)."""
    table = read_table(path)
    header = list(table.header)
    ext = tuple(h for h in header if h.startswith("ext_"))
    intl = tuple(h for h in header if h.startswith("int_"))
    if "t" not in header or not ext or not intl:
        raise TraceFileError(f"{table.path}, line {table.header_line}: header {header} needs a column "
                             f"'t', at least one 'ext_*' (external) and at least one 'int_*' "
                             f"(internal) column")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise TraceFileError(f"{table.path}, line {table.header_line}: duplicated column(s) {dup}")
    cols = table_columns(table, ("t", *ext, *intl), min_rows=min_rows)
    check_rate(table.path, cols["t"])
    reg = fill_dropouts(table.path, cols["t"], np.stack([cols[c] for c in (*ext, *intl)], 1),
                        table.lines, max_missing)
    if reg.reason:
        warnings.warn(f"{table.path}: {reg.reason}", TraceWarning, stacklevel=2)
    return PairedRecording(table.path, reg.t, reg.values[:, :len(ext)], reg.values[:, len(ext):],
                           ext, intl, reg.measured)
