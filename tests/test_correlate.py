"""``experiments.correlate.correlate_recording``: one correlation model over a paired recording.

References are closed forms (an exactly linear internal/external relation, snapshot counting)
and perturbation tests (causality: changing the future never changes the past).
"""
import functools
import json
import math

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments import correlate as correlate_module
from mocomp.experiments.correlate import format_summary, snapshot_mask
from mocomp.mocap.io import TraceFileError

#: These tests fix the protocol (X-rays every 10 s from the start unless they name a stage), so
#: they do not depend on the one results/resp_correlation.json recommends (tested apart below).
correlate_recording = functools.partial(correlate_module.correlate_recording, xray_every_s=10.0,
                                        init_xrays=0, init_interval_s=1.5)

RATE = 5.0


def _world(n=400, seed=0, gain=(0.5, 2.0, -1.0), offset=(1.0, -2.0, 3.0)):
    """1-D external breathing, internal exactly affine in it (any model with >= 2 snapshots
    spanning the range is exact inside it)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    phase = 2 * np.pi * t / 4.0 + 0.3 * np.sin(0.05 * t)
    e = 5.0 * np.sin(phase) ** 2 + 0.05 * rng.normal(size=n)
    y = np.asarray(offset) + e[:, None] * np.asarray(gain)
    return t, e, y


def _csv(path, t, e, y, extra_cols=None):
    df = pd.DataFrame({"t": t, "ext_ap": e, "int_lr": y[:, 0], "int_si": y[:, 1], "int_ap": y[:, 2]})
    for k, v in (extra_cols or {}).items():
        df[k] = v
    df.to_csv(path, index=False)
    return path


def _interact(folder, t, e, y, name="rec"):
    rows = [f"{ti:.1f} {a:.6f} {b:.6f} {c:.6f} 0 0 0" for ti, (a, b, c) in zip(t, y)]
    (folder / f"{name}.txt").write_text("\n".join(rows) + "\n")
    (folder / f"{name}_resp.txt").write_text("\n".join(f"{ti:.1f} {x:.6f}" for ti, x in zip(t, e)) + "\n")
    return folder / f"{name}.txt"


def test_output_columns_and_summary_csv(tmp_path):
    t, e, y = _world()
    out = tmp_path / "o.csv"
    df, s = correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="linear", xray_every_s=2.0,
                                fifo=5, out=out)
    assert list(df.columns) == ["t", "ext_ap", "int_lr", "int_si", "int_ap", "pred_int_lr", "pred_int_si",
                                "pred_int_ap", "err_mm", "beam", "snapshot", "n_snapshots",
                                "measured"]
    assert len(df) == len(t) and out.exists()
    back = pd.read_csv(out)
    assert list(back.columns) == list(df.columns) and len(back) == len(df)
    np.testing.assert_allclose(df["int_si"], y[:, 1])
    # err_mm is the 3-D distance of prediction and truth.
    d = df[["pred_int_lr", "pred_int_si", "pred_int_ap"]].to_numpy() - y
    np.testing.assert_allclose(df["err_mm"], np.linalg.norm(d, axis=1), rtol=1e-5, atol=1e-5)
    assert s["n_snapshots"] == int(df["snapshot"].sum()) == 40
    assert s["rmse_3d_mm"] == pytest.approx(math.sqrt((df["err_mm"][df["beam"] == 1] ** 2).mean()), rel=1e-6)
    line = format_summary(s)
    assert "\n" not in line and "3-D RMSE" in line and f"{s['rmse_3d_mm']:.3f}" in line


def test_interact_pair_columns_and_exactness(tmp_path):
    t, e, y = _world(seed=1)
    df, s = correlate_recording(_interact(tmp_path, t, e, y), model="linear", xray_every_s=2.0, fifo=5)
    assert list(df.columns)[:5] == ["t", "ext_disp", "int_lr", "int_si", "int_ap"]
    assert s["format"] == "interact"
    # An affine relation: the linear model is exact (to the file's 6 decimals and the external
    # noise entering the fit, which is the same affine map) once the table is full.
    on = df["beam"] == 1
    assert on.any() and df["err_mm"][on].max() < 1e-3


def test_beam_off_until_table_full_and_counts(tmp_path):
    t, e, y = _world()
    df, _ = correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="deformation",
                                xray_every_s=3.0, fifo=4)
    snap = df["snapshot"].to_numpy().astype(bool)
    assert snap[0] and np.allclose(np.diff(df["t"][snap]), 3.0)
    # n_snapshots = snapshots taken at or before t (the FIFO holds at most 4).
    np.testing.assert_array_equal(df["n_snapshots"], np.minimum(np.cumsum(snap), 4))
    np.testing.assert_array_equal(df["beam"], (np.cumsum(snap) >= 4).astype(int))


@pytest.mark.parametrize("model", ["deformation", "dual_linear", "none"])
def test_causality_future_changes_never_change_the_past(tmp_path, model):
    """The prediction at time t uses only snapshots taken at or before t: rewriting the internal
    AND external traces from sample i0 on leaves every prediction before i0 unchanged, and the
    predictions from i0 on do change (the test can fail)."""
    t, e, y = _world(seed=2)
    i0 = 173                                   # between snapshots (every 10 samples)
    e2, y2 = e.copy(), y.copy()
    e2[i0:] += 3.0
    y2[i0:] += np.array([4.0, -3.0, 2.0])
    kw = dict(model=model, xray_every_s=2.0, fifo=5)
    a, _ = correlate_recording(_csv(tmp_path / "a.csv", t, e, y), **kw)
    b, _ = correlate_recording(_csv(tmp_path / "b.csv", t, e2, y2), **kw)
    cols = ["pred_int_lr", "pred_int_si", "pred_int_ap", "beam", "n_snapshots"]
    pd.testing.assert_frame_equal(a[cols].iloc[:i0], b[cols].iloc[:i0])
    if model != "none":
        assert not np.allclose(a[cols[:3]].iloc[i0:], b[cols[:3]].iloc[i0:])


def test_prediction_at_a_snapshot_uses_that_snapshot(tmp_path):
    """'At or before t': changing only the internal value at snapshot sample k changes the
    predictions from k on, not before."""
    t, e, y = _world(seed=3)
    k = 120                                    # a snapshot sample (every 10)
    y2 = y.copy()
    y2[k] += 5.0
    kw = dict(model="linear", xray_every_s=2.0, fifo=5)
    a, _ = correlate_recording(_csv(tmp_path / "a.csv", t, e, y), **kw)
    b, _ = correlate_recording(_csv(tmp_path / "b.csv", t, e, y2), **kw)
    p = ["pred_int_lr", "pred_int_si", "pred_int_ap"]
    assert a["snapshot"][k] == 1
    np.testing.assert_array_equal(a[p].iloc[:k].to_numpy(), b[p].iloc[:k].to_numpy())
    assert np.abs(a[p].iloc[k].to_numpy() - b[p].iloc[k].to_numpy()).max() > 0.1
    # Internal values between snapshots are never read.
    y3 = y.copy()
    y3[k + 1:k + 10] += 50.0
    c, _ = correlate_recording(_csv(tmp_path / "c.csv", t, e, y3), **kw)
    np.testing.assert_array_equal(a[p].to_numpy(), c[p].to_numpy())


def test_shift_detected_at_next_snapshot_with_delta(tmp_path):
    t, e, y = _world(n=500, seed=4)
    y2 = y.copy()
    y2[255:] += np.array([0.0, 4.0, 0.0])      # next snapshot at sample 260
    df, s = correlate_recording(_csv(tmp_path / "r.csv", t, e, y2), model="linear", xray_every_s=2.0,
                                fifo=5, delta_mm=1.0)
    assert s["detections"] == 1
    beam = df["beam"].to_numpy()
    assert beam[259] == 1 and beam[260] == 0
    # Off until 5 fresh snapshots (270, 280, ..., 310) rebuilt the table; the rebuilt model is exact.
    assert beam[260:310].sum() == 0 and beam[310] == 1
    assert df["err_mm"][310:].max() < 1e-3


def test_multi_marker_csv_uses_centres_of_mass(tmp_path):
    t, e, y = _world(seed=5)
    cols = {"ext_m1_x": e - 1.0, "ext_m1_y": 0 * e, "ext_m1_z": 0 * e,
            "ext_m2_x": e + 1.0, "ext_m2_y": 0 * e, "ext_m2_z": 0 * e}
    df = pd.DataFrame({"t": t, **cols, "int_x": y[:, 0], "int_y": y[:, 1], "int_z": y[:, 2]})
    df.to_csv(tmp_path / "m.csv", index=False)
    out, s = correlate_recording(tmp_path / "m.csv", model="linear", xray_every_s=2.0)
    assert s["rmse_3d_mm"] < 1e-3 and "pred_int_z" in out.columns and "ext_m2_x" in out.columns


# ---- refusals: options (ConfigError) and files (TraceFileError), nothing written -------------

@pytest.mark.parametrize("kw, msg", [
    (dict(model="kalman"), r"model = 'kalman' is not allowed; choose one of"),
    (dict(fifo=1), r"fifo = 1 is out of range; allowed \[2, 100\]"),
    (dict(fifo=2.5), r"fifo = 2.5 must be an integer; allowed \[2, 100\]"),
    (dict(xray_every_s=0.0), r"xray_every_s = 0.0 is out of range"),
    (dict(xray_every_s=0.05), r"xray_every_s = 0.05 is out of range for this recording .* allowed \[0.2, "),
    (dict(xray_every_s=30.0, fifo=5), r"xray_every_s = 30 is out of range .* fifo = 5"),
    (dict(delta_mm=-1.0), r"delta_mm = -1.0 is out of range"),
])
def test_bad_options_refused_and_nothing_written(tmp_path, kw, msg):
    t, e, y = _world(n=400)
    src = _csv(tmp_path / "r.csv", t, e, y)
    out = tmp_path / "o.csv"
    with pytest.raises(ConfigError, match=msg):
        correlate_recording(src, out=out, **kw)
    assert not out.exists()


def _lines_csv(t, e, y):
    return ["t,ext_ap,int_lr,int_si,int_ap"] + [f"{a:.1f},{b:.4f},{c:.4f},{d:.4f},{f:.4f}"
                                                 for a, b, (c, d, f) in zip(t, e, y)]


@pytest.mark.parametrize("edit, line, msg", [
    (lambda L: L.__setitem__(6, "1.0,nan,0.1,0.2,0.3"), 7, "not finite"),
    (lambda L: L.__setitem__(9, "0.2,1.0,0.1,0.2,0.3"), 10, "does not increase"),
    (lambda L: L.__setitem__(4, "0.6,1.0,0.1,0.2"), 5, "4 fields, the header has 5"),
    (lambda L: L.__setitem__(0, "t,int_lr,int_si"), 1, "needs a column 't', at least one 'ext_*'"),
])
def test_bad_csv_files_name_file_and_line(tmp_path, edit, line, msg):
    """``line`` is the file's 1-based line (list index + 1)."""
    t, e, y = _world(n=60)
    lines = _lines_csv(t, e, y)
    edit(lines)
    src = tmp_path / "bad.csv"
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.csv"
    with pytest.raises(TraceFileError) as err:
        correlate_recording(src, xray_every_s=1.0, out=out)
    assert f"bad.csv, line {line}" in str(err.value) and msg in str(err.value)
    assert not out.exists()


