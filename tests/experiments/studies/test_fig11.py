"""The fig11 study (Yuen et al. 2009, Figs. 10-11) through the run skeleton: config validation
and ``--set`` of any key, the error metric, a tiny synthetic run checked against its own per-trial
arrays, real records (paths relative to the data root, files keyed by content), the ordering
flags, ``mocomp validate-rr``, and a run killed with SIGKILL mid-run then resumed, giving
byte-identical CSVs."""
import json
import signal
import subprocess
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config, run_study
from cli_process import mocomp

ROOT = Path(__file__).resolve().parents[3]
TINY = {"kind": "fig11", "name": "tiny", "subjects": {"n": 2},
        "eval": {"init_s": 11.0, "eval_s": 2.0, "trials": 6, "chunk": 3},
        "predictors": {"ar": {"order": 10}, "fading_ar": {"order": 10}, "ekf": {"n_init": 280}}}


def _raw(**tables):
    return {"kind": "fig11", **tables}


@pytest.mark.parametrize("raw, match", [
    (_raw(subjects={"colour": 1}), r"subjects: unknown key\(s\) \['colour'\]"),
    (_raw(subjects={"format": "edf"}), r"subjects.format = 'edf' is not allowed"),
    (_raw(subjects={"n": 0}), r"subjects.n = 0 is out of range; allowed \[1, 100\]"),
    (_raw(subjects={"files": ["a.txt"]}), "subjects.files needs subjects.folder"),
    (_raw(subjects={"folder": "x", "files": ["a.txt"], "n": 2}), "names 1 record"),
    (_raw(eval={"init_s": 5.0}), r"eval.init_s = 5.0: \w+ needs 280 samples"),
    (_raw(eval={"trials": 0}), r"eval.trials = 0 is out of range"),
    (_raw(motion={}), r"unknown top-level key\(s\) \['motion'\]"),
    (_raw(predictors={"kalman": {}}), "unknown predictor 'kalman'"),
    # run flags and cross-option checks of the model, refused at the boundary (not at run time)
    (_raw(predictors={"ekf": {"fused": True}}), r"predictors.ekf.fused = true: .*lost-lock rate.*allowed: false"),
    (_raw(predictors={"ekf": {"fused": True, "relock_every": 14}}), r"predictors.ekf: .*relock_every = 14 is not implemented in the fused"),
    (_raw(predictors={"ekf": {"relock_every": 14, "relock_window": 400}}), r"predictors.ekf: .*relock_window = 400 exceeds n_init = 280"),
])
def test_config_errors_name_the_key(raw, match):
    with pytest.raises(ConfigError, match=match):
        load_config(raw)


def test_paper_defaults_and_the_shipped_config():
    _, cfg = load_config(_raw())
    p = {pc.name: {**dict(pc.static), **dict(pc.params)} for pc in cfg.predictors}
    assert set(p) == {"last_cycle", "wflc", "ar", "fading_ar", "ekf"}
    assert p["ekf"]["sigma_omega_sq"] == 1.0 and p["fading_ar"]["fading"] == 0.985
    assert cfg.sensor.sigma_mm == 1.3 and cfg.eval.init_s == 30.0 and cfg.eval.eval_s == 10.0
    study, shipped = load_config(ROOT / "configs" / "fig11_rr.toml")
    assert study.kind == "fig11" and study.trials_key == "eval.trials"
    assert shipped.eval.trials == 300 and shipped.subjects.folder == "" and shipped.subjects.n == 5
    _, tiny = load_config(ROOT / "configs" / "fig11_rr.toml", study.tiny)
    assert tiny.eval.trials == 2 and tiny.subjects.n == 1


def test_set_reaches_every_key_and_is_validated(tmp_path):
    rec = tmp_path / "recs"
    rec.mkdir()
    for name in ("a.txt", "b.txt"):
        (rec / name).write_text("0.8\n0.9\n")
    _, cfg = load_config(_raw(), ["eval.trials=7", "predictors.ekf.q_omega=0.002", "title=x y",
                                  f"subjects.folder={rec}", "subjects.format=text",
                                  'subjects.files=["a.txt", "b.txt"]', "subjects.n=2", "seed=4"])
    assert cfg.eval.trials == 7 and isinstance(cfg.eval.trials, int) and cfg.title == "x y"
    assert dict(next(p for p in cfg.predictors if p.name == "ekf").params)["q_omega"] == 0.002
    assert cfg.subjects.folder == str(rec) and cfg.subjects.files == ("a.txt", "b.txt") and cfg.seed == 4
    with pytest.raises(ConfigError, match=r"sensor.sigma_mm = -1.0 is out of range"):
        load_config(_raw(), ["sensor.sigma_mm=-1"])
    with pytest.raises(ConfigError, match=r"--set motion.bpm: no such key"):
        load_config(_raw(), ["motion.bpm=60"])
    with pytest.raises(ConfigError, match=r"subjects.files: \['c.txt'\] not found"):
        load_config(_raw(), [f"subjects.folder={rec}", 'subjects.files=["a.txt", "c.txt"]', "subjects.n=2"])
    with pytest.raises(ConfigError, match=r"holds 2 record\(s\); subjects.n = 5"):
        load_config(_raw(), [f"subjects.folder={rec}"])


