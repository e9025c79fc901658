"""What the external signal carries: correlation error of the real pairs with every internal sample.

    python -m mocomp.experiments.resp_ceiling [--config configs/resp_correlation.toml] [--out results]

The correlation study (``configs/resp_correlation.toml``) fits its models to X-ray snapshots, one
every 10 s.  This reference asks how far the same model families get when the internal position is
known at *every* sample of the recording (5 Hz on the IntERAct pairs), so that the number of
snapshots no longer limits the fit and only the external signal's information about the internal
motion does.  For each shared pair and each family, at every evaluated sample t:

- ``causal``: a ridge least-squares fit to every sample in [t - W, t - 1 sample] (the internal
  motion known up to the previous sample, as if imaged continuously), evaluated at t;
- ``in-sample``: the same fit including t itself, in [t - W, t] (optimistic: the evaluated sample
  is in its own fit; the gap to ``causal`` shows how much a window of this length overfits).

W = inf is one fit to the whole recording (always in-sample): the best a fixed relation does.

Families (terms of the 1-D external signal s; 3-D internal target, intercept always):
``pos`` s; ``pos_vel`` s and its backward velocity over the study's ``vel_window_s`` (the terms
of the study's ``lagged`` models); ``lag14`` s and its 14 previous samples (15 terms, a
linear model on the external signal's recent history of 2.8 s at 5 Hz); ``+drift`` adds a linear
trend in time, evaluated at t, as ``lagged_drift`` does.  The ridge is fixed, not tuned:
``RIDGE`` times the number of fitted samples on the standardised terms and the drift (as in
``lagged_drift``, the drift is penalised like the terms), none on the intercept.

Scored as the study scores: 3-D RMSE over the samples from the first treatment sample
(``init_xrays`` x ``init_interval_s`` of the config) to the end of each pair, median over the
pairs, and apart over the config's ``held_out`` pairs and the rest.  A plain NumPy reference
(not an estimator of the product): no JAX computation, nothing to compile; its fit is checked
against ``numpy.linalg.lstsq`` and closed-form cases in tests/experiments/test_resp_ceiling.py.
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from ..models.lagged_correlation import DRIFT_FADE_S, DRIFT_UNIT_S  # lagged_drift's fade, the trend's unit

#: The correlation study's config: its real pairs, timeline and held-out split.
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "resp_correlation.toml"

#: Ridge on the standardised terms, per fitted sample (a fixed reference, not tuned).
RIDGE = 1e-4


class Family(NamedTuple):
    name: str
    terms: str          # "pos", "pos_vel" or "lag14"
    drift: bool
    window_s: float     # inf: one fit to the whole recording


#: The families and windows of the reference table.
FAMILIES = (
    Family("pos", "pos", False, math.inf),
    Family("pos_vel", "pos_vel", False, math.inf),
    Family("lag14", "lag14", False, math.inf),
    *(Family("pos_vel+drift", "pos_vel", True, w) for w in (10.0, 20.0, DRIFT_FADE_S, 90.0, 180.0)),
    *(Family("lag14+drift", "lag14", True, w) for w in (DRIFT_FADE_S, 90.0, 180.0)),
)


def terms(s: np.ndarray, kind: str, lag: int, rate_hz: float) -> np.ndarray:
    """(N, F) terms of the 1-D signal ``s`` (N,); past samples before the first are held at s[0]."""
    def past(k):
        return np.concatenate([np.full(k, s[0]), s[:-k]])
    if kind == "pos":
        return s[:, None]
    if kind == "pos_vel":
        return np.stack([s, (s - past(lag)) * rate_hz / lag], 1)
    if kind == "lag14":
        return np.stack([s] + [past(k) for k in range(1, 15)], 1)
    raise ValueError(f"terms: kind {kind!r} is not one of pos, pos_vel, lag14")


def ridge_predict(f: np.ndarray, y: np.ndarray, f_at: np.ndarray, ridge: float) -> np.ndarray:
    """Fit y (K, D) ~ standardised f (K, F) + intercept by ridge (``ridge`` x K on the terms, none
    on the intercept) and predict at ``f_at`` (F,) or (R, F)."""
    mu, sd = f.mean(0), f.std(0) + 1e-9

    def with_one(z):
        return np.concatenate([z, np.ones(z.shape[:-1] + (1,))], -1)
    a = with_one((f - mu) / sd)
    g = a.T @ a + np.diag(np.r_[np.full(f.shape[1], ridge * len(f)), 0.0])
    coef = np.linalg.solve(g, a.T @ y)
    return with_one((f_at - mu) / sd) @ coef


def window_errors(f: np.ndarray, y: np.ndarray, t: np.ndarray, fam: Family, causal: bool,
                  start: int, ridge: float = RIDGE) -> np.ndarray:
    """(N - start,) squared 3-D errors at samples start.. of the family's window fits (module doc)."""
    n = len(t)
    if math.isinf(fam.window_s):            # one in-sample fit to the whole recording
        a = f if not fam.drift else np.concatenate([f, (t / DRIFT_UNIT_S)[:, None]], 1)
        return np.sum((ridge_predict(a, y, a[start:], ridge) - y[start:]) ** 2, axis=1)
    out = np.empty(n - start)
    lo = 0
    for i in range(start, n):
        while t[lo] < t[i] - fam.window_s:
            lo += 1
        hi = i if causal else i + 1
        fi, yi = f[lo:hi], y[lo:hi]
        at = f[i]
        if fam.drift:
            fi = np.concatenate([fi, ((t[lo:hi] - t[i]) / DRIFT_UNIT_S)[:, None]], 1)
            at = np.r_[at, 0.0]
        out[i - start] = np.sum((ridge_predict(fi, yi, at, ridge) - y[i]) ** 2)
    return out


