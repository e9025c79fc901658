"""Every shipped config names a registered study kind, refuses an unknown key with exit 2, and
runs at a tiny size with its trial count set to 2 (through the registry and the run skeleton)."""
from pathlib import Path

import pytest

from mocomp.experiments import runner
from mocomp.experiments.cli import main
from mocomp.experiments.registry import STUDIES, get_study

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


def test_there_are_configs_and_studies():
    assert len(CONFIGS) >= 14 and len(STUDIES) >= 11
    assert {runner.read_toml(p)["kind"] for p in CONFIGS} == set(STUDIES)  # every kind has a config


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_names_a_registered_kind_and_refuses_unknown_keys(path, tmp_path, capsys):
    raw = runner.read_toml(path)
    study = get_study(raw.get("kind"))
    _, cfg = runner.load_config(path)
    assert type(cfg) is study.config
    out = tmp_path / "o"
    assert main(["run", str(path), "--out", str(out), "--set", "no.such.key=1"]) == 2
    err = capsys.readouterr().err
    assert "no.such.key" in err and "no such key" in err
    assert not out.exists()
    assert runner.load_config(path, [f"{study.trials_key}=2"])[1] is not None


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_runs_tiny_with_two_trials(path, tmp_path):
    study = get_study(runner.read_toml(path)["kind"])
    overrides = list(study.tiny)
    if not any(item.startswith(study.trials_key + "=") for item in overrides):
        overrides.append(f"{study.trials_key}=2")
    _, results = runner.run_study(path, tmp_path, overrides=overrides, log=lambda msg: None)
    name = runner.load_config(path, overrides)[1].name
    assert (tmp_path / f"{name}.json").exists()
    assert not (tmp_path / "_work" / name).exists()
    # the plots are redrawn from the written files alone
    for png in tmp_path.glob("*.png"):
        png.unlink()
    runner.plot_result(tmp_path / f"{name}.json")


def test_one_study_imports_only_its_own_module():
    """``get_study(kind)`` imports ``studies/<kind>.py`` alone: a sweep (Fig. 9) run does not
    import MuJoCo or the other studies; the study is the one full discovery registers."""
    import subprocess
    import sys

    code = ("import sys; from mocomp.experiments.registry import get_study; s = get_study('sweep'); "
            "others = sorted(m for m in sys.modules if m.startswith('mocomp.experiments.studies.') "
            "and m != 'mocomp.experiments.studies.sweep'); "
            "print(s.kind, 'mujoco' in sys.modules, others)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split()[:2] == ["sweep", "False"] and out.strip().endswith("[]"), out
    from mocomp.experiments import registry

    for kind in registry.kinds():
        assert registry._named_after(kind) is registry.STUDIES[kind]