@pytest.mark.parametrize("which, row, text, msg", [
    ("int", 5, "1.0 nan 0.2 0.3 0 0 0", "is not finite"),
    ("int", 8, "0.4 0.1 0.2 0.3 0 0 0", "does not increase"),
    ("int", 3, "0.4 0.1 0.2 0.3 0 0", "6 fields, an internal trace"),
    ("ext", 7, "1.2 0.5 0.1", "3 fields, an external trace"),
    ("ext", 4, "0.6 inf", "is not finite"),
])
def test_bad_interact_files_name_file_and_line(tmp_path, which, row, text, msg):
    t, e, y = _world(n=60)
    src = _interact(tmp_path, t, e, y)
    target = src if which == "int" else tmp_path / "rec_resp.txt"
    lines = target.read_text().splitlines()
    lines[row - 1] = text
    target.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.csv"
    with pytest.raises(TraceFileError) as err:
        correlate_recording(src, xray_every_s=1.0, out=out)
    assert f"{target.name}, line {row}" in str(err.value) and msg in str(err.value)
    assert not out.exists()


def test_csv_with_external_argument_refused(tmp_path):
    t, e, y = _world(n=60)
    with pytest.raises(ConfigError, match="external"):
        correlate_recording(_csv(tmp_path / "r.csv", t, e, y), external=tmp_path / "x.txt")


