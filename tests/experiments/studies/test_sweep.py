"""Sweep engine: reproducibility, chunk independence, resume, float32 vs float64."""
import dataclasses

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.config import ConfigError
from mocomp.experiments import sharding

from mocomp.experiments import runner


def parse_config(raw: dict):
    """A sweep config table, validated by the run skeleton."""
    return runner.load_config({"kind": "sweep", **raw})[1]


def run_study(cfg, out_dir, **kw):
    """The sweep's main table, run through the run skeleton."""
    return runner.run_study(cfg, out_dir, **kw)[1].tables[""]


SMALL = {
    "name": "small", "seed": 3,
    "motion": {"bpm": 60.0},
    "eval": {"init_s": 12.0, "eval_s": 3.0, "trials": 6, "chunk": 6},
    "sweep": {"param": "sensor.sigma_mm", "values": [0.5, 2.0]},
    "predictors": {"ekf": {}, "ar": {"order": 10}, "last_cycle": {}, "wflc": {}, "fading_ar": {"order": 10}},
}


def _cfg(**over):
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in SMALL.items()}
    for k, v in over.items():
        if isinstance(v, dict):
            raw[k] = {**raw.get(k, {}), **v}
        else:
            raw[k] = v
    return parse_config(raw)


def _quiet(msg):
    pass


def test_same_config_same_csv_bytes(tmp_path):
    cfg = _cfg()
    run_study(cfg, tmp_path / "a", log=_quiet)
    run_study(cfg, tmp_path / "b", log=_quiet)
    assert (tmp_path / "a" / "small.csv").read_bytes() == (tmp_path / "b" / "small.csv").read_bytes()
    table = pd.read_csv(tmp_path / "a" / "small.csv")
    assert len(table) == 2 * 5
    assert (table["n"] == 6).all() and (table["n_diverged"] == 0).all()
    assert not (tmp_path / "a" / "_work" / "small").exists()


def test_chunking_does_not_change_results(tmp_path, monkeypatch):
    # blocks of 2 trials per call: 6 trials in one chunk = 3 calls; chunks of 4 = 2 + 1 calls
    monkeypatch.setattr(sharding, "CPU_BLOCK", 2)
    run_study(_cfg(), tmp_path / "a", log=_quiet)
    run_study(_cfg(eval={"chunk": 4}), tmp_path / "b", log=_quiet)
    assert (tmp_path / "a" / "small.csv").read_bytes() == (tmp_path / "b" / "small.csv").read_bytes()
    a, b = np.load(tmp_path / "a" / "small_trials.npz"), np.load(tmp_path / "b" / "small_trials.npz")
    assert sorted(a.files) == sorted(b.files) and a.files
    for k in a.files:  # every trial bit for bit (every call has CPU_BLOCK trials: sharding.trial_blocks)
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_different_seed_different_numbers(tmp_path):
    a = run_study(_cfg(), tmp_path / "a", log=_quiet)
    b = run_study(_cfg(seed=4), tmp_path / "b", log=_quiet)
    assert not np.allclose(a["rmse_mean_mm"], b["rmse_mean_mm"])


class _Interrupt(Exception):
    pass


def test_resume_after_interruption_is_identical(tmp_path):
    cfg = _cfg(eval={"chunk": 2})
    run_study(cfg, tmp_path / "ref", log=_quiet)
    calls = []

    def die_after_three(msg):
        calls.append(msg)
        if sum("trials" in m for m in calls) == 3:  # the third piece's progress line
            raise _Interrupt

    with pytest.raises(_Interrupt):
        run_study(cfg, tmp_path / "run", log=die_after_three)
    assert not (tmp_path / "run" / "small.csv").exists()
    assert len(list((tmp_path / "run" / "_work" / "small").glob("c*.npz"))) == 3
    logs = []
    run_study(cfg, tmp_path / "run", resume=True, log=logs.append)
    assert sum("reused" in m for m in logs) == 3
    assert (tmp_path / "ref" / "small.csv").read_bytes() == (tmp_path / "run" / "small.csv").read_bytes()


def test_resume_refuses_a_changed_config(tmp_path):
    cfg = _cfg(eval={"chunk": 2})

    def die(msg):
        raise _Interrupt

    with pytest.raises(_Interrupt):
        run_study(cfg, tmp_path, log=die)
    changed = dataclasses.replace(cfg, seed=99)
    with pytest.raises(ConfigError, match="cannot resume"):
        run_study(changed, tmp_path, resume=True, log=_quiet)


def _interrupted(cfg, out, pieces):
    """Run ``cfg`` into ``out`` and stop it after ``pieces`` finished pieces."""
    calls = []

    def die(msg):
        calls.append(msg)
        if sum("trials" in m for m in calls) == pieces:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        run_study(cfg, out, log=die)
    return sorted((out / "_work" / cfg.name).glob("c*.npz"))