def test_a_named_missing_folder_is_refused(tmp_path, capsys, monkeypatch):
    from mocomp.experiments.cli import main

    monkeypatch.setenv("MOCOMP_DATA", str(tmp_path / "data"))
    missing = str(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match=r"subjects\.folder = .*nowhere.* is not a folder"):
        load_config(_raw(subjects={"folder": missing}))
    cfg = tmp_path / "f.toml"
    cfg.write_text('kind = "fig11"\nname = "f"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "out"), "--set", f"subjects.folder={missing}"]) == 2
    assert "subjects.folder" in capsys.readouterr().err
    assert not (tmp_path / "out" / "f.json").exists()


def test_error_fn_against_rmse_and_a_numpy_max():
    from mocomp.experiments.studies.fig11 import error_fn
    from mocomp.experiments.evaluation import batch_rmse_fn, predictor_setup
    from mocomp.mocap.rr_synth import draw_subject
    from mocomp.mocap.rr_traces import synthetic_batch
    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import default_template
    from mocomp.models.predictors import rollout

    _, cfg = load_config(_raw(predictors={"ar": {"order": 10}}, eval={"init_s": 11.0, "eval_s": 2.0}))
    pred, params = predictor_setup(cfg.predictors[0], cfg.study(), np.float32)
    t = sample_times(13.0, 28.0)
    y, z, _ = synthetic_batch(jax.random.split(jax.random.PRNGKey(0), 4), t, default_template(),
                              draw_subject(jax.random.PRNGKey(1)), 1.3, 13.0)
    n_init = 308
    r, m = error_fn(pred, n_init, 1)(params, z, y)
    # RMSE: the same number as the sweep's metric (models.predictors.rmse), float32 rounding
    np.testing.assert_allclose(np.asarray(r), np.asarray(batch_rmse_fn(pred, n_init, 1)(params, z, y)), rtol=1e-6)
    # RMSE and max |error| in NumPy (float64) from each trace's predictions, one trace at a
    # time (unbatched: float32 rounding of the filters differs from the vmapped run, ~1e-6)
    one = jax.jit(lambda zz: rollout(pred, params, zz, n_init, 1))
    for i in range(4):
        e = np.asarray(one(z[i]), np.float64) - np.asarray(y[i, n_init:], np.float64)
        assert float(m[i]) == pytest.approx(float(np.max(np.abs(e))), rel=2e-5)
        assert float(r[i]) == pytest.approx(float(np.sqrt(np.mean(e.astype(np.float64) ** 2))), rel=2e-5)


def test_tiny_run_writes_the_result_set(tmp_path):
    from mocomp.experiments.runner import plot_result

    run_study(TINY, tmp_path, log=lambda m: None)
    for suffix in (".csv", "_subjects.csv", "_ordering.csv", ".png", ".json", "_trials.npz"):
        assert (tmp_path / f"tiny{suffix}").is_file(), suffix
    table = pd.read_csv(tmp_path / "tiny.csv")
    subjects = pd.read_csv(tmp_path / "tiny_subjects.csv")
    assert len(table) == 2 * 3 and (table["n"] == 6).all() and (table["n_diverged"] == 0).all()
    assert list(subjects["subject"]) == ["synthetic_1", "synthetic_2"]
    assert (subjects["min_hr_bpm"] <= subjects["mean_hr_bpm"]).all()
    assert (subjects["mean_hr_bpm"] <= subjects["max_hr_bpm"]).all()
    # The summary columns recomputed from the per-trial arrays (float64 statistics; CSV %.6g).
    trials = np.load(tmp_path / "tiny_trials.npz")
    for row in table.itertuples():
        r = trials[f"{row.subject}/{row.predictor}/rmse"].astype(np.float64)
        m = trials[f"{row.subject}/{row.predictor}/maxabs"].astype(np.float64)
        assert r.size == 6 and np.all(m >= r)
        assert row.rmse_mean_mm == pytest.approx(r.mean(), rel=1e-5)
        assert row.rmse_std_mm == pytest.approx(r.std(ddof=1), rel=1e-5)
        assert row.rmse_sem_mm == pytest.approx(r.std(ddof=1) / np.sqrt(6), rel=1e-5)
        assert row.maxabs_mean_mm == pytest.approx(m.mean(), rel=1e-5)
        if row.predictor == "ekf":
            lost = trials[f"{row.subject}/ekf/lost_lock"]
            assert row.lost_lock_n == lost.sum() and row.lost_lock_rate == pytest.approx(lost.mean())
            assert row.lost_lock_rate < row.lost_lock_ci95_hi <= 1
        else:
            assert np.isnan(row.lost_lock_ci95_hi)
    for row in subjects.itertuples():
        ecg = trials[f"{row.subject}/ecg_last_rr/lost_lock"]
        assert ecg.size == 6 and row.ecg_lost_lock_n == ecg.sum()
        assert row.ecg_lost_lock_rate == pytest.approx(ecg.mean())
    meta = json.loads((tmp_path / "tiny.json").read_text())
    assert meta["kind"] == "fig11" and meta["inputs"] == {} and meta["columns"][0] == "study"
    (tmp_path / "tiny.png").unlink()
    assert plot_result(tmp_path / "tiny.csv") and (tmp_path / "tiny.png").stat().st_size > 1000


def test_real_records_relative_to_the_data_root(shared_data, tmp_path, monkeypatch):
    """``--set subjects.folder=nsrdb_nn`` (under the data root) as README's runs do: sources and
    inputs recorded relative to the data root, no machine path; the simulated heart rates lie
    within those of the record itself."""
    from mocomp.mocap.rr import read_rr

    monkeypatch.setenv("MOCOMP_DATA", str(shared_data))
    monkeypatch.chdir(tmp_path)
    raw = {**TINY, "name": "rec", "predictors": {"ar": {"order": 10}}}
    run_study(raw, tmp_path / "out", log=lambda m: None,
              overrides=["subjects.folder=nsrdb_nn", 'subjects.files=["series_1.txt", "series_6.txt"]'])
    table = pd.read_csv(tmp_path / "out" / "rec.csv")
    subjects = pd.read_csv(tmp_path / "out" / "rec_subjects.csv")
    assert list(subjects["source"]) == ["nsrdb_nn/series_1.txt", "nsrdb_nn/series_6.txt"]
    assert list(table["source"]) == ["nsrdb_nn/series_1.txt", "nsrdb_nn/series_6.txt"]
    for f in ("rec.csv", "rec_subjects.csv", "rec.json"):
        assert str(shared_data) not in (tmp_path / "out" / f).read_text(), f
    meta = json.loads((tmp_path / "out" / "rec.json").read_text())
    assert sorted(meta["inputs"]) == ["nsrdb_nn/series_1.txt", "nsrdb_nn/series_6.txt"]
    for row in subjects.itertuples():
        rr = read_rr(shared_data / row.source, out_of_range="split").rr_s
        assert 60.0 / rr.max() - 1e-3 <= row.min_hr_bpm <= row.max_hr_bpm <= 60.0 / rr.min() + 1e-3


def test_wfdb_record_inputs_are_its_annotation_and_header(shared_data, monkeypatch):
    from mocomp.experiments.studies.fig11 import STUDY

    monkeypatch.setenv("MOCOMP_DATA", str(shared_data))
    _, cfg = load_config(_raw(subjects={"folder": "nsr2db_wfdb", "format": "wfdb", "n": 2}))
    names = sorted(p.name for p in STUDY.inputs(cfg))
    assert names == ["nsr001.ecg", "nsr001.hea", "nsr004.ecg", "nsr004.hea"]


def _binom_cdf(k: int, n: int, p: float) -> float:
    from math import comb

    return sum(comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k + 1))


