"""The arm_tracking study (the Table 1-calibrated arm follows the correlation model's predicted
internal target) through the run skeleton: config validation, real-data folders (named and
missing: refused; default and absent: skipped), the real pairs read, and a tiny run killed with
SIGKILL after its first piece, then resumed: CSVs byte-identical to an uninterrupted run, whose
tables are checked against the correlation model's own error (an independent reference)."""
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "resp_tracking.toml"
T1 = ROOT / "configs" / "table1_robot_lag.toml"

TINY = f"""kind = "arm_tracking"
name = "at_tiny"
table1_config = "{T1}"
[correlation]
models = ["deformation"]
[synthetic]
patients = 1
treat_s = 10.0
[real]
enabled = false
[prediction]
methods = ["none", "wavelet_lms", "future"]
[eval]
warmup_s = 2.0
"""
CSVS = ("at_tiny.csv", "at_tiny_runs.csv", "at_tiny_latency_prediction.csv", "at_tiny_series.csv")


def _raw(**sections) -> dict:
    return {"kind": "arm_tracking", "table1_config": str(T1), **sections}


def test_config_validation():
    study, cfg = load_config(CONFIG)
    assert study.kind == "arm_tracking" and cfg.name == "arm_resp_tracking"
    assert cfg.correlation.models == ("deformation", "linear")
    with pytest.raises(ConfigError, match="kalman"):
        load_config(_raw(prediction={"methods": ["kalman"]}))
    with pytest.raises(ConfigError, match="sensor.ir_rate_hz.*integer"):
        load_config(_raw(sensor={"ir_rate_hz": 33.0}))
    with pytest.raises(ConfigError, match="correlation.init_xrays"):
        load_config(_raw(correlation={"init_xrays": 5}))
    with pytest.raises(ConfigError, match="internal.lr_axis"):
        load_config(_raw(internal={"lr_axis": [0.0, 0.0, 0.0]}))
    with pytest.raises(ConfigError, match="float32 only"):
        load_config(_raw(dtype="float64"))
    with pytest.raises(ConfigError, match="unknown"):  # the seed is the top-level one
        load_config(_raw(eval={"seed": 1}))
    # the Table 1 config is read and validated as a robot_lag config
    with pytest.raises(ConfigError, match="table1_config.*does not exist"):
        load_config({**_raw(), "table1_config": "configs/none.toml"})
    with pytest.raises(ConfigError, match="table1_config.*robot_lag"):
        load_config({**_raw(), "table1_config": str(CONFIG)})
    load_config(CONFIG, study.tiny)
    # the calibration's file keys the digest (no real data read here)
    assert study.inputs(load_config(tomllib.loads(TINY))[1]) == [T1]


@pytest.mark.parametrize("sets, msg", [
    # 'ekf' is skipped (heart band): alone it leaves nothing to run
    (['prediction.methods=["ekf"]'], r"prediction\.methods = \['ekf'\] leaves no method.*'none', 'nlms'"),
    (["eval.warmup_s=1000"], r"eval\.warmup_s = 1000.* below synthetic\.treat_s = 10\.0.*allowed \[0, 10\)"),
    (["internal.si_axis=[1.0, 0.0, 0.0]"], r"internal\.lr_axis = .* and internal\.si_axis = .* not perpendicular"),
    (["internal.ap_axis=[0.0, -1.0, 0.1]"], r"internal\.si_axis = .* and internal\.ap_axis = .* not perpendicular"),
], ids=["ekf_only", "warmup_beyond_treatment", "si_parallel_to_lr", "ap_near_si"])
def test_refused_before_computing(tmp_path, capsys, sets, msg):
    """Bad settings exit 2 with a message naming the key, before any piece: no output folder."""
    from mocomp.experiments.cli import main

    cfg = tmp_path / "at_tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), *(a for s in sets for a in ("--set", s))]) == 2
    err = capsys.readouterr().err
    assert re.search(msg, err), err
    assert "Traceback" not in err
    assert not out.exists()


def test_real_data_folders(tmp_path, monkeypatch):
    from mocomp.experiments.studies.arm_tracking import real_traces
    from mocomp.experiments.study import RunContext

    # named explicitly but missing: refused, naming the key
    with pytest.raises(ConfigError, match="real.folder"):
        load_config(_raw(real={"folder": str(tmp_path / "nowhere")}))
    # the default folder absent: skipped with a message
    monkeypatch.setenv("MOCOMP_DATA", str(tmp_path / "no_data"))
    _, cfg = load_config(_raw(synthetic={"patients": 1}))
    msgs = []
    ctx = RunContext(name=cfg.name, store=None, dtype=None, out_dir=tmp_path, log=msgs.append)
    assert real_traces(cfg, ctx) == []
    assert "skipped" in msgs[0] and "absent" in msgs[0]
    with pytest.raises(ConfigError, match="no trace to run"):  # and nothing else to run
        load_config(_raw(synthetic={"patients": 0}))


