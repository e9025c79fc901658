"""The predictor tuning study (issue 7) through the run skeleton: config errors name the key and the
allowed values; a run stopped right after a saved optimizer state continues from that state (not
from the start); a run killed with SIGKILL mid-optimisation and resumed gives CSVs
byte-identical to an uninterrupted run."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocomp.experiments.checkpoint import ChunkStore
from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config, run_study
from mocomp.experiments.schema import parse, to_dict

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "tune_ekf.toml"
REAL_LOAD = ChunkStore.load_or_compute
REAL_SAVE_PARTIAL = ChunkStore.save_partial

TINY = """kind = "tune_predictor"\nname = "rs_tune"
[data]\ninit_s = 10.0\neval_s = 2.0\ntrain_traces = 3\nmixed_traces = 3\neval_traces = 4\neval_chunk = 2
[optim]\nsteps = 5\nsave_every = 2\nlog_every = 1
[conditions.a]\nbpm = 70.0
[predictors.fading_ar]\norder = 8\nfading = 0.985
"""
CSVS = ("rs_tune.csv", "rs_tune_loss.csv")
MINIMAL = {"kind": "tune_predictor", "conditions": {"a": {}}, "predictors": {"ekf": {}}}


class Stop(Exception):
    """Stands for a kill: raised inside the run, after some state was saved."""


def test_config_is_validated_and_errors_name_key_value_and_range():
    study, cfg = load_config(CONFIG)
    assert study.kind == "tune_predictor" and cfg.name == "tune_ekf"
    assert [p.name for p in cfg.predictors] == ["ekf", "fading_ar", "wflc"]
    assert parse(study.config, to_dict(cfg)) == cfg
    load_config(CONFIG, study.tiny)
    load_config(MINIMAL)
    cases = [
        (["optim.lr=-1.0"], r"optim.lr = -1.0 is out of range; allowed \(0.0, 10.0\]"),
        (['predictors.wflc.tune=["mu0", "mu_b"]'], r"predictors.wflc.tune .*\['mu_b'\] not tunable"),
        (["conditions.fixed_60.bpm=500.0"], r"conditions.fixed_60.bpm = 500.0 is out of range"),
        (['optim.checkpoint="sometimes"'], "optim.checkpoint"),
        (["data.init_s=5.0"], r"data.init_s = 5.0: predictors.ekf needs"),
        (["predictors.ekf.harmonics=20"], "above the Nyquist rate"),
        (["predictors={last_cycle={}}"], "'last_cycle' has nothing to tune"),
        (["no.such=1"], "no.such"),
    ]
    for overrides, needle in cases:
        with pytest.raises(ConfigError, match=needle):
            load_config(CONFIG, overrides)
    with pytest.raises(ConfigError, match="in_mixed"):
        load_config({**MINIMAL, "conditions": {"a": {"in_mixed": False}}})
    with pytest.raises(ConfigError, match="conditions must hold"):
        load_config({k: v for k, v in MINIMAL.items() if k != "conditions"})


def test_resumes_mid_optimisation_from_the_saved_state(monkeypatch, tmp_path, capsys):
    """Stopped right after the second optimisation saved its state at step 2 (the first one
    finished): the resumed run (``mocomp tune --resume``) reuses the first, continues the second
    from step 2, and writes the uninterrupted tables."""
    from mocomp.experiments.cli import main

    cfg = tmp_path / "tune.toml"
    cfg.write_text(TINY)
    a, b = tmp_path / "a", tmp_path / "b"
    run_study(cfg, a, log=lambda m: None)

    def save_then_stop(self, key, arrays):
        REAL_SAVE_PARTIAL(self, key, arrays)
        if key == "tune_fading_ar_mixed":
            raise Stop

    monkeypatch.setattr(ChunkStore, "save_partial", save_then_stop)
    with pytest.raises(Stop):
        run_study(cfg, b, log=lambda m: None)
    work = b / "_work" / "rs_tune"
    assert sorted(p.name for p in work.glob("*.npz")) == ["tune_fading_ar_a.npz",
                                                           "tune_fading_ar_mixed.partial.npz"]
    assert not any((b / c).exists() for c in CSVS)
    monkeypatch.setattr(ChunkStore, "save_partial", REAL_SAVE_PARTIAL)
    seen = []

    def recording(self, key, compute):
        arrays, reused = REAL_LOAD(self, key, compute)
        seen.append((key, reused))
        return arrays, reused

    monkeypatch.setattr(ChunkStore, "load_or_compute", recording)
    capsys.readouterr()
    assert main(["tune", str(cfg), "--out", str(b), "--resume"]) == 0
    err = capsys.readouterr().err
    assert seen[0] == ("tune_fading_ar_a", True) and all(not r for _, r in seen[1:])
    assert [k for k, _ in seen[1:]] == ["tune_fading_ar_mixed", "eval_fading_ar_a_hand",
                                        "eval_fading_ar_a_per_condition", "eval_fading_ar_a_mixed"]
    after = err.split("continuing at step 2")
    assert len(after) == 2 and "step    0" not in after[1] and "step    2" in after[1]
    for f in CSVS:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (b / "rs_tune_loss.png").exists() and (b / "rs_tune.json").exists()
    assert not work.exists()


def test_sigkill_mid_optimisation_then_resume_gives_the_uninterrupted_csvs(tmp_path):
    """A run killed (SIGKILL) as soon as the first optimisation saved an optimizer state, before
    it finished, and resumed: it continues from the saved state and writes the same CSVs."""
    steps = ["optim.steps=100", "optim.save_every=5", "optim.log_every=50"]  # 95 steps (~2 s) left after the first save
    cfg = tmp_path / "tune.toml"
    cfg.write_text(TINY)
    run_study(cfg, tmp_path / "ref", overrides=steps, log=lambda m: None)
    out = tmp_path / "run"
    args = [sys.executable, "-m", "mocomp.experiments.cli", "run", str(cfg), "--out", str(out)]
    for s in steps:
        args += ["--set", s]
    run = subprocess.Popen(args, cwd=ROOT, env=dict(os.environ), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    work = out / "_work" / "rs_tune"
    partial = work / "tune_fading_ar_a.partial.npz"
    deadline = time.time() + 240
    while time.time() < deadline and not partial.exists() and run.poll() is None:
        time.sleep(0.005)
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=30)
    assert partial.exists() and not (work / "tune_fading_ar_a.npz").exists(), \
        "the run must be killed in the middle of its first optimisation"
    again = subprocess.run(args + ["--resume"], cwd=ROOT, env=dict(os.environ), capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "continuing at step" in again.stderr
    for f in CSVS:
        assert (tmp_path / "ref" / f).read_bytes() == (out / f).read_bytes(), f
    assert not work.exists()