def test_snapshot_mask_non_uniform_times():
    t = np.array([0.0, 0.4, 0.9, 1.0, 1.6, 2.1, 2.9, 3.05])
    np.testing.assert_array_equal(np.nonzero(snapshot_mask(t, 1.0))[0], [0, 3, 5, 7])


def test_real_interact_pair(shared_data):
    p = shared_data / "respiratory" / "interact_lark" / "1.Mean_motion_1_092.txt"
    df, s = correlate_recording(p, model="linear", xray_every_s=10.0, fifo=5)
    _, s_none = correlate_recording(p, model="none", xray_every_s=10.0, fifo=5)
    assert s["n_samples"] == len(df) > 1000 and 0.5 < s["beam_on_fraction"] < 1.0
    # Real breathing: tracking with the correlation model beats the static plan.
    assert s["rmse_3d_mm"] < 0.6 * s_none["rmse_3d_mm"]


def test_summary_json_beside_out_and_nothing_on_refusal(tmp_path):
    """The summary is written as ``<out>.json`` (the returned dict); a refused file leaves
    neither the CSV nor the JSON."""
    import json

    t, e, y = _world(n=100)
    out = tmp_path / "o.csv"
    _, s = correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="linear", xray_every_s=2.0,
                               fifo=10, out=out)
    back = json.loads((tmp_path / "o.json").read_text())
    assert back == json.loads(json.dumps(s)) and back["alignment"] is None and back["warnings"] == []
    lines = _lines_csv(t, e, y)
    lines[7] = "1.2,1.0,0.1,5000,0.3"                 # 5 m: impossible
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    out2 = tmp_path / "o2.csv"
    with pytest.raises(TraceFileError, match=r"bad\.csv, line 8: column 'int_si' = '5000' is beyond ±1000 mm"):
        correlate_recording(tmp_path / "bad.csv", xray_every_s=1.0, out=out2)
    assert not out2.exists() and not (tmp_path / "o2.json").exists()


