"""Dropped samples (``mocap.io.fill_dropouts``) and the readers and commands that use it:
``read_interact`` / ``read_paired_csv`` (``mocomp correlate``) and ``mocomp predict``.

References: a plain loop that walks the recorded samples and fills each gap by the two-point
line between its neighbours; the real IntERAct pair with rows deleted beside the untouched pair;
``mocomp predict`` on a trace with rows deleted beside the same command on the trace with those
rows restored by the same line (the predictions of the kept rows must be identical)."""
import json

import numpy as np
import pandas as pd
import pytest

from mocomp.experiments.cli import main
from mocomp.experiments.correlate import on_measured
from mocomp.mocap.io import JITTER_TOL, MAX_MISSING, TraceFileError, TraceWarning, fill_dropouts
from mocomp.mocap.resp_io import read_interact, read_paired_csv

INTERACT = ("respiratory", "interact_lark", "1.Mean_motion_1_092")


def _loop_fill(t, v, dt):
    """Reference: walk the recorded samples; a spacing of k dt gets k - 1 points on the line."""
    tt, vv, meas = [t[0]], [v[0]], [True]
    for j in range(1, len(t)):
        k = int(round((t[j] - t[j - 1]) / dt))
        for m in range(1, k):
            w = m / k
            tt.append(t[j - 1] + w * (t[j] - t[j - 1]))
            vv.append(v[j - 1] + w * (v[j] - v[j - 1]))
            meas.append(False)
        tt.append(t[j]), vv.append(v[j]), meas.append(True)
    return np.array(tt), np.array(vv), np.array(meas)