def test_a_run_without_resume_keeps_finished_pieces_and_restart_discards_them(tmp_path):
    """Finished work is never dropped silently: without --resume the folder is refused (pieces
    untouched, for this config and for another); --restart starts over and gives the same CSV."""
    cfg = _cfg(eval={"chunk": 2})
    run_study(cfg, tmp_path / "ref", log=_quiet)
    out = tmp_path / "run"
    pieces = _interrupted(cfg, out, 2)
    assert len(pieces) == 2
    before = {p.name: p.read_bytes() for p in pieces}
    with pytest.raises(ConfigError, match=r"holds 2 finished piece\(s\) .* this same configuration.*--resume"):
        run_study(cfg, out, log=_quiet)
    with pytest.raises(ConfigError, match="another configuration.*--restart"):
        run_study(dataclasses.replace(cfg, seed=99), out, log=_quiet)
    with pytest.raises(ConfigError, match="exclude each other"):
        run_study(cfg, out, resume=True, restart=True, log=_quiet)
    assert {p.name: p.read_bytes() for p in (out / "_work" / "small").glob("c*.npz")} == before
    logs = []
    run_study(cfg, out, restart=True, log=logs.append)
    assert not any("reused" in m for m in logs)
    assert (tmp_path / "ref" / "small.csv").read_bytes() == (out / "small.csv").read_bytes()


def test_resume_computes_a_piece_cut_short_on_disk_again(tmp_path, capsys):
    cfg = _cfg(eval={"chunk": 2})
    run_study(cfg, tmp_path / "ref", log=_quiet)
    out = tmp_path / "run"
    pieces = _interrupted(cfg, out, 3)
    pieces[0].write_bytes(pieces[0].read_bytes()[:40])  # a crash mid-write on a disk without rename
    pieces[1].write_bytes(b"")
    logs = []
    run_study(cfg, out, resume=True, log=logs.append)
    assert sum("reused" in m for m in logs) == 1
    assert capsys.readouterr().err.count("unreadable") == 2
    assert (tmp_path / "ref" / "small.csv").read_bytes() == (out / "small.csv").read_bytes()


def test_resume_refuses_an_unreadable_manifest_by_name(tmp_path):
    cfg = _cfg(eval={"chunk": 2})
    out = tmp_path / "run"
    _interrupted(cfg, out, 1)
    (out / "_work" / "small" / "manifest.json").write_text("{broken")
    with pytest.raises(ConfigError, match="manifest.json of an interrupted run is unreadable.*--restart"):
        run_study(cfg, out, resume=True, log=_quiet)
    assert len(list((out / "_work" / "small").glob("c*.npz"))) == 1


def test_a_refused_second_run_leaves_the_running_ones_lock_and_manifest(tmp_path):
    """While one run holds the lock (no piece finished yet), a second is refused and removes
    nothing of it, so a third is refused as well."""
    from mocomp.experiments.checkpoint import RunBusy, locked

    work = tmp_path / "_work" / "small"
    with locked(tmp_path, "small") as lock:
        work.mkdir(parents=True)
        (work / "manifest.json").write_text("{}")
        for _ in range(2):
            with pytest.raises(RunBusy, match="another run of study 'small'"):
                run_study(_cfg(), tmp_path, log=_quiet)
            assert lock.exists() and (work / "manifest.json").exists()


def test_a_missing_motion_csv_is_refused_by_name(tmp_path):
    for source in ("trace_csv", "cycle_csv"):
        for path, what in ((tmp_path / "absent.csv", "does not exist"), (tmp_path, "is a folder")):
            with pytest.raises(ConfigError, match=f"motion.csv = .* {what}; motion.source = '{source}'"):
                _cfg(motion={"source": source, "csv": str(path)})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ConfigError, match="motion.csv must name a file when motion.source = 'trace_csv'"):
        _cfg(motion={"source": "trace_csv"})  # empty: not mistaken for the working folder
    with pytest.raises(ConfigError, match="motion.csv = 'x.csv' would be ignored"):
        _cfg(motion={"csv": "x.csv"})


def test_an_output_folder_that_cannot_be_written_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="--out is empty"):
        run_study(_cfg(), "", log=_quiet)
    if not __import__("sys").platform.startswith("linux"):
        pytest.skip("/proc is Linux's")
    with pytest.raises(ConfigError, match="--out '/proc' is not writable"):  # root too
        run_study(_cfg(), "/proc", log=_quiet)


def test_float32_and_float64_agree(tmp_path):
    """Mean RMSEs of float32 and float64 runs agree within 1e-3 mm (0.1 % of the ~1 mm errors);
    the per-trial RMSEs within 5e-3 mm."""
    a = run_study(_cfg(), tmp_path / "a", log=_quiet)
    b = run_study(_cfg(dtype="float64"), tmp_path / "b", log=_quiet)
    np.testing.assert_allclose(a["rmse_mean_mm"], b["rmse_mean_mm"], atol=1e-3, rtol=0)
    ta, tb = np.load(tmp_path / "a" / "small_trials.npz"), np.load(tmp_path / "b" / "small_trials.npz")
    for k in ta.files:
        np.testing.assert_allclose(ta[k], tb[k], atol=5e-3, rtol=0)