def pair_rows(name: str, t: np.ndarray, internal: np.ndarray, external: np.ndarray, start_s: float,
              vel_window_s: float, families=FAMILIES) -> list[dict]:
    """One row per (family, window, supervision) for one pair."""
    t = t - t[0]
    rate = 1.0 / float(np.median(np.diff(t)))
    lag = max(1, int(round(vel_window_s * rate)))
    start = int(np.searchsorted(t, start_s - 1e-9))
    if start >= len(t):
        raise ValueError(f"{name}: {t[-1]:.1f} s is shorter than the evaluation start {start_s:g} s")
    rows = []
    for fam in families:
        f = terms(external, fam.terms, lag, rate)
        for causal in ((False,) if math.isinf(fam.window_s) else (True, False)):
            e2 = window_errors(f, internal, t, fam, causal, start)
            rows.append({"trace": name, "family": fam.name, "window_s": fam.window_s,
                         "supervision": "causal" if causal else "in-sample",
                         "rmse_mm": float(np.sqrt(np.mean(e2))), "n": int(e2.size)})
    return rows


def summary(per_pair: pd.DataFrame, held_out) -> pd.DataFrame:
    held = per_pair["trace"].isin(set(held_out))
    g = ["family", "window_s", "supervision"]
    out = per_pair.groupby(g, sort=False)["rmse_mm"].median().rename("rmse_median_mm").to_frame()
    out["rmse_median_held_out_mm"] = per_pair[held].groupby(g, sort=False)["rmse_mm"].median()
    out["rmse_median_rest_mm"] = per_pair[~held].groupby(g, sort=False)["rmse_mm"].median()
    out["traces"] = per_pair.groupby(g, sort=False)["trace"].nunique()
    return out.reset_index()


