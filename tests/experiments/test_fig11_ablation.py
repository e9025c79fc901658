"""experiments/fig11_ablation.py: its pieces against closed forms, and a tiny run that writes both
files (the numbers of results/fig11_ablation.* come from the same code at --trials 40)."""
import numpy as np
import pandas as pd
import pytest

import jax.numpy as jnp

from mocomp.experiments import fig11_ablation as ab


def test_scale_rr_is_the_scaled_deviation():
    rr = jnp.asarray([0.7, 0.9, 1.1, 0.8])
    np.testing.assert_allclose(np.asarray(ab.scale_rr(rr, 0.85, 0.5)), 0.85 + 0.5 * (np.asarray(rr) - 0.85), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ab.scale_rr(rr, 0.85, 0.0)), 0.85, rtol=1e-6)
    assert float(ab.scale_rr(jnp.asarray([0.2]), 0.9, 1.0)[0]) == pytest.approx(0.3)  # rr_synth's floor


def test_std_dhr_counts_the_beats_in_the_span():
    rr = np.array([[1.0, 0.5, 1.0, 0.5, 1.0, 0.5]])  # beats start at 0, 1, 1.5, 2.5, 3, 4
    hr = 60 / rr[0, :5]                               # the five beats starting before 3.5 s
    assert ab.std_dhr(rr, 3.5) == pytest.approx(np.diff(hr).std(ddof=1))


def test_choose_breaks_ties_by_grid_order():
    rows = pd.DataFrame({"predictor": ["paper", "b", "a", "b", "a"], "lost_lock_rate": [0.5, 0.0, 0.0, 0.0, 0.0],
                         "rmse_mean_mm": [2.0, 1.0, 1.0, 1.0, 1.0]})
    assert ab.choose(rows) == "b"
    rows.loc[2, "rmse_mean_mm"] = 0.9
    assert ab.choose(rows) == "a"
    rows.loc[1, "lost_lock_rate"] = -1.0  # a lower lost-lock rate wins over RMSE
    assert ab.choose(rows) == "b"


def test_choose_puts_the_worst_subject_first():
    # b: mean lost 0.005 but one subject at 0.01; a: mean 0.0075 with no subject above 0.0075
    rows = pd.DataFrame({"predictor": ["b", "a", "b", "a"], "lost_lock_rate": [0.0, 0.0075, 0.01, 0.0075],
                         "rmse_mean_mm": [1.0, 1.2, 1.0, 1.2]})
    assert ab.choose(rows) == "a"
    rows.loc[3, "lost_lock_rate"] = 0.02  # now a's worst subject is worse than b's
    assert ab.choose(rows) == "b"


def test_irregular_marks_pauses_and_premature_beats():
    regular = [0.8, 0.82, 0.79, 0.81, 0.8, 0.78, 0.8]
    pause = [0.8, 0.82, 1.6, 0.81, 0.8, 0.78, 0.8]       # 2 x the median: a missed beat
    premature = [0.8, 0.82, 0.45, 1.1, 0.8, 0.78, 0.8]  # < 0.65 x the median
    got = ab.irregular(np.array([regular, pause, premature]), 5.0)
    assert got.tolist() == [False, True, True]


def test_crossing_interpolates_linearly():
    x = np.array([0.0, 1.0, 2.0])
    assert ab.crossing(x, np.array([0.8, 1.2, 2.0]), 1.3) == pytest.approx(1.0 + 0.1 / 0.8)
    assert np.isnan(ab.crossing(x, np.array([0.8, 1.0, 1.1]), 1.3))  # never reaches 1.3


