"""Servo study (Sections 5.4 and 6) through the run skeleton: config validation by key, every
predictor end-to-end with the compliant pad and every plot redrawn from the written files, the
variable-rate config, zero delay and noise, and a run killed with SIGKILL then resumed."""
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config, plot_result, run_study
from mocomp.models.predictors import PREDICTORS

ROOT = Path(__file__).resolve().parents[3]
CONFIGS = ROOT / "configs"
TINY_EVAL = {"init_s": 12.0, "lead_s": 0.5, "eval_s": 2.0, "trials": 2}


def _cfg(**raw):
    return load_config({"kind": "servo", **raw})[1]


@pytest.mark.parametrize("raw, needle", [
    ({"sensor": {"sigma_mm": [1.3, -1.0]}}, r"sensor.sigma_mm\[1\]"),
    ({"interp": {"window": "cubic"}}, "interp.window"),
    ({"predictors": {}}, "at least one predictor"),
    ({"predictors": {"kalman": {}}}, "unknown predictor 'kalman'"),
    ({"predictors": {"ar": {"harmonics": 8}}}, r"predictors.ar: unknown key 'harmonics'"),
    ({"eval": {"lead_s": 0.05}}, "lead_s"),
    ({"eval": {"init_s": 5.0}}, r"eval.init_s = 5.0: predictors.ekf needs"),
    ({"motion": {"sigma_hr_bpm": [1.0, -2.0]}}, r"motion.sigma_hr_bpm\[1\]"),
    ({"motion": {"sigma_hr_bpm": []}}, "motion.sigma_hr_bpm is empty"),
    ({"baseline": {"uncompensated_delay_ms": []}}, "baseline.uncompensated_delay_ms is empty"),
    ({"contact": {"preload_n": 5.0}}, "contact.preload_n"),  # beyond the 1.75 N stall force
    ({"contact": {"stiffness_n_per_mm": 0.0}}, "contact.stiffness_n_per_mm"),
    ({"contact": {"damping": 1.0}}, r"contact: unknown key\(s\) \['damping'\]"),
    ({"contact": {"enabled": 1}}, "contact.enabled"),
    ({"sensor": {"segmentation_sigma_mm": 1.3, "sigma_mm": [1.0, 3.3]}},
     r"\[1.0\] below sensor.segmentation_sigma_mm = 1.3; allowed sigma_mm >= 1.3"),
    ({"sensor": {"combine": "sum"}}, "sensor.combine"),
    ({"sensor": {"coloured_frac": 1.5}}, "sensor.coloured_frac"),
    ({"instrument": {"force_droop": -0.1}}, "instrument.force_droop"),
])
def test_config_rejects_bad_values_with_key_names(raw, needle):
    with pytest.raises(ConfigError, match=needle):
        _cfg(**raw)


def test_defaults_and_overrides():
    cfg = _cfg()
    assert cfg.horizon == math.ceil(0.082 * 28.0)  # 82 ms at 28 Hz -> 3 samples
    assert [p.name for p in cfg.predictors] == list(PREDICTORS)
    _, cfg = load_config(CONFIGS / "servo_3dus.toml", ["eval.trials=3", "sensor.sigma_mm=[2.5]"])
    assert cfg.eval.trials == 3 and cfg.sensor.sigma_mm == (2.5,)
    with pytest.raises(ConfigError, match="eval.trials"):
        load_config(CONFIGS / "servo_3dus.toml", ["eval.trials=0"])


