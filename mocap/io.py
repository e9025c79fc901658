"""Readers for user-supplied motion files, with errors that name the file and the line.

Every reader of the project goes through ``read_lines`` and ``number_row``, so all of them accept
what real exports contain and refuse the same nonsense the same way:

* accepted: a UTF-8 byte-order mark, UTF-16 text with its byte-order mark, CRLF / CR / LF line
  ends, blank lines, comment lines (first non-blank character ``#``, anywhere), quoted header
  names with spaces around them (``"t", "z"``) and a trailing delimiter (``t,z,`` / ``0.1,2.5,``);
* refused with file and line (``TraceFileError``): binary data (a NUL byte, bytes that are not
  UTF-8), a row of only delimiters (``,``), non-numeric / NaN / infinite fields, time stamps that
  do not increase or span more than ``MAX_SPAN_S``, and physically impossible values: a position
  beyond ``POSITION.bound`` = 1000 mm (1 m) from the origin of its axis, which no breathing or
  heart motion reaches.

Dropped frames and jitter: a time series is sampled on a fixed clock, and a real export may miss
a sample or two and stamp the others a little off the clock.  ``fill_dropouts`` takes spacings
within ``JITTER_TOL`` (25 %) of a whole number of clock intervals as on the clock, bridges runs of
at most ``MAX_MISSING`` missing samples by linear interpolation, marks them
(``Regular.measured``) and says both; any other irregular spacing, or a longer gap, is refused
with the line.
"""
from __future__ import annotations

import codecs
import csv
import math
import re
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np


class TraceFileError(ValueError):
    """A motion file that cannot be used; the message names the file and the line."""


class TraceWarning(UserWarning):
    """A reader changed or dropped something (trimmed, resampled, dropped intervals); the
    message names the file and the count."""


class Limit(NamedTuple):
    """A physical bound on the magnitude of a field: |value| <= bound (unit)."""

    bound: float
    unit: str
    why: str


#: Positions and displacements of the tracked motions (mm).
POSITION = Limit(1000.0, "mm", "a position beyond 1 m is physically impossible for these motions")
#: Rotations (deg).
ANGLE = Limit(360.0, "deg", "a rotation beyond one full turn is physically impossible here")
#: Absolute camera coordinates of an optical tracker (mm).
CAMERA = Limit(10000.0, "mm", "a marker beyond 10 m lies outside any optical tracker's working volume")
#: Longest span of one recording (s): 1e6 s = 11.6 days of continuous sampling.
MAX_SPAN_S = 1e6

_LINE_END = re.compile(r"\r\n|\n|\r")


def read_lines(path: str | Path) -> list[str]:
    """The text lines of ``path`` (line i of the list is line i + 1 of the file), byte-order mark
    removed.  Refuses a missing file and binary data (NUL bytes, invalid UTF-8) by line."""
    path = Path(path)
    if not path.is_file():
        raise TraceFileError(f"{path}: no such file")
    raw = path.read_bytes()
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        try:
            text = raw.decode("utf-16")
        except UnicodeDecodeError as e:
            raise TraceFileError(f"{path}: starts with a UTF-16 byte-order mark but is not valid "
                                 f"UTF-16 text ({e.reason})") from None
    else:
        if raw.startswith(codecs.BOM_UTF8):
            raw = raw[len(codecs.BOM_UTF8):]
        nul = raw.find(b"\x00")
        if nul >= 0:
            line = raw.count(b"\n", 0, nul) + 1
            raise TraceFileError(f"{path}, line {line}: a NUL byte; this is binary data, not a "
                                 f"text file")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            line = raw.count(b"\n", 0, e.start) + 1
            col = e.start - (raw.rfind(b"\n", 0, e.start) + 1) + 1
            raise TraceFileError(f"{path}, line {line}: byte 0x{raw[e.start]:02x} at column {col} is "
                                 f"not UTF-8 text; is this a binary file? (save text files as "
                                 f"UTF-8)") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    return _LINE_END.split(text)