def test_tiny_run_writes_csv_and_report(tmp_path, monkeypatch):
    monkeypatch.setattr(ab, "N_SUBJECTS", 1)
    monkeypatch.setattr(ab, "SCALES", (0.0, 1.0))
    monkeypatch.setattr(ab, "SIGMA_HR", (0.0, 4.0))
    monkeypatch.setattr(ab, "RELOCK_GRID", [ab.RELOCK])
    monkeypatch.setattr(ab, "Q_OMEGA_SCAN", (1e-3,))
    monkeypatch.setattr(ab, "TUNING_RECORDS", ab.TUNING_RECORDS[:2] + (ab.TUNING_RECORDS[2][:1],))
    monkeypatch.setattr(ab, "HELDOUT_RECORDS", ab.HELDOUT_RECORDS[:2] + (ab.HELDOUT_RECORDS[2][:1],))
    monkeypatch.setenv("MOCOMP_DATA", str(tmp_path / "no_data"))  # part C skipped: no records
    ab.main(["--trials", "2", "--out", str(tmp_path), "--results", str(tmp_path / "none")])
    assert pd.read_csv(tmp_path / "fig11_lock_irregular.csv").empty  # part D: no committed sets there
    modes = pd.read_csv(tmp_path / "fig11_lock_modes.csv")             # part E: one subject
    assert list(modes.columns) == ab.LOCK_MODE_COLUMNS and len(modes) == 1
    assert modes["near_half"].iloc[0] + modes["below_0.4"].iloc[0] + modes["other"].iloc[0] == modes["lost"].iloc[0]
    df = pd.read_csv(tmp_path / "fig11_ablation.csv")
    assert list(df.columns) == ab.COLUMNS
    assert set(df["predictor"]) == {"ar", "fading_ar", "ekf", "ekf_relock", "ekf_known_rate", "ekf_ecg_rate"}
    # A: 2 scales x 6 predictors; B: 2 sigma_HR x 4; B2: 2 sigma_HR x the 2 rate-estimating EKFs
    assert len(df) == 2 * 6 + 2 * 4 + 2 * 2 and (df["n"] == 2).all() and np.isfinite(df["rmse_mean_mm"]).all()
    # at a fixed rate the ideal ECG reports the true rate: the two known-rate filters agree exactly
    fixed = df[((df["part"] == "A_variability") & (df["scale"] == 0)) | ((df["part"] == "B_sigma_hr") & (df["sigma_hr_bpm"] == 0))]
    for _, g in fixed.groupby(["part"]):
        m = g.set_index("predictor")["rmse_mean_mm"]
        assert m["ekf_ecg_rate"] == m["ekf_known_rate"]
    varied = df[(df["part"] == "B_sigma_hr") & (df["sigma_hr_bpm"] == 4.0)].set_index("predictor")["rmse_mean_mm"]
    assert varied["ekf_ecg_rate"] != varied["ekf_known_rate"]
    # B2 at q_omega = 1e-3 is part B itself (the servo config's q_omega): the same traces, the same numbers
    b = df[df["part"] == "B_sigma_hr"].set_index(["sigma_hr_bpm", "predictor"])["rmse_mean_mm"]
    b2 = df[(df["part"] == "B2_q_omega") & (df["subject"] == "q_omega=0.001")].set_index(["sigma_hr_bpm", "predictor"])
    assert set(b2.index.get_level_values("predictor")) == {"ekf", "ekf_relock"}
    np.testing.assert_allclose(b2["rmse_mean_mm"].sort_index(), b.loc[b2.index].sort_index(), rtol=1e-6)
    # s = 0 is a fixed rate: no beat-to-beat change
    assert (df[(df["part"] == "A_variability") & (df["scale"] == 0)]["std_dhr_bpm"] == 0).all()
    md = (tmp_path / "fig11_ablation.md").read_text()
    assert "## A." in md and "## B." in md and "### B2." in md and "synthetic_1" in md and "q_omega = " in md
    (tmp_path / "fig11_ablation.md").unlink()      # --report-only redraws the same report from the CSVs
    ab.main(["--report-only", "--out", str(tmp_path)])
    assert (tmp_path / "fig11_ablation.md").read_text() == md


@pytest.mark.parametrize("args", [["--trials", "1"], ["--select-trials", "1"], ["--parts", "AX"], ["--parts", ""],
                                  ["--report-only"]])
def test_bad_arguments_exit_2(tmp_path, args):
    with pytest.raises(SystemExit) as e:
        ab.main(args + ["--out", str(tmp_path)])
    assert e.value.code == 2 and not list(tmp_path.iterdir())