def test_non_finite_predictions_counted_exit_3_nothing_written(tmp_path, capsys, monkeypatch):
    """Whatever makes a model's predictions non-finite, ``mocomp correlate`` counts them, exits 3
    and writes nothing."""
    import jax.numpy as jnp

    import mocomp.experiments.correlate as cr
    from mocomp.experiments.cli import main

    real = cr._stream_jit

    def poisoned(est, fifo, freeze):
        f = real(est, fifo, freeze)
        return lambda *a: (lambda o: o._replace(pred=o.pred.at[10:13].set(jnp.nan)))(f(*a))

    monkeypatch.setattr(cr, "_stream_jit", poisoned)
    t, e, y = _world(n=100)
    out = tmp_path / "o.csv"
    assert main(["correlate", str(_csv(tmp_path / "r.csv", t, e, y)), "--xray-every", "2", "--fifo", "10",
                 "--init-xrays", "0", "--out", str(out)]) == 3
    # 3 samples x 1 target x 3 axes
    assert "9 of 300 predictions are not finite" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_real_pair_of_unequal_lengths_is_aligned(shared_data, tmp_path):
    """A real pair whose external file lacks its last row (as exports come): aligned by time, the
    run matches the run on the pair cut to the same rows, and the summary says what was trimmed."""
    src = shared_data / "respiratory" / "interact_lark" / "1.Mean_motion_1_092"
    internal = src.with_name(src.name + ".txt").read_text().splitlines()[:300]
    external = src.with_name(src.name + "_resp.txt").read_text().splitlines()[:300]
    (tmp_path / "a.txt").write_text("\n".join(internal) + "\n")
    (tmp_path / "a_resp.txt").write_text("\n".join(external[:-1]) + "\n")
    (tmp_path / "b.txt").write_text("\n".join(internal[:-1]) + "\n")
    (tmp_path / "b_resp.txt").write_text("\n".join(external[:-1]) + "\n")
    a, sa = correlate_recording(tmp_path / "a.txt", model="linear", xray_every_s=5.0, fifo=10)
    b, sb = correlate_recording(tmp_path / "b.txt", model="linear", xray_every_s=5.0, fifo=10)
    pd.testing.assert_frame_equal(a, b)
    assert sa["alignment"]["internal_trimmed"] == 1 and sb["alignment"]["internal_trimmed"] == 0
    assert len(sa["warnings"]) == 1 and "1 internal and 0 external" in sa["warnings"][0]


