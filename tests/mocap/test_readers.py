"""Every reader accepts real exports and refuses nonsense by file and line (mocap.io, mocap.resp_io,
mocap.rr, and through them ``mocomp predict`` / ``mocomp correlate``).

Fixtures are a few lines of the real recordings (../shared/data, copied into tmp_path) or
synthetic text; references are independent reads (``np.loadtxt`` of the untouched lines, the
closed-form midpoint of a half-sample shift) and the plain file beside its decorated variant.
"""
import codecs
import json
import math
import warnings

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.cli import main
from mocomp.mocap.io import TraceFileError, TraceWarning, read_columns
from mocomp.mocap.resp_io import align_pair, read_extmarker, read_interact, read_paired_csv
from mocomp.mocap.rr import RRFileError, read_rr, read_rr_text

INTERACT = ("respiratory", "interact_lark", "1.Mean_motion_1_092")


def _real_pair(shared_data, n=200):
    """The first ``n`` lines of a real IntERAct pair (internal, external)."""
    src = shared_data.joinpath(*INTERACT)
    internal = src.with_name(src.name + ".txt").read_text().splitlines()[:n]
    external = src.with_name(src.name + "_resp.txt").read_text().splitlines()[:n]
    return internal, external


def _write_pair(tmp_path, internal, external, name="rec"):
    (tmp_path / f"{name}.txt").write_text("\n".join(internal) + "\n")
    (tmp_path / f"{name}_resp.txt").write_text("\n".join(external) + "\n")
    return tmp_path / f"{name}.txt"


def _correlate(tmp_path, internal, *extra, out_name="o.csv"):
    out = tmp_path / out_name
    code = main(["correlate", str(internal), *extra, "--model", "linear", "--xray-every", "2",
                 "--fifo", "5", "--out", str(out)])
    return code, out


# ---- pairs: aligned by time stamp ------------------------------------------------------------------

def test_real_pair_one_sample_longer_is_trimmed_and_reported(shared_data, tmp_path, capsys):
    """The internal file has one more row than the external one: the pair is cut to the common
    span, the count is in the summary JSON and on stderr, and the values are the files' own."""
    internal, external = _real_pair(shared_data)
    src = _write_pair(tmp_path, internal, external[:-1])
    with pytest.warns(TraceWarning, match="1 internal and 0 external sample"):
        tr = read_interact(src)
    ref_i = np.loadtxt(internal[:-1])
    ref_e = np.loadtxt(external[:-1])
    np.testing.assert_array_equal(tr.t, ref_i[:, 0])
    np.testing.assert_array_equal(tr.internal, ref_i[:, 1:4])
    np.testing.assert_array_equal(tr.external, ref_e[:, 1])
    assert tr.alignment.internal_trimmed == 1 and tr.alignment.external_resampled == 0

    code, out = _correlate(tmp_path, src)
    assert code == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    al = summary["alignment"]
    assert al["reference"] == "internal"
    assert (al["internal_trimmed"], al["external_trimmed"], al["external_resampled"]) == (1, 0, 0)
    assert summary["n_samples"] == len(internal) - 1 == len(pd.read_csv(out))
    assert "1 internal and 0 external sample(s) outside it dropped" in capsys.readouterr().err


def test_real_pair_on_shifted_grid_is_interpolated(shared_data, tmp_path):
    """External time stamps shifted by half a sample (0.1 s at 5 Hz): every internal sample inside
    the common span gets the midpoint of its two external neighbours (closed form of linear
    interpolation), one sample is trimmed at each end."""
    internal, external = _real_pair(shared_data)
    e = np.loadtxt(external)
    shifted = [f"{float(t) + 0.1:.1f} {v}" for t, v in (x.split() for x in external)]
    src = _write_pair(tmp_path, internal, shifted)
    with pytest.warns(TraceWarning, match="linearly interpolated"):
        tr = read_interact(src)
    ti = np.loadtxt(internal)[:, 0]
    np.testing.assert_allclose(tr.t, ti[1:])                       # t = 0 lies before the external start
    np.testing.assert_allclose(tr.external, 0.5 * (e[:-1, 1] + e[1:, 1]), atol=1e-12)
    al = tr.alignment
    assert (al.internal_trimmed, al.external_trimmed, al.external_resampled) == (1, 1, len(ti) - 1)