def test_parts_subset_writes_only_those(tmp_path):
    ab.main(["--parts", "d", "--out", str(tmp_path), "--results", str(tmp_path / "none")])  # D: reads, computes nothing
    assert pd.read_csv(tmp_path / "fig11_ablation.csv").empty and pd.read_csv(tmp_path / "fig11_lock_modes.csv").empty
    md = (tmp_path / "fig11_ablation.md").read_text()
    assert md.startswith("# Fig. 11") and "## " not in md and "Findings" not in md


def test_relock_selection_rule_and_split(shared_data, monkeypatch):
    """Part C on one synthetic subject + one tuning and one held-out record, 2 trials: the chosen
    variant is the grid's lowest (worst lost lock, mean lost lock, RMSE) on the tuning rows, and the held-out rows are
    only the paper's EKF and the chosen one, on records the tuning set does not hold."""
    monkeypatch.setattr(ab, "N_SUBJECTS", 1)
    grid = [ab.RELOCK, {"relock_every": 28, "relock_window": 140, "relock_tol_pct": 10}]
    monkeypatch.setattr(ab, "RELOCK_GRID", grid)
    monkeypatch.setattr(ab, "TUNING_RECORDS", ab.TUNING_RECORDS[:2] + (ab.TUNING_RECORDS[2][:1],))
    monkeypatch.setattr(ab, "HELDOUT_RECORDS", ab.HELDOUT_RECORDS[:2] + (ab.HELDOUT_RECORDS[2][:1],))
    rows, chosen = ab.run_relock_selection(2, log=lambda m: None)
    df = pd.DataFrame(rows)
    tun = df[df["part"] == "C_tuning"]
    best = None
    for r in grid:  # plain loop: lowest (worst lost, mean lost, mean RMSE), first of the grid on a tie
        g = tun[tun["predictor"] == ab.relock_label(r)]
        score = (g["lost_lock_rate"].max(), g["lost_lock_rate"].mean(), g["rmse_mean_mm"].mean())
        if best is None or score < best[0]:
            best = (score, ab.relock_label(r))
    assert chosen == best[1]
    assert len(tun) == 2 * (1 + len(grid))  # paper + grid on 1 synthetic + 1 record
    held = df[df["part"] == "C_heldout"]
    assert set(held["predictor"]) == {"paper", chosen}
    assert not set(held["subject"]) & set(df[df["part"] == "C_tuning"]["subject"])


def test_irregular_reads_a_result_set(shared_data, tmp_path, monkeypatch):
    """Part D on a constructed result set (its JSON config and lost-lock flags) over a real record:
    one row per record, the counts bounded by each other, every lost trial counted."""
    import json

    cfg = {"seed": 0, "sensor": {"rate_hz": 28.0, "sigma_mm": 1.3}, "eval": {"init_s": 30.0, "eval_s": 10.0, "trials": 6},
           "subjects": {"folder": "nsr2db_rr", "files": ["nsr003_rr_secs.txt"], "format": "nsr2db_rr", "units": "auto",
                        "out_of_range": "split", "n": 1}}
    (tmp_path / "fake.json").write_text(json.dumps({"config": cfg}))
    np.savez(tmp_path / "fake_trials.npz", **{"nsr003_rr_secs.txt/ekf/lost_lock": np.array([1, 0, 1, 0, 0, 1], bool),
                                              "nsr003_rr_secs.txt/ecg_last_rr/lost_lock": np.array([1, 1, 0, 0, 0, 0], bool)})
    monkeypatch.setattr(ab, "LOCK_SETS", ("fake", "absent"))
    rows = ab.run_irregular(tmp_path, log=lambda m: None)
    assert len(rows) == 1
    x = rows[0]
    assert (x["study"], x["subject"], x["trials"], x["lost"]) == ("fake", "nsr003_rr_secs.txt", 6, 3)
    assert 0 <= x["lost_irregular"] <= min(3, x["irregular_trials"]) and x["irregular_trials"] <= 6
    assert (x["ecg_lost"], x["lost_and_ecg_lost"]) == (2, 1)
