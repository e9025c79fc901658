"""Readers for user-supplied motion files, with errors that name the file and the line."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


class TraceFileError(ValueError):
    """A motion file that cannot be used; the message names the file and the line."""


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
            vals = []
            for c, i in zip(columns, idx):
                text = row[i].strip()
                try:
                    v = float(text)
                except ValueError:
                    raise TraceFileError(f"{path}, line {lineno}: column {c!r} = {text!r} is not a number") from None
                if not math.isfinite(v):
                    raise TraceFileError(f"{path}, line {lineno}: column {c!r} = {text!r} is not finite")
                vals.append(v)
            if rows and vals[0] <= rows[-1][0]:
                raise TraceFileError(f"{path}, line {lineno}: time {vals[0]} does not increase "
                                     f"(previous {rows[-1][0]})")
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
