"""The resp_tracking study (Schweikard et al. 2000) through the run skeleton: config validation,
data folders (named and missing: refused; default and absent: skipped), a synthetic run, a real
trace, and a run killed with SIGKILL mid-run then resumed, giving byte-identical CSVs."""
import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config, run_study
from cli_process import mocomp

ROOT = Path(__file__).resolve().parents[3]
SYNTHETIC = """kind = "resp_tracking"
name = "rt_tiny"
methods = ["deformation", "none"]
[patients]
drift_max_mm_s = 0.0
[sensor]
ir_rate_hz = 10.0
[treatment]
treat_s = 30.0
[eval]
patients = 3
chunk = 1
"""


def _raw(**tables):
    return {"kind": "resp_tracking", **tables}


@pytest.mark.parametrize("raw, msg", [
    (_raw(bogus=1), "unknown top-level key"),
    (_raw(mode="both"), r"mode = 'both' is not allowed"),
    (_raw(treatment={"table_size": 1}), r"treatment\.table_size = 1 is out of range"),
    (_raw(treatment={"init_xrays": 5}), r"init_xrays = 5 must exceed treatment\.table_size = 5"),
    (_raw(treatment={"min_snapshots": 6, "init_xrays": 10}), r"min_snapshots = 6 exceeds"),
    (_raw(sensor={"xray_interval_s": 10.01}), "not a whole number of IR samples"),
    (_raw(treatment={"treat_s": 5.0}), "holds no X-ray interval"),
    (_raw(methods=["deformation", "kalman"]), r"methods\[1\] = 'kalman' is not allowed"),
    (_raw(methods=[]), r"methods = \[\] must list at least one"),
    (_raw(patients={"period_lo_s": 5.0, "period_hi_s": 4.0}), "period_lo_s = 5.0 exceeds"),
    (_raw(eval={"patients": 0}), r"eval\.patients = 0 is out of range"),
])
def test_config_refused_with_key_and_range(raw, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(raw)


def test_shipped_configs_parse_and_tiny_applies():
    for name, mode in (("resp_synthetic", "synthetic"), ("resp_real", "real")):
        study, cfg = load_config(ROOT / "configs" / f"{name}.toml")
        assert study.kind == "resp_tracking" and cfg.mode == mode and cfg.name == name
        _, tiny = load_config(ROOT / "configs" / f"{name}.toml", study.tiny)
        assert tiny.eval.patients == 2 and tiny.methods == ("deformation", "none")


def test_a_named_missing_folder_is_refused(tmp_path, capsys):
    from mocomp.experiments.cli import main

    missing = str(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match=r"real\.folder = .*nowhere.* is not a folder"):
        load_config(_raw(mode="real", real={"folder": missing}))
    with pytest.raises(ConfigError, match=r"real\.extmarker_folder = .*nowhere"):
        load_config(_raw(mode="real", real={"folder": str(tmp_path), "extmarker": True,
                                            "extmarker_folder": missing}))
    cfg = tmp_path / "r.toml"
    cfg.write_text(f'kind = "resp_tracking"\nname = "r"\nmode = "real"\n[real]\nfolder = "{missing}"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    assert "real.folder" in capsys.readouterr().err
    assert not (tmp_path / "out" / "r.json").exists()


def test_a_bad_real_pair_is_refused_before_computing(bad_pair_folder, tmp_path, capsys):
    """Every pair is read before the first piece: the bad second pair exits 2 naming file and line,
    and the good first pair leaves no piece (no output folder at all)."""
    from mocomp.experiments.cli import main

    cfg = tmp_path / "r.toml"
    cfg.write_text(f'kind = "resp_tracking"\nname = "r"\nmode = "real"\nmethods = ["linear"]\n'
                   f'[real]\nfolder = "{bad_pair_folder}"\n')
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "b_bad.txt, line 50" in err and "'nan' is not finite" in err, err
    assert "Traceback" not in err and "a_good" not in err  # the good pair was not computed
    assert not out.exists()


def test_a_default_folder_absent_is_skipped(tmp_path, monkeypatch):
    monkeypatch.setenv("MOCOMP_DATA", str(tmp_path / "no_data_here"))
    msgs = []
    _, results = run_study(_raw(name="r", mode="real", real={"extmarker": True}), tmp_path / "out",
                           log=msgs.append)
    assert results.table.empty and not results.tables
    skipped = [m for m in msgs if "skipped" in m]
    assert len(skipped) == 2 and all("absent" in m for m in skipped)
    assert str(tmp_path) not in " ".join(skipped)  # no machine path: relative to the data root
    assert not (tmp_path / "out" / "r.csv").exists() and not (tmp_path / "out" / "r.png").exists()
    meta = json.loads((tmp_path / "out" / "r.json").read_text())
    assert len(meta["skipped"]) == 2


def test_detection_stats_match_a_plain_loop():
    from mocomp.experiments.studies.resp_tracking import detection_stats

    rng = np.random.default_rng(1)
    t_x = np.arange(12) * 10.0
    det = rng.random((30, 12)) < 0.2
    event_t = np.where(rng.random(30) < 0.6, rng.uniform(0, 110, 30), np.nan)
    n, n_det, delay, hit = detection_stats(det, t_x, event_t, 30.0)
    delays = []
    for p in range(30):
        if not np.isfinite(event_t[p]):
            assert not hit[p].any()
            continue
        first = [t for j, t in enumerate(t_x) if det[p, j] and event_t[p] <= t <= event_t[p] + 30.0]
        if first:
            delays.append(first[0] - event_t[p])
    assert n == int(np.isfinite(event_t).sum()) and n_det == len(delays)
    assert delay == pytest.approx(np.mean(delays), rel=1e-12)


def test_synthetic_run_and_plot(tmp_path):
    from mocomp.experiments.runner import plot_result

    _, results = run_study(load_config_text(tmp_path, SYNTHETIC), tmp_path, log=lambda m: None)
    table = pd.read_csv(tmp_path / "rt_tiny.csv").set_index("method")
    assert list(table.index) == ["deformation", "none"] and (tmp_path / "rt_tiny.png").exists()
    none = table.loc["none"]
    assert none["beam_on_fraction"] == 1.0 and none["n_shifts"] == 0 and none["n"] == 3
    # Regular breathing without events: tracking beats a static beam.
    assert table.loc["deformation", "rmse_mean_mm"] < none["rmse_mean_mm"]
    per = np.load(tmp_path / "rt_tiny_patients.npz")
    np.testing.assert_allclose(per["rmse_mm/deformation"].mean(), table.loc["deformation", "rmse_mean_mm"],
                               rtol=1e-5)  # the CSV's %.6g
    (tmp_path / "rt_tiny.png").unlink()
    assert plot_result(tmp_path / "rt_tiny.csv") and (tmp_path / "rt_tiny.png").stat().st_size > 1000


def load_config_text(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_real_trace(shared_data, tmp_path, monkeypatch):
    from mocomp.mocap.resp_io import read_interact

    monkeypatch.setenv("MOCOMP_DATA", str(shared_data))
    raw = _raw(name="one", mode="real", methods=["deformation", "none"],
               real={"traces": ["1.Mean_motion_1_092"]})
    run_study(raw, tmp_path, log=lambda m: None)
    table = pd.read_csv(tmp_path / "one.csv").set_index("method")
    assert table.loc["none", "beam_on_fraction"] == 1.0
    assert table.loc["deformation", "rmse_mm"] < table.loc["none", "rmse_mm"]
    # Independent of the study code: the scored samples (whole X-ray intervals after the
    # initialisation, 10 pairs 2 s apart, an X-ray every 10 s) and the motion's size.
    tr = read_interact(shared_data / "respiratory" / "interact_lark" / "1.Mean_motion_1_092.txt")
    rate = 1.0 / np.median(np.diff(tr.t))
    t0, L = 10 * round(2.0 * rate), round(10.0 * rate)
    assert table.loc["none", "n"] == (tr.t.size - t0) // L * L
    assert table.loc["none", "motion_std_mm"] == pytest.approx(np.sqrt(np.var(tr.internal, 0).sum()), rel=1e-5)
    meta = json.loads((tmp_path / "one.json").read_text())
    assert sorted(meta["inputs"]) == ["respiratory/interact_lark/1.Mean_motion_1_092.txt",
                                      "respiratory/interact_lark/1.Mean_motion_1_092_resp.txt"]
    assert set(table["trace"]) == {"1.Mean_motion_1_092"}
    assert str(shared_data) not in (tmp_path / "one.csv").read_text()


# ---- SIGKILL mid-run, then --resume -----------------------------------------------------------

def _mocomp(args):
    return mocomp(args, stderr=subprocess.PIPE)


def test_sigkill_then_resume_gives_the_uninterrupted_csvs(tmp_path, capsys):
    from mocomp.experiments.cli import main

    cfg = load_config_text(tmp_path, SYNTHETIC)
    ref = _mocomp(["run", str(cfg), "--out", str(tmp_path / "ref")])
    run = _mocomp(["run", str(cfg), "--out", str(tmp_path / "run")])
    piece = tmp_path / "run" / "_work" / "rt_tiny" / "p000000000.npz"
    deadline = time.time() + 240.0
    while time.time() < deadline and not piece.exists() and run.poll() is None:
        time.sleep(0.02)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=30)
    assert piece.exists(), "the run must have saved its first piece before the kill"
    assert not (tmp_path / "run" / "rt_tiny.json").exists(), "killed before publication"
    # pieces of one config are never used for another (a copy of the killed run's pieces)
    shutil.copytree(tmp_path / "run" / "_work", tmp_path / "c" / "_work")
    changed = tmp_path / "changed.toml"
    changed.write_text(SYNTHETIC.replace("treat_s = 30.0", "treat_s = 40.0"))
    capsys.readouterr()
    assert main(["run", str(changed), "--out", str(tmp_path / "c"), "--resume"]) == 2
    assert "different configuration" in capsys.readouterr().err
    assert (tmp_path / "c" / "_work" / "rt_tiny" / "p000000000.npz").exists()  # kept

    err = ref.communicate(timeout=300)[1].decode()
    assert ref.returncode == 0, err[-2000:]
    again = _mocomp(["run", str(cfg), "--out", str(tmp_path / "run"), "--resume"])
    err = again.communicate(timeout=300)[1].decode()
    assert again.returncode == 0, err[-2000:]
    (line,) = [ln for ln in err.splitlines() if "patients 0-0" in ln]
    assert "reused" in line, line  # the saved piece is not recomputed
    assert (tmp_path / "ref" / "rt_tiny.csv").read_bytes() == (tmp_path / "run" / "rt_tiny.csv").read_bytes()
    assert not (tmp_path / "run" / "_work" / "rt_tiny").exists()


def test_real_traces_resume(stop_and_resume, shared_data, monkeypatch):
    monkeypatch.setenv("MOCOMP_DATA", str(shared_data))
    raw = _raw(name="rt_real", mode="real", methods=["deformation", "none"],
               real={"traces": ["1.Mean_motion_1_092", "2.Medium_complexity_093"]})
    seen = stop_and_resume(raw, "rt_real", ["rt_real.csv"])
    assert [k for k, _ in seen] == ["interact000", "interact001"]
