"""``mocomp validate-rr``: HRV statistics of the synthetic RR generator beside real RR records.

The synthetic subjects (``mocap.rr_synth``, the population the Fig. 11 study draws from) and
ECGSYN's default model are compared with any folder of real RR records through the 5-minute
window statistics of ``mocap.hrv`` (Task Force 1996: mean NN, SDNN, RMSSD, LF/HF, mean HR).
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pandas as pd

from mocomp.mocap.hrv import window_stats
from mocomp.mocap.rr import list_records, read_rr
from mocomp.mocap.rr_synth import DEFAULT_POPULATION, draw_subject, ecgsyn_subject, subject_rr

from .config import ConfigError
from .outputs import check_out_dir, check_targets, write_all
from .schema import check_name

VALIDATE_STATS = ("mean_nn_ms", "sdnn_ms", "rmssd_ms", "lf_hf", "mean_hr_bpm")


def synthetic_windows(n_subjects: int = 200, seed: int = 0, ecgsyn: bool = False) -> dict:
    """5-minute window statistics of ``n_subjects`` synthetic subjects (or ECGSYN's default)."""
    from mocomp.mocap.hrv import hrv_stats, split_windows

    keys = jax.random.split(jax.random.PRNGKey(seed), 2 * n_subjects).reshape(2, n_subjects, -1)
    if ecgsyn:
        fn = jax.vmap(lambda ks, kr: subject_rr(kr, ecgsyn_subject(), 300.0))
    else:
        fn = jax.vmap(lambda ks, kr: subject_rr(kr, draw_subject(ks, DEFAULT_POPULATION), 300.0))
    rr = np.asarray(jax.jit(fn)(keys[0], keys[1]), float)
    rows = [hrv_stats(split_windows(r)[0]) for r in rr]
    return {k: np.asarray([r[k] for r in rows]) for k in rows[0]}


def validate_rr(folder_or_files, out_dir: str | Path = "results", fmt: str = "auto",
                out_of_range: str = "split", n_synthetic: int = 200, seed: int = 0,
                name: str = "rr_validation") -> pd.DataFrame:
    """HRV statistics of the synthetic generator beside those of real RR records.

    Every record of ``folder_or_files`` is read (``mocap.rr.read_rr``; gaps split runs with
    ``out_of_range='split'``) and cut into 5-minute windows; the table gives, per statistic, the
    quartiles over the real windows, over ``n_synthetic`` synthetic subjects (one window each) and
    over ECGSYN's default model.  Prints it and writes ``<out_dir>/<name>.csv`` (summary) and
    ``<name>_windows.csv`` (every real window, with its record), both or neither.  ``name`` and
    ``out_dir`` are checked before anything is read or computed.
    """
    check_name("--name", name)
    out_dir = check_out_dir(out_dir)
    summary_csv, windows_csv = out_dir / f"{name}.csv", out_dir / f"{name}_windows.csv"
    check_targets([summary_csv, windows_csv])
    per_rec = []
    for p in list_records(folder_or_files, fmt):
        s = read_rr(p, fmt, out_of_range=out_of_range)
        w = window_stats(s.rr_s, s.run_start)
        if w["n_beats"].size:
            per_rec.append(pd.DataFrame({"record": Path(s.source).name, **w}))
    if not per_rec:
        raise ConfigError(f"{folder_or_files}: no record holds a 5-minute window")
    real = pd.concat(per_rec, ignore_index=True)
    synth = synthetic_windows(n_synthetic, seed)
    ecg = synthetic_windows(min(n_synthetic, 50), seed, ecgsyn=True)
    rows = []
    for k in VALIDATE_STATS:
        row = {"statistic": k}
        for label, vals in (("real", real[k].to_numpy()), ("synthetic", synth[k]), ("ecgsyn", ecg[k])):
            q = np.percentile(vals, [25, 50, 75])
            row.update({f"{label}_q25": q[0], f"{label}_median": q[1], f"{label}_q75": q[2]})
        row["synthetic_median_in_real_iqr"] = bool(row["real_q25"] <= row["synthetic_median"] <= row["real_q75"])
        rows.append(row)
    table = pd.DataFrame(rows)
    table.attrs["n_real_windows"] = len(real)
    print(f"{len(real)} real 5-min windows from {real['record'].nunique()} file(s) or record(s); "
          f"{n_synthetic} synthetic subjects; quartiles q25 / median / q75")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    write_all({summary_csv: lambda p: _write_csv(table, p), windows_csv: lambda p: _write_csv(real, p)})
    return table


def _write_csv(df: pd.DataFrame, p: Path) -> None:
    df.to_csv(p, index=False, float_format="%.6g", lineterminator="\n")
