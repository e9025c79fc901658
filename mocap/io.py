"""Readers for user-supplied motion files, with errors that name the file and the line."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


class TraceFileError(ValueError):
    """A motion file that cannot be used; the message names the file and the line."""


def number_row(path: Path, lineno: int, fields, labels, previous: list | None) -> list[float]:
    """The fields of one data row as finite floats, the first (time) above ``previous[0]``;
    otherwise a TraceFileError naming the file, the line and the field (``labels``)."""
    vals = []
    for label, text in zip(labels, fields):
        text = text.strip()
        try:
            v = float(text)
        except ValueError:
            raise TraceFileError(f"{path}, line {lineno}: {label} = {text!r} is not a number") from None
        if not math.isfinite(v):
            raise TraceFileError(f"{path}, line {lineno}: {label} = {text!r} is not finite")
        vals.append(v)
    if previous and vals[0] <= previous[0]:
        raise TraceFileError(f"{path}, line {lineno}: time {vals[0]} does not increase "
                             f"(previous {previous[0]})")
    return vals


def read_columns(path: str | Path, columns: tuple[str, ...], min_rows: int = 2,
                 uniform: bool = False) -> dict[str, np.ndarray]:
    """Numeric columns ``columns`` of a CSV with a header row; the first column is time (s).

    Refuses a missing file or column, empty/NaN/non-numeric fields, non-increasing or duplicated
    time stamps, fewer than ``min_rows`` rows and (``uniform=True``) non-uniform sampling
    (spacing deviating from the median by more than 1 %).
    """
    path = Path(path)
    if not path.is_file():
        raise TraceFileError(f"{path}: no such file")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise TraceFileError(f"{path}: the file is empty") from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise TraceFileError(f"{path}, line 1: missing column(s) {missing}; header is {header}, "
                                 f"needed {list(columns)}")
        idx = [header.index(c) for c in columns]
        rows: list[list[float]] = []
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not f.strip() for f in row):
                continue
            if len(row) != len(header):
                raise TraceFileError(f"{path}, line {lineno}: {len(row)} fields, the header has {len(header)}")
            vals = number_row(path, lineno, [row[i] for i in idx], [f"column {c!r}" for c in columns],
                              rows[-1] if rows else None)
            rows.append(vals)
    if len(rows) < min_rows:
        raise TraceFileError(f"{path}: {len(rows)} data rows, at least {min_rows} needed")
    data = np.asarray(rows, float)
    if uniform:
        dt = np.diff(data[:, 0])
        med = np.median(dt)
        bad = np.nonzero(np.abs(dt - med) > 0.01 * med)[0]
        if bad.size:
            k = int(bad[0])
            raise TraceFileError(f"{path}, line {k + 3}: sample spacing {dt[k]:.6g} s differs from the "
                                 f"median {med:.6g} s by more than 1 %; the file must be uniformly sampled")
    return {c: data[:, j] for j, c in enumerate(columns)}
