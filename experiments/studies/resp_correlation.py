"""Correlation error over time with FIFO updates (Schweikard et al. 2000, "Practical
Improvements"), per model and FIFO size, and the paper's regression-line test (Results).

Every ``correlation_study.models`` entry ``method:fifo`` tracks the same synthetic patients (one
piece per chunk of patients and FIFO size) and the recorded IntERAct pairs (one piece per trace),
with the table size and the fresh snapshots needed after a detection both set to the FIFO size.
The main table has one row per source, trace, model and FIFO size; ``_real_summary`` per model
and FIFO size the median 3-D beam-on RMSE over the IntERAct traces next to the beam-on duty
cycle, also over the ``held_out`` traces and over the rest apart; ``_series`` the RMSE per X-ray
interval over treatment time; ``_regression`` the regression-line test (absolute displacements
of internal and external at ``regression_snapshots`` snapshots; the paper reports an RMS of
0.61 mm for 50 X-ray pairs of one patient).  The JSON's ``recommended`` is the model, FIFO
and imaging ``protocol`` ``mocomp correlate`` defaults to (read by
``experiments.correlate.recommended`` and ``recommended_protocol``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mocomp.mocap.breathing import make_spec, simulate_batch
from mocomp.mocap.resp_data import interact_files, interact_selection
from mocomp.models.resp_comparators import METHODS

from ..checkpoint import pack_rows, unpack_rows
from ..config import ConfigError, check_value, field_range
from ..resp_common import (KEY_DERIVATION, check_folder, interact_folder, interact_paths, method_setup,
                           monitor_params, read_pairs, real_snapshots, setup_of, skipped, synthetic_raw,
                           track_jit, track_kwargs)
from ..resp_sections import (InteractConfig, PatientsConfig, PatientsEvalConfig, RespSensorConfig,
                             TreatmentConfig, check_ir_clock, check_nonempty, check_patients, check_treatment)
from ..schema import Common
from ..study import Results, ResultFiles, RunContext, Study

CORR_COLUMNS = ["study", "source", "trace", "method", "fifo", "n", "rmse_mean_mm", "rmse_median_mm",
                "rmse_p95_mm", "beam_on_fraction", "seed", "dtype"]

#: Schweikard et al. (2000), Results: regression-line RMS of 50 X-ray pairs, one patient.
PAPER_REGRESSION_RMS_MM = 0.61

PAPER = ("Results: regression line of 50 X-ray pairs (staple vs fiducial absolute displacement), RMS "
         "deviation 0.61 mm on one pancreas patient; the FIFO of five snapshots 'can compensate both "
         "for systematic drift ... and for small changes in the pattern of respiration'.")


@dataclass(frozen=True)
class CorrelationConfig:
    """Correlation error over time with FIFO updates, per model and FIFO size."""
    models: tuple[str, ...] = field(
        default=("deformation:5", "deformation_segment:5", "linear:5", "quadratic:5", "dual_linear:5",
                 "none:5", "deformation:10", "linear:10", "dual_linear:10", "linear:20", "dual_linear:20"),
        metadata={"doc": "'method:fifo' entries (method from the study's methods, fifo 2-100)"})
    synthetic: bool = field(default=True, metadata={"doc": "run on synthetic patients"})
    real: bool = field(default=True, metadata={"doc": "run on the IntERAct pairs"})
    regression_snapshots: int = field(default=50, metadata=field_range(
        3, 100000, doc="snapshots of the regression-line test (50 in the paper)"))
    held_out: tuple[str, ...] = field(default=(), metadata={
        "doc": "IntERAct traces (file stems of real.folder's pairs) kept out of design choices: "
               "the real-pair summary gives the median over those run apart from the others'"})
    xray_offsets_s: tuple[float, ...] = field(default=(0.0,), metadata={
        "doc": "each real pair is run once per offset, its recording started that many seconds later "
               "(the initialisation stage and the X-rays shifted against the breathing); its row "
               "gives the mean, median and p95 over the offsets (n = their number), ``_series`` "
               "the first offset's run; each in [0, 600) s, distinct"})
    real_xray_sigma_mm: float = field(default=0.0, metadata=field_range(
        0.0, 10.0, doc="X-ray localisation noise added to the recorded internal positions at the real "
                       "pairs' snapshots (mm; 0: they are measurements already, as in resp_real.toml and "
                       "mocomp correlate); sensor.xray_sigma_mm is the synthetic patients'"))


@dataclass(frozen=True)
class RespCorrelationConfig(Common):
    """``kind = "resp_correlation"``."""

    correlation_study: CorrelationConfig = CorrelationConfig()
    patients: PatientsConfig = PatientsConfig()
    sensor: RespSensorConfig = RespSensorConfig()
    treatment: TreatmentConfig = TreatmentConfig()
    real: InteractConfig = InteractConfig()
    eval: PatientsEvalConfig = PatientsEvalConfig()


def parse_model_specs(specs) -> list[tuple[str, int]]:
    """'method:fifo' (or 'method': FIFO 5) -> [(method, fifo)]; errors name the entry."""
    out = []
    for i, spec in enumerate(specs):
        name, _, k = spec.partition(":")
        check_value(f"correlation_study.models[{i}]", name, {"choices": METHODS})
        try:
            fifo = int(k) if k else 5
        except ValueError:
            raise ConfigError(f"correlation_study.models[{i}] = {spec!r}: fifo {k!r} is not an integer; "
                              f"write 'method:fifo' with fifo in [2, 100]") from None
        check_value(f"correlation_study.models[{i}] fifo", fifo, {"range": (2, 100, True, True)})
        out.append((name, fifo))
    if len(set(out)) != len(out):
        raise ConfigError(f"correlation_study.models has duplicated entries: {list(specs)}")
    return out


def _by_fifo(cfg) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for name, k in parse_model_specs(cfg.correlation_study.models):
        out.setdefault(k, []).append(name)
    return out


def _fifo_setup(cfg, names, fifo: int, real: bool = False):
    """The setup of ``names`` at FIFO size ``fifo``; ``real``: for the recorded pairs, whose
    snapshots get ``correlation_study.real_xray_sigma_mm`` of localisation noise."""
    tr = dataclasses.replace(cfg.treatment, table_size=fifo, min_snapshots=fifo)
    if not real:
        return setup_of(cfg, methods=names, treatment=tr)
    sensor = dataclasses.replace(cfg.sensor, xray_sigma_mm=cfg.correlation_study.real_xray_sigma_mm)
    return setup_of(cfg, methods=names, treatment=tr, sensor=sensor)


def regression_rms(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(slope, intercept, RMS of the pointwise deviation of y from the least-squares line)."""
    a, b = np.polyfit(x, y, 1)
    return float(a), float(b), float(np.sqrt(np.mean((y - (a * x + b)) ** 2)))


