"""The command line: bad input is refused with exit code 2 and nothing written; predict is causal."""
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.cli import main
from mocomp.experiments.config import ConfigError
from mocomp.experiments.runner import load_config


def parse_config(raw: dict):
    """A sweep config table, validated by the run skeleton."""
    return load_config({"kind": "sweep", **raw})[1]

ROOT = Path(__file__).resolve().parents[2]

GOOD = """
kind = "sweep"
name = "tiny"
seed = 1
[eval]
init_s = 12.0
eval_s = 2.0
trials = 4
[sweep]
param = "sensor.sigma_mm"
values = [1.0]
[predictors.ar]
order = 10
"""


@pytest.mark.parametrize("text,needle", [
    ('[sensor]\nsigma_mm = -1.0', "sensor.sigma_mm = -1.0 is out of range; allowed [0.0, 50.0]"),
    ('[sensor]\nsigmaR = 1.0', "sensor: unknown key(s) ['sigmaR']"),
    ('[eval]\ntrials = 1.5', "eval.trials = 1.5 must be an integer"),
    ('[predictors.fading_ar]\nfading = 1.2', "predictors.fading_ar.fading = 1.2 is out of range; allowed (0.0, 1.0]"),
    ('[predictors.kalman]', "unknown predictor 'kalman'"),
    ('[sweep]\nparam = "sensor.sigma_mm"\nvalues = []', "sweep.values is empty"),
    ('[sweep]\nparam = "sensor.sigma_mm"\nvalues = [0.3, 0.6, 0.3]', "sweep.values holds [0.3] more than once"),
    ('[sweep]\nparam = "sensor.colour"\nvalues = [1.0]', "sensor has no numeric key 'colour'"),
    ('[eval]\ninit_s = 5.0', "eval.init_s = 5.0: ekf needs 280 samples"),
    ('[motion]\nbpm = 150.0', "predictors.ekf.harmonics = 8"),
    ('frobnicate = 3', "unknown top-level key(s) ['frobnicate']"),
    ('dtype = "float16"', "dtype = 'float16' is not allowed"),
    ('[sensor]\ndelay_ms = 4000.0\n[eval]\ninit_s = 3.0', "sensor.delay_ms = 4000.0 is longer than the initialisation span"),
])
def test_bad_config_is_refused_with_key_value_and_range(text, needle):
    with pytest.raises(ConfigError) as e:
        parse_config(__import__("tomllib").loads(text))
    assert needle in str(e.value)


def test_cli_bad_config_exits_2_and_writes_nothing(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(GOOD.replace("values = [1.0]", "values = [1.0, -2.0]"))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "sensor.sigma_mm = -2.0 is out of range; allowed [0.0, 50.0]" in err
    assert not out.exists()


def test_a_config_with_a_byte_order_mark_runs_like_the_plain_one(tmp_path):
    from mocomp.experiments.runner import read_toml

    plain, bom = tmp_path / "plain.toml", tmp_path / "bom.toml"
    plain.write_text(GOOD)
    bom.write_bytes(b"\xef\xbb\xbf" + GOOD.encode())
    assert read_toml(bom) == read_toml(plain)


def test_cli_run_and_plot(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(GOOD)
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out)]) == 0
    for suffix in (".csv", ".png", ".json", "_trials.npz"):
        assert (out / f"tiny{suffix}").exists()
    (out / "tiny.png").unlink()
    assert main(["plot", str(out / "tiny.csv")]) == 0
    assert (out / "tiny.png").stat().st_size > 1000
    # the JSON records the sha256 of every result file it indexes (the plots excepted)
    import hashlib
    import json
    outputs = json.loads((out / "tiny.json").read_text())["outputs"]
    assert sorted(outputs) == ["tiny.csv", "tiny_trials.npz"]
    assert all(hashlib.sha256((out / n).read_bytes()).hexdigest() == d for n, d in outputs.items())


def test_shipped_configs_are_valid():
    for path in sorted((ROOT / "configs").glob("fig9*.toml")):
        cfg = load_config(path)[1]
        assert cfg.eval.trials >= 100 and len(cfg.predictors) == 5


