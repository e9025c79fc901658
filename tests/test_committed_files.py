"""Committed files speak of the project alone, and every committed result set redraws.

- No absolute path of a build or run machine in any tracked file (results, logs, code, docs);
  the only ones allowed are the tests' own temporary folders, in test code.
- ``mocomp plot`` redraws the plots of every committed result set of every study kind.
"""
import json
import re
import subprocess
from pathlib import Path

import pytest

from mocomp.experiments.cli import main

ROOT = Path(__file__).resolve().parents[1]
MACHINE_PATH = re.compile(r"(?<![\w.])(/work/|/home/\w|/root/|/Users/\w|/mnt/\w|[A-Z]:\\\\Users)")


def _tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return out.stdout.split()


def test_no_machine_paths_in_tracked_files():
    hits = []
    for name in _tracked():
        p = ROOT / name
        if not p.is_file() or p.suffix in (".png", ".npz", ".whl"):
            continue
        try:
            text = p.read_text()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if name == "tests/test_committed_files.py":  # the pattern itself
                break
            if MACHINE_PATH.search(line) and not (name.startswith("tests/") and "/tmp/" in line):
                hits.append(f"{name}:{i}: {line.strip()[:120]}")
    assert not hits, "\n".join(hits)


def _result_sets(pattern: str = "**/*.json"):
    for meta in sorted((ROOT / "results").glob(pattern)):
        if "_work" in meta.parts:  # pieces of a run in progress (git-ignored)
            continue
        try:
            kind = json.loads(meta.read_text()).get("kind")
        except (json.JSONDecodeError, AttributeError):
            continue
        if kind:
            yield pytest.param(meta, id=str(meta.relative_to(ROOT / "results")))


@pytest.mark.parametrize("meta", list(_result_sets()))
def test_plot_redraws_every_committed_result(meta, tmp_path):
    assert main(["plot", str(meta), "--out", str(tmp_path)]) == 0
    assert any(tmp_path.glob("*.png"))


def test_every_study_kind_has_a_committed_result():
    from mocomp.experiments.registry import STUDIES

    kinds = {json.loads(p.read_text()).get("kind") for p in (ROOT / "results").glob("*.json")}
    assert set(STUDIES) <= kinds, sorted(set(STUDIES) - kinds)


def test_readme_claims_table_is_generated_from_claims_csv():
    """The README's comparison block is ``markdown(claims.csv)``, and every row keeps its nine
    columns (a ``|`` inside a cell, as in ``|ΔHR|``, is escaped)."""
    from mocomp.experiments import claims

    table = claims.read_table(ROOT / "results" / "claims.csv")
    text = (ROOT / "README.md").read_text()
    block = text.split(claims.README_START, 1)[1].split(claims.README_END, 1)[0]
    assert claims.markdown(table) in block and claims.summary(table) in block
    rows = [line for line in block.splitlines() if line.startswith("| ")]
    assert len(rows) == len(table) + 1
    assert all(len(re.split(r"(?<!\\)\|", r)) == 11 for r in rows)


@pytest.mark.parametrize("meta", list(_result_sets("*.json")))
def test_committed_result_config_is_canonical_under_the_current_schema(meta):
    """Every committed result set of ``results/`` (not its sub-folders: GPU runs kept as they were
    measured, under the schema of their day) was made by a config the current schema reads back unchanged:
    a field added, renamed or re-defaulted since the run (its recorded config then lacks or
    differs from the canonical form, and its digest no longer keys it) fails here until the set
    is re-run.  Options a predictor does not record (its own defaults) are not covered."""
    from mocomp.experiments import runner, schema

    recorded = json.loads(meta.read_text())["config"]
    _, cfg = runner.load_config(recorded)
    assert schema.to_dict(cfg) == recorded