def _regression_row(cfg, source, trace, internal, external, n_snap):
    """The paper's test (Results, second experiment): absolute displacements (3-D distance from the
    first snapshot, as for Fig. 10) of internal (x) and external (y) at ``n_snap`` snapshots."""
    idx = np.unique(np.round(np.linspace(0, internal.shape[0] - 1, n_snap)).astype(int))
    di = np.linalg.norm(internal[idx] - internal[idx[0]], axis=-1)
    de = np.linalg.norm(external[idx] - external[idx[0]], axis=-1)
    _, _, rms_paper = regression_rms(di, de)
    a, b, rms_inv = regression_rms(de, di)
    dia = np.linalg.norm(internal - internal[0], axis=-1)
    dea = np.linalg.norm(external - external[0], axis=-1)
    return {"study": cfg.name, "source": source, "trace": trace, "n_snapshots": int(idx.size),
            "rms_ext_on_int_mm": rms_paper, "rms_int_on_ext_mm": rms_inv, "slope_int_per_ext": a,
            "rms_int_on_ext_all_samples_mm": regression_rms(dea, dia)[2],
            "r": float(np.corrcoef(di, de)[0, 1]), "internal_range_mm": float(np.ptp(di)),
            "external_range_mm": float(np.ptp(de)), "paper_rms_mm": PAPER_REGRESSION_RMS_MM}