def test_align_pair_matches_a_loop_on_an_irregular_grid():
    """Linear interpolation at arbitrary times against a plain loop over the two neighbours."""
    rng = np.random.default_rng(0)
    te = np.cumsum(rng.uniform(0.1, 0.3, 50))
    ve = rng.normal(size=50)
    ti = np.linspace(te[0] - 0.5, te[-1] + 0.5, 80)
    keep, on, al = align_pair(ti, te, ve, "i.txt", "e.txt")
    ref = []
    for t in ti[keep]:
        j = min(max(np.searchsorted(te, t) - 1, 0), te.size - 2)
        w = (t - te[j]) / (te[j + 1] - te[j])
        ref.append(ve[j] + w * (ve[j + 1] - ve[j]) if 0 <= w <= 1 else ve[j] if w < 0 else ve[j + 1])
    np.testing.assert_allclose(on, ref, rtol=0, atol=1e-12)
    assert al.internal_trimmed == int((~keep).sum()) > 0 and al.external_resampled == int(keep.sum())


def test_non_overlapping_pair_refused_exit_2(shared_data, tmp_path, capsys):
    internal, external = _real_pair(shared_data)
    late = [f"{float(x.split()[0]) + 1000:.1f} {x.split()[1]}" for x in external]
    src = _write_pair(tmp_path, internal, late)
    code, out = _correlate(tmp_path, src)
    err = capsys.readouterr().err
    assert code == 2 and "rec_resp.txt, lines 1-200" in err and "rec.txt, lines 1-200" in err
    assert "the pair must be simultaneous" in err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_external_times_in_milliseconds_refused_exit_2(shared_data, tmp_path, capsys):
    """External time stamps 1000x too large (200 s apart) are refused by the file's own rate check
    (1 Hz to 10 kHz), naming the file and the unit, not interpolated into nonsense."""
    internal, external = _real_pair(shared_data)
    ms = [f"{float(x.split()[0]) * 1000:g} {x.split()[1]}" for x in external]
    src = _write_pair(tmp_path, internal, ms)
    code, out = _correlate(tmp_path, src)
    err = capsys.readouterr().err
    assert code == 2 and "rec_resp.txt: time stamps 200 s apart" in err
    assert "allowed 1 to 10000 Hz" in err and "in seconds?" in err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_external_much_sparser_than_internal_refused_exit_2(shared_data, tmp_path, capsys):
    """An external stream at 1.25 Hz (every 4th sample) against the 5 Hz internal one: within the
    rate range, but more than 2x sparser, so the pair is refused naming both spacings."""
    internal, external = _real_pair(shared_data)
    src = _write_pair(tmp_path, internal, external[::4])
    code, out = _correlate(tmp_path, src)
    err = capsys.readouterr().err
    assert code == 2 and "rec_resp.txt, lines 1-50: 50 external sample(s)" in err
    assert "at most 2x sparser" in err and "in seconds?" in err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_broken_time_in_one_stream_refused_with_line(shared_data, tmp_path):
    internal, external = _real_pair(shared_data, n=50)
    external[20] = external[18]
    src = _write_pair(tmp_path, internal, external)
    with pytest.raises(TraceFileError, match=r"rec_resp\.txt, line 21: time 3.6 does not increase"):
        read_interact(src)


# ---- what real exports contain ---------------------------------------------------------------------

def _trace_lines(n=1200, rate=28.0):
    """Data lines ``t,z`` of a uniformly sampled synthetic trace."""
    t = np.arange(n) / rate
    z = 5.0 * np.sin(2 * np.pi * 1.1 * t) + 0.3 * np.cos(2 * np.pi * 3.3 * t)
    return [f"{a:.6f},{b:.6f}" for a, b in zip(t, z)]


