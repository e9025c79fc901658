"""Shared by the study tests of this folder: an interrupted run resumed through the skeleton, and
a small sweep of all five predictors."""
import pytest

from mocomp.experiments.checkpoint import ChunkStore

REAL_LOAD = ChunkStore.load_or_compute


class Stop(Exception):
    """Stands for a kill: raised inside the run, after some pieces were saved."""


@pytest.fixture
def stop_and_resume(monkeypatch, tmp_path):
    """``check(config, name, csvs, n_first=1, overrides=())``: run A uninterrupted; run B stopped
    after ``n_first`` computed pieces, then resumed.  The resumed run must reuse exactly the saved
    pieces, compute the rest, write CSVs byte-identical to A's and drop its pieces.  Returns the
    (key, reused) of every piece of the resumed run."""
    from mocomp.experiments.runner import run_study

    def check(config, name, csvs, n_first=1, overrides=()):
        a, b = tmp_path / "a", tmp_path / "b"
        run_study(config, a, overrides=overrides, log=lambda m: None)
        done = []

        def stopping(self, key, compute):
            if len(done) >= n_first:
                raise Stop
            arrays, reused = REAL_LOAD(self, key, compute)
            done.append(key)
            return arrays, reused

        monkeypatch.setattr(ChunkStore, "load_or_compute", stopping)
        with pytest.raises(Stop):
            run_study(config, b, overrides=overrides, log=lambda m: None)
        work = b / "_work" / name
        assert sorted(p.stem for p in work.glob("*.npz")) == sorted(done)
        assert not any((b / c).exists() for c in csvs)
        seen = []

        def recording(self, key, compute):
            arrays, reused = REAL_LOAD(self, key, compute)
            seen.append((key, reused))
            return arrays, reused

        monkeypatch.setattr(ChunkStore, "load_or_compute", recording)
        run_study(config, b, resume=True, overrides=overrides, log=lambda m: None)
        monkeypatch.setattr(ChunkStore, "load_or_compute", REAL_LOAD)
        assert [k for k, reused in seen if reused] == done, seen
        assert any(not reused for _, reused in seen), "the rest must be computed"
        for c in csvs:
            assert (a / c).read_bytes() == (b / c).read_bytes(), c
        assert not work.exists()
        return seen

    return check


SMALL_SWEEP = """
kind = "sweep"
name = "{name}"
[eval]
init_s = 12.0
eval_s = 2.0
trials = {trials}
chunk = {chunk}
[sweep]
param = "sensor.sigma_mm"
values = [0.3, 1.0, 2.5]
pack = {pack}
[predictors.ar]
order = 10
[predictors.fading_ar]
order = 10
[predictors.ekf]
[predictors.wflc]
[predictors.last_cycle]
"""


@pytest.fixture
def small_sweep(tmp_path):
    """``make(name, trials, chunk, pack=False)``: the path of a sweep config over three noise levels
    with all five predictors and 14 s traces."""
    def make(name, trials, chunk, pack=False):
        path = tmp_path / f"{name}.toml"
        path.write_text(SMALL_SWEEP.format(name=name, trials=trials, chunk=chunk, pack=str(pack).lower()))
        return path

    return make


@pytest.fixture
def bad_pair_folder(shared_data, tmp_path):
    """An IntERAct folder: ``a_good`` (a whole recorded pair) and ``b_bad`` (its first 300 lines,
    the internal file with ``nan`` at line 50)."""
    src = shared_data / "respiratory" / "interact_lark" / "1.Mean_motion_1_092"
    folder = tmp_path / "bad_pairs"
    folder.mkdir()
    for suffix in ("", "_resp"):
        text = src.with_name(src.name + suffix + ".txt").read_text()
        (folder / f"a_good{suffix}.txt").write_text(text)
        lines = text.splitlines(keepends=True)[:300]
        if not suffix:
            f = lines[49].split()
            lines[49] = " ".join([f[0], "nan", *f[2:]]) + "\n"
        (folder / f"b_bad{suffix}.txt").write_text("".join(lines))
    return folder
