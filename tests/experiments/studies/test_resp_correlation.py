"""The resp_correlation study (Schweikard et al. 2000, "Practical Improvements", regression-line
test) through the run skeleton: config validation, the regression line, the recommendation that
``mocomp correlate`` defaults to, and an interrupted run resumed to the same CSVs."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "resp_correlation.toml"


def _raw(**tables):
    return {"kind": "resp_correlation", **tables}


@pytest.mark.parametrize("raw, msg", [
    (_raw(correlation_study={"models": ["linear:1"]}),
     r"correlation_study\.models\[0\] fifo = 1 is out of range; allowed \[2, 100\]"),
    (_raw(correlation_study={"models": ["kalman:5"]}), r"correlation_study\.models\[0\] = 'kalman' is not allowed"),
    (_raw(correlation_study={"models": ["linear:x"]}), r"fifo 'x' is not an integer"),
    (_raw(correlation_study={"models": ["linear:5", "linear"]}), "duplicated entries"),
    (_raw(correlation_study={"models": []}), r"correlation_study\.models = \[\] must list"),
    (_raw(real={"folder": "/nowhere/at/all"}), r"real\.folder = '/nowhere/at/all' is not a folder"),
    (_raw(methods=["linear"]), "unknown top-level key"),
    (_raw(correlation_study={"xray_offsets_s": [0.0, -1.0]}),
     r"correlation_study\.xray_offsets_s\[1\] = -1\.0 is out of range; allowed \[0, 600\) s"),
    (_raw(correlation_study={"xray_offsets_s": [2.5, 2.5]}), r"xray_offsets_s has duplicated entries"),
    (_raw(correlation_study={"xray_offsets_s": []}), r"correlation_study\.xray_offsets_s"),
])
def test_config_refused_with_key_and_range(raw, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(raw)


def test_a_bad_real_pair_is_refused_before_computing(bad_pair_folder, tmp_path, capsys):
    """The real pairs are read before the synthetic part: a bad file exits 2 naming file and line,
    and the run leaves nothing (no piece, no manifest, no output folder)."""
    from mocomp.experiments.cli import main

    cfg = tmp_path / "rc.toml"
    cfg.write_text(f"""kind = "resp_correlation"