def test_lagged_models_recover_a_lag_and_the_gated_one_starts_early(tmp_path):
    """internal = a e(t - 0.4 s) + b (the velocity window, two samples): the lagged model is
    exact once its table spans the range (the linear one is not); the gated one switches the
    beam on as soon as its leave-one-out check passes, before the FIFO of 10 is full, and the
    ungated one only with the full FIFO."""
    t, e, _ = _world(seed=3)
    lag = 2
    y = np.asarray([1.0, -2.0, 3.0]) + np.r_[np.full(lag, e[0]), e[:-lag]][:, None] * np.asarray([0.5, 2.0, -1.0])
    src = _csv(tmp_path / "r.csv", t[lag:], e[lag:], y[lag:])
    kw = dict(xray_every_s=1.6, fifo=10, vel_window_s=lag / RATE, dtype="float64")
    free, s_free = correlate_recording(src, model="lagged", **kw)
    gated, s_gated = correlate_recording(src, model="lagged_gated", **kw)
    lin, _ = correlate_recording(src, model="linear", **kw)
    late = np.arange(len(free)) >= len(free) // 2
    # exact up to the smallest ridge of the grid (1e-3 on standardised terms: ~1e-3 mm here)
    assert free["err_mm"][late].max() < 5e-3 and lin["err_mm"][late].mean() > 0.1
    first_on = lambda df: int(df["n_snapshots"][df["beam"] == 1].iloc[0])   # noqa: E731
    assert first_on(free) == 10 and 3 <= first_on(gated) < 10
    assert s_gated["beam_on_fraction"] > s_free["beam_on_fraction"]


def test_drift_model_follows_a_baseline_drift_and_starts_with_its_memory(tmp_path):
    """internal = a e(t) + b t + c: the drift model (trend taken at the newest X-ray) is off by
    no more than the drift since that X-ray, |b| x 10 s, once its memory is filled; the lagged
    model without the trend lags behind it.  Its beam comes on with the snapshots of its memory,
    1 + ceil(3 fade_s / xray_every_s) = 15 at 10 s, before the FIFO of 20 is full."""
    from mocomp.experiments.correlate import MEMORY_FADES, first_beam_snapshots
    from mocomp.models.correlation_models import make_correlation_model
    from mocomp.models.lagged_correlation import DRIFT_FADE_S

    t, e, _ = _world(n=int(250 * RATE), seed=4)
    b = np.asarray([0.004, 0.01, -0.006])                   # mm/s: 0.6 mm/min along SI
    y = np.asarray([1.0, -2.0, 3.0]) + e[:, None] * np.asarray([0.5, 2.0, -1.0]) + t[:, None] * b
    src = _csv(tmp_path / "d.csv", t, e, y)
    kw = dict(xray_every_s=10.0, fifo=20, dtype="float64")
    drift, s_drift = correlate_recording(src, model="lagged_drift", **kw)
    plain, _ = correlate_recording(src, model="lagged", **kw)
    n_mem = 1 + int(np.ceil(MEMORY_FADES * DRIFT_FADE_S / 10.0))
    assert n_mem == first_beam_snapshots(make_correlation_model("lagged_drift", 20), 20, 10.0) == 15
    # two time scales: the terms weigh the whole FIFO, so the beam waits for all of it
    assert first_beam_snapshots(make_correlation_model("lagged_level", 20), 20, 10.0) == 20
    first_on = int(drift["n_snapshots"][drift["beam"] == 1].iloc[0])
    assert first_on == n_mem
    late = drift["n_snapshots"] >= 20
    assert drift["err_mm"][late].max() <= np.linalg.norm(b) * 10.0 + 1e-2
    assert plain["err_mm"][late].mean() > 2 * drift["err_mm"][late].mean()


def test_default_fifo_follows_the_study_ranking(tmp_path):
    """Without --fifo: the recommended FIFO for the recommended model, the best-ranked FIFO of
    another model, the fallback for a model the ranking lacks or an unreadable file."""
    from mocomp.experiments.correlate import FALLBACK_FIFO, default_fifo

    rec = {"recommended": {"model": "lagged_drift", "fifo": 30, "ranking": [
        {"method": "lagged_drift", "fifo": 30, "rmse_mm": 1.6}, {"method": "deformation", "fifo": 10, "rmse_mm": 2.8},
        {"method": "deformation", "fifo": 5, "rmse_mm": 2.9}]}}
    p = tmp_path / "r.json"
    p.write_text(json.dumps(rec))
    assert default_fifo("lagged_drift", p) == 30
    assert default_fifo("deformation", p) == 10
    assert default_fifo("quadratic", p) == FALLBACK_FIFO
    assert default_fifo("deformation", tmp_path / "missing.json") == FALLBACK_FIFO