@pytest.mark.parametrize("k, n", [(0, 300), (3, 300), (9, 3600), (1, 6), (6, 6)])
def test_lost_lock_upper_bound_is_clopper_pearson(k, n):
    """Against a plain bisection on the binomial CDF: the p with P(X <= k) = 0.025 (to 1e-9)."""
    from mocomp.experiments.studies.fig11 import rate_upper_95

    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _binom_cdf(k, n, mid) > 0.025 else (lo, mid)
    assert rate_upper_95(k, n) == pytest.approx(1.0 if k == n else lo, abs=1e-9)
    if k == 0:
        assert rate_upper_95(k, n) == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)  # closed form


def test_ordering_flags():
    from mocomp.experiments.studies.fig11 import ordering

    table = pd.DataFrame({"subject": ["s"] * 5, "predictor": ["ekf", "ar", "fading_ar", "last_cycle", "wflc"],
                          "rmse_mean_mm": [1.0, 1.5, 1.6, 1.7, 3.0]})
    trials = {"s/ar/rmse": np.array([1.4, 1.6]), "s/fading_ar/rmse": np.array([1.5, 1.7])}
    row = ordering(table, trials).iloc[0]
    assert row["ekf_best"] and row["wflc_worst"] and row["ar_beats_fading"] and row["last_cycle_worse"]
    assert row["ar_minus_fading_mm"] == pytest.approx(-0.1)
    assert row["ar_minus_fading_sem_mm"] == pytest.approx(0.0, abs=1e-12)


