"""The design grid of ``lagged_level`` (two time scales) on the real pairs: chosen on the tuning five.

    python -m mocomp.experiments.resp_level_grid [--config configs/resp_correlation.toml] [--out results]

Every candidate is the lagged model with the drift term on or off, the level's fading time
``fade_s`` and the terms' ``shape_fade_s`` (``models.lagged_correlation``, "Level"), FIFO 30, run
exactly as the correlation study runs its real pairs (same snapshots and localisation noise,
``correlation_study.real_xray_sigma_mm``, the same beam-on RMSE, its mean over the X-ray
offsets ``correlation_study.xray_offsets_s``).  The choice rule is the study's recommendation rule
(``studies.resp_correlation.recommend``, called on the grid): the lowest mean RMSE over the
pairs *not* held out
(``correlation_study.held_out``); the held-out pairs' numbers are reported beside it and take no
part in the choice.  ``lagged_drift`` (FIFO 30) is the first row, for comparison.
Writes ``resp_correlation_level_grid.csv`` (per candidate and pair) and ``.md`` (the summary).
"""
from __future__ import annotations

import itertools
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

#: The grid (seconds; inf: every FIFO snapshot weighs alike).
LEVEL_FADES = (10.0, 20.0, 30.0, 45.0)
SHAPE_FADES = (float("inf"), 150.0)
FIFO = 30


def candidates():
    yield "lagged_drift", {}
    for drift, fade, shape in itertools.product((True, False), LEVEL_FADES, SHAPE_FADES):
        yield "lagged", {"drift": drift, "fade_s": fade, "shape_fade_s": shape}


def run(config: str | Path, overrides=()) -> pd.DataFrame:
    import jax
    import jax.numpy as jnp

    from ..mocap.resp_io import read_interact
    from ..models.correlation_models import make_correlation_model
    from . import runner
    from .resp_common import interact_folder, interact_paths, monitor_params, track_jit, track_kwargs
    from .studies.resp_correlation import _fifo_setup, offset_snapshots, score_offsets

    _, cfg = runner.load_config(Path(config), list(overrides))
    paths = interact_paths(cfg.real)
    if not paths:
        raise FileNotFoundError(f"no IntERAct pairs under {interact_folder(cfg.real)[0]} (set MOCOMP_DATA)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pairs = [read_interact(p) for p in paths]
    dtype = jnp.dtype(cfg.dtype)
    setup = _fifo_setup(cfg, ["lagged_drift"], FIFO, real=True)
    mp = monitor_params(setup.treatment, dtype)
    key = jax.random.PRNGKey(cfg.seed)
    snaps = [offset_snapshots(cfg, setup, p, key, i, dtype) for i, p in enumerate(pairs)]
    held = set(cfg.correlation_study.held_out)
    rows = []
    for name, opts in candidates():
        est = make_correlation_model(name, FIFO, **opts)
        params = jax.tree.map(lambda v: jnp.asarray(v, dtype), est.default_params())
        fn = track_jit(est, **track_kwargs(name, setup.treatment))
        for pair, runs in zip(pairs, snaps):
            rmse, frac, _ = score_offsets(fn, params, mp, runs)   # the study's X-ray offsets: their mean
            rows.append({"model": name, "drift": est.drift, "fade_s": est.fade_s,
                         "shape_fade_s": est.shape_fade_s if est.shape_fade_s is not None else float("nan"),
                         "fifo": FIFO, "trace": pair.name, "held_out": pair.name in held,
                         "rmse_mm": float(np.mean(rmse)), "beam_on_fraction": float(np.mean(frac))})
        print(f"{name} {opts}: done", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


def summarise(df: pd.DataFrame) -> pd.DataFrame:
    g = df.groupby(KEYS, sort=False, dropna=False)
    out = pd.DataFrame({
        "tuning_mean_mm": g.apply(lambda d: d.loc[~d.held_out, "rmse_mm"].mean(), include_groups=False),
        "tuning_median_mm": g.apply(lambda d: d.loc[~d.held_out, "rmse_mm"].median(), include_groups=False),
        "held_out_median_mm": g.apply(lambda d: d.loc[d.held_out, "rmse_mm"].median(), include_groups=False),
        "all_median_mm": g["rmse_mm"].median(),
        "beam_on_mean": g["beam_on_fraction"].mean()}).reset_index()
    return out


KEYS = ["model", "drift", "fade_s", "shape_fade_s"]


def chosen(summ: pd.DataFrame, df: pd.DataFrame) -> pd.Series:
    """The row of ``summ`` that the correlation study's recommendation rule
    (``studies.resp_correlation.recommend``: lowest mean over the pairs not held out, beam on
    enough, finite everywhere) picks among the two-time-scale candidates of ``df``."""
    from .studies.resp_correlation import recommend

    two = df[df.model == "lagged"]
    two = two.assign(source="interact", method=_labels(two), fifo=FIFO, rmse_mean_mm=two.rmse_mm)
    pick = recommend(two, held_out=set(two.trace[two.held_out]))["model"]
    return summ[_labels(summ) == pick].iloc[0]


def _labels(frame: pd.DataFrame) -> pd.Series:
    """One string per row naming its candidate (``KEYS``)."""
    return pd.Series(["/".join(map(str, row)) for row in frame[KEYS].itertuples(index=False)], index=frame.index)


def markdown(summ: pd.DataFrame, df: pd.DataFrame, cmd: str) -> str:
    c = chosen(summ, df)
    lines = ["# lagged_level: the design grid on the real pairs", "",
             f"`{cmd}` (configs/resp_correlation.toml's real pairs, X-ray every 10 s, FIFO {FIFO}, beam-on "
             "3-D RMSE in mm). Chosen by the lowest mean over the tuning pairs (the study's "
             "recommendation rule); the held-out median takes no part in the choice.", "",
             "| model | drift | level fade (s) | terms fade (s) | tuning mean | tuning median | held-out median | all nine, median |",
             "|---|---|---|---|---|---|---|---|"]
    for r in summ.itertuples():
        mark = " **chosen**" if r.Index == c.name else ""
        sf = "-" if np.isnan(r.shape_fade_s) else f"{r.shape_fade_s:g}"
        lines.append(f"| {r.model}{mark} | {'yes' if r.drift else 'no'} | {r.fade_s:g} | {sf} | "
                     f"{r.tuning_mean_mm:.3f} | {r.tuning_median_mm:.3f} | {r.held_out_median_mm:.3f} | "
                     f"{r.all_median_mm:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from .checkpoint import atomic_write
    from .resp_ceiling import parse_args

    a = parse_args(__doc__, argv)
    try:
        df = run(a.config)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summ = summarise(df)
    text = markdown(summ, df, "python -m mocomp.experiments.resp_level_grid --out results")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fmt = dict(index=False, float_format="%.6g", lineterminator="\n")
    atomic_write(out / "resp_correlation_level_grid.csv", lambda p: df.to_csv(p, **fmt))
    atomic_write(out / "resp_correlation_level_grid.md", lambda p: p.write_text(text))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