def test_fill_dropouts_matches_a_loop():
    rng = np.random.default_rng(0)
    t_full = 3.0 + np.arange(400) * 0.04
    v_full = rng.normal(size=(400, 2))
    drop = [10, 11, 57, 200, 201, 399 - 5]
    keep = np.setdiff1d(np.arange(400), drop)
    t, v = t_full[keep], v_full[keep]
    reg = fill_dropouts("x.csv", t, v, list(range(2, 2 + t.size)))
    rt, rv, rm = _loop_fill(t, v, 0.04)
    np.testing.assert_allclose(reg.t, rt, rtol=0, atol=1e-12)
    np.testing.assert_allclose(reg.values, rv, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(reg.measured, rm)
    np.testing.assert_array_equal(reg.t[reg.index], t)           # recorded samples untouched
    assert reg.filled == len(drop) and "6 missing sample(s)" in reg.reason and "4 gap(s)" in reg.reason
    np.testing.assert_allclose(reg.t, t_full, atol=1e-12)         # back on the 25 Hz clock


def test_fill_dropouts_leaves_a_uniform_series_alone():
    t = np.arange(50) / 28.0
    v = np.sin(t)[:, None]
    reg = fill_dropouts("x.csv", t, v, list(range(1, 51)))
    assert reg.filled == 0 and reg.reason == "" and reg.measured.all()
    assert reg.t is t or np.array_equal(reg.t, t)


@pytest.mark.parametrize("case, match", [
    ("long_gap", r"x\.csv, line 31: sample spacing 0\.4 s is 4 times the median 0\.1 s: 3 samples "
                 r"missing in a row, at most 2 in a row are bridged"),
    ("off_clock", r"x\.csv, line 31: sample spacing 0\.15 s differs from the median 0\.1 s by more "
                  r"than 25% and is not a whole number of samples"),
])
def test_fill_dropouts_refuses_a_long_gap_or_an_off_clock_spacing(case, match):
    t = np.arange(60) * 0.1
    if case == "long_gap":
        t = np.delete(t, [30, 31, 32])
    else:  # half an interval off: no whole number of ticks
        t = np.concatenate([t[:30], t[30:] + 0.05])
    with pytest.raises(TraceFileError, match=match):
        fill_dropouts("x.csv", t, np.zeros((t.size, 1)), list(range(1, t.size + 1)))
    assert MAX_MISSING == 2 and JITTER_TOL == 0.25


def test_jittered_time_stamps_are_taken_on_the_clock_and_said():
    """Stamps off a 28 Hz clock by up to +-5 % (spacings off by up to 10 %), one sample dropped:
    the dropped one is filled between its neighbours, the recorded times are kept, the reason
    gives the largest spacing error; +-0.4 % stays quiet."""
    rng = np.random.default_rng(1)
    clock = np.arange(300) / 28.0
    for amp, said in ((0.05, True), (0.002, False)):
        t_full = clock + rng.uniform(-amp, amp, 300) / 28.0
        keep = np.setdiff1d(np.arange(300), [150])
        t = t_full[keep]
        reg = fill_dropouts("x.csv", t, np.sin(t)[:, None], list(range(1, 300)))
        assert reg.filled == 1 and not reg.measured[150] and reg.measured.sum() == 299
        np.testing.assert_array_equal(reg.t[reg.index], t)
        assert np.isclose(reg.t[150], 0.5 * (t[149] + t[150]))
        dt = np.diff(t)
        med = np.median(dt)
        ref = np.max(np.abs(dt - np.rint(dt / med) * med)) / med
        assert np.isclose(reg.jitter, ref) and (ref > 0.01) == said
        assert ("jitter" in reg.reason) == said


def test_on_measured_moves_snapshots_off_filled_samples():
    mask = np.zeros(12, bool)
    mask[[0, 4, 8, 11]] = True
    measured = np.ones(12, bool)
    measured[[4, 5, 11]] = False
    np.testing.assert_array_equal(np.flatnonzero(on_measured(mask, measured)), [0, 6, 8])
    np.testing.assert_array_equal(on_measured(mask, np.ones(12, bool)), mask)


def _pair(shared_data, tmp_path, drop_int=(), drop_ext=(), cols=7, name="rec"):
    src = shared_data.joinpath(*INTERACT)
    internal = src.with_name(src.name + ".txt").read_text().splitlines()
    external = src.with_name(src.name + "_resp.txt").read_text().splitlines()
    internal = [" ".join(x.split()[:cols]) for i, x in enumerate(internal) if i not in set(drop_int)]
    external = [x for i, x in enumerate(external) if i not in set(drop_ext)]
    (tmp_path / f"{name}.txt").write_text("\n".join(internal) + "\n")
    (tmp_path / f"{name}_resp.txt").write_text("\n".join(external) + "\n")
    return tmp_path / f"{name}.txt"


def test_real_pair_with_dropped_frames_is_filled_marked_and_said(shared_data, tmp_path):
    full = read_interact(_pair(shared_data, tmp_path, name="full"))
    src = _pair(shared_data, tmp_path, drop_int=(100, 300, 301), drop_ext=(700,))
    with pytest.warns(TraceWarning) as said:
        tr = read_interact(src)
    text = " | ".join(str(w.message) for w in said)
    assert "rec.txt: 3 missing sample(s) of the 0.2 s clock in 2 gap(s)" in text
    assert "rec_resp.txt: 1 missing sample(s)" in text
    np.testing.assert_allclose(tr.t, full.t, atol=1e-9)
    assert np.flatnonzero(~tr.measured).tolist() == [100, 300, 301]
    keep = tr.measured
    np.testing.assert_array_equal(tr.internal[keep], full.internal[keep])
    ref = 0.5 * (full.internal[99] + full.internal[101])       # one missing: the midpoint
    np.testing.assert_allclose(tr.internal[100], ref, atol=1e-12)
    np.testing.assert_allclose(tr.external[700], 0.5 * (full.external[699] + full.external[701]),
                               atol=1e-12)
    assert np.array_equal(np.delete(tr.external, 700), np.delete(full.external, 700))


def test_internal_file_without_rotations_reads_like_the_full_one(shared_data, tmp_path):
    full = read_interact(_pair(shared_data, tmp_path, name="full"))
    four = read_interact(_pair(shared_data, tmp_path, cols=4))
    np.testing.assert_array_equal(four.t, full.t)
    np.testing.assert_array_equal(four.internal, full.internal)
    np.testing.assert_array_equal(four.external, full.external)
    assert np.isnan(four.rotation).all() and np.isfinite(full.rotation).all()


def test_correlate_scores_recorded_samples_only_and_images_none_that_was_filled(shared_data, tmp_path):
    src = _pair(shared_data, tmp_path, drop_int=(100, 300, 301, 501))
    out = tmp_path / "o.csv"
    assert main(["correlate", str(src), "--model", "linear", "--xray-every", "10", "--fifo", "5",
                 "--init-xrays", "0", "--out", str(out)]) == 0
    df, summary = pd.read_csv(out), json.loads(out.with_suffix(".json").read_text())
    filled = df.index[df.measured == 0].tolist()
    assert filled == [100, 300, 301, 501] and summary["filled_samples"] == 4
    assert not df.snapshot[df.measured == 0].any()
    # the X-rays due at t = 20 s and 60 s (filled samples) are taken at 20.2 s and 60.4 s
    assert df.snapshot[[100, 101, 300, 301, 302]].tolist() == [0, 1, 0, 0, 1]
    assert df.snapshot.sum() == summary["n_snapshots"] == len(df) // 50 + 1
    on = (df.beam == 1) & (df.measured == 1)
    assert np.isclose(summary["rmse_3d_mm"], np.sqrt(np.mean(df.err_mm[on] ** 2)), rtol=1e-6)
    assert np.isclose(summary["beam_on_fraction"], (df.beam == 1).mean())


def test_paired_csv_with_a_dropped_row_is_filled(tmp_path):
    t = np.arange(60) / 5.0
    rows = [f"{a:.1f},{np.sin(a):.5f},{np.cos(a):.5f}" for i, a in enumerate(t) if i != 20]
    p = tmp_path / "r.csv"
    p.write_text("t,ext_ap,int_si\n" + "\n".join(rows) + "\n")
    with pytest.warns(TraceWarning, match="1 missing sample"):
        rec = read_paired_csv(p)
    np.testing.assert_allclose(rec.t, t, atol=1e-12)
    assert np.flatnonzero(~rec.measured).tolist() == [20]
    s = np.round(np.sin(t), 5)
    assert np.isclose(rec.external[20, 0], 0.5 * (s[19] + s[21]))


def test_predict_with_dropped_rows_equals_the_trace_filled_in_beforehand(tmp_path):
    """The predictions of the kept rows are those of the same trace with the dropped rows put
    back on the line between their neighbours (the reference file), to the last digit written."""
    rate, n = 28.0, 1200
    t = np.arange(n) / rate
    z = 5.0 * np.sin(2 * np.pi * 1.1 * t) + 0.3 * np.cos(2 * np.pi * 3.3 * t)
    z = np.round(z, 6)
    drop = [900, 1000, 1001]
    keep = np.setdiff1d(np.arange(n), drop)
    zf = z.copy()
    zf[900] = 0.5 * (z[899] + z[901])
    zf[1000], zf[1001] = z[999] + (z[1002] - z[999]) / 3, z[999] + 2 * (z[1002] - z[999]) / 3
    gap = tmp_path / "gap.csv"
    gap.write_text("t,z\n" + "\n".join(f"{t[i]:.6f},{z[i]:.6f}" for i in keep) + "\n")
    ref = tmp_path / "ref.csv"
    ref.write_text("t,z\n" + "\n".join(f"{a:.6f},{b:.17g}" for a, b in zip(t, zf)) + "\n")
    with pytest.warns(TraceWarning, match=r"gap\.csv: 3 missing sample\(s\) .* 2 gap\(s\)"):
        assert main(["predict", str(gap), "--predictor", "ar", "--out", str(tmp_path / "a.csv")]) == 0
    assert main(["predict", str(ref), "--predictor", "ar", "--out", str(tmp_path / "b.csv")]) == 0
    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    assert len(a) == keep.size and np.allclose(a.t, t[keep], atol=1e-6)
    np.testing.assert_array_equal(a.prediction.to_numpy(), b.prediction.to_numpy()[keep])


def test_predict_takes_a_jittered_trace_on_its_clock(tmp_path):
    """+-3 % stamp jitter on a 28 Hz trace: the predictions are those of the same values with
    exact stamps (the predictors are sample-indexed), the jitter is said, the stamps kept.  The
    start, 29.98 s, is 839.4 samples at 28 Hz: the same 839 at the rate the jittered median gives."""
    init = ["--init-s", "29.98"]
    rng = np.random.default_rng(2)
    t = np.arange(1200) / 28.0
    z = np.round(5.0 * np.sin(2 * np.pi * 1.1 * t), 6)
    tj = t + rng.uniform(-0.03, 0.03, t.size) / 28.0
    for name, tt in (("exact", t), ("jitter", tj)):
        (tmp_path / f"{name}.csv").write_text("t,z\n" + "\n".join(f"{a:.7f},{b:.6f}" for a, b in zip(tt, z)) + "\n")
    with pytest.warns(TraceWarning, match=r"jitter\.csv: time stamps off the .* clock by up to [0-9.]+% "):
        assert main(["predict", str(tmp_path / "jitter.csv"), "--predictor", "ar", "--out",
                     str(tmp_path / "a.csv"), *init]) == 0
    assert main(["predict", str(tmp_path / "exact.csv"), "--predictor", "ar", "--out",
                 str(tmp_path / "b.csv"), *init]) == 0
    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    np.testing.assert_allclose(a.t, tj, atol=1e-6)
    np.testing.assert_array_equal(a.prediction.to_numpy(), b.prediction.to_numpy())


def test_study_snapshots_skip_filled_samples_and_score_causally():
    """``resp_common.real_snapshots`` (the correlation studies) with dropped frames: an X-ray due
    at a filled sample is taken at the next recorded one, and the samples of its interval before
    it, like the filled samples, are not scored; all recorded gives what no mask gives."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from mocomp.experiments.runner import load_config
    from mocomp.experiments.resp_common import real_snapshots

    cfg = load_config("configs/resp_correlation.toml")[1]
    s = dataclasses.replace(cfg.sensor, xray_sigma_mm=0.0)
    tr = cfg.treatment
    rate, n = 5.0, 1000
    t = np.arange(n) / rate
    internal = np.stack([np.sin(t), 2 * np.sin(t + 0.3), np.cos(t)], 1)
    external = np.sin(t - 0.2)
    key = jax.random.PRNGKey(0)
    args = (t, internal, external, s, tr, key, jnp.float64)
    with jax.enable_x64(True):
        plain = real_snapshots(*args)
        same = real_snapshots(*args, np.ones(n, bool))
        init_t = np.asarray(plain[0].t)
        t0 = int(np.ceil(tr.init_xrays * tr.init_interval_s * rate - 1e-6))
        L = int(round(s.xray_interval_s * rate))
        i3 = int(round(init_t[3] * rate))
        measured = np.ones(n, bool)
        measured[[i3, t0 + 2 * L, t0 + 2 * L + 1, t0 + 5 * L + 7]] = False
        got = real_snapshots(*args, measured)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(same)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert plain[5].all()
    init_got, treat_plain, treat_got = np.asarray(got[0].t), np.asarray(plain[1].t), np.asarray(got[1].t)
    np.testing.assert_allclose(init_got, np.where(np.arange(init_t.size) == 3, init_t + 0.2, init_t))
    np.testing.assert_allclose(treat_got[2], treat_plain[2] + 0.4)
    np.testing.assert_allclose(np.delete(treat_got, 2), np.delete(treat_plain, 2))
    np.testing.assert_allclose(np.asarray(got[1].internal)[2, 0], internal[t0 + 2 * L + 2])
    scored = got[5]
    assert np.flatnonzero(~scored.reshape(-1)).tolist() == [2 * L, 2 * L + 1, 5 * L + 7]


def test_paired_csv_with_times_in_milliseconds_refused(tmp_path, capsys):
    t = np.arange(60) * 200.0   # 5 Hz written in ms
    p = tmp_path / "ms.csv"
    p.write_text("t,ext_ap,int_si\n" + "\n".join(f"{a:g},{np.sin(a):.5f},0.1" for a in t) + "\n")
    with pytest.raises(TraceFileError, match=r"ms\.csv: time stamps 200 s apart .* in seconds\?"):
        read_paired_csv(p)
    assert main(["correlate", str(p), "--out", str(tmp_path / "o.csv")]) == 2
    assert "in seconds?" in capsys.readouterr().err and not (tmp_path / "o.csv").exists()


def test_max_missing_option_bridges_longer_gaps_and_is_range_checked(tmp_path, capsys):
    t = np.arange(1200) / 28.0
    keep = np.r_[0:500, 505:1200]          # 5 samples missing in a row
    src = tmp_path / "gap.csv"
    src.write_text("t,z\n" + "\n".join(f"{a:.6f},{np.sin(a):.6f}" for a, in zip(t[keep])) + "\n")
    out = tmp_path / "o.csv"
    assert main(["predict", str(src), "--predictor", "ar", "--out", str(out)]) == 2
    assert "5 samples missing in a row, at most 2 in a row are bridged" in capsys.readouterr().err
    assert not out.exists()
    with pytest.warns(TraceWarning, match="5 missing sample"):
        assert main(["predict", str(src), "--predictor", "ar", "--out", str(out), "--max-missing", "5"]) == 0
    assert len(pd.read_csv(out)) == keep.size
    for bad in ("-1", "11"):
        assert main(["predict", str(src), "--predictor", "ar", "--out", str(tmp_path / "x.csv"),
                     "--max-missing", bad]) == 2
        assert "max_missing" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()
    assert main(["correlate", str(src), "--out", str(tmp_path / "c.csv"), "--max-missing", "11"]) == 2
    assert "allowed integers 0 to 10" in capsys.readouterr().err
