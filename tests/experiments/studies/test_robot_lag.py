"""The robot_lag study (Schweikard et al. 2000, Table 1, Fig. 13) through the run skeleton:
config validation, and a run killed with SIGKILL after its first piece, then resumed, giving
CSVs byte-identical to an uninterrupted run."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "table1_robot_lag.toml"

TINY = """kind = "robot_lag"
name = "rl_tiny"
[motion_table]
speeds_mm_s = [6.0, 10.0]
duration_s = 3.0
[paper]
rms_mm = [1.8, 2.8]
lag_s = [0.30, 0.30]
phase_deg = [16.5, 25.2]
"""
CSVS = ("rl_tiny.csv", "rl_tiny_breathing.csv", "rl_tiny_envelope.csv")


def test_table1_config_is_validated():
    study, good = load_config(CONFIG)
    assert study.kind == "robot_lag" and good.name == "table1_robot_lag"
    assert good.motion_table.speeds_mm_s == (3.0, 6.0, 10.0)
    with pytest.raises(ConfigError, match="motion_table.stroke_mm"):
        load_config(CONFIG, ["motion_table.stroke_mm=-1.0"])
    with pytest.raises(ConfigError, match=r"paper.rms_mm .*one value per speed"):
        load_config(CONFIG, ["paper.rms_mm=[0.9]"])
    with pytest.raises(ConfigError, match=r"paper.fit_to .*allowed .*'lag_6'"):  # no such speed
        load_config(CONFIG, ["paper.fit_to=['lag_7']"])
    with pytest.raises(ConfigError, match="paper.fit_to"):
        load_config(CONFIG, ["paper.fit_to=['rms_3', 'rms_3']"])
    assert load_config(CONFIG)[1].paper.fit_to == ("lag_6",)
    with pytest.raises(ConfigError, match="breathing.direction"):
        load_config(CONFIG, ["breathing.direction=[0.0, 0.0, 0.0]"])
    with pytest.raises(ConfigError, match="settle_s"):
        load_config(CONFIG, ["motion_table.settle_s=30.0"])
    with pytest.raises(ConfigError, match="name"):  # the name becomes a file name
        load_config(CONFIG, ["name='../x'"])
    with pytest.raises(ConfigError, match="unknown"):
        load_config({**{"kind": "robot_lag"}, "motion_tabel": {}})
    load_config(CONFIG, study.tiny)


def test_interrupted_run_resumes_to_the_uninterrupted_csvs(tmp_path, stop_and_resume):
    """Stopped after its first piece (the arm alone) and resumed through the skeleton (the
    SIGKILL path of the skeleton is tested with the sweep, servo and respiratory studies)."""
    cfg = tmp_path / "rl_tiny.toml"
    cfg.write_text(TINY)
    seen = stop_and_resume(cfg, "rl_tiny", CSVS, n_first=1)
    assert seen[0] == ("arm_alone", True)  # the saved piece is not recomputed

    # the written result set: Table 1 rows, phase = 360 lag / period (closed form), calibration
    out = tmp_path / "a"
    table = pd.read_csv(out / "rl_tiny.csv")
    assert list(table.speed_mm_s) == [6.0, 10.0]
    period = 2.0 * 20.0 / table.speed_mm_s
    np.testing.assert_allclose(table.phase_deg, 360.0 * table.lag_s / period, rtol=1e-5)  # %.6g
    assert np.all(table.rms_mm > 0) and np.all(table.max_torque_frac < 1.0)
    meta = json.loads((out / "rl_tiny.json").read_text())
    assert meta["kind"] == "robot_lag" and meta["envelope_check"]["ok"]
    cal = meta["calibration"]
    ramp = cal["predicted_ramp_lag_s"]
    assert ramp["total_s"] == pytest.approx(ramp["latency_s"] + ramp["generator_s"] + ramp["servo_s"])
    assert ramp["latency_s"] == pytest.approx(0.5 / 60 + 1 / 60 + 1.5 * 0.012)  # 60 Hz IR, 12 ms cycle
    assert ramp["servo_s"] == pytest.approx(1 / 20.0)  # 1 / Kv, no feed-forward
    # the MJX arm against the reduced NumPy model of the same chain (dynamics cancelled)
    np.testing.assert_allclose(table.lag_s, table.lag_reduced_model_s, atol=0.003)
    np.testing.assert_allclose(table.rms_mm, table.rms_reduced_model_mm, rtol=0.02)
    # without the pipeline latency the lag drops by about that latency
    np.testing.assert_allclose(table.lag_s - table.lag_arm_alone_s, ramp["latency_s"], atol=0.005)
    claims = pd.read_csv(out / "rl_tiny_claims.csv")
    assert list(claims.kind.value_counts().sort_index().index) == ["fitted", "input", "prediction"]
    # T is fitted to the lag at 6 mm/s only: that row is "fitted", the other Table 1 rows are
    # predictions, and the reduced model meets the fitted number (to the fit's 1e-4 s tolerance)
    kinds = claims.set_index("id").kind
    assert kinds["table1_lag_6"] == "fitted" and kinds["generator_tau"] == "fitted"
    assert (kinds[["table1_rms_6", "table1_rms_10", "table1_lag_10", "table1_lag_falls"]] == "prediction").all()
    assert cal["fitted_to"] == ["lag_6"] and cal["residuals_order"][2:] == ["lag_6", "lag_10"]
    assert abs(cal["residuals_rel"][cal["residuals_order"].index("lag_6")]) < 2e-3
    rms = claims.set_index("id").loc["table1_rms_10"]
    assert bool(rms.holds) == (abs(float(rms.ours) / 2.8 - 1.0) <= 0.15)
    breath = pd.read_csv(out / "rl_tiny_breathing.csv")
    np.testing.assert_allclose(np.diff(breath.t_s), 0.04, atol=1e-9)  # every 10th 4 ms step
    env = pd.read_csv(out / "rl_tiny_envelope.csv")
    assert env.reachable.all() and env.in_limits.all() and env.collision_free.all()
    assert (out / "rl_tiny_fig13.png").stat().st_size > 0