def test_short_recording_needs_only_the_snapshots_the_beam_waits_for(tmp_path):
    """A fading model's beam comes on before its FIFO is full, so a recording that holds those
    snapshots (not the whole FIFO) is accepted; one too short for them is refused naming the need."""
    from mocomp.experiments.correlate import first_beam_snapshots, make_estimator

    est = make_estimator("lagged_drift", 30)
    need = first_beam_snapshots(est, 30, 10.0)
    assert need < 30
    t, e, y = _world(n=int((need + 2) * 10 * RATE))
    _, s = correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="lagged_drift", xray_every_s=10.0,
                               fifo=30)
    assert s["fifo"] == 30
    t, e, y = _world(n=int((need - 3) * 10 * RATE))
    with pytest.raises(ConfigError, match=f"the beam needs {need} snapshots"):
        correlate_recording(_csv(tmp_path / "s.csv", t, e, y), model="lagged_drift", xray_every_s=10.0, fifo=30)


# ---- the initialisation stage (--init-xrays) ----------------------------------------------------

def test_init_stage_mask_is_the_studies_timeline():
    """On a uniform 5 Hz grid, with spacings that are whole numbers of samples, the
    initialisation X-rays and the treatment X-rays fall on j x init_step, then t0 + j L, written
    out here independently; a spacing that is not (1.5 s at 5 Hz) takes the first sample at or
    after each X-ray time: 0, 8, 15, 23, 30.  The real-pair studies use this timeline
    (``resp_common.real_snapshots``; tested against correlate in test_resp_correlation)."""
    from mocomp.experiments.correlate import init_then_treat_mask

    t = 100.0 + np.arange(1500) / RATE                       # 300 s, not starting at 0
    mask, start = init_then_treat_mask(t, 10.0, 21, 2.0)
    init_step, L = int(round(2.0 * RATE)), int(round(10.0 * RATE))
    t0 = 21 * init_step
    want = np.r_[np.arange(21) * init_step, t0 + np.arange((1500 - t0) // L + 1) * L]
    want = want[want < 1500]
    np.testing.assert_array_equal(np.flatnonzero(mask), want)
    assert start == pytest.approx(42.0)
    odd, _ = init_then_treat_mask(t, 10.0, 4, 1.5)
    np.testing.assert_array_equal(np.flatnonzero(odd)[:5], [0, 8, 15, 23, 30])
    plain, s0 = init_then_treat_mask(t, 10.0, 0, 1.5)
    np.testing.assert_array_equal(plain, snapshot_mask(t, 10.0))
    assert s0 == 0.0


def test_init_stage_turns_the_beam_on_when_treatment_starts(tmp_path):
    """lagged_level (its beam waits for the whole FIFO): without an initialisation stage the beam
    comes on at the 20th X-ray, 190 s in; with 20 initial X-rays 1.5 s apart it comes on at the
    first treatment sample (30 s) and never during the stage; the exact affine world is then
    predicted to round-off over every beam-on sample."""
    t, e, y = _world(n=int(250 * RATE), seed=5)
    src = _csv(tmp_path / "r.csv", t, e, y)
    kw = dict(model="lagged_level", xray_every_s=10.0, fifo=20, dtype="float64")
    plain, s_plain = correlate_recording(src, **kw)
    init, s_init = correlate_recording(src, init_xrays=20, init_interval_s=1.5, **kw)
    on_p = plain["t"][plain["beam"] == 1]
    on_i = init["t"][init["beam"] == 1]
    assert on_p.iloc[0] == pytest.approx(190.0) and on_i.iloc[0] == pytest.approx(30.0)
    assert s_init["beam_on_fraction"] > 0.85 > 0.3 > s_plain["beam_on_fraction"]
    assert s_init["treatment_start_s"] == pytest.approx(30.0) and s_init["init_xrays"] == 20
    assert int(init["n_snapshots"][init["t"] < 30.0].max()) == 20
    assert s_init["rmse_3d_mm"] < 1e-3
    assert "after 20 initial X-rays 1.5 s apart" in format_summary(s_init)


@pytest.mark.parametrize("kw, field", [({"init_xrays": -1}, "init_xrays"), ({"init_xrays": 2.5}, "init_xrays"),
                                        ({"init_xrays": 5, "init_interval_s": 0.0}, "init_interval_s"),
                                        ({"init_xrays": 500, "init_interval_s": 1.0}, "init_xrays")])
def test_init_stage_out_of_range_is_refused_naming_the_field(tmp_path, kw, field):
    t, e, y = _world(n=int(100 * RATE), seed=6)
    out = tmp_path / "o.csv"
    with pytest.raises(ConfigError, match=field):
        correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="linear", fifo=5, out=out, **kw)
    assert not out.exists()


def test_cli_init_stage(tmp_path, capsys):
    """mocomp correlate --init-xrays/--init-interval: passed through (the summary line says so),
    and an out-of-range value exits 2 naming the option, writing nothing."""
    from mocomp.experiments.cli import main

    t, e, y = _world(n=int(120 * RATE), seed=7)
    src = str(_csv(tmp_path / "r.csv", t, e, y))
    out = tmp_path / "o.csv"
    assert main(["correlate", src, "--model", "linear", "--fifo", "5", "--init-xrays", "6",
                 "--init-interval", "2", "--out", str(out)]) == 0
    assert "after 6 initial X-rays 2 s apart" in capsys.readouterr().out
    assert json.loads(out.with_suffix(".json").read_text())["treatment_start_s"] == pytest.approx(12.0)
    bad = tmp_path / "b.csv"
    assert main(["correlate", src, "--model", "linear", "--fifo", "5", "--init-xrays", "-3", "--out", str(bad)]) == 2
    assert "init_xrays" in capsys.readouterr().err and not bad.exists()


def test_fifo_larger_than_the_stage_starts_from_its_snapshots(tmp_path):
    """As in the studies: lagged_level with FIFO 30 after a 21-X-ray stage (fewer than the FIFO
    it would wait for) turns the beam on when the stage ends, with the stage's 21 snapshots."""
    from mocomp.experiments.correlate import first_beam_snapshots, make_estimator

    est = make_estimator("lagged_level", 30)
    assert first_beam_snapshots(est, 30, 10.0) == 30
    assert first_beam_snapshots(est, 30, 10.0, init_xrays=21) == 21
    assert first_beam_snapshots(make_estimator("lagged_drift", 30), 30, 10.0, init_xrays=21) == \
        min(21, first_beam_snapshots(make_estimator("lagged_drift", 30), 30, 10.0))
    t, e, y = _world(n=int(120 * RATE), seed=8)
    df, s = correlate_recording(_csv(tmp_path / "r.csv", t, e, y), model="lagged_level", fifo=30,
                                init_xrays=21, init_interval_s=1.5, dtype="float64")
    on = df[df["beam"] == 1]
    # the first sample at or after 21 x 1.5 s, where the first treatment X-ray is taken too
    assert on["t"].iloc[0] == pytest.approx(31.6) and int(on["n_snapshots"].iloc[0]) == 22
    assert s["rmse_3d_mm"] < 1e-3


def test_cli_defaults_to_the_recommended_protocol(tmp_path, capsys):
    """Without --init-xrays/--init-interval/--xray-every, ``mocomp correlate`` runs the protocol
    results/resp_correlation.json's recommendation was ranked under."""
    from mocomp.experiments import correlate as cr
    from mocomp.experiments.cli import main

    t, e, y = _world(n=int(150 * RATE), seed=9)
    out = tmp_path / "o.csv"
    assert main(["correlate", str(_csv(tmp_path / "r.csv", t, e, y)), "--model", "linear", "--fifo", "5",
                 "--out", str(out)]) == 0
    s = json.loads(out.with_suffix(".json").read_text())
    assert (s["init_xrays"], s["xray_every_s"]) == (cr.RECOMMENDED_INIT_XRAYS, cr.RECOMMENDED_XRAY_EVERY_S)
    assert s["treatment_start_s"] == pytest.approx(cr.RECOMMENDED_INIT_XRAYS * cr.RECOMMENDED_INIT_INTERVAL_S)