def _corr_row(cfg, source, trace, method, fifo, rmse, frac):
    ok = np.isfinite(rmse)
    pick = lambda f: float(f(rmse[ok])) if ok.any() else float("nan")  # noqa: E731
    return {"study": cfg.name, "source": source, "trace": trace, "method": method, "fifo": int(fifo),
            "n": int(rmse.size), "rmse_mean_mm": pick(np.mean), "rmse_median_mm": pick(np.median),
            "rmse_p95_mm": pick(lambda a: np.percentile(a, 95)), "beam_on_fraction": float(np.mean(frac)),
            "seed": cfg.seed, "dtype": cfg.dtype}


#: A model is recommended only if its beam is on at least this fraction of the time on average
#: and its RMSE is finite on every trace (a model that gates itself off is not comparable).
RECOMMEND_MIN_DUTY = 0.9


def recommend(table: pd.DataFrame, held_out=()) -> dict:
    """The best (method, fifo) by mean RMSE over the real IntERAct traces (synthetic if absent)
    that are not ``held_out`` (the choice is made where the models were designed; the held-out
    traces only check it), among those with a finite RMSE on every such trace and a mean beam-on
    fraction of at least ``RECOMMEND_MIN_DUTY`` ('none' never), and its gain over the paper's
    deformation model with 5 snapshots."""
    src = "interact" if (table["source"] == "interact").any() else "synthetic"
    sub = table[(table["source"] == src) & (table["method"] != "none")]
    held = set(held_out) if src == "interact" else set()
    if held and not sub["trace"].isin(held).all():
        sub = sub[~sub["trace"].isin(held)]
    else:
        held = set()
    if "beam_on_fraction" not in sub:
        sub = sub.assign(beam_on_fraction=1.0)
    g = sub.groupby(["method", "fifo"])
    ok = g["rmse_mean_mm"].apply(lambda r: bool(np.isfinite(r).all())) & \
        (g["beam_on_fraction"].mean() >= RECOMMEND_MIN_DUTY)
    agg = g["rmse_mean_mm"].mean()[ok].sort_values()
    (m, k), best = agg.index[0], float(agg.iloc[0])
    ref = float(agg.get(("deformation", 5), float("nan")))
    return {"model": m, "fifo": int(k),
            "criterion": f"lowest mean beam-on RMSE over the {src} traces"
                         + (f" not held out ({sub['trace'].nunique()})" if held else "")
                         + f" (beam on >= {RECOMMEND_MIN_DUTY:.0%} on average, finite on every trace)",
            "rmse_mm": best, "deformation_fifo5_rmse_mm": ref,
            "reduction_vs_deformation_fifo5": (1.0 - best / ref) if ref == ref else None,
            "ranking": [{"method": a, "fifo": int(b), "rmse_mm": float(v)} for (a, b), v in agg.items()]}


def protocol(cfg) -> dict:
    """The imaging protocol the models were ranked under (``mocomp correlate``'s defaults): the
    initialisation stage (``treatment.init_xrays`` X-rays ``init_interval_s`` apart, the beam off
    until it ends) and then one X-ray every ``sensor.xray_interval_s``."""
    return {"init_xrays": int(cfg.treatment.init_xrays), "init_interval_s": float(cfg.treatment.init_interval_s),
            "xray_interval_s": float(cfg.sensor.xray_interval_s)}


REAL_SUMMARY_COLUMNS = ["method", "fifo", "traces", "traces_beam_on", "rmse_median_mm", "rmse_mean_mm",
                        "beam_on_fraction_mean", "beam_on_fraction_median",
                        "traces_held_out", "rmse_median_held_out_mm", "beam_on_fraction_mean_held_out",
                        "rmse_median_rest_mm", "beam_on_fraction_mean_rest"]


def _median_finite(r: np.ndarray) -> float:
    ok = np.isfinite(r)
    return float(np.median(r[ok])) if ok.any() else float("nan")