def _write_trace(path, n=1200, rate=28.0, seed=0):
    t = np.arange(n) / rate
    y = 8 * np.sin(2 * np.pi * t) + 3 * np.sin(4 * np.pi * t - 1)
    z = y + np.random.default_rng(seed).normal(0, 0.5, n)
    pd.DataFrame({"t": t, "z": z}).to_csv(path, index=False)
    return t, z


@pytest.mark.parametrize("name", ["ar", "ekf", "last_cycle"])
def test_predict_is_causal_and_aligned(tmp_path, name):
    """Row s holds the prediction of t_s from measurements up to t_(s-K): changing z after row
    s - K leaves it unchanged; rows of the initialisation stay empty."""
    k = 3
    trace = tmp_path / "trace.csv"
    t, z = _write_trace(trace)
    args = ["predict", str(trace), "--predictor", name, "--horizon", str(k), "--init-s", "30",
            "--out", str(tmp_path / "p.csv"), "--set", "sigma_r=0.5"] if name == "ekf" else \
           ["predict", str(trace), "--predictor", name, "--horizon", str(k), "--init-s", "30",
            "--out", str(tmp_path / "p.csv")]
    assert main(args) == 0
    a = pd.read_csv(tmp_path / "p.csv")
    n_init = int(math.floor(30 * 28.0 + 1e-9))
    assert a["prediction"].iloc[:n_init].isna().all()
    assert a["prediction"].iloc[n_init:].notna().all()
    assert list(a.columns) == ["t", "z", "prediction"]
    s = n_init + 100
    z2 = z.copy()
    z2[s - k + 1:] += 50.0  # future of the prediction made at s - k
    pd.DataFrame({"t": t, "z": z2}).to_csv(trace, index=False)
    assert main(args) == 0
    b = pd.read_csv(tmp_path / "p.csv")
    np.testing.assert_allclose(b["prediction"].iloc[:s + 1], a["prediction"].iloc[:s + 1], rtol=1e-6)
    assert abs(b["prediction"].iloc[s + 1] - a["prediction"].iloc[s + 1]) > 1e-3


@pytest.mark.parametrize("content,needle", [
    ("t,z\n0,1\n0.1,x\n", "line 3: column 'z' = 'x' is not a number"),
    ("t,z\n0,1\n0,2\n", "line 3: time 0.0 does not increase"),
    ("t,q\n0,1\n", "missing column(s) ['z']"),
    ("t,z\n0,1\n0.1,nan\n", "line 3: column 'z' = 'nan' is not finite"),
    ("t,z\n0,1\n0.1\n", "line 3: 1 fields, the header has 2"),
    ("t,z\n" + "".join(f"{i * 35.7},{i % 3}\n" for i in range(20)), "is 't' in seconds?"),
])
def test_predict_bad_trace_exits_2(tmp_path, capsys, content, needle):
    trace = tmp_path / "bad.csv"
    trace.write_text(content)
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ar", "--out", str(out)]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("init_s", ["5", "100"])
def test_predict_init_too_short_or_too_long_exits_2(tmp_path, capsys, init_s):
    """The EKF needs 280 samples (10 s at 28 Hz); 400 samples leave at most 399 to start on: the
    message names the allowed seconds."""
    trace = tmp_path / "trace.csv"
    _write_trace(trace, n=400)
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ekf", "--init-s", init_s, "--set", "sigma_r=1",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--init-s = {float(init_s)}: allowed 10.00 to 14.25 s" in err
    assert not out.exists()


def test_devices_out_of_range_or_on_a_non_sweep_study_is_refused(tmp_path, capsys):
    """--devices is checked against the devices JAX sees, and only sweeps take it (exit 2,
    nothing written)."""
    import jax

    n = jax.device_count()
    assert main(["run", "configs/fig9a_noise.toml", "--devices", str(n + 1), "--out", str(tmp_path)]) == 2
    assert f"outside [1, {n}]" in capsys.readouterr().err
    assert main(["run", "configs/table1_robot_lag.toml", "--devices", "1", "--out", str(tmp_path)]) == 2
    assert "--devices applies to" in capsys.readouterr().err
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


# ---- bad values and output paths of predict / correlate: a message and exit 2, no traceback ----