# Decorations of a file with header names H and data lines L, as real exports write them.
VARIANTS = {
    "bom": lambda H, L: codecs.BOM_UTF8 + (",".join(H) + "\n" + "\n".join(L) + "\n").encode(),
    "utf16": lambda H, L: (",".join(H) + "\r\n" + "\r\n".join(L) + "\r\n").encode("utf-16"),
    "comments": lambda H, L: ("# exported by tracker v2\n# units: s, mm\n" + ",".join(H) + "\n"
                              + "\n".join(L[:5]) + "\n  # pause\n" + "\n".join(L[5:]) + "\n").encode(),
    "quoted_header": lambda H, L: (", ".join(f'"{h}"' for h in H) + "\n" + "\n".join(L) + "\n").encode(),
    "trailing_delimiter": lambda H, L: (",".join(H) + ",\n" + "\n".join(x + "," for x in L) + "\n").encode(),
    "crlf_blank": lambda H, L: (",".join(H) + "\r\n\r\n" + "\r\n".join(L) + "\r\n\r\n").encode(),
}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_predict_accepts_real_export_variants(tmp_path, variant):
    """Each decorated file gives the plain file's output exactly."""
    lines = _trace_lines()
    plain = tmp_path / "plain.csv"
    plain.write_text("t,z\n" + "\n".join(lines) + "\n")
    fancy = tmp_path / "fancy.csv"
    fancy.write_bytes(VARIANTS[variant](["t", "z"], lines))
    assert main(["predict", str(plain), "--predictor", "ar", "--out", str(tmp_path / "a.csv")]) == 0
    assert main(["predict", str(fancy), "--predictor", "ar", "--out", str(tmp_path / "b.csv")]) == 0
    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    assert list(b.columns) == ["t", "z", "prediction"]
    pd.testing.assert_frame_equal(a, b)


def test_paired_csv_with_a_gap_in_time_refused_with_line(tmp_path):
    """Rows 20-49 missing (6 s at 5 Hz): refused at the first line after the gap."""
    t = np.arange(60) / 5.0
    rows = [f"{a:.1f},{np.sin(a):.5f},0.1,0.2,0.3" for i, a in enumerate(t) if not 20 <= i < 50]
    p = tmp_path / "gap.csv"
    p.write_text("t,ext_ap,int_lr,int_si,int_ap\n" + "\n".join(rows) + "\n")
    with pytest.raises(TraceFileError, match=r"gap\.csv, line 22: sample spacing 6.2 s .* uniformly"):
        read_paired_csv(p)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_paired_csv_accepts_real_export_variants(tmp_path, variant):
    t = np.arange(60) / 5.0
    e = np.sin(t)
    plain = [f"{a:.1f},{b:.5f},{2 * b:.5f},{-b:.5f},0.5" for a, b in zip(t, e)]
    fancy = tmp_path / "r.csv"
    fancy.write_bytes(VARIANTS[variant](["t", "ext_ap", "int_lr", "int_si", "int_ap"], plain))
    rec = read_paired_csv(fancy)
    assert rec.ext_names == ("ext_ap",) and rec.int_names == ("int_lr", "int_si", "int_ap")
    ref = np.loadtxt(plain, delimiter=",")
    np.testing.assert_array_equal(rec.t, ref[:, 0])
    np.testing.assert_array_equal(rec.internal, ref[:, 2:5])


def test_real_extmarker_with_bom_comment_and_trailing_separator(shared_data, tmp_path):
    src = shared_data / "respiratory" / "extmarker" / "201205101519-LAC-1-T-222-6.csv"
    lines = src.read_text().splitlines()[:30]
    (tmp_path / "plain.csv").write_text("\n".join(lines) + "\n")
    fancy = [lines[0] + ";", "# session 201205101519"] + [x + ";" for x in lines[1:]]
    (tmp_path / "fancy.csv").write_bytes(codecs.BOM_UTF8 + ("\r\n".join(fancy) + "\r\n").encode())
    a, b = read_extmarker(tmp_path / "plain.csv"), read_extmarker(tmp_path / "fancy.csv")
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.t, b.t)
    assert b.xyz.shape == (29, 3)