def test_reads_the_real_pairs(shared_data, tmp_path):
    from mocomp.experiments.runner import rel
    from mocomp.experiments.studies.arm_tracking import real_traces
    from mocomp.experiments.study import RunContext

    folder = shared_data / "respiratory" / "interact_lark"
    study, cfg = load_config(_raw(real={"folder": str(folder), "traces": ["1.Mean_motion_1_092"],
                                        "treat_s": 30.0}))
    ctx = RunContext(name=cfg.name, store=None, dtype=None, out_dir=tmp_path, log=print)
    (tr,) = real_traces(cfg, ctx)
    assert tr.rate_hz == pytest.approx(5.0)
    assert tr.t.size == 10 * 10 + 150  # 10 X-rays 2 s apart at 5 Hz, then 30 s
    np.testing.assert_array_equal(tr.xray[:, 0, :], tr.target)  # real internal trace = X-ray
    assert np.all(tr.ext[:, 1:] == 0.0) and np.ptp(tr.ext[:, 0]) > 1.0
    inputs = study.inputs(cfg)
    assert [p.name for p in inputs[1:]] == ["1.Mean_motion_1_092.txt", "1.Mean_motion_1_092_resp.txt"]
    assert not Path(rel(inputs[1])).is_absolute()  # recorded without machine paths
    with pytest.raises(ConfigError, match="real.traces"):
        study.inputs(load_config(_raw(real={"folder": str(folder), "traces": ["nope"]}))[1])


@pytest.mark.parametrize("lines, sets, msg", [
    (120, ["synthetic.patients=0"], r"b_short\.txt: 4 s of treatment after the 20 s initialisation stage.*at least one X-ray interval"),
    (200, ["synthetic.patients=0", "eval.warmup_s=25"], r"b_short\.txt: 20 s of treatment .*eval\.warmup_s = 25.0 leaves none.*\[0, 20\)"),
], ids=["shorter_than_an_xray_interval", "warmup_beyond_the_recording"])
def test_a_short_real_recording_is_refused_before_computing(shared_data, tmp_path, capsys, lines, sets, msg):
    """Read with the other pairs before any piece: exit 2 naming the file, nothing written."""
    from mocomp.experiments.cli import main

    src = shared_data / "respiratory" / "interact_lark" / "1.Mean_motion_1_092"
    folder = tmp_path / "pairs"
    folder.mkdir()
    for suffix in ("", "_resp"):
        text = src.with_name(src.name + suffix + ".txt").read_text().splitlines(keepends=True)
        (folder / f"b_short{suffix}.txt").write_text("".join(text[:lines]))
    cfg = tmp_path / "at_tiny.toml"
    cfg.write_text(TINY.replace("[real]\nenabled = false", f'[real]\nfolder = "{folder}"'))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), *(a for s in sets for a in ("--set", s))]) == 2
    err = capsys.readouterr().err
    assert re.search(msg, err), err
    assert not out.exists()


def test_interrupted_run_resumes_to_the_uninterrupted_csvs(tmp_path, stop_and_resume):
    """One synthetic patient, 10 s of treatment, the deformation model, no / wavelet / ideal
    prediction: two pieces (the trace, then one batch of arm rollouts).  Stopped after the first
    piece and resumed through the skeleton (the SIGKILL path of the skeleton is tested with the
    sweep, servo and respiratory studies): the same CSVs byte for byte."""
    cfg = tmp_path / "at_tiny.toml"
    cfg.write_text(TINY)
    stop_and_resume(cfg, "at_tiny", CSVS, n_first=1)

    # the numbers of the uninterrupted run
    out = tmp_path / "a"
    table = pd.read_csv(out / "at_tiny.csv")
    assert len(table) == 2 * 3  # beam_off in (False, True) x 3 methods
    assert set(table.method) == {"none", "wavelet_lms", "future"}
    assert np.all((table.beam_on_fraction >= 0) & (table.beam_on_fraction <= 1))
    assert np.all(table[~table.beam_off].beam_on_fraction == 1.0)
    r = table.set_index(["beam_off", "method"])
    # the ideal command (correlation output one lag ahead) leaves the arm's own error small:
    # beam-axis error within 0.5 mm of the correlation model's 3-D error (beam axis <= 3-D)
    fut = r.loc[(False, "future")]
    assert fut.rms_axis_mm < fut.rms_correlation_mm + 0.5
    # the uncompensated ~0.32 s lag costs more than that
    assert r.loc[(False, "none")].rms_axis_mm > fut.rms_axis_mm
    lat = pd.read_csv(out / "at_tiny_latency_prediction.csv")
    assert np.allclose(lat[lat.method == "future"].lag_error_removed, 1.0)
    assert np.allclose(lat[lat.method == "none"].lag_error_removed, 0.0)
    meta = json.loads((out / "at_tiny.json").read_text())
    assert meta["kind"] == "arm_tracking"
    assert list(meta["inputs"]) == ["configs/table1_robot_lag.toml"]  # relative, keyed by content
    assert meta["identified_lag_s"] == pytest.approx(meta["L_s"] + meta["T_s"] + meta["servo_lag_s"])
    assert (out / "at_tiny.png").stat().st_size > 0