@pytest.mark.parametrize("combine, total", [("linear", math.hypot(1.3, 2.0)), ("quadrature", 3.3)])
def test_measurements_combine_sigma_r_as_configured(combine, total):
    """sigma_R = 3.3 with a 1.3 mm segmentation error: the study's measurements have RMS error
    hypot(1.3, 3.3 - 1.3) = 2.39 mm (linear) or 3.3 mm (quadrature); 4 x 1400 samples, s.e. 1 %,
    tolerance 4 %."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.mocap.traces import make_condition
    from mocomp.experiments.servo_pipeline import measurements

    cfg = _cfg(sensor={"segmentation_sigma_mm": 1.3, "combine": combine})
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    t = sample_times(50.0, 28.0)
    y, z = measurements(cfg, keys, t, default_template(), make_condition(60.0, sigma_mm=0.0), 51.0, 80.0,
                        3.3, jnp.float32)
    assert float(jnp.sqrt(jnp.mean((z - y) ** 2))) == pytest.approx(total, rel=0.04)


def test_tiny_servo_study_all_predictors_and_plots_from_files(tmp_path):
    """Every predictor runs end-to-end (prediction, W-S command, MJX in free space and on the pad);
    the plots are redrawn from the written result set alone."""
    raw = {"kind": "servo", "name": "servo_tiny", "sensor": {"sigma_mm": [0.3]}, "eval": TINY_EVAL,
           "baseline": {"uncompensated_delay_ms": [75.0]}}
    _, res = run_study(raw, tmp_path, log=lambda m: None)
    df = res.tables[""]
    pngs = ["servo_tiny.png", "servo_tiny_fig8.png", "servo_tiny_fig24.png", "servo_tiny_force.png"]
    for f in ["servo_tiny.csv", "servo_tiny.json", "servo_tiny_examples.npz", *pngs]:
        assert (tmp_path / f).exists(), f
    back = pd.read_csv(tmp_path / "servo_tiny.csv")
    assert list(back["predictor"]) == ["none", *PREDICTORS]
    assert list(back["condition"]) == ["uncompensated_noiseless"] + ["compensated"] * len(PREDICTORS)
    base, comp = df.iloc[0], df.iloc[1:]
    # Independent sanity bounds: the measured noise is sigma_R within sampling error (~430 samples
    # per trial -> ~3.4 % s.e. of an RMS), and every predictor beats the uncompensated 75 ms servo.
    assert np.allclose(comp["meas_rmse_mm"], 0.3, rtol=0.15)
    assert (comp["mci_rmse_mm"] < 0.5 * base["mci_rmse_mm"]).all()
    assert base["max_error_mm"] > base["mci_rmse_mm"]
    cols = ["pred_rmse_mm", "mci_rmse_mm", "force_p_n", "force_peak_n", "contact_lost_frac", "force_rigid_p_n"]
    assert np.isfinite(df[cols[2:]].to_numpy()).all() and np.isfinite(comp[cols[:2]].to_numpy()).all()
    assert (df["force_peak_n"] >= df["force_p_n"]).all() and (df["force_p_n"] > 0).all()
    # A tool held on its path (never yielding) feels far more than the back-drivable MCI on the pad,
    # whose ~1.75 N voice coil gives way: the 75 ms lag is ~12 mm of pad compression, ~55 N.
    assert base["force_rigid_peak_n"] > 3.0 * base["force_peak_n"]
    # Paper numbers are printed only beside the EKF rows of the Section 6 condition (82 ms, 60 bpm).
    assert comp.loc[comp["predictor"] != "ekf", "paper_mci_rmse_mm"].isna().all()
    assert comp.loc[comp["predictor"] == "ekf", "paper_mci_rmse_mm"].isna().all()  # sigma 0.3 not in paper
    # the stored examples: Fig. 8 is trial 0 of the 75 ms baseline (its RMS is that trial's,
    # recomputed here over the stored 3 s), the force sets' percentiles are the table's
    with np.load(tmp_path / "servo_tiny_examples.npz") as ex:
        assert float(ex["fig8/delay_ms"]) == 75.0
        err = ex["fig8/q"] - ex["fig8/y"]
        assert np.sqrt(np.mean(err ** 2)) == pytest.approx(float(ex["fig8/rmse"]), rel=1e-5)
        assert str(ex["fig24/0/predictor"]) == "ekf"
        assert str(ex["force/0/label"]).startswith("delayed 75 ms")
        assert float(ex["force/0/percentile"]) == pytest.approx(base["force_p_n"], rel=1e-5)
        widths = np.diff(ex["force/bins"])
        assert float(np.sum(ex["force/0/density"] * widths)) == pytest.approx(1.0, abs=0.01)
    for f in pngs:
        (tmp_path / f).unlink()
    redrawn = plot_result(tmp_path / "servo_tiny.csv")
    assert sorted(p.name for p in redrawn) == sorted(pngs)
    assert all((tmp_path / f).stat().st_size > 1000 for f in pngs)


def test_variable_hr_config_runs(tmp_path):
    """configs/servo_variable_hr.toml (Section 5.4: 89 ms, sigma_HR 1..4 bpm) parses; shrunk in
    time and to one predictor it runs, one row set per sigma_HR, and the rate fluctuation is real:
    the target differs from the fixed-rate one (the uncompensated error changes)."""
    path = CONFIGS / "servo_variable_hr.toml"
    _, cfg = load_config(path)
    assert cfg.motion.sigma_hr_bpm == (0.0, 1.0, 2.0, 3.0, 4.0)
    assert cfg.sensor.imaging_delay_ms + cfg.instrument.lag_ms == 89.0
    assert {p.name for p in cfg.predictors} == set(PREDICTORS)
    small = [f"eval.{k}={v}" for k, v in TINY_EVAL.items()] + [
        "name=servo_vhr_tiny", "motion.sigma_hr_bpm=[0.0, 4.0]", "contact.enabled=false",
        "predictors={ekf = {harmonics = 8, n_init = 280}}"]
    _, res = run_study(path, tmp_path, overrides=small, log=lambda m: None)
    df = res.tables[""]
    assert list(df["sigma_hr_bpm"]) == [0.0, 0.0, 4.0, 4.0]
    assert list(df["predictor"]) == ["none", "ekf", "none", "ekf"]
    assert (df["effective_delay_ms"] == 89.0).all()
    assert df.iloc[0]["mci_rmse_mm"] != pytest.approx(df.iloc[2]["mci_rmse_mm"], rel=1e-3)
    assert (df.loc[df["predictor"] == "ekf", "mci_rmse_mm"].values
            < df.loc[df["predictor"] == "none", "mci_rmse_mm"].values).all()
    assert "force_p_n" not in df  # contact disabled
    assert (df.loc[df["predictor"] == "ekf", "lost_lock_n"] >= 0).all()  # the EKF's rate is scored
    assert df.loc[df["predictor"] == "none", "lost_lock_n"].isna().all()
    assert (tmp_path / "servo_vhr_tiny.png").exists() and not (tmp_path / "servo_vhr_tiny_force.png").exists()


def test_zero_delay_zero_noise_follows_target_to_the_instrument_error(tmp_path):
    """No imaging delay and no noise: the EKF's predictions of the noiseless periodic target are
    near-exact, so the instrument's error against the target is its own command-following error
    (within 0.05 mm), and far below the uncompensated 75 ms servo."""
    raw = {"kind": "servo", "name": "servo_zero", "sensor": {"sigma_mm": [0.0], "imaging_delay_ms": 0.0},
           "eval": TINY_EVAL, "baseline": {"uncompensated_delay_ms": [75.0]}, "contact": {"enabled": False},
           "predictors": {"ekf": {"harmonics": 12}}}
    df = run_study(raw, tmp_path, log=lambda m: None)[1].tables[""]
    ekf = df[df["predictor"] == "ekf"].iloc[0]
    base = df[df["predictor"] == "none"].iloc[0]
    assert ekf["pred_rmse_mm"] < 0.05
    assert abs(ekf["mci_rmse_mm"] - ekf["mci_follow_rmse_mm"]) < 0.05
    assert ekf["mci_rmse_mm"] < 0.1 * base["mci_rmse_mm"]


RESUME_CONFIG = """kind = "servo"
name = "rs_servo"
[sensor]
sigma_mm = [0.3, 1.3, 2.3]
[eval]
init_s = 12.0
lead_s = 0.5
eval_s = 1.0
trials = 2
[baseline]
uncompensated_delay_ms = [75.0]
[contact]
enabled = false
[predictors.ar]
order = 10
[predictors.last_cycle]
"""


def test_resume_reuses_the_saved_pieces(tmp_path, monkeypatch):
    """In process: a run stopped after two pieces resumes by reusing exactly those, and its CSV
    is byte-identical to an uninterrupted run's (the SIGKILL path of the same run skeleton is
    tested with the sweep, fig11, resp_tracking and tune_predictor studies)."""
    from mocomp.experiments.checkpoint import ChunkStore

    real = ChunkStore.load_or_compute
    cfg = tmp_path / "rs_servo.toml"
    cfg.write_text(RESUME_CONFIG)
    saved, seen = [], []

    class Stop(Exception):
        pass

    def stop_after_two(self, key, compute):
        if len(saved) >= 2:
            raise Stop
        arrays, reused = real(self, key, compute)
        saved.append(key)
        return arrays, reused

    run_study(cfg, tmp_path / "ref", log=lambda m: None)
    monkeypatch.setattr(ChunkStore, "load_or_compute", stop_after_two)
    with pytest.raises(Stop):
        run_study(cfg, tmp_path, log=lambda m: None)

    def record(self, key, compute):
        arrays, reused = real(self, key, compute)
        seen.append((key, reused))
        return arrays, reused

    monkeypatch.setattr(ChunkStore, "load_or_compute", record)
    run_study(cfg, tmp_path, resume=True, log=lambda m: None)
    assert [k for k, _ in seen] == ["h00_b00", "h00_s00_ar", "h00_s00_last_cycle", "h00_s01_ar",
                                    "h00_s01_last_cycle", "h00_s02_ar", "h00_s02_last_cycle"]
    assert [k for k, reused in seen if reused] == saved == ["h00_b00", "h00_s00_ar"]
    assert (tmp_path / "ref" / "rs_servo.csv").read_bytes() == (tmp_path / "rs_servo.csv").read_bytes()
    assert not (tmp_path / "_work" / "rs_servo").exists()  # finished: pieces gone


def test_lost_lock_counts_only_the_evaluated_span():
    """The servo study's lost-lock flag (``servo_chain(...).lock``): the EKF's rate estimate on a
    noiseless 60 bpm trace against a stated 'true' rate.  Equal to the trace's rate: no flag; 30 %
    above it for 3 s inside the evaluated span: flagged; for 1.5 s (below the 2 s of the
    definition) or for 3 s before the span (during initialisation and lead-in): not flagged."""
    import jax
    import jax.numpy as jnp

    from mocomp.experiments.servo_pipeline import measurements, predictor_params, servo_chain, servo_setup
    from mocomp.mocap.traces import make_condition

    cfg = _cfg(eval={"init_s": 12.0, "lead_s": 0.5, "eval_s": 6.0, "trials": 1}, contact={"enabled": False},
               sensor={"sigma_mm": [0.0]}, predictors={"ekf": {"harmonics": 8, "n_init": 280}})
    su = servo_setup(cfg)
    chain = servo_chain(cfg, su)
    cond = make_condition(60.0, sigma_mm=0.0)
    _, z = measurements(cfg, su.keys, su.t_samp, su.tpl, cond, su.duration, su.max_bpm, 0.0, jnp.float32)
    params = predictor_params(chain.predict["ekf"][0], cfg.predictors[0], 0.0, jnp.float32)
    t = np.asarray(su.t_samp)
    arrive = t + cfg.sensor.imaging_delay_ms * 1e-3
    t_eval0 = cfg.eval.init_s + cfg.eval.lead_s

    def flagged(t0, span):
        w = np.full(t.shape, 2 * np.pi)
        w[(arrive >= t0) & (arrive < t0 + span)] *= 1.3
        return bool(chain.lock["ekf"](params, z, jnp.asarray(w[None], jnp.float32))[0])

    assert not flagged(0.0, 0.0)
    assert flagged(t_eval0 + 1.0, 3.0)
    assert not flagged(t_eval0 + 1.0, 1.5)
    assert not flagged(t_eval0 - 3.2, 3.0)
    assert set(chain.lock) == {"ekf"}