@pytest.mark.parametrize("extra,needle", [
    (["--set", "harmonics=nan"], "harmonics=nan: must be a finite number"),
    (["--set", "sigma_r=inf"], "sigma_r=inf: must be a finite number"),
    (["--init-s", "nan"], "--init-s = nan: must be a finite number"),
])
def test_predict_non_finite_option_exits_2(tmp_path, capsys, extra, needle):
    trace = tmp_path / "trace.csv"
    _write_trace(trace)
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ekf", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["predict", "correlate"])
def test_out_that_is_a_folder_exits_2(tmp_path, capsys, command):
    trace = tmp_path / "trace.csv"
    _write_trace(trace)
    folder = tmp_path / "a_folder"
    folder.mkdir()
    argv = (["predict", str(trace), "--predictor", "ar"] if command == "predict"
            else ["correlate", str(trace)]) + ["--out", str(folder)]
    assert main(argv) == 2
    assert "is a folder; give a file name" in capsys.readouterr().err
    assert not any(folder.iterdir())


def test_list_names_every_study_model_predictor_and_template(capsys):
    """``mocomp list``: one line for each registered study kind, correlation model, predictor (with
    its registry defaults) and built-in cycle template."""
    from mocomp.experiments.registry import STUDIES
    from mocomp.mocap.template import TEMPLATES
    from mocomp.models.correlation_models import CORRELATION_MODELS
    from mocomp.models.predictors import PREDICTORS

    assert main(["list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = {ln.split()[0] for ln in lines if ln.startswith("  ")}
    assert set(STUDIES) | set(CORRELATION_MODELS) | set(PREDICTORS) | set(TEMPLATES) <= names
    fading = next(ln for ln in lines if ln.split()[:1] == ["fading_ar"])
    assert "fading = 0.985" in fading
    assert not any("issue" in ln.lower() for ln in lines)


# ---- validate-rr, reproduce, plot: bad --out / --name / --only / result sets ------------------------

def _rr_record(path, n=1000, seed=2):
    """An RR text record of ``n`` beats (~13 min: two 5-minute windows)."""
    rr = 0.8 + 0.05 * np.random.default_rng(seed).standard_normal(n)
    path.write_text("\n".join(f"{v:.4f}" for v in rr) + "\n")
    return path


def _refused(capsys, argv, *needles) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err
    return err


@pytest.mark.parametrize("out,needle", [
    ("afile", "is a file, not a folder"),
    ("/sys/mocomp_unwritable", "cannot be created"),
    ("/sys", "is not writable"),
])
def test_validate_rr_bad_out_exits_2_before_computing(tmp_path, capsys, out, needle):
    rec = _rr_record(tmp_path / "rec.txt")
    if out == "afile":
        out = tmp_path / "afile"
        out.write_text("keep me\n")
    _refused(capsys, ["validate-rr", str(rec), "--out", str(out)], f"--out {str(out)!r}", needle)
    assert "real 5-min windows" not in capsys.readouterr().out  # refused before computing
    if out == tmp_path / "afile":
        assert out.read_text() == "keep me\n"


def test_validate_rr_target_that_is_a_folder_exits_2_and_writes_no_partial_set(tmp_path, capsys):
    rec = _rr_record(tmp_path / "rec.txt")
    out = tmp_path / "res"
    (out / "rr_validation_windows.csv").mkdir(parents=True)
    _refused(capsys, ["validate-rr", str(rec), "--out", str(out)],
             str(out / "rr_validation_windows.csv"), "is a folder")
    assert sorted(p.name for p in out.iterdir()) == ["rr_validation_windows.csv"]


def test_result_set_is_written_all_or_nothing(tmp_path):
    """A writer that fails leaves none of the set's files (nor a temporary) behind."""
    from mocomp.experiments.outputs import write_all

    def fail(p):
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_all({tmp_path / "a.csv": lambda p: p.write_text("a\n"), tmp_path / "b.csv": fail})
    assert not any(tmp_path.iterdir())
    write_all({tmp_path / "a.csv": lambda p: p.write_text("a\n"), tmp_path / "b.csv": lambda p: p.write_text("b\n")})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "b.csv"]


@pytest.mark.parametrize("name", ["../escaped", "a/b", "", ".hidden", "a b"])
def test_validate_rr_bad_name_exits_2_and_writes_nothing(tmp_path, capsys, name):
    rec = _rr_record(tmp_path / "rec.txt")
    out = tmp_path / "sub" / "res"
    _refused(capsys, ["validate-rr", str(rec), "--out", str(out), "--name", name],
             f"--name = {name!r} must be letters, digits, '_' or '-'")
    assert not (tmp_path / "sub").exists()


@pytest.fixture
def no_study_runs(monkeypatch):
    """``reproduce`` must refuse bad input before any study runs (they take minutes)."""
    from mocomp.experiments import claims

    def run_source(key, *a, **kw):
        raise AssertionError(f"source {key!r} ran before the input was checked")

    monkeypatch.setattr(claims, "run_source", run_source)


def test_reproduce_unknown_only_exits_2_listing_ids_and_sources(tmp_path, capsys, no_study_runs):
    out, work = tmp_path / "o", tmp_path / "w"
    err = _refused(capsys, ["reproduce", "--out", str(out), "--work", str(work), "--only", "fig9a", "bogus_claim"],
                   "--only", "'bogus_claim'", "'fig9a'", "'Y-9A-ekf'")
    assert "'fig9b'" in err
    assert not out.exists() and not work.exists()


@pytest.mark.parametrize("option", ["--out", "--work"])
def test_reproduce_out_or_work_that_is_a_file_exits_2(tmp_path, capsys, option, no_study_runs):
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    other = tmp_path / "other"
    argv = ["reproduce", "--only", "fig9a", option, str(afile),
            "--work" if option == "--out" else "--out", str(other)]
    _refused(capsys, argv, f"{option} {str(afile)!r} is a file, not a folder")
    assert afile.read_text() == "keep me\n"
    assert not (other / "fig9a").exists() and not (other / "claims.csv").exists()


def _sweep_result_set(folder, csv_bytes=None):
    """A result set's JSON of a sweep study, with ``csv_bytes`` as its CSV (none if None)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "r.json").write_text('{"kind": "sweep", "config": {"title": "t"}}')
    if csv_bytes is not None:
        (folder / "r.csv").write_bytes(csv_bytes)
    return folder / "r.json"


def test_plot_out_that_is_a_file_exits_2(tmp_path, capsys):
    meta = _sweep_result_set(tmp_path / "rs", b"garbage\n1\n")
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    _refused(capsys, ["plot", str(meta), "--out", str(afile)], f"--out {str(afile)!r} is a file, not a folder")
    assert afile.read_text() == "keep me\n"


def test_plot_result_set_without_its_csv_exits_2_naming_it(tmp_path, capsys):
    meta = _sweep_result_set(tmp_path / "rs")
    _refused(capsys, ["plot", str(meta)], str(tmp_path / "rs" / "r.csv"), "missing")
    assert not list((tmp_path / "rs").glob("*.png"))


@pytest.mark.parametrize("csv_bytes", [b"hello,world\n1,2\n", b"", b"\x00\xff\xfe garbage\n"])
def test_plot_garbage_csv_exits_2_naming_it(tmp_path, capsys, csv_bytes):
    meta = _sweep_result_set(tmp_path / "rs", csv_bytes)
    _refused(capsys, ["plot", str(meta)], str(tmp_path / "rs" / "r.csv"), "'sweep'")
    assert not list((tmp_path / "rs").glob("*.png"))


def test_plot_tells_a_damaged_file_from_a_fault_of_the_plot(tmp_path, capsys):
    """The JSON records each result file's sha256 (``outputs``). A plot that fails on a file the
    run wrote as it is raises as it is (a fault of the plot: not exit 2 "rerun the study"); on a
    file whose bytes changed since, exit 2 names it as changed."""
    import hashlib
    import json

    from mocomp.experiments.plots import plot_result_set

    csv_bytes = b"hello,world\n1,2\n"
    meta = _sweep_result_set(tmp_path / "rs", csv_bytes)
    record = {"kind": "sweep", "config": {"title": "t"},
              "outputs": {"r.csv": hashlib.sha256(csv_bytes).hexdigest()}}
    meta.write_text(json.dumps(record))
    with pytest.raises(KeyError):
        plot_result_set(meta)
    record["outputs"]["r.csv"] = hashlib.sha256(b"what the run wrote").hexdigest()
    meta.write_text(json.dumps(record))
    _refused(capsys, ["plot", str(meta)], str(tmp_path / "rs" / "r.csv"), "changed since the run wrote it")

