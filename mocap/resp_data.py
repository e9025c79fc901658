"""Recorded respiratory traces arranged as the studies use them (readers: ``mocap.resp_io``).

``extmarker_pairs``: the paper's test of its hypothesis on the ExtMarker sessions -- one
abdominal marker predicts each other marker ("the abdominal movement itself was used to predict
the motion of the chest surface", Schweikard et al. 2000, Results, Sensor System).
``interact_selection`` / ``interact_files``: the IntERAct pairs a study reads, and the files
(internal and external) whose contents key its digest.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import TraceFileError
from .resp_io import extmarker_sessions, interact_pairs, read_extmarker



#: Name prefix of the ExtMarker traces (one external marker predicted from another; no internal
#: target), which tell them from the IntERAct pairs in a study's tables.
EXTMARKER_PREFIX = "extmarker_"

def extmarker_pairs(folder: str | Path, input_marker: str, rate_hz: float):
    """(name, t, target (N, 3), input (N, 3)) per session and non-input marker of ``folder``.

    The markers of a session are resampled (linear interpolation) on a common uniform grid from
    0 to the end of the shortest one; axes are reordered (x, z, y) so that column 1 is
    superior-inferior.  Sessions without ``input_marker`` are left out."""
    out = []
    for session, paths in extmarker_sessions(folder).items():
        tr = {p.name.split("-")[1]: read_extmarker(p) for p in paths}
        if input_marker not in tr:
            continue
        t_end = min(float(v.t[-1]) for v in tr.values())
        t = np.arange(0.0, t_end, 1.0 / rate_hz)

        def grid(m):
            return np.stack([np.interp(t, tr[m].t, tr[m].xyz[:, k]) for k in (0, 2, 1)], 1)

        for m in sorted(tr):
            if m != input_marker:
                out.append((f"{EXTMARKER_PREFIX}{session}_{m}_from_{input_marker}", t, grid(m), grid(input_marker)))
    return out


def extmarker_files(folder: str | Path) -> list[Path]:
    """Every marker file of the ExtMarker sessions of ``folder``."""
    return [p for paths in extmarker_sessions(folder).values() for p in paths]


def interact_selection(folder: str | Path, dedupe: bool = True, traces=()) -> list[Path]:
    """The internal-trace paths of the IntERAct pairs of ``folder`` (``traces``: these file stems,
    in that order; empty: all).  A folder without pairs is a ``TraceFileError``; an unknown
    name a ``ValueError`` listing the pairs."""
    paths = interact_pairs(folder, dedupe=dedupe)
    if not paths:
        raise TraceFileError(f"{folder}: no IntERAct pairs (<name>.txt with <name>_resp.txt)")
    if traces:
        by_name = {p.stem: p for p in paths}
        missing = [n for n in traces if n not in by_name]
        if missing:
            raise ValueError(f"{missing} not among the pairs of {folder} ({sorted(by_name)})")
        paths = [by_name[n] for n in traces]
    return paths


def interact_files(paths) -> list[Path]:
    """The internal and external file of each pair (``<name>.txt``, ``<name>_resp.txt``)."""
    return [f for p in paths for f in (Path(p), Path(p).with_name(Path(p).stem + "_resp.txt"))]
