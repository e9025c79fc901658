"""Run one predictor over a user's recorded trace (``mocomp predict``).

The trace is read by ``mocap.io`` (byte-order mark, ``#`` comments, quoted header names and a
trailing comma accepted; binary data, rows of only commas, non-numeric/non-finite fields and
positions beyond ±1000 mm refused by file and line).  The samples are taken on the trace's
clock (``mocap.io.fill_dropouts``): time-stamp jitter up to 25 % of its interval is accepted and a
dropped sample or two (at most ``mocap.io.MAX_MISSING`` in a row) is filled in by linear
interpolation, both said in a ``TraceWarning``; the predictor runs on the clock, and each row of
the file gets the prediction made for it.  If any prediction is not finite, nothing is
written and ``NonFiniteOutput`` says how many ("N of M predictions are not finite"); the CLI
exits with status 3 for it.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mocomp.mocap.io import (MAX_MISSING, MAX_MISSING_RANGE, TraceFileError, TraceWarning,
                             fill_dropouts, read_table, table_columns)
from mocomp.models.predictors import make_predictor, option_specs, rollout

from .config import ConfigError, check_value
from .checkpoint import atomic_write
from .outputs import check_out_dir, check_targets
from .runner import jnp_dtype, precision


class NonFiniteOutput(ArithmeticError):
    """A run whose results hold NaN or infinite values; nothing was written (CLI exit 3)."""


def check_finite(values: np.ndarray, what: str, where: str) -> None:
    """Raise ``NonFiniteOutput`` "N of M <what> are not finite" if any of ``values`` is not."""
    bad = ~np.isfinite(np.asarray(values, float))
    if bad.any():
        raise NonFiniteOutput(f"{where}: {int(bad.sum())} of {bad.size} {what} are not finite; "
                              f"nothing written")


def check_max_missing(max_missing) -> None:
    """Dropped samples in a row a reader may fill in (``mocap.io.fill_dropouts``)."""
    lo, hi = MAX_MISSING_RANGE
    if isinstance(max_missing, bool) or not isinstance(max_missing, (int, np.integer)) \
            or not lo <= max_missing <= hi:
        raise ConfigError(f"max_missing = {max_missing!r} is out of range; allowed integers {lo} to "
                          f"{hi} samples")


def parse_overrides(name: str, items: list[str]) -> tuple[dict, dict]:
    """``key=value`` strings -> (static options, params), validated like a config."""
    static, params = {}, {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: use key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--set {key}={text!r}: not a number") from None
        if not math.isfinite(value):
            raise ConfigError(f"--set {key}={text.strip()}: must be a finite number")
        spec = option_specs(name).get(key)
        if spec is not None and spec.kind == "static":
            if value != int(value):
                raise ConfigError(f"--set {key}={text}: must be an integer")
            check_value(key, int(value), {"range": spec.range})
            static[key] = int(value)
        elif spec is not None and spec.kind == "param":
            check_value(key, value, {"range": spec.range})
            params[key] = value
        else:
            allowed = sorted(k for k, s in option_specs(name).items() if s.kind != "flag")
            raise ConfigError(f"--set {key}: {name} has no option {key!r}; allowed {allowed}")
    return static, params


def predict_trace(trace: str | Path, predictor: str, horizon: int, out: str | Path,
                  init_s: float = 30.0, overrides: list[str] | None = None,
                  dtype: str = "float32", max_missing: int = MAX_MISSING) -> pd.DataFrame:
    """Write ``out``: the rows of ``trace`` plus ``prediction``.

    Row s holds the position predicted for t_s from the measurements up to ``horizon`` samples
    of the trace's clock earlier only (a filled-in dropped sample counts as one); it is empty for
    the rows used to initialise the predictor (the first ``init_s`` seconds).
    """
    check_max_missing(max_missing)
    check_out_dir(Path(out).parent)  # before anything is read or computed
    check_targets([Path(out)])
    table = read_table(trace)
    cols = table_columns(table, ("t", "z"), min_rows=8)
    reg = fill_dropouts(table.path, cols["t"], cols["z"], table.lines, max_missing)
    if reg.reason:
        warnings.warn(f"{table.path}: {reg.reason}", TraceWarning, stacklevel=2)
    t, z = reg.t, reg.values[:, 0]
    rate = 1.0 / float(np.median(np.diff(t)))
    if not 1.0 <= rate <= 10000.0:
        raise TraceFileError(f"{trace}: column 't' gives a sample rate of {rate:.6g} Hz; allowed "
                             "1 to 10000 Hz -- is 't' in seconds?")
    static, params = parse_overrides(predictor, overrides or [])
    if not (isinstance(init_s, (int, float)) and math.isfinite(init_s) and init_s > 0):
        raise ConfigError(f"--init-s = {init_s}: must be a finite number of seconds > 0")
    pred = make_predictor(predictor, rate, **static)
    n_init = int(math.floor(init_s * rate + 1e-9))
    if horizon < 1:
        raise ConfigError(f"--horizon = {horizon}: allowed >= 1 sample")
    need = pred.min_history() + horizon - 1
    if need >= len(z):
        raise ConfigError(f"--horizon = {horizon}: allowed 1 to {len(z) - pred.min_history()} "
                          f"samples for {predictor} on this trace of {len(z)} samples "
                          f"({predictor} needs {pred.min_history()} samples of history)")
    if n_init < need or n_init >= len(z):
        raise ConfigError(f"--init-s = {init_s}: allowed {need / rate:.2f} to {(len(z) - 1) / rate:.2f} s "
                          f"({n_init} samples at {rate:.3g} Hz; {predictor} needs at least {need} samples "
                          f"and the trace has {len(z)}, leaving at least one to predict)")
    with precision(dtype):
        dt = jnp_dtype(dtype)
        p = pred.default_params()
        if predictor == "ekf" and "sigma_r" not in params:
            raise ConfigError("--set sigma_r=...: the EKF needs the measurement noise std (mm) of this trace")
        p = jax.tree.map(lambda v: jnp.asarray(v, dt), p._replace(**params))
        preds = np.asarray(jax.jit(lambda zz: rollout(pred, p, zz, n_init, horizon))(jnp.asarray(z, dt)))
    check_finite(preds, "predictions", f"{trace}, {predictor}")
    df = pd.DataFrame(table.rows, columns=list(table.header))
    for c in df.columns:
        try:
            df[c] = pd.to_numeric(df[c])
        except (ValueError, TypeError):
            pass  # a text column of the user's, written back as it was
    df["t"], df["z"] = cols["t"], cols["z"]
    col = np.full(len(z), np.nan)
    col[n_init:] = preds
    df["prediction"] = col[reg.index]   # each recorded row's own time on the clock
    # the file's own fields written back as they were (a time stamp keeps every digit it had),
    # the prediction to 6 significant digits
    text = pd.DataFrame(table.rows, columns=list(table.header))
    text["prediction"] = ["" if not math.isfinite(v) else f"{v:.6g}" for v in df["prediction"]]
    atomic_write(Path(out), lambda path: text.to_csv(path, index=False))
    return df