def is_comment(line: str) -> bool:
    """A comment line: its first non-blank character is ``#``."""
    return line.lstrip().startswith("#")


def split_fields(line: str, delimiter: str = ",") -> list[str]:
    """The fields of one delimited line: quotes removed, blanks around each field stripped."""
    row = next(csv.reader([line], delimiter=delimiter, skipinitialspace=True), [])
    return [f.strip().strip('"').strip() for f in row]


class Table(NamedTuple):
    """The text of a delimited file with a header: fields as strings, with their line numbers."""

    path: Path
    header: tuple[str, ...]
    header_line: int
    rows: list[list[str]]    # data rows (``table_columns`` checks each has len(header) fields)
    lines: list[int]         # 1-based file line of each row


def read_table(path: str | Path, delimiter: str = ",") -> Table:
    """A delimited text file whose first non-blank, non-comment line is the header.

    Skips blank and comment lines; drops one trailing empty field (trailing delimiter) of the
    header and of each row that has one field more than the header; refuses a row of only
    delimiters, naming the line.  Field counts are checked by ``table_columns``, after the
    header's columns."""
    path = Path(path)
    header, header_line, rows, lines = None, 0, [], []
    for lineno, line in enumerate(read_lines(path), start=1):
        if not line.strip() or is_comment(line):
            continue
        fields = split_fields(line, delimiter)
        if header is None:
            if len(fields) > 1 and fields[-1] == "":
                fields = fields[:-1]
            header, header_line = tuple(fields), lineno
            continue
        if all(f == "" for f in fields):
            raise TraceFileError(f"{path}, line {lineno}: {line.strip()!r} is a row of only "
                                 f"delimiters, no values; remove it")
        if len(fields) == len(header) + 1 and fields[-1] == "":
            fields = fields[:-1]
        rows.append(fields)
        lines.append(lineno)
    if header is None:
        raise TraceFileError(f"{path}: the file is empty (no header line)")
    return Table(path, header, header_line, rows, lines)


def number_row(path: Path, lineno: int, fields, labels, previous: list | None,
               limits: Sequence[Limit | None] | None = None) -> list[float]:
    """The fields of one data row as finite floats, the first (time) above ``previous[0]`` and
    each within its ``limits`` entry (None: no bound); otherwise a TraceFileError naming the
    file, the line and the field (``labels``)."""
    vals = []
    limits = limits if limits is not None else [None] * len(labels)
    for label, text, lim in zip(labels, fields, limits):
        text = text.strip()
        try:
            v = float(text)
        except ValueError:
            hint = ""
            if re.fullmatch(r"[+-]?\d+,\d+", text):
                hint = " (a decimal comma was seen; this format uses a decimal point)"
            raise TraceFileError(f"{path}, line {lineno}: {label} = {text!r} is not a number{hint}") from None
        if not math.isfinite(v):
            raise TraceFileError(f"{path}, line {lineno}: {label} = {text!r} is not finite")
        if lim is not None and abs(v) > lim.bound:
            raise TraceFileError(f"{path}, line {lineno}: {label} = {text!r} is beyond "
                                 f"±{lim.bound:g} {lim.unit}; {lim.why}")
        vals.append(v)
    if previous and vals[0] <= previous[0]:
        raise TraceFileError(f"{path}, line {lineno}: time {vals[0]} does not increase "
                             f"(previous {previous[0]})")
    return vals


def check_span(path: Path, t: np.ndarray, lines: Sequence[int], scale_s: float = 1.0) -> None:
    """Refuse a time stamp more than ``MAX_SPAN_S`` after the first (``t * scale_s`` in s)."""
    span = (np.asarray(t, float) - float(t[0])) * scale_s
    bad = np.flatnonzero(span > MAX_SPAN_S)
    if bad.size:
        k = int(bad[0])
        raise TraceFileError(f"{path}, line {lines[k]}: time {t[k]:g} lies {span[k]:.3g} s after the "
                             f"first sample; one recording spans at most {MAX_SPAN_S:g} s (11.6 days)")