def test_real_rr_file_with_bom_keeps_its_first_interval(shared_data, tmp_path):
    src = shared_data / "nsrdb_nn" / "series_1.txt"
    data = [x for x in src.read_text().splitlines()[1:] if x.strip() and not x.startswith("#")]
    data = [x for x in data if x.replace(".", "", 1).strip().isdigit()]
    p = tmp_path / "bom.txt"
    p.write_bytes(codecs.BOM_UTF8 + ("\n".join(data[:50]) + "\n").encode())
    s = read_rr_text(p)
    np.testing.assert_array_equal(s.rr_s, np.loadtxt(data[:50]))
    assert s.n_dropped == 0


def test_interact_header_line_and_comments(shared_data, tmp_path):
    internal, external = _real_pair(shared_data, n=40)
    src = _write_pair(tmp_path, ['"t" "LR" "SI" "AP" "rot1" "rot2" "rot3"', "# tumour"] + internal,
                      ["t displacement_mm"] + external)
    tr = read_interact(src)
    np.testing.assert_array_equal(tr.internal, np.loadtxt(internal)[:, 1:4])
    assert not tr.alignment.changed


# ---- nonsense, refused by file and line ------------------------------------------------------------

def test_predict_refuses_1e30_with_line_and_bound(tmp_path, capsys):
    lines = _trace_lines()
    lines[100] = lines[100].split(",")[0] + ",1e30"
    trace = tmp_path / "huge.csv"
    trace.write_text("t,z\n" + "\n".join(lines) + "\n")
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ar", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "huge.csv, line 102: column 'z' = '1e30' is beyond ±1000 mm" in err
    assert not out.exists()


def test_predict_names_the_horizon_when_it_exceeds_the_trace(tmp_path, capsys):
    trace = tmp_path / "tr.csv"
    trace.write_text("t,z\n" + "\n".join(_trace_lines()) + "\n")  # 1200 samples
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ar", "--horizon", "100000", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--horizon = 100000: allowed 1 to" in err and "1200 samples" in err and "--init-s" not in err
    assert not out.exists()


def test_predict_and_correlate_refuse_an_unwritable_out_before_reading(shared_data, tmp_path, capsys):
    """/sys is read-only for root too; a folder where the CSV or its summary goes is refused."""
    trace = tmp_path / "tr.csv"
    trace.write_text("t,z\n" + "\n".join(_trace_lines()) + "\n")
    assert main(["predict", str(trace), "--predictor", "ar", "--out", "/sys/p.csv"]) == 2
    assert "--out '/sys' is not writable" in capsys.readouterr().err
    src = _write_pair(tmp_path, *_real_pair(shared_data))
    code, _ = _correlate(tmp_path, src, out_name="/sys/c.csv")
    assert code == 2 and "--out '/sys' is not writable" in capsys.readouterr().err
    (tmp_path / "o.json").mkdir()  # where the summary of o.csv goes
    code, out = _correlate(tmp_path, src)
    assert code == 2 and "is a folder, where a result file goes" in capsys.readouterr().err
    assert not out.exists()


def test_correlate_refuses_1e30_in_csv_and_interact(shared_data, tmp_path, capsys):
    internal, external = _real_pair(shared_data)
    external[57] = external[57].split()[0] + " 1e30"
    src = _write_pair(tmp_path, internal, external)
    code, out = _correlate(tmp_path, src)
    assert code == 2 and "rec_resp.txt, line 58: field 2 = '1e30' is beyond ±1000 mm" in capsys.readouterr().err
    assert not out.exists()
    rows = ["t,ext_ap,int_lr"] + [f"{i / 5:.1f},{math.sin(i / 5):.4f},{math.cos(i / 5):.4f}" for i in range(80)]
    rows[40] = "7.8,0.5,-1e30"
    (tmp_path / "r.csv").write_text("\n".join(rows) + "\n")
    code, out = _correlate(tmp_path, tmp_path / "r.csv")
    assert code == 2 and "r.csv, line 41: column 'int_lr' = '-1e30' is beyond ±1000 mm" in capsys.readouterr().err
    assert not out.exists()