def test_validate_rr_side_by_side(shared_data, tmp_path, capsys):
    from mocomp.experiments.validate_rr import validate_rr

    table = validate_rr(shared_data / "nsrdb_nn", tmp_path, n_synthetic=64)
    assert (tmp_path / "rr_validation.csv").is_file() and (tmp_path / "rr_validation_windows.csv").is_file()
    assert "25 real 5-min windows" in capsys.readouterr().out
    row = table.set_index("statistic").loc["sdnn_ms"]
    assert row["ecgsyn_median"] < row["real_q25"] <= row["synthetic_median"] <= row["real_q75"]


# ---- SIGKILL mid-run, then --resume -----------------------------------------------------------

KILLME = """kind = "fig11"
name = "f11_kill"
[subjects]
n = 2
[eval]
init_s = 11.0
eval_s = 2.0
trials = 24
chunk = 2
[predictors.ar]
order = 10
[predictors.ekf]
n_init = 280
"""


def _mocomp(args):
    return mocomp(args, stderr=subprocess.PIPE)


def test_sigkill_then_resume_gives_the_uninterrupted_csvs(tmp_path):
    cfg = tmp_path / "killme.toml"
    cfg.write_text(KILLME)
    ref = _mocomp(["run", str(cfg), "--out", str(tmp_path / "ref")])  # uninterrupted, alongside
    run = _mocomp(["run", str(cfg), "--out", str(tmp_path / "run")])
    work = tmp_path / "run" / "_work" / "f11_kill"
    first = work / "s0000_t000000000.npz"
    deadline = time.time() + 240.0
    while time.time() < deadline and not first.exists() and run.poll() is None:
        time.sleep(0.005)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=30)
    done = sorted(p.stem for p in work.glob("s*.npz"))
    assert first.exists() and len(done) < 24, "the run must be killed part-way"
    assert not (tmp_path / "run" / "f11_kill.json").exists(), "killed before publication"
    err = ref.communicate(timeout=300)[1].decode()
    assert ref.returncode == 0, err[-2000:]
    again = _mocomp(["run", str(cfg), "--out", str(tmp_path / "run"), "--resume"])
    err = again.communicate(timeout=300)[1].decode()
    assert again.returncode == 0, err[-2000:]
    (line,) = [ln for ln in err.splitlines() if "synthetic_1 trials 0-1" in ln]
    assert "reused" in line, line  # the saved piece is not recomputed
    assert sum(": reused (" in ln for ln in err.splitlines()) == len(done)
    for f in ("f11_kill.csv", "f11_kill_subjects.csv", "f11_kill_ordering.csv"):
        assert (tmp_path / "ref" / f).read_bytes() == (tmp_path / "run" / f).read_bytes(), f
    assert not work.exists()


def test_ideal_ecg_reference_loses_lock_only_where_the_rate_outruns_a_beat():
    """The ideal-ECG rate (the last completed RR) is off by the change of every beat: a steady
    rate keeps lock, one step 0.6 -> 1.0 s is off for one 1.0 s beat (< 2 s: kept), alternating
    0.6 / 1.0 s beats are off all the time (lost)."""
    import jax
    import jax.numpy as jnp

    from mocomp.experiments.studies.fig11 import ecg_lock_fn
    from mocomp.mocap.heart import rate_from_rr
    from mocomp.mocap.rr_traces import trace_ecg_rate

    fs, n_init = 28.0, 280
    t = jnp.arange(0, 20.0, 1 / fs, dtype=jnp.float32)
    steady = np.full(40, 0.8)
    step = np.concatenate([np.full(22, 0.6), np.full(18, 1.0)])
    alt = np.tile([0.6, 1.0], 20)
    rr = jnp.asarray(np.stack([steady, step, alt]), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)

    def true_rate(key, rr_i):  # the rate of the trace drawn from ``key``: same offset as trace_ecg_rate
        _, k_tr = jax.random.split(key)
        k_off, _ = jax.random.split(k_tr)
        return rate_from_rr(t, rr_i, jax.random.uniform(k_off, (), t.dtype))

    w = jax.vmap(true_rate)(keys, rr)
    ecg = jax.vmap(trace_ecg_rate, in_axes=(0, None, 0))(keys, t, rr)
    assert np.any(np.asarray(ecg) != np.asarray(w))
    lost = np.asarray(ecg_lock_fn(t, n_init, 1, fs)(keys, rr, w))
    assert lost.tolist() == [False, False, True]