name = "rc_bad"
[correlation_study]
models = ["linear:5"]
regression_snapshots = 5
[eval]
patients = 2
chunk = 1
[treatment]
treat_s = 20.0
[sensor]
ir_rate_hz = 10.0
[real]
folder = "{bad_pair_folder}"
""")
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "b_bad.txt, line 50" in err and "'nan' is not finite" in err, err
    assert "Traceback" not in err and "patients 0-0" not in err  # nothing computed
    assert not out.exists()


def test_regression_rms():
    from mocomp.experiments.studies.resp_correlation import regression_rms

    x = np.linspace(0, 10, 50)
    noise = np.tile([0.3, -0.3], 25)
    a, b, r = regression_rms(x, 2.0 * x + 1.0 + noise)
    # The alternating +-0.3 is (almost) orthogonal to the line: slope ~2, RMS ~0.3.
    assert a == pytest.approx(2.0, abs=0.02) and r == pytest.approx(0.3, abs=0.01)


def test_recommend_picks_the_lowest_mean_on_the_real_traces():
    from mocomp.experiments.studies.resp_correlation import RECOMMEND_MIN_DUTY, recommend

    rows = [("interact", "a", "deformation", 5, 3.0, 1.0), ("interact", "b", "deformation", 5, 5.0, 1.0),
            ("interact", "a", "linear", 10, 2.0, 1.0), ("interact", "b", "linear", 10, 4.0, 1.0),
            ("interact", "a", "none", 5, 0.1, 1.0), ("synthetic", "s", "quadratic", 5, 0.5, 1.0),
            # gated off on trace b (no beam-on sample): not comparable, left out
            ("interact", "a", "lagged_gated", 10, 0.5, 0.8), ("interact", "b", "lagged_gated", 10, np.nan, 0.0),
            # on too little of the time on average
            ("interact", "a", "gating", 5, 1.0, RECOMMEND_MIN_DUTY / 2), ("interact", "b", "gating", 5, 1.0, 1.0)]
    table = pd.DataFrame(rows, columns=["source", "trace", "method", "fifo", "rmse_mean_mm", "beam_on_fraction"])
    rec = recommend(table)
    assert (rec["model"], rec["fifo"]) == ("linear", 10)   # 'none', gated-off and synthetic rows left out
    assert [(r["method"], r["fifo"]) for r in rec["ranking"]] == [("linear", 10), ("deformation", 5)]
    assert rec["rmse_mm"] == 3.0 and rec["deformation_fifo5_rmse_mm"] == 4.0
    assert rec["reduction_vs_deformation_fifo5"] == pytest.approx(0.25)
    assert recommend(table[table.source == "synthetic"])["model"] == "quadratic"


def test_real_summary_is_the_median_over_the_traces_with_beam_on():
    from mocomp.experiments.studies.resp_correlation import real_summary

    rows = [("interact", "a", "linear", 5, 1.0, 1.0), ("interact", "b", "linear", 5, 3.0, 1.0),
            ("interact", "c", "linear", 5, 8.0, 0.5), ("interact", "a", "lagged_gated", 10, 0.5, 0.2),
            ("interact", "b", "lagged_gated", 10, np.nan, 0.0), ("synthetic", "s", "linear", 5, 0.1, 1.0)]
    table = pd.DataFrame(rows, columns=["source", "trace", "method", "fifo", "rmse_mean_mm", "beam_on_fraction"])
    got = real_summary(table)
    assert list(zip(got.method, got.fifo)) == [("lagged_gated", 10), ("linear", 5)]   # by median RMSE
    lin = got.iloc[1]
    assert (lin.traces, lin.traces_beam_on, lin.rmse_median_mm, lin.rmse_mean_mm) == (3, 3, 3.0, 4.0)
    assert lin.beam_on_fraction_mean == pytest.approx(2.5 / 3) and lin.beam_on_fraction_median == 1.0
    gated = got.iloc[0]
    assert (gated.traces, gated.traces_beam_on, gated.rmse_median_mm) == (2, 1, 0.5)
    assert gated.beam_on_fraction_mean == pytest.approx(0.1)


def test_real_summary_gives_the_held_out_traces_apart():
    from mocomp.experiments.studies.resp_correlation import real_summary

    rows = [("interact", "a", "linear", 5, 1.0, 1.0), ("interact", "b", "linear", 5, 3.0, 1.0),
            ("interact", "c", "linear", 5, 8.0, 0.5), ("interact", "a", "lagged_gated", 10, 0.5, 0.2),
            ("interact", "b", "lagged_gated", 10, np.nan, 0.0)]
    table = pd.DataFrame(rows, columns=["source", "trace", "method", "fifo", "rmse_mean_mm", "beam_on_fraction"])
    got = real_summary(table, held_out=("b",)).set_index("method")
    lin, gated = got.loc["linear"], got.loc["lagged_gated"]
    assert (lin.traces_held_out, lin.rmse_median_held_out_mm, lin.beam_on_fraction_mean_held_out) == (1, 3.0, 1.0)
    assert (lin.rmse_median_rest_mm, lin.beam_on_fraction_mean_rest) == (4.5, 0.75)
    assert np.isnan(gated.rmse_median_held_out_mm) and gated.beam_on_fraction_mean_held_out == 0.0
    assert (gated.rmse_median_rest_mm, gated.beam_on_fraction_mean_rest) == (0.5, 0.2)
    none_held = real_summary(table).set_index("method").loc["linear"]
    assert none_held.traces_held_out == 0 and np.isnan(none_held.rmse_median_held_out_mm)
    assert none_held.rmse_median_rest_mm == none_held.rmse_median_mm == 3.0


def test_held_out_refused_when_not_a_pair_or_repeated():
    from mocomp.experiments.runner import data_root

    with pytest.raises(ConfigError, match="correlation_study.held_out has duplicated entries"):
        load_config(_raw(correlation_study={"held_out": ["Test_motion_091", "Test_motion_091"]}))
    if not (data_root() / "respiratory" / "interact_lark").is_dir():
        pytest.skip("the shared IntERAct pairs are absent (set MOCOMP_DATA)")
    with pytest.raises(ConfigError, match=r"correlation_study\.held_out\[0\] = 'nope' is not one of the IntERAct "
                                          r"pairs of real\.folder; choose among \['1\.Mean_motion_1_092'"):
        load_config(_raw(correlation_study={"held_out": ["nope"]}))
    cfg = load_config(CONFIG)[1]
    assert len(cfg.correlation_study.held_out) == 4


def test_correlate_default_is_the_committed_recommendation():
    """``mocomp correlate`` defaults to the model results/resp_correlation.json recommends and to
    the protocol it was ranked under, which is the committed config's."""
    import inspect

    from mocomp.experiments import correlate as cr

    rec = json.loads((ROOT / "results" / "resp_correlation.json").read_text())["recommended"]
    assert (rec["model"], rec["fifo"]) == (cr.RECOMMENDED_MODEL, cr.RECOMMENDED_FIFO)
    sig = inspect.signature(cr.correlate_recording).parameters
    assert (sig["model"].default, sig["fifo"].default) == (cr.RECOMMENDED_MODEL, cr.RECOMMENDED_FIFO)
    cfg = load_config(CONFIG)[1]
    want = (cfg.treatment.init_xrays, cfg.treatment.init_interval_s, cfg.sensor.xray_interval_s)
    assert (rec["protocol"]["init_xrays"], rec["protocol"]["init_interval_s"],
            rec["protocol"]["xray_interval_s"]) == want
    assert (cr.RECOMMENDED_INIT_XRAYS, cr.RECOMMENDED_INIT_INTERVAL_S, cr.RECOMMENDED_XRAY_EVERY_S) == want
    assert (sig["init_xrays"].default, sig["init_interval_s"].default, sig["xray_every_s"].default) == want