def test_sweep_over_a_predictor_parameter(tmp_path):
    raw = dict(SMALL, predictors={"fading_ar": {"order": 10}},
               sweep={"param": "predictors.fading_ar.fading", "values": [0.9, 1.0]})
    cfg = parse_config(raw)
    table = run_study(cfg, tmp_path, log=_quiet)
    assert list(table["value"]) == [0.9, 1.0]
    assert table["rmse_mean_mm"].iloc[0] != table["rmse_mean_mm"].iloc[1]


def test_concurrent_run_of_the_same_study_is_refused(tmp_path):
    import fcntl

    lock = tmp_path / "_work" / "small.lock"
    lock.parent.mkdir(parents=True)
    with lock.open("a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match="another run of study 'small'"):
            run_study(_cfg(), tmp_path, log=_quiet)
    run_study(_cfg(), tmp_path, log=_quiet)  # released: runs


def test_user_cycle_and_trace_csv_sources(tmp_path):
    """A recorded cycle (fitted, then warped like the template) and a whole recorded trace (cut at
    random offsets) both drive a sweep; a too-short trace is refused naming the file."""
    import jax.numpy as jnp

    from mocomp.mocap.template import default_template, position

    ph = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    y = np.asarray(position(default_template(), jnp.asarray(ph)))
    pd.DataFrame({"t": ph / (2 * np.pi), "position": y}).to_csv(tmp_path / "cycle.csv", index=False)
    t = np.arange(0, 30.0, 0.005)
    yt = np.asarray(position(default_template(), jnp.asarray(2 * np.pi * 1.1 * t)))
    pd.DataFrame({"t": t, "position": yt}).to_csv(tmp_path / "trace.csv", index=False)
    small = {"eval": {"init_s": 12.0, "eval_s": 3.0, "trials": 4}, "predictors": {"ekf": {}},
             "sweep": {"param": "sensor.sigma_mm", "values": [1.0]}}
    tpl = run_study(parse_config({**small, "name": "tpl"}), tmp_path, log=_quiet)
    cyc = run_study(parse_config({**small, "name": "cyc", "motion": {"source": "cycle_csv",
                                                                     "csv": str(tmp_path / "cycle.csv")}}),
                    tmp_path, log=_quiet)
    # the fitted cycle is the template itself: identical traces up to float32 rounding of the fit
    np.testing.assert_allclose(cyc["rmse_mean_mm"], tpl["rmse_mean_mm"], atol=2e-3)
    rec = run_study(parse_config({**small, "name": "rec", "motion": {"source": "trace_csv",
                                                                     "csv": str(tmp_path / "trace.csv")}}),
                    tmp_path, log=_quiet)
    assert rec["n"].iloc[0] == 4 and 0 < rec["rmse_mean_mm"].iloc[0] < 1.0
    pd.DataFrame({"t": t[:1000], "position": yt[:1000]}).to_csv(tmp_path / "short.csv", index=False)
    with pytest.raises(ConfigError, match="short.csv.*spans"):
        run_study(parse_config({**small, "name": "short", "motion": {"source": "trace_csv",
                                                                     "csv": str(tmp_path / "short.csv")}}),
                  tmp_path / "short_out", log=_quiet)
    assert not (tmp_path / "short_out").exists()  # refused before anything was written


def test_builtin_template_choice(tmp_path):
    """``motion.template = "nyquist9"`` drives the sweep with the 9-harmonic template: the same
    numbers as that template given as a recorded cycle (fitted with 12 harmonics, the 10th-12th
    then zero up to the fit's rounding); another name is refused with the choices (exit 2)."""
    import jax.numpy as jnp

    from mocomp.mocap.template import named_template, position

    ph = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    y = np.asarray(position(named_template("nyquist9"), jnp.asarray(ph)))
    pd.DataFrame({"t": ph / (2 * np.pi), "position": y}).to_csv(tmp_path / "cycle9.csv", index=False)
    small = {"eval": {"init_s": 12.0, "eval_s": 3.0, "trials": 4}, "predictors": {"ekf": {}, "ar": {"order": 10}},
             "sweep": {"param": "sensor.sigma_mm", "values": [0.3]}}
    t9 = run_study(parse_config({**small, "name": "t9", "motion": {"template": "nyquist9"}}), tmp_path, log=_quiet)
    cyc = run_study(parse_config({**small, "name": "c9", "motion": {"source": "cycle_csv",
                                                                    "csv": str(tmp_path / "cycle9.csv")}}),
                    tmp_path, log=_quiet)
    t12 = run_study(parse_config({**small, "name": "t12"}), tmp_path, log=_quiet)
    np.testing.assert_allclose(t9["rmse_mean_mm"], cyc["rmse_mean_mm"], atol=2e-3)
    assert np.all(np.abs(t9["rmse_mean_mm"].to_numpy() - t12["rmse_mean_mm"].to_numpy()) > 5e-3)
    with pytest.raises(ConfigError, match="motion.template.*nyquist9"):
        parse_config({**small, "name": "bad", "motion": {"template": "nyquist8"}})