def table_columns(table: Table, columns: tuple[str, ...], min_rows: int = 2, uniform: bool = False,
                  limit: Limit | None = POSITION) -> dict[str, np.ndarray]:
    """Numeric columns ``columns`` of a ``Table``; the first is time (s), the others are bounded
    by ``limit`` (default ``POSITION``: |value| <= 1000 mm)."""
    path, header = table.path, list(table.header)
    missing = [c for c in columns if c not in header]
    if missing:
        hint = ""
        if len(header) == 1 and any(d in header[0] for d in ";\t"):
            hint = " (the separator must be ',')"
        raise TraceFileError(f"{path}, line {table.header_line}: missing column(s) {missing}; header "
                             f"is {header}, needed {list(columns)}{hint}")
    dup = sorted({c for c in columns if header.count(c) > 1})
    if dup:
        raise TraceFileError(f"{path}, line {table.header_line}: duplicated column(s) {dup}")
    idx = [header.index(c) for c in columns]
    labels = [f"column {c!r}" for c in columns]
    limits = [None] + [limit] * (len(columns) - 1)
    rows: list[list[float]] = []
    for lineno, row in zip(table.lines, table.rows):
        if len(row) != len(header):
            raise TraceFileError(f"{path}, line {lineno}: {len(row)} fields, the header has {len(header)}")
        rows.append(number_row(path, lineno, [row[i] for i in idx], labels,
                               rows[-1] if rows else None, limits))
    if len(rows) < min_rows:
        raise TraceFileError(f"{path}: {len(rows)} data rows, at least {min_rows} needed")
    data = np.asarray(rows, float)
    check_span(path, data[:, 0], table.lines)
    if uniform:
        fill_dropouts(path, data[:, 0], data[:, 1:], table.lines, max_missing=0, tol=QUIET_JITTER)
    return {c: data[:, j] for j, c in enumerate(columns)}


#: The longest run of consecutive missing samples (dropped frames) the readers bridge by
#: default; ``MAX_MISSING_RANGE`` is what a user may ask for (``mocomp predict / correlate
#: --max-missing``).
MAX_MISSING, MAX_MISSING_RANGE = 2, (0, 10)
#: Time-stamp jitter ``fill_dropouts`` accepts, as a fraction of the clock's interval: up to it a
#: spacing is assigned to a whole number of clock ticks unambiguously (an error of 1/2 would not
#: be); above ``QUIET_JITTER`` it is said.
JITTER_TOL, QUIET_JITTER = 0.25, 0.01


class Regular(NamedTuple):
    """A time series on its uniform sample clock (``fill_dropouts``)."""

    t: np.ndarray         # (M,) s: the recorded times, interpolated at the missing samples
    values: np.ndarray    # (M, C) the recorded values, linearly interpolated at the missing ones
    measured: np.ndarray  # (M,) bool: True at a recorded sample
    index: np.ndarray     # (N,) position on the clock of each recorded sample
    filled: int           # samples filled in
    jitter: float         # largest |spacing - k dt| / dt of the recorded samples
    reason: str           # one line: what was filled and where, and jitter above QUIET_JITTER
    #                       ("" if neither)

    def clock_lines(self, lines: Sequence[int]) -> list[int]:
        """The file line of each sample on the clock, given those of the recorded rows: a filled
        sample takes the line after its gap."""
        after = np.minimum(np.searchsorted(self.index, np.arange(self.t.size)), len(lines) - 1)
        return [lines[int(j)] for j in after]