@pytest.mark.parametrize("protocol", [None, "x", {"init_xrays": -1, "init_interval_s": 1.5, "xray_interval_s": 10},
                                      {"init_xrays": 2.0, "init_interval_s": 1.5, "xray_interval_s": 10},
                                      {"init_xrays": 5, "init_interval_s": 0, "xray_interval_s": 10},
                                      {"init_xrays": 5, "init_interval_s": 1.5}])
def test_protocol_falls_back_when_the_json_lacks_a_usable_one(tmp_path, protocol):
    from mocomp.experiments.correlate import FALLBACK_PROTOCOL, recommended_protocol

    path = tmp_path / "resp_correlation.json"
    path.write_text(json.dumps({"recommended": {"model": "linear", "fifo": 5, "protocol": protocol}}))
    fb = FALLBACK_PROTOCOL
    assert recommended_protocol(path) == (fb["init_xrays"], fb["init_interval_s"], fb["xray_interval_s"])
    path.write_text(json.dumps({"recommended": {"protocol": {"init_xrays": 7, "init_interval_s": 2,
                                                             "xray_interval_s": 5}}}))
    assert recommended_protocol(path) == (7, 2.0, 5.0)


def test_study_and_correlate_agree_on_a_real_pair(shared_data, tmp_path):
    """The study's row for a real pair is the mean over its X-ray offsets of what ``mocomp
    correlate`` gives with the config's protocol on the recording started that much later (both
    on ``resp_common.init_then_treat_mask``'s timeline; 1.5 s at 5 Hz is not a whole number of
    samples), over the study's whole X-ray intervals: the two code paths
    (``models.correlation.track`` on the study's snapshots, ``track_stream`` over the
    recording) agree to 1e-5 relative in float64 (the CSV keeps 6 digits), for FIFOs larger and
    smaller than the stage, and the study adds no localisation noise to the recorded positions
    (``real_xray_sigma_mm`` = 0).  Two pairs: on Test_motion_101 the median sample interval is a
    hair above 0.2 s.  (Not the deformation model: its closest point on a polyline jumps between
    segments, so round-off alone moves its RMSE by ~1 % on a pair.)"""
    from mocomp.experiments import runner
    from mocomp.experiments.correlate import correlate_recording

    folder = shared_data / "respiratory" / "interact_lark"
    names = ["Test_motion_101", "Test_motion_103"]
    models = (("lagged_level", 30), ("linear", 5), ("lagged_drift", 10))
    offsets, rate = (0.0, 5.0), 5.0
    runner.run_study(CONFIG, tmp_path / "s", overrides=(
        "correlation_study.synthetic=false", f"correlation_study.models={[f'{m}:{k}' for m, k in models]}",
        f"correlation_study.xray_offsets_s={list(offsets)}", f"real.traces={names}", f"real.folder='{folder}'",
        "dtype='float64'"))
    table = pd.read_csv(tmp_path / "s" / "resp_correlation.csv").set_index(["trace", "method", "fifo"])
    cfg = load_config(CONFIG)[1]
    tr = cfg.treatment
    t0 = int(np.ceil(tr.init_xrays * tr.init_interval_s * rate - 1e-6))   # the first sample at or after 31.5 s
    L = round(cfg.sensor.xray_interval_s * rate)
    for name in names:
        files = []
        for off in offsets:   # the recording started off s later: its first off x rate rows dropped
            cut = int(round(off * rate))
            for suffix in ("", "_resp"):
                rows = (folder / f"{name}{suffix}.txt").read_text().splitlines()[cut:]
                (tmp_path / f"{name}_{cut}{suffix}.txt").write_text("\n".join(rows) + "\n")
            files.append(tmp_path / f"{name}_{cut}.txt")
        for model, fifo in models:
            want = []
            for f in files:
                df, _ = correlate_recording(f, model=model, fifo=fifo, dtype="float64")  # protocol: the defaults
                err = df["err_mm"].to_numpy()[t0:t0 + (len(df) - t0) // L * L]
                beam = df["beam"].to_numpy()
                assert beam[t0:].all() and not beam[:t0].any()
                want.append(np.sqrt(np.mean(err ** 2)))
            row = table.loc[(name, model, fifo)]
            assert row["n"] == len(offsets) and want[0] != pytest.approx(want[1], rel=1e-3)
            assert row["rmse_mean_mm"] == pytest.approx(np.mean(want), rel=1e-5), (name, model)



@pytest.mark.parametrize("text", [None, "{not json", '{"other": 1}', '{"recommended": {"model": "kalman", "fifo": 5}}',
                                  '{"recommended": {"model": "linear", "fifo": 1}}',
                                  '{"recommended": {"model": "linear", "fifo": "10"}}'])
def test_recommendation_falls_back_when_the_json_is_unusable(tmp_path, text):
    from mocomp.experiments.correlate import FALLBACK_FIFO, FALLBACK_MODEL, recommended

    path = tmp_path / "resp_correlation.json"
    if text is not None:
        path.write_text(text)
    assert recommended(path) == (FALLBACK_MODEL, FALLBACK_FIFO)
    path.write_text('{"recommended": {"model": "dual_linear", "fifo": 20}}')
    assert recommended(path) == ("dual_linear", 20)


def test_the_packaged_recommendation_is_the_committed_study_s():
    """The copy that installs with the package (a non-editable install has no results/) holds
    the committed study's ``recommended`` entry, so ``mocomp correlate`` has the same defaults
    there; refresh it with ``correlate.write_packaged_recommendation()``."""
    from mocomp.experiments import correlate as c

    study = json.loads(c.STUDY_RECOMMENDATION.read_text())["recommended"]
    packaged = json.loads(c.PACKAGED_RECOMMENDATION.read_text())["recommended"]
    assert packaged == study, "run correlate.write_packaged_recommendation() after re-running the study"
    assert c.recommended(c.PACKAGED_RECOMMENDATION) == c.recommended(c.STUDY_RECOMMENDATION) != (
        c.FALLBACK_MODEL, c.FALLBACK_FIFO)
    assert c.recommended_protocol(c.PACKAGED_RECOMMENDATION) == c.recommended_protocol(c.STUDY_RECOMMENDATION)


def test_tiny_run_resumes(stop_and_resume, tmp_path):
    from mocomp.experiments.runner import data_root

    study, _ = load_config(CONFIG)
    real = (data_root() / "respiratory" / "interact_lark").is_dir()
    csvs = ["resp_correlation.csv", "resp_correlation_series.csv", "resp_correlation_regression.csv"] + (
        ["resp_correlation_real_summary.csv"] if real else [])
    seen = stop_and_resume(CONFIG, "resp_correlation", csvs, n_first=2, overrides=study.tiny)
    assert [k for k, _ in seen] == ["fifo005_p000000000", "fifo005_p000000001", "regression_synthetic"] + (
        ["interact000"] if real else [])
    out = tmp_path / "a"
    table = pd.read_csv(out / "resp_correlation.csv")
    assert set(zip(table.method, table.fifo)) == {("linear", 5), ("none", 5)}
    meta = json.loads((out / "resp_correlation.json").read_text())
    rec = meta["recommended"]
    assert (rec["model"], rec["fifo"]) == ("linear", 5)  # 'none' is never recommended
    reg = pd.read_csv(out / "resp_correlation_regression.csv")
    assert (reg["n_snapshots"] == 5).all() and (reg.source == "synthetic").sum() == 2
    if real:
        assert "over the interact traces" in rec["criterion"]
        assert set(meta["inputs"]) == {"respiratory/interact_lark/1.Mean_motion_1_092.txt",
                                       "respiratory/interact_lark/1.Mean_motion_1_092_resp.txt"}
        assert set(table.loc[table.source == "interact", "trace"]) == {"1.Mean_motion_1_092"}
        summary = pd.read_csv(out / "resp_correlation_real_summary.csv")
        real_rows = table[table.source == "interact"].set_index(["method", "fifo"])
        for r in summary.itertuples():
            assert r.rmse_median_mm == pytest.approx(real_rows.loc[(r.method, r.fifo), "rmse_mean_mm"], rel=1e-5)
    assert (out / "resp_correlation.png").exists()