def real_summary(table: pd.DataFrame, held_out=()) -> pd.DataFrame:
    """Per (method, fifo) over the IntERAct traces: the median (and mean) of the per-trace 3-D
    beam-on RMSE over the traces with a beam-on sample (``traces_beam_on`` of ``traces``), next
    to the beam-on duty cycle (mean and median over all traces); the same median and mean duty
    over the ``held_out`` traces and over the rest (NaN where a part has no trace); sorted by
    the median RMSE."""
    sub = table[table["source"] == "interact"]
    held = set(held_out)
    out = []
    for (m, k), g in sub.groupby(["method", "fifo"], sort=False):
        r = g["rmse_mean_mm"].to_numpy(float)
        ok = np.isfinite(r)
        frac = g["beam_on_fraction"].to_numpy(float)
        is_held = g["trace"].isin(held).to_numpy()
        part = {}
        for tag, sel in (("held_out", is_held), ("rest", ~is_held)):
            part[f"rmse_median_{tag}_mm"] = _median_finite(r[sel])
            part[f"beam_on_fraction_mean_{tag}"] = float(frac[sel].mean()) if sel.any() else float("nan")
        out.append({"method": m, "fifo": int(k), "traces": int(r.size), "traces_beam_on": int(ok.sum()),
                    "rmse_median_mm": _median_finite(r),
                    "rmse_mean_mm": float(np.mean(r[ok])) if ok.any() else float("nan"),
                    "beam_on_fraction_mean": float(frac.mean()), "beam_on_fraction_median": float(np.median(frac)),
                    "traces_held_out": int(is_held.sum()), **part})
    return pd.DataFrame(out, columns=REAL_SUMMARY_COLUMNS).sort_values(
        ["rmse_median_mm", "method", "fifo"], kind="stable").reset_index(drop=True)


def _synthetic(cfg, ctx, rows, series, reg) -> None:
    cc = cfg.correlation_study
    for k, names in _by_fifo(cfg).items():
        raw, _, t_x = synthetic_raw(_fifo_setup(cfg, names, k), ctx, cfg.seed, cfg.eval.patients,
                                    cfg.eval.chunk, f"fifo{k:03d}_")
        t_rel = t_x - t_x[0]
        for n in names:
            rmse, frac, per_int = raw[n][0], raw[n][1], raw[n][4]
            rows.append(_corr_row(cfg, "synthetic", "synthetic", n, k, rmse, frac))
            for j in range(per_int.shape[1]):
                col = per_int[:, j]
                series.append({"source": "synthetic", "trace": "synthetic", "method": n, "fifo": k,
                               "t_s": float(t_rel[j]), "rmse_mean_mm": float(np.nanmean(col)),
                               "rmse_median_mm": float(np.nanmedian(col)), "n": int(np.isfinite(col).sum())})

    def regression():
        """The regression-line test on the same synthetic patients (IR rate, no X-ray noise)."""
        dtype = ctx.dtype
        spec = make_spec(dtype, **dataclasses.asdict(cfg.patients))
        rate = cfg.sensor.ir_rate_hz
        dur = cc.regression_snapshots * cfg.sensor.xray_interval_s / 4
        tt = jnp.arange(int(dur * rate), dtype=dtype) / rate
        keys = jax.random.split(jax.random.PRNGKey(cfg.seed), min(cfg.eval.patients, 200))
        _, trs = jax.jit(lambda kk: simulate_batch(kk, tt, spec, cfg.sensor.ir_sigma_mm, dur))(keys)
        tg, ex = np.asarray(trs.target, float), np.asarray(trs.ext, float)
        return pack_rows([_regression_row(cfg, "synthetic", f"patient{i}", tg[i], ex[i], cc.regression_snapshots)
                          for i in range(tg.shape[0])])

    reg.extend(unpack_rows(ctx.piece("regression_synthetic", regression, "synthetic regression-line test")))


def offset_snapshots(cfg, setup, pair, key, i: int, dtype) -> list:
    """The ``real_snapshots`` of ``pair`` started each ``correlation_study.xray_offsets_s`` later
    (keys: ``fold_in(key, i)`` at the first offset, then ``fold_in(fold_in(key, i), j)`` for
    offset j)."""
    out = []
    for j, off in enumerate(cfg.correlation_study.xray_offsets_s):
        i0 = int(np.searchsorted(pair.t - pair.t[0], off - 1e-9))
        k = jax.random.fold_in(key, i) if j == 0 else jax.random.fold_in(jax.random.fold_in(key, i), j)
        measured = None if pair.measured is None else pair.measured[i0:]
        out.append(real_snapshots(pair.t[i0:], pair.internal[i0:], pair.external[i0:], setup.sensor,
                                  setup.treatment, k, dtype, measured))
    return out