def fill_dropouts(path, t: np.ndarray, values: np.ndarray, lines: Sequence[int],
                  max_missing: int = MAX_MISSING, tol: float = JITTER_TOL) -> Regular:
    """Put a uniformly clocked series with dropped samples back on its clock.

    The clock is the median spacing dt of ``t`` (strictly increasing).  Every spacing must be a
    whole number k >= 1 of dt to within ``tol`` dt (time-stamp jitter: the samples are taken on
    the clock, as a sample-indexed predictor takes them; the recorded times are kept); a spacing
    of k dt is k - 1 missing samples, at most ``max_missing`` in a row, which are filled by linear
    interpolation between their recorded neighbours (time and values alike) and marked
    ``measured = False``.  Otherwise a ``TraceFileError`` names the file line after the spacing:
    the file must be uniformly sampled.  ``reason`` says what was filled, and the jitter when
    it exceeds ``QUIET_JITTER``."""
    t = np.asarray(t, float)
    values = np.asarray(values, float).reshape(t.size, -1)
    dt = np.diff(t)
    med = float(np.median(dt))
    k = np.rint(dt / med).astype(np.int64)
    bad = np.flatnonzero((k < 1) | (np.abs(dt - k * med) > tol * med))
    if bad.size:
        j = int(bad[0])
        raise TraceFileError(f"{path}, line {lines[j + 1]}: sample spacing {dt[j]:.6g} s differs from "
                             f"the median {med:.6g} s by more than {tol:.0%} and is not a whole number "
                             f"of samples; the file must be uniformly sampled")
    if k.max(initial=1) - 1 > max_missing:
        j = int(np.argmax(k))
        bridged = (f"at most {max_missing} in a row are bridged by interpolation (max_missing)"
                   if max_missing else "this reader bridges none")
        raise TraceFileError(f"{path}, line {lines[j + 1]}: sample spacing {dt[j]:.6g} s is "
                             f"{int(k[j])} times the median {med:.6g} s: {int(k[j]) - 1} samples "
                             f"missing in a row, {bridged}; the file must be uniformly sampled")
    index = np.concatenate([[0], np.cumsum(k)])
    jitter = float(np.max(np.abs(dt - k * med)) / med) if dt.size else 0.0
    said = (f"time stamps off the {med:.6g} s clock by up to {jitter:.1%} of its interval (jitter; "
            f"the samples are taken on the clock)") if jitter > QUIET_JITTER else ""
    if index[-1] == t.size - 1:
        return Regular(t, values, np.ones(t.size, bool), index, 0, jitter, said)
    grid = np.arange(index[-1] + 1)
    measured = np.zeros(grid.size, bool)
    measured[index] = True
    t_grid = np.interp(grid, index, t)
    t_grid[index] = t
    filled_vals = np.stack([np.interp(grid, index, values[:, c]) for c in range(values.shape[1])], 1)
    filled_vals[index] = values
    gaps = np.flatnonzero(k > 1)
    n = int(grid.size - t.size)
    reason = (f"{n} missing sample(s) of the {med:.6g} s clock in {gaps.size} gap(s) (at most "
              f"{int(k.max()) - 1} in a row; the first before line {lines[int(gaps[0]) + 1]}) filled "
              f"by linear interpolation")
    return Regular(t_grid, filled_vals, measured, index, n, jitter, "; ".join(filter(None, (reason, said))))


def read_columns(path: str | Path, columns: tuple[str, ...], min_rows: int = 2,
                 uniform: bool = False, limit: Limit | None = POSITION) -> dict[str, np.ndarray]:
    """Numeric columns ``columns`` of a CSV with a header row; the first column is time (s), the
    others positions bounded by ``limit`` (default: |value| <= 1000 mm, ``POSITION``).

    Accepts and refuses what the module docstring lists; also refuses a missing file or column,
    fewer than ``min_rows`` rows and (``uniform=True``) non-uniform sampling (spacing deviating
    from the median by more than 1 %).
    """
    return table_columns(read_table(path), columns, min_rows, uniform, limit)