def markdown(summ: pd.DataFrame, snapshot: pd.DataFrame | None, cmd: str, start_s: float,
             xray_s: float) -> str:
    lines = ["# Real pairs: correlation error with every internal sample (dense-supervision reference)", "",
             f"`{cmd}`: every shared IntERAct pair, 3-D RMSE (mm) from {start_s:g} s (the study's first "
             "treatment sample) to the end, median over the pairs; held out / rest: the correlation "
             "study's split. Fits use every internal sample of the window (5 Hz), not one X-ray per "
             f"{xray_s:g} s; ridge {RIDGE:g} per sample on standardised terms, fixed. causal: fitted up to the "
             "previous sample; in-sample: the evaluated sample is in its own fit.", "",
             "| family | window (s) | supervision | median | held out | rest |", "|---|---|---|---|---|---|"]
    for r in summ.itertuples():
        w = "whole" if math.isinf(r.window_s) else f"{r.window_s:g}"
        lines.append(f"| {r.family} | {w} | {r.supervision} | {r.rmse_median_mm:.2f} | "
                     f"{r.rmse_median_held_out_mm:.2f} | {r.rmse_median_rest_mm:.2f} |")
    if snapshot is not None and len(snapshot):
        lines += ["", "Beside it, from X-ray snapshots (results/resp_correlation_real_summary.csv, "
                  f"X-ray every {xray_s:g} s):", "", "| model | FIFO | median | held out | rest |", "|---|---|---|---|---|"]
        for r in snapshot.itertuples():
            lines.append(f"| {r.method} | {r.fifo} | {r.rmse_median_mm:.2f} | "
                         f"{r.rmse_median_held_out_mm:.2f} | {r.rmse_median_rest_mm:.2f} |")
    causal = summ[summ.supervision == "causal"]
    if len(causal):
        b = causal.sort_values("rmse_median_mm").iloc[0]
        lines += ["", f"Best causal reference: {b.family}, {b.window_s:g} s window, median "
                  f"{b.rmse_median_mm:.2f} mm ({b.rmse_median_held_out_mm:.2f} held out). Short windows "
                  f"win because the relation drifts within tens of seconds; with one X-ray every {xray_s:g} s "
                  f"a window of W seconds holds W / {xray_s:g} snapshots, so the short ones cannot be "
                  "fitted from snapshots at all."]
        at = causal[(causal.family == "pos_vel+drift") & (causal.window_s == DRIFT_FADE_S)]
        if len(at) and snapshot is not None and (snapshot.method == "lagged_drift").any():
            d = snapshot[snapshot.method == "lagged_drift"].iloc[0]
            lines += ["", f"At {DRIFT_FADE_S:g} s (the fading time of `lagged_drift`) continuous imaging gives "
                      f"{at.iloc[0].rmse_median_mm:.2f} mm where the same terms fitted to X-ray snapshots "
                      f"give {d.rmse_median_mm:.2f} mm (`lagged_drift`, FIFO {d.fifo})."]
    return "\n".join(lines) + "\n"


def run(config: str | Path, overrides=()):
    """(per-pair rows, summary, evaluation start (s), X-ray interval (s)) for the config's real pairs."""
    from ..mocap.resp_io import read_interact
    from . import runner
    from .resp_common import interact_folder, interact_paths

    _, cfg = runner.load_config(Path(config), list(overrides))
    folder, _ = interact_folder(cfg.real)
    paths = interact_paths(cfg.real)
    if not paths:
        raise FileNotFoundError(f"no IntERAct pairs under {folder} (set MOCOMP_DATA or real.folder)")
    start_s = cfg.treatment.init_xrays * cfg.treatment.init_interval_s
    rows = []
    for p in paths:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = read_interact(p)
        rows += pair_rows(tr.name, tr.t, tr.internal, tr.external, start_s, cfg.sensor.vel_window_s)
        print(f"{tr.name}: done", file=sys.stderr, flush=True)
    per_pair = pd.DataFrame(rows)
    held_out = cfg.correlation_study.held_out
    return per_pair, summary(per_pair, held_out), start_s, cfg.sensor.xray_interval_s


def parse_args(doc: str, argv=None) -> argparse.Namespace:
    """``--config`` (default: the correlation study's) and ``--out`` (default results/)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--out", default="results")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    from .checkpoint import atomic_write

    a = parse_args(__doc__, argv)
    try:
        per_pair, summ, start_s, xray_s = run(a.config)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    snap_path = out / "resp_correlation_real_summary.csv"
    snapshot = None
    if snap_path.is_file():
        s = pd.read_csv(snap_path)
        snapshot = s[s.method.isin(["lagged_level", "lagged_drift", "lagged", "linear", "deformation"])].sort_values("rmse_median_mm")
        snapshot = snapshot.groupby("method", sort=False).head(1)
    cmd = "python -m mocomp.experiments.resp_ceiling --out results"
    fmt = dict(index=False, float_format="%.6g", lineterminator="\n")
    atomic_write(out / "resp_correlation_ceiling.csv", lambda p: per_pair.to_csv(p, **fmt))
    text = markdown(summ, snapshot, cmd, start_s, xray_s)
    atomic_write(out / "resp_correlation_ceiling.md", lambda p: p.write_text(text))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
