"""The distribution installs one top-level package, ``mocomp``; a user's own ``models`` folder
neither shadows mocomp's nor is shadowed by it."""
import importlib.metadata as md
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_is_listed_and_under_mocomp():
    st = _setuptools()
    dirs = st["package-dir"]
    assert all(name == "mocomp" or name.startswith("mocomp.") for name in dirs)
    expected = set()
    for name, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            if "__pycache__" not in rel.parts:
                expected.add(".".join([name, *rel.parts]))
    assert set(st["packages"]) == expected
    assert all(p == "mocomp" or p.startswith("mocomp.") for p in st["packages"])


def test_installed_top_level_name_is_mocomp_only():
    top = md.distribution("mocomp").read_text("top_level.txt").split()
    assert top == ["mocomp"]


def test_import_mocomp_exposes_the_api():
    import mocomp

    assert mocomp.__version__ == md.version("mocomp")
    for name in mocomp.__all__:
        assert getattr(mocomp, name) is not None, name
    assert "ekf" in mocomp.PREDICTORS and "sweep" in mocomp.STUDIES
    assert mocomp.run_study.__doc__ and mocomp.load_config.__doc__


def test_a_users_models_package_does_not_shadow_mocomp(tmp_path):
    """From a folder holding its own ``models``, ``import models`` is the user's and
    ``mocomp.models`` is mocomp's."""
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "__init__.py").write_text("USER = True\n")
    (tmp_path / "mocap").mkdir()
    (tmp_path / "mocap" / "__init__.py").write_text("USER = True\n")
    code = ("import models, mocap, mocomp.models.predictors as p, mocomp.mocap.traces as t; "
            "assert models.USER and mocap.USER; "
            "assert not hasattr(p, 'USER') and hasattr(p, 'make_predictor'); "
            "print(p.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve().is_relative_to(ROOT)


def test_mjx_notices_stay_off_the_cli_output():
    """MuJoCo's MJX prints "Failed to import warp" on stdout where MuJoCo Warp is absent (as
    here): a fresh ``mocomp list`` that imports the MJX models writes none of it, on stdout or
    stderr."""
    code = ("import mocomp.models.arm, mocomp.models.mci, sys; "
            "from mocomp.experiments.cli import main; sys.exit(main(['list']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "MOCOMP_MJX_IMPL": "jax"})
    assert p.returncode == 0 and "studies" in p.stdout
    assert "Failed to import" not in p.stdout + p.stderr
