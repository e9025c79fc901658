"""The run skeleton (experiments.runner, schema, study): parsing, overrides, refusals with exit 2,
staged publication of a result set, resume, progress and Ctrl-C.  A tiny sweep stands for any
study (every kind goes through the same code)."""
import json
import os
from pathlib import Path

import pandas as pd
import pytest

from mocomp.experiments import runner, schema
from mocomp.experiments.checkpoint import ChunkStore
from mocomp.experiments.cli import main
from mocomp.experiments.config import ConfigError

TINY = """
kind = "sweep"
name = "tiny"
seed = 3
[eval]
init_s = 12.0
eval_s = 2.0
trials = 4
chunk = 2
[sweep]
param = "sensor.sigma_mm"
values = [0.5, 1.0]
[predictors.ar]
order = 10
[predictors.last_cycle]
"""


@pytest.fixture
def tiny(tmp_path) -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


def _files(folder: Path) -> set:
    return {p.name for p in folder.iterdir() if p.is_file()} if folder.exists() else set()


# ---- schema ------------------------------------------------------------------------------------

@pytest.mark.parametrize("item,needle", [
    ("eval.trials=nan", "eval.trials = nan must be an integer"),
    ("eval.trials=inf", "eval.trials = inf must be an integer"),
    ("eval.horizon=inf", "eval.horizon = inf must be an integer"),
    ("sensor.delay_ms=nan", "sensor.delay_ms = nan must be a finite number"),
    ("sensor.delay_ms=-inf", "sensor.delay_ms = -inf must be a finite number"),
    ("eval.trials=0", "eval.trials = 0 is out of range; allowed [1, 10000000]"),
    ("no.such.key=1", "--set no.such.key: no such key"),
    ("eval.nosuch=1", "--set eval.nosuch: no such key"),
    ("eval=3", "eval is a table; set one of its keys: eval.init_s"),
    ("eval.trials", "use key=value"),
    ("name=a/b", "name = 'a/b' must be letters, digits"),
    ("sensor.sigma_mm=2", "this study sweeps sensor.sigma_mm"),
    ("motion.delta_bpm=-45", "motion.delta_bpm = -45.0 takes the heart rate to 15 bpm"),
])
def test_bad_override_is_refused_naming_the_key(tiny, item, needle):
    with pytest.raises(ConfigError) as e:
        runner.load_config(tiny, [item])
    assert needle in str(e.value)


def test_override_sets_any_key_and_is_validated_like_the_file(tiny):
    _, cfg = runner.load_config(tiny, ["eval.trials=2", "predictors.ar.order=12", "title=x y",
                                       "sweep.values=[0.25]", "motion.random_phase=false"])
    assert cfg.eval.trials == 2 and cfg.title == "x y" and cfg.sweep.values == (0.25,)
    assert dict(next(p for p in cfg.predictors if p.name == "ar").static)["order"] == 12
    assert cfg.motion.random_phase is False


def test_to_dict_round_trips_through_parse(tiny):
    study, cfg = runner.load_config(tiny)
    again = schema.parse(study.config, schema.to_dict(cfg))
    assert again == cfg


def test_missing_or_unknown_kind_lists_the_known_kinds():
    for raw, needle in (({"name": "x"}, "kind is missing"), ({"kind": "swep"}, "kind = 'swep' is not a known")):
        with pytest.raises(ConfigError) as e:
            runner.load_config(raw)
        assert needle in str(e.value) and "'sweep'" in str(e.value)


# ---- refusals through the CLI: exit 2, nothing written ------------------------------------------