def score_offsets(fn, params, mp, runs) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(beam-on RMSE per run, beam-on fraction per run, (err, beam & scored) of the first run) of
    the tracker ``fn`` over the ``offset_snapshots`` ``runs`` (the RMSE over the beam-on samples
    ``real_snapshots`` scores; NaN where the beam never is on)."""
    rmse, frac, first = [], [], None
    for *snaps, scored in runs:
        o = fn(params, mp, *snaps)
        err, beam = np.asarray(o.err, float), np.asarray(o.beam)
        hit = beam & scored
        rmse.append(float(np.sqrt(np.mean(err[hit] ** 2))) if hit.any() else float("nan"))
        frac.append(float(beam.mean()))
        if first is None:
            first = (err, hit)
    return np.asarray(rmse), np.asarray(frac), first


def _real_trace(cfg, ctx, i, pair, key):
    """One IntERAct pair: every FIFO size and model at every X-ray offset, and its regression-line
    test (one piece)."""
    cc = cfg.correlation_study
    dtype = ctx.dtype

    def compute():
        t_rows, t_series = [], []
        ext3 = np.stack([pair.external, 0 * pair.external, 0 * pair.external], 1)
        t_reg = _regression_row(cfg, "interact", pair.name, pair.internal, ext3, cc.regression_snapshots)
        dt = float(np.median(np.diff(pair.t)))
        for k, names in _by_fifo(cfg).items():
            setup = _fifo_setup(cfg, names, k, real=True)
            mp = monitor_params(setup.treatment, dtype)
            runs = offset_snapshots(cfg, setup, pair, key, i, dtype)
            for mname, est, params in method_setup(setup, dtype):
                fn = track_jit(est, **track_kwargs(mname, setup.treatment))
                rmse, frac, (err, beam) = score_offsets(fn, params, mp, runs)
                t_rows.append(_corr_row(cfg, "interact", pair.name, mname, k, rmse, frac))
                L = err.shape[1] * dt   # the X-ray interval in whole samples (s); the first offset's run
                for q in range(err.shape[0]):
                    bq = beam[q]
                    t_series.append({
                        "source": "interact", "trace": pair.name, "method": mname, "fifo": k, "t_s": q * L,
                        "rmse_mean_mm": float(np.sqrt(np.mean(err[q][bq] ** 2))) if bq.any() else float("nan"),
                        "rmse_median_mm": float("nan"), "n": int(bq.sum())})
        return {**pack_rows([t_reg], "reg"), **pack_rows(t_rows), **pack_rows(t_series, "series")}

    return ctx.piece(f"interact{i:03d}", compute, pair.name)


def run(cfg: RespCorrelationConfig, ctx: RunContext) -> Results:
    cc = cfg.correlation_study
    notes, pairs = [], []
    if cc.real:
        folder, _ = interact_folder(cfg.real)
        pairs = read_pairs(interact_paths(cfg.real))  # a bad file is refused before the synthetic part
        if not folder.is_dir():
            notes.append(skipped(ctx, "real part", folder, "real.folder"))
    n_chunks = -(-cfg.eval.patients // cfg.eval.chunk)
    ctx.expect((len(_by_fifo(cfg)) * n_chunks + 1 if cc.synthetic else 0) + len(pairs))
    rows, series, reg = [], [], []
    if cc.synthetic:
        _synthetic(cfg, ctx, rows, series, reg)
    key = jax.random.PRNGKey(cfg.seed)
    for i, pair in enumerate(pairs):
        got = _real_trace(cfg, ctx, i, pair, key)
        reg.extend(unpack_rows(got, "reg"))
        rows.extend(unpack_rows(got))
        series.extend(unpack_rows(got, "series"))
    meta = {"paper": PAPER, "columns": CORR_COLUMNS, "keys": {"seed": cfg.seed, "derivation": KEY_DERIVATION}}
    if notes:
        meta["skipped"] = notes
    if not rows:
        ctx.log(f"[{cfg.name}] no data: no table written")
        return Results(meta=meta)
    table = pd.DataFrame(rows, columns=CORR_COLUMNS)
    tables = {"": table}
    meta["recommended"] = {**recommend(table, cc.held_out), "protocol": protocol(cfg)}
    if (table["source"] == "interact").any():
        tables["_real_summary"] = real_summary(table, cc.held_out)
        meta["held_out"] = list(cc.held_out)
    reg, series = pd.DataFrame(reg), pd.DataFrame(series)
    if not reg.empty:
        tables["_regression"] = reg
        meta["regression_summary"] = {
            src: {"traces": int(len(g)), "rms_ext_on_int_mm_median": float(g["rms_ext_on_int_mm"].median()),
                  "rms_int_on_ext_mm_median": float(g["rms_int_on_ext_mm"].median()),
                  "paper_rms_mm": PAPER_REGRESSION_RMS_MM}
            for src, g in reg.groupby("source")}
    if not series.empty:
        tables["_series"] = series
    return Results(tables=tables, meta=meta)


def plot(files: ResultFiles) -> list:
    from ..resp_plots import plot_correlation

    if not files.has("", "csv"):
        return []
    side = {k: files.table(f"_{k}") if files.has(f"_{k}", "csv") else pd.DataFrame()
            for k in ("series", "regression")}
    return [plot_correlation(files.table(), side, files.plot_path(), files.title or files.name)]


def _validate(cfg: RespCorrelationConfig) -> None:
    cc = cfg.correlation_study
    check_nonempty("correlation_study.models", cc.models, "'method:fifo' entry")
    parse_model_specs(cc.models)
    check_patients(cfg.patients)
    check_treatment(cfg.treatment)
    if cc.synthetic:
        check_ir_clock(cfg.sensor, cfg.treatment)
    offs = cc.xray_offsets_s
    check_nonempty("correlation_study.xray_offsets_s", offs, "offset in seconds")
    for j, off in enumerate(offs):
        if isinstance(off, bool) or not isinstance(off, (int, float)) or not 0 <= off < 600:
            raise ConfigError(f"correlation_study.xray_offsets_s[{j}] = {off!r} is out of range; allowed [0, 600) s")
    if len(set(offs)) != len(offs):
        raise ConfigError(f"correlation_study.xray_offsets_s has duplicated entries: {list(offs)}")
    if cc.real:
        check_folder("real.folder", *interact_folder(cfg.real))
        interact_paths(cfg.real)
        folder, _ = interact_folder(cfg.real)
        names = [p.stem for p in interact_selection(folder, dedupe=cfg.real.dedupe)] if folder.is_dir() else []
        if len(set(cc.held_out)) != len(cc.held_out):
            raise ConfigError(f"correlation_study.held_out has duplicated entries: {list(cc.held_out)}")
        for i, n in enumerate(cc.held_out):
            if names and n not in names:
                raise ConfigError(f"correlation_study.held_out[{i}] = {n!r} is not one of the IntERAct "
                                  f"pairs of real.folder; choose among {names} (on other pairs than "
                                  "the shared set: --set 'correlation_study.held_out=[]')")


def _inputs(cfg: RespCorrelationConfig) -> list:
    return interact_files(interact_paths(cfg.real)) if cfg.correlation_study.real else []


STUDY = Study(
    kind="resp_correlation",
    config=RespCorrelationConfig,
    run=run,
    plot=plot,
    doc="Correlation error over time with FIFO updates, per model and FIFO size (Schweikard et al. 2000).",
    trials_key="eval.patients",
    tiny=("eval.patients=2", "eval.chunk=1", "treatment.treat_s=20", "sensor.ir_rate_hz=10",
          "correlation_study.models=['linear:5', 'none:5']", "correlation_study.regression_snapshots=5",
          "real.traces=['1.Mean_motion_1_092']", "correlation_study.xray_offsets_s=[0.0, 5.0]"),
    validate=_validate,
    inputs=_inputs,
)