def test_impossible_time_span_refused(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("t,z\n0,1\n0.1,1\n1e30,1\n")
    with pytest.raises(TraceFileError, match=r"t\.csv, line 4: time 1e\+30 lies .* at most 1e\+06 s"):
        read_columns(p, ("t", "z"))


@pytest.mark.parametrize("reader", ["predict", "paired", "interact", "extmarker", "rr"])
def test_binary_garbage_refused_with_line(tmp_path, reader):
    rng = np.random.default_rng(1)  # 0xff never occurs in UTF-8
    junk = b"t,z\n0,1\n\xff" + bytes(rng.integers(0, 256, 64, dtype=np.uint8))
    p = tmp_path / ("g.txt" if reader in ("interact", "rr") else "g.csv")
    p.write_bytes(junk)
    (tmp_path / "g_resp.txt").write_bytes(junk)
    call = {"predict": lambda: read_columns(p, ("t", "z")), "paired": lambda: read_paired_csv(p),
            "interact": lambda: read_interact(p), "extmarker": lambda: read_extmarker(p),
            "rr": lambda: read_rr(p)}[reader]
    with pytest.raises(TraceFileError, match=r"g(_resp)?\.(txt|csv), line 3: byte 0x[0-9a-f]{2} at column 1 "
                                             r"is not UTF-8 text"):
        call()


def test_nul_bytes_refused_with_line(tmp_path, capsys):
    p = tmp_path / "n.csv"
    p.write_bytes(b"t,z\n0,1\n0.1,\x00\x00\n")
    out = tmp_path / "p.csv"
    assert main(["predict", str(p), "--predictor", "ar", "--out", str(out)]) == 2
    assert "n.csv, line 3: a NUL byte" in capsys.readouterr().err and not out.exists()


def test_lone_comma_row_refused_with_line(tmp_path, capsys):
    lines = _trace_lines()
    lines.insert(300, ",")
    trace = tmp_path / "comma.csv"
    trace.write_text("t,z\n" + "\n".join(lines) + "\n")
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ar", "--out", str(out)]) == 2
    assert "comma.csv, line 302: ',' is a row of only delimiters" in capsys.readouterr().err
    assert not out.exists()


# ---- no silent changes in RR files -----------------------------------------------------------------

def test_decimal_comma_rr_file_names_the_line(shared_data, tmp_path):
    src = shared_data / "nsrdb_nn" / "series_1.txt"
    lines = src.read_text().splitlines()[:40]
    first = next(i for i, x in enumerate(lines) if x.strip() and x[0].isdigit())
    p = tmp_path / "comma_rr.txt"
    p.write_text("\n".join(lines[:first] + [x.replace(".", ",") for x in lines[first:]]) + "\n")
    with pytest.raises(RRFileError, match=rf"comma_rr\.txt, line {first + 1}: '.*' has a decimal comma"):
        read_rr_text(p)


def test_out_of_range_rr_intervals_are_counted_and_said(shared_data, tmp_path):
    """A stretch of nsr001 around its first gap (4.7 s): the dropped count equals an independent
    count of the values outside [0.25, 3] s; the warning names the file and the count."""
    src = shared_data / "nsr2db_rr" / "nsr001_rr_secs.txt"
    lines = src.read_text().splitlines()[44700:44760]
    vals = np.loadtxt(lines)
    expected = int(((vals < 0.25) | (vals > 3.0)).sum())
    assert expected >= 1
    p = tmp_path / "gap.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.warns(TraceWarning, match=rf"gap\.txt: dropped {expected} of {vals.size} interval"):
        s = read_rr_text(p, out_of_range="split")
    assert s.n_dropped == expected and s.rr_s.size == vals.size - expected
    np.testing.assert_array_equal(s.rr_s, vals[(vals >= 0.25) & (vals <= 3.0)])
    ok = tmp_path / "ok.txt"
    ok.write_text("\n".join(x for x, v in zip(lines, vals) if 0.25 <= v <= 3.0) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing dropped, nothing said
        assert read_rr_text(ok, out_of_range="split").n_dropped == 0


def test_validate_rr_says_what_it_dropped(tmp_path):
    """``mocomp validate-rr`` reads through the loaders: a record with out-of-range intervals
    gives a TraceWarning naming the file and the count (the `mocomp` command prints it as one line)."""
    rng = np.random.default_rng(2)
    rr = 0.8 + 0.05 * rng.standard_normal(1000)
    rr[[10, 990]] = [0.1, 5.0]
    (tmp_path / "rec.txt").write_text("\n".join(f"{v:.4f}" for v in rr) + "\n")
    with pytest.warns(TraceWarning, match=r"rec\.txt: dropped 2 of 1000 interval"):
        assert main(["validate-rr", str(tmp_path / "rec.txt"), "--out", str(tmp_path / "res")]) == 0


def test_the_mocomp_command_shows_its_notices_as_one_line(tmp_path, capsys, monkeypatch):
    """The ``mocomp`` console entry (``cli.console``) prints a TraceWarning as ``mocomp: warning:
    <message>``, without Python's source path and line; other warnings keep Python's form."""
    import warnings

    from mocomp.experiments import cli

    rr = 0.8 + 0.05 * np.random.default_rng(2).standard_normal(1000)
    rr[[10, 990]] = [0.1, 5.0]
    (tmp_path / "rec.txt").write_text("\n".join(f"{v:.4f}" for v in rr) + "\n")
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # restored after the test
    monkeypatch.setattr("sys.argv", ["mocomp", "validate-rr", str(tmp_path / "rec.txt"), "--out", str(tmp_path / "res")])
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert cli.console() == 0
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if "dropped 2 of 1000" in x]
    assert len(lines) == 1 and lines[0].startswith("mocomp: warning: ") and "rec.txt" in lines[0]
    assert "rr.py" not in err and "TraceWarning" not in err
    passed_on = []  # any other warning goes to Python's own showwarning, unchanged
    monkeypatch.setattr(cli, "_PYTHON_SHOWWARNING", lambda *a: passed_on.append(a))
    cli._show_warning(RuntimeWarning("another kind"), RuntimeWarning, "x.py", 7)
    assert passed_on and passed_on[0][1:4] == (RuntimeWarning, "x.py", 7)
    assert "another kind" not in capsys.readouterr().err


# ---- non-finite results ------------------------------------------------------------------------------

def test_non_finite_predictions_exit_3_and_write_nothing(tmp_path, capsys, monkeypatch):
    """Whatever makes a predictor produce NaN/inf, the CLI counts them, exits 3, writes nothing."""
    import mocomp.experiments.predict_csv as pc

    real_rollout = pc.rollout

    def poisoned(pred, p, z, n_init, horizon):
        out = real_rollout(pred, p, z, n_init, horizon)
        return out.at[5:12].set(np.nan).at[20].set(np.inf)

    monkeypatch.setattr(pc, "rollout", poisoned)
    trace = tmp_path / "trace.csv"
    lines = _trace_lines()
    trace.write_text("t,z\n" + "\n".join(lines) + "\n")
    out = tmp_path / "p.csv"
    assert main(["predict", str(trace), "--predictor", "ar", "--out", str(out)]) == 3
    n_pred = len(lines) - int(math.floor(30 * 28.0 + 1e-9))
    assert f"8 of {n_pred} predictions are not finite" in capsys.readouterr().err
    assert not out.exists()


def test_predict_writes_the_time_stamps_back_as_they_were(tmp_path):
    """A trace 24 h into a recording (t = 86400 s + k / 28): each row's fields come back as the
    file had them (6 significant digits would have written every stamp of a second as 86400)."""
    t = 86400.0 + np.arange(400) / 28.0
    lines = [f"{a:.6f},{5.0 * np.sin(a):.6f}" for a in t]
    src = tmp_path / "late.csv"
    src.write_text("t,z\n" + "\n".join(lines) + "\n")
    out = tmp_path / "o.csv"
    assert main(["predict", str(src), "--predictor", "ar", "--init-s", "5", "--out", str(out)]) == 0
    back = out.read_text().splitlines()
    assert back[0] == "t,z,prediction"
    assert [",".join(x.split(",")[:2]) for x in back[1:]] == lines
    assert pd.read_csv(out)["t"].is_unique