def test_cli_refusals_exit_2_and_write_nothing(tmp_path, tiny, capsys):
    out = tmp_path / "out"
    cases = [
        (["run", str(tmp_path), "--out", str(out)], "is a directory, not a TOML file"),
        (["run", str(tmp_path / "none.toml"), "--out", str(out)], "does not exist"),
        (["run", str(tiny), "--out", str(out), "--set", "eval.trials=nan"], "must be an integer"),
        (["run", str(tiny), "--out", str(out), "--set", "sensor.sigma_mm=3"], "sweeps sensor.sigma_mm"),
        (["tune", str(tiny), "--out", str(out), "--set", "no.such.key=1"], "no.such.key"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        assert needle in capsys.readouterr().err
    assert not out.exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["run", str(tiny), "--out", str(a_file)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_unreadable_config_exits_2(tmp_path, tiny, monkeypatch, capsys):
    real = Path.read_text

    def denied(self, *a, **k):
        if self == tiny:
            raise PermissionError(13, "Permission denied")
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "read_text", denied)
    assert main(["run", str(tiny), "--out", str(tmp_path / "o")]) == 2
    assert "cannot be read (permission denied)" in capsys.readouterr().err


def test_unwritable_out_exits_2(tmp_path, tiny, monkeypatch, capsys):
    out = tmp_path / "ro"
    out.mkdir()
    monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != out)
    assert main(["run", str(tiny), "--out", str(out)]) == 2
    assert "is not writable" in capsys.readouterr().err
    assert not any(out.iterdir())


# ---- publication, resume, progress -------------------------------------------------------------

class Stop(Exception):
    """Stands for a kill inside the run."""


def test_a_kill_before_publication_shows_nothing_and_resume_recomputes_nothing(tmp_path, tiny, monkeypatch):
    """Killed after every piece is saved but while the plots are drawn: no result file is
    visible, the pieces are kept, and --resume computes no piece and publishes the same set."""
    ref = tmp_path / "ref"
    runner.run_study(tiny, ref)
    out = tmp_path / "out"
    real_stage = runner._stage

    def stage(study, name, results, meta, folder):
        real_stage(study, name, results, meta, folder)  # staged, plots drawn: killed here
        raise Stop

    monkeypatch.setattr(runner, "_stage", stage)
    with pytest.raises(Stop):
        runner.run_study(tiny, out)
    assert _files(out) == set()
    assert len(list((out / "_work" / "tiny").glob("c*.npz"))) == 4
    monkeypatch.setattr(runner, "_stage", real_stage)
    computed = []
    real_load = ChunkStore.load_or_compute

    def load(self, key, compute):
        arrays, reused = real_load(self, key, compute)
        if not reused:
            computed.append(key)
        return arrays, reused

    monkeypatch.setattr(ChunkStore, "load_or_compute", load)
    runner.run_study(tiny, out, resume=True)
    assert computed == []
    assert _files(out) == {"tiny.csv", "tiny.json", "tiny.png", "tiny_trials.npz"}
    assert (out / "tiny.csv").read_bytes() == (ref / "tiny.csv").read_bytes()
    assert not (out / "_work" / "tiny").exists()


def test_a_kill_during_the_renames_is_completed_by_resume(tmp_path, tiny, monkeypatch):
    out = tmp_path / "out"
    real_replace = os.replace
    moved = []

    def replace(src, dst):
        if str(dst).startswith(str(out)) and "_work" not in str(dst) and moved:
            raise Stop  # after the first file of the set
        real_replace(src, dst)
        if str(dst).startswith(str(out)) and "_work" not in str(dst):
            moved.append(dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(Stop):
        runner.run_study(tiny, out)
    monkeypatch.setattr(os, "replace", real_replace)
    assert len(_files(out)) == 1 and "tiny.json" not in _files(out)  # the index goes last
    assert (out / "_work" / "tiny" / "publish.json").exists()
    runner.run_study(tiny, out, resume=True)
    assert _files(out) == {"tiny.csv", "tiny.json", "tiny.png", "tiny_trials.npz"}
    meta = json.loads((out / "tiny.json").read_text())
    assert meta["kind"] == "sweep" and meta["digest"]


def test_progress_line_comes_before_the_first_piece_of_a_huge_run(tiny, tmp_path, monkeypatch):
    """--set eval.trials=10000000: a line announces the pieces before anything is computed."""
    lines = []

    def load(self, key, compute):
        raise Stop

    monkeypatch.setattr(ChunkStore, "load_or_compute", load)
    with pytest.raises(Stop):
        runner.run_study(tiny, tmp_path / "o", overrides=["eval.trials=10000000", "eval.chunk=1000"],
                         log=lines.append)
    assert any("20000 piece(s)" in line for line in lines)


def test_progress_lines_give_elapsed_and_time_left(tiny, tmp_path):
    lines = []
    runner.run_study(tiny, tmp_path / "o", log=lines.append)
    pieces = [line for line in lines if "trials" in line]
    assert len(pieces) == 4 and all("elapsed" in line for line in pieces)
    assert "left" in pieces[1] and "4/4" in pieces[-1]


def test_ctrl_c_prints_the_resume_command_and_exits_130(tiny, tmp_path, monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_study", interrupted)
    out = tmp_path / "o"
    assert main(["run", str(tiny), "--out", str(out), "--set", "eval.trials=2"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"mocomp run {tiny} --out {out} --resume --set eval.trials=2" in err


def test_run_compares_with_the_committed_reference(tiny, tmp_path, capsys):
    ref, out = tmp_path / "ref", tmp_path / "out"
    runner.run_study(tiny, ref)
    runner.run_study(tiny, out)
    assert "identical" in runner.compare_with_reference(out, "tiny", ref)
    runner.run_study(tiny, out, overrides=["seed=4"])
    line = runner.compare_with_reference(out, "tiny", ref)
    assert "largest difference" in line and "seed" in line
    # a reference written before a key existed (it holds its default now) is not "other settings"
    meta = json.loads((ref / "tiny.json").read_text())
    assert meta["config"]["motion"].pop("template") == "default"
    (ref / "tiny.json").write_text(json.dumps(meta))
    line = runner.compare_with_reference(out, "tiny", ref)
    assert "settings: seed)" in line and "template" not in line
    assert "rounding" not in line


def test_reference_comparison_names_rounding_only_below_its_bound(tiny, tmp_path):
    """The same run with one committed value moved by 5e-5 relative reads as rounding (with
    the relative size of the largest difference); moved by 1e-3, it does not."""
    ref, out = tmp_path / "ref", tmp_path / "out"
    runner.run_study(tiny, ref)
    runner.run_study(tiny, out)
    table = pd.read_csv(ref / "tiny.csv")
    for rel, rounding in ((5e-5, True), (1e-3, False)):
        moved = table.copy()
        moved.loc[0, "rmse_mean_mm"] *= 1 + rel
        moved.to_csv(ref / "tiny.csv", index=False)
        line = runner.compare_with_reference(out, "tiny", ref)
        assert "rmse_mean_mm (row 2 of the CSV" in line and f"{rel / (1 + rel):.2g} relative" in line
        assert ("floating-point rounding" in line) == rounding


def test_plot_redraws_from_any_file_of_the_set(tiny, tmp_path):
    out = tmp_path / "o"
    runner.run_study(tiny, out)
    (out / "tiny.png").unlink()
    assert runner.plot_result(out / "tiny_trials.npz") == [out / "tiny.png"]
    assert (out / "tiny.png").stat().st_size > 1000
    with pytest.raises(ConfigError):
        runner.plot_result(tmp_path / "tiny.toml")


def test_inputs_are_keyed_by_content_and_recorded_relative(tmp_path, monkeypatch):
    """Moving the data folder keeps the digest (content-keyed) and the recorded name."""
    cycle = pd.DataFrame({"t": [i / 100 for i in range(101)],
                          "position": [float(i % 50) for i in range(101)]})
    for root in ("a", "b"):
        (tmp_path / root / "rec").mkdir(parents=True)
        cycle.to_csv(tmp_path / root / "rec" / "cycle.csv", index=False)
    digests = []
    for root in ("a", "b"):
        monkeypatch.setenv("MOCOMP_DATA", str(tmp_path / root))
        recorded = runner.input_digests([tmp_path / root / "rec" / "cycle.csv"])
        assert list(recorded) == ["rec/cycle.csv"]
        digests.append(recorded)
    assert digests[0] == digests[1]


def test_paths_in_a_config_file_are_read_against_its_folder(tmp_path, monkeypatch):
    """A relative ``motion.csv`` in a config file names the file beside the config, from any
    working folder; the same value given by ``--set`` is read against the working folder; a
    table (no file) is read as given. The shipped arm-tracking config loads from elsewhere."""
    (tmp_path / "cfgs" / "data").mkdir(parents=True)
    (tmp_path / "cfgs" / "data" / "cycle.csv").write_text("t,position\n0,0\n0.5,1\n1,0\n")
    (tmp_path / "elsewhere" / "data").mkdir(parents=True)
    (tmp_path / "elsewhere" / "data" / "other.csv").write_text("t,position\n0,0\n0.5,2\n1,0\n")
    text = TINY.replace('[eval]', '[motion]\nsource = "cycle_csv"\ncsv = "data/cycle.csv"\n[eval]')
    (tmp_path / "cfgs" / "c.toml").write_text(text)
    monkeypatch.chdir(tmp_path / "elsewhere")
    _, cfg = runner.load_config(Path("../cfgs/c.toml"))
    assert cfg.motion.csv == os.path.join("..", "cfgs", "data", "cycle.csv")  # relative to the cwd
    assert Path(cfg.motion.csv).resolve() == (tmp_path / "cfgs" / "data" / "cycle.csv").resolve()
    _, cfg = runner.load_config(tmp_path / "cfgs" / "c.toml", ['motion.csv="data/other.csv"'])
    assert cfg.motion.csv == "data/other.csv"
    with pytest.raises(ConfigError, match="motion.csv = 'data/cycle.csv' does not exist"):
        import tomllib
        runner.load_config(tomllib.loads(text))  # a table: as given, against the working folder
    root = Path(__file__).resolve().parents[2]
    _, cfg = runner.load_config(root / "configs" / "resp_tracking.toml")
    assert Path(cfg.table1_config).resolve() == (root / "configs" / "table1_robot_lag.toml").resolve()
