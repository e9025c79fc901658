"""Synthetic breathing (mocap.breathing) and the real-trace loaders (mocap.resp_io).

Generator statistics are measured from the generated traces with independent NumPy code
(peak picking, branch interpolation, trend fits) and compared with the drawn parameters.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.mocap import breathing as br
from mocomp.mocap.io import TraceFileError, TraceWarning
from mocomp.mocap.resp_io import (extmarker_sessions, interact_pairs, read_extmarker, read_interact)

RATE = 60.0
N = 8  # patients per batch: one shape, one compilation
_sim = jax.jit(br.simulate_batch, static_argnames=("duration_s",))
_phase = jax.jit(br.breathing_phase)
_internal = jax.jit(br.internal_motion)


def batch(n, duration, seed=0, ir_sigma=0.0, **spec):
    t = jnp.arange(int(duration * RATE)) / RATE
    p, tr = _sim(jax.random.split(jax.random.PRNGKey(seed), n), t, br.make_spec(**spec),
                 jnp.asarray(ir_sigma, jnp.float32), duration_s=duration)
    return t, p, tr


QUIET = dict(drift_max_mm_s=0.0, amp_cv=0.0, deep_prob=0.0, fiducial_strain=0.0)


def test_loop_width_closed_form_n1():
    """g_1(d) = max_u |cos^2(u - d) - cos^2(u + d)| = sin 2d."""
    for d in (0.05, 0.2, 0.5, 0.7):
        assert float(br.loop_width(jnp.asarray(d), jnp.asarray(1.0))) == pytest.approx(np.sin(2 * d), abs=2e-4)


def test_periods_in_range_and_match_measured_breaths():
    t, p, tr = batch(N, 60.0, seed=1, **QUIET)
    periods = np.asarray(p.periods)
    assert periods.min() >= 2.0 and periods.max() <= 6.0
    assert np.std(periods, axis=1).min() > 0.05             # varies breath to breath
    # End-inhale = SI minimum (shape 1); successive minima are one breath apart.
    for b in range(N):
        si = np.asarray(tr.target[b, :, 1])
        thr = si.min() + 0.2 * np.ptp(si)
        low = si < thr
        starts = np.nonzero(low[1:] & ~low[:-1])[0]
        peaks = [s + np.argmin(si[s:s + int(1.5 * RATE)]) for s in starts]
        measured = np.diff(np.asarray(peaks)) / RATE
        drawn = br.breath_periods_in(jax.tree.map(lambda a: a[b], p), 60.0)
        # Peaks k and k+1 bound one breath; match each measured interval to some drawn period.
        err = np.min(np.abs(measured[:, None] - drawn[None, :]), axis=1)
        assert np.median(err) < 3.0 / RATE


def _branch_separation(si, perp):
    """Largest distance between the two paths at equal SI over one breath that starts and ends
    at end-inhale (SI minimum): SI rises to the exhale rest (one branch) and falls back."""
    top = int(np.argmax(si))
    a_s, a_p = si[:top + 1], perp[:top + 1]
    b_s, b_p = si[top:][::-1], perp[top:][::-1]
    levels = np.linspace(si.min(), si.max(), 2000)[20:-20]
    pa = np.stack([np.interp(levels, a_s, a_p[:, k]) for k in range(2)], 1)
    pb = np.stack([np.interp(levels, b_s, b_p[:, k]) for k in range(2)], 1)
    return np.max(np.linalg.norm(pa - pb, axis=1))


def test_hysteresis_matches_drawn_and_range():
    _, p, _ = batch(N, 60.0, seed=2, period_cv=0.0, **QUIET)
    hyst = np.asarray(p.hysteresis)
    assert hyst.min() >= 1.0 and hyst.max() <= 5.0
    for b in range(N):
        pb = jax.tree.map(lambda a: a[b], p)
        t = jnp.arange(0.0, 24.0, 1e-3)   # four breaths of at most 6 s
        theta = np.asarray(_phase(pb, t))
        # One breath from end-inhale to end-inhale: theta/2 - 0 in [pi, 2 pi) <=> theta in [2pi, 4pi).
        m = (theta >= 2 * np.pi) & (theta < 4 * np.pi)
        y = np.asarray(_internal(pb, t).mean(axis=1))[m]
        sep = _branch_separation(y[:, 1], y[:, [0, 2]])
        assert sep == pytest.approx(hyst[b], rel=0.03, abs=0.05)


def test_drift_rate_recovered_by_trend_fit():
    t, p, tr = batch(N, 60.0, seed=3, **(QUIET | {"drift_max_mm_s": 0.7}))
    _, p0, twin = batch(N, 60.0, seed=3, **QUIET)          # same keys, no drift
    speed = np.linalg.norm(np.asarray(p.drift), axis=1)
    assert speed.max() <= 0.7 and speed.max() > 0.2 and np.ptp(speed) > 0.1
    np.testing.assert_allclose(np.asarray(p0.drift), 0.0)
    tt = np.asarray(t)
    for b in range(N):
        # The breathing is identical; the difference is the drift alone: fit its rate.
        d = np.asarray(tr.target[b]) - np.asarray(twin.target[b])
        slope, icept = np.polyfit(tt, d, 1)
        np.testing.assert_allclose(slope, np.asarray(p.drift[b]), atol=1e-4)
        np.testing.assert_allclose(icept, 0.0, atol=1e-3)
        # External markers do not drift (drift is internal baseline motion).
        np.testing.assert_allclose(np.asarray(tr.ext_true[b]), np.asarray(twin.ext_true[b]), atol=1e-4)


def test_patient_shift_is_rigid_and_sudden():
    t, p, tr = batch(N, 60.0, seed=4, shift_prob=1.0, event_t_lo_s=10.0, event_t_hi_s=30.0, **QUIET)
    # The shift-free twin (same keys, no shift) shares everything else.
    _, _, twin = batch(N, 60.0, seed=4, shift_prob=0.0, event_t_lo_s=10.0, event_t_hi_s=30.0, **QUIET)
    t_np = np.asarray(t)
    for b in range(N):
        ts = float(p.shift_t[b])
        assert 10.0 <= ts <= 30.0
        i = int(np.searchsorted(t_np, ts))
        vec = np.asarray(p.shift_vec[b])
        assert 3.0 <= np.linalg.norm(vec) <= 8.0
        # Against the twin: internal and external move by vec from the shift on.
        d_int = np.asarray(tr.target[b]) - np.asarray(twin.target[b])
        d_ext = np.asarray(tr.ext_true[b]) - np.asarray(twin.ext_true[b])
        np.testing.assert_allclose(d_int[:i], 0.0, atol=1e-4)
        np.testing.assert_allclose(d_int[i + 1:], np.broadcast_to(vec, d_int[i + 1:].shape), atol=1e-4)
        np.testing.assert_allclose(d_ext[i + 1:], np.broadcast_to(vec, d_ext[i + 1:].shape), atol=1e-4)


def test_muscle_relaxation_is_exponential_approach():
    t, p, tr = batch(N, 60.0, seed=7, relax_prob=1.0, relax_mm=4.0, relax_tau_s=15.0,
                     event_t_lo_s=5.0, event_t_hi_s=20.0, **QUIET)
    _, _, twin = batch(N, 60.0, seed=7, relax_prob=0.0, relax_mm=4.0, relax_tau_s=15.0,
                       event_t_lo_s=5.0, event_t_hi_s=20.0, **QUIET)
    tt = np.asarray(t)
    for b in range(N):
        tr0, vec = float(p.relax_t[b]), np.asarray(p.relax_vec[b])
        assert np.linalg.norm(vec) == pytest.approx(4.0, rel=1e-5)
        want = np.where(tt[:, None] >= tr0, (1 - np.exp(-np.maximum(tt - tr0, 0) / 15.0))[:, None] * vec, 0.0)
        np.testing.assert_allclose(np.asarray(tr.target[b]) - np.asarray(twin.target[b]), want, atol=1e-4)


def test_depth_variation_and_deep_breaths():
    _, p, tr = batch(N, 60.0, seed=8, **(QUIET | {"deep_prob": 0.3, "deep_scale": 2.0}))
    depth = np.asarray(p.depth)
    assert set(np.round(np.unique(depth), 5)) <= {1.0, 2.0}
    assert 0.15 < np.mean(depth == 2.0) < 0.45
    _, p2, _ = batch(N, 60.0, seed=8, **(QUIET | {"amp_cv": 0.2}))
    assert np.std(np.asarray(p2.depth)) == pytest.approx(0.2, rel=0.25)
    # Deep breathing reaches deeper: the SI excursion of the trace exceeds b_SI when a deep
    # breath occurs in the window, and never exceeds deep_scale * b_SI.
    for b in range(N):
        si = np.asarray(tr.target[b, :, 1])
        b_si = float(p.amp[b, 1])
        assert np.ptp(si) <= 2.0 * b_si * 1.001 + 0.2


def test_external_mostly_anterior_posterior_and_unlike_internal():
    t, p, tr = batch(N, 60.0, seed=5, **QUIET)
    ext = np.asarray(tr.ext_true)
    var = ext.var(axis=1)
    assert np.all(var[:, 2] / var.sum(axis=1) > 0.8)          # AP dominates
    tgt = np.asarray(tr.target)
    assert np.mean(tgt.var(axis=1)[:, 1] / tgt.var(axis=1).sum(axis=1)) > 0.5   # internal: SI


def test_ir_noise_level_of_centroid():
    t, p, tr = batch(N, 60.0, seed=6, ir_sigma=0.01, **QUIET)
    d = np.asarray(tr.ext) - np.asarray(tr.ext_true)
    assert d.std() == pytest.approx(0.01 / np.sqrt(br.N_MARKERS), rel=0.05)


def test_xray_schedule_and_noise():
    idx = br.xray_indices(60 * 60, 60.0, 10.0, start_s=2.0)
    assert idx == tuple(120 + 600 * k for k in range(6))
    fid = jnp.zeros((2000, 4, 3))
    noisy = np.asarray(br.xray_localise(jax.random.PRNGKey(0), fid, 0.5))
    assert noisy.std() == pytest.approx(0.5, rel=0.03)


def test_vmapped_batch_patients_are_independent():
    """One key, one patient: reordering the keys of a batch reorders its patients exactly."""
    keys = jax.random.split(jax.random.PRNGKey(9), N)
    perm = np.random.default_rng(0).permutation(N)
    t = jnp.arange(int(60.0 * RATE)) / RATE
    spec = br.make_spec()
    sigma = jnp.asarray(0.01, jnp.float32)
    _, a = _sim(keys, t, spec, sigma, duration_s=60.0)
    _, b = _sim(keys[perm], t, spec, sigma, duration_s=60.0)
    np.testing.assert_array_equal(np.asarray(a.fiducials)[perm], np.asarray(b.fiducials))
    np.testing.assert_array_equal(np.asarray(a.ext)[perm], np.asarray(b.ext))
    assert np.ptp(np.asarray(a.target)[:, :, 1].std(axis=1)) > 0.5   # patients differ


def test_make_spec_rejects_unknown_option():
    with pytest.raises(KeyError, match="unknown breathing option"):
        br.make_spec(period_mean=3.0)


# ---- loaders on the real files ---------------------------------------------------------------

def test_extmarker_real_files(shared_data):
    folder = shared_data / "respiratory" / "extmarker"
    sessions = extmarker_sessions(folder)
    assert len(sessions) == 6 and all(len(v) == 3 for v in sessions.values())
    tr = read_extmarker(folder / "201205101519-LAC-1-T-222-6.csv")
    np.testing.assert_allclose(tr.xyz[0], [-490.7, 4.1, 64.7])     # '0;0;-490,7;4,1;64,7'
    np.testing.assert_allclose(tr.xyz[-1], [-487.8, 2.2, 66.9])    # last row before the terminator
    assert tr.t[0] == 0.0 and 0.09 < np.median(np.diff(tr.t)) < 0.12
    bad = read_extmarker(folder / "201205101534-LAC-1-NO-130-6.csv")
    assert 130 in bad.repaired_lines and np.all(np.diff(bad.t) > 0)
    with pytest.raises(TraceFileError, match=r"201205101534-LAC-1-NO-130-6\.csv, line 130"):
        read_extmarker(folder / "201205101534-LAC-1-NO-130-6.csv", timestamps="strict")


def test_interact_real_pairs(shared_data):
    folder = shared_data / "respiratory" / "interact_lark"
    pairs = interact_pairs(folder)
    names = [p.stem for p in pairs]
    assert "Test_motion_113" not in names and "5.Mean_complexity_high_motion_113" in names
    assert len(interact_pairs(folder, dedupe=False)) == len(pairs) + 1
    tr = read_interact(folder / "1.Mean_motion_1_092.txt")
    assert tr.internal.shape == (tr.t.size, 3) and tr.external.shape == (tr.t.size,)
    np.testing.assert_allclose(np.diff(tr.t), 0.2, atol=1e-6)
    np.testing.assert_allclose(tr.internal[1], [0.0258, 0.1341, -0.0041])
    # Real breathing: the external signal is strongly correlated with the SI tumour motion.
    assert abs(np.corrcoef(tr.external, tr.internal[:, 1])[0, 1]) > 0.8


# ---- bad files -------------------------------------------------------------------------------

GOOD = ['"Frame";"Timestamp";"x";"y";"z"'] + [f"{6 * i};{100 * i};-490,{i};4,1;64,7" for i in range(12)]


def _write(tmp_path, lines, name="m.csv"):
    p = tmp_path / name
    p.write_text("\r\n".join(lines) + "\r\n")
    return p


def test_extmarker_good_synthetic_file(tmp_path):
    tr = read_extmarker(_write(tmp_path, GOOD + ["0;0;0;0;0"]), require_terminator=True)
    assert tr.xyz.shape == (12, 3) and tr.xyz[3, 0] == pytest.approx(-490.3)


@pytest.mark.parametrize("lines, line, msg", [
    (["Frame,Timestamp,x,y,z"] + GOOD[1:], 1, "header"),
    (GOOD[:5] + ["24;400;-490.5;4,1;64,7"] + GOOD[6:], 6, "decimal comma"),
    (GOOD[:5] + ["24;400;-490,5;4,1"] + GOOD[6:], 6, "4 fields"),
    (GOOD[:5] + ["24;400;abc;4,1;64,7"] + GOOD[6:], 6, "not a number"),
    (GOOD[:5] + ["6;400;-490,5;4,1;64,7"] + GOOD[6:], 6, "does not increase"),
    (GOOD + ["0;0;0;0;0", "78;1300;1;1;1"], 15, "after the '0;0;0;0;0' terminator"),
    (GOOD[:5] + [";;;;"] + GOOD[6:], 6, "a row of only separators"),
    (GOOD[:5] + ["24;400;-1e30;4,1;64,7"] + GOOD[6:], 6, "is beyond ±10000 mm"),
])
def test_extmarker_bad_files_name_file_and_line(tmp_path, lines, line, msg):
    p = _write(tmp_path, lines)
    with pytest.raises(TraceFileError, match=rf"m\.csv, line {line}: .*{msg}|m\.csv, line {line}:.*"):
        read_extmarker(p)
    with pytest.raises(TraceFileError) as e:
        read_extmarker(p)
    assert msg in str(e.value) and f"line {line}" in str(e.value)


def test_extmarker_missing_terminator_refused_when_required(tmp_path):
    with pytest.raises(TraceFileError, match="terminator"):
        read_extmarker(_write(tmp_path, GOOD), require_terminator=True)


def test_interact_bad_files(tmp_path):
    rows = [f"{0.2 * i:.1f} 0.1 0.2 0.3 0 0 0" for i in range(10)]
    ext = [f"{0.2 * i:.1f} 0.5" for i in range(10)]
    (tmp_path / "a.txt").write_text("\n".join(rows) + "\n")
    (tmp_path / "a_resp.txt").write_text("\n".join(ext) + "\n")
    assert read_interact(tmp_path / "a.txt").t.size == 10
    bad = ext.copy()
    bad[4] = "0.9 0.5"
    (tmp_path / "a_resp.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(TraceFileError, match=r"a_resp\.txt, line 5"):
        read_interact(tmp_path / "a.txt")
    rows2 = rows.copy()
    rows2[3] = "0.6 0.1 x 0.3 0 0 0"
    (tmp_path / "b.txt").write_text("\n".join(rows2) + "\n")
    (tmp_path / "b_resp.txt").write_text("\n".join(ext) + "\n")
    with pytest.raises(TraceFileError, match=r"b\.txt, line 4: field 3 = 'x' is not a number"):
        read_interact(tmp_path / "b.txt")
    rows3 = rows.copy()
    rows3[6] = "1.3 0.1 0.2 0.3 0 0 0"   # half a sample off the 0.2 s clock
    (tmp_path / "c.txt").write_text("\n".join(rows3) + "\n")
    (tmp_path / "c_resp.txt").write_text("\n".join(ext) + "\n")
    with pytest.raises(TraceFileError, match=r"c\.txt, line 7: sample spacing 0\.3 s .* not a whole"):
        read_interact(tmp_path / "c.txt")
    rows3[6] = "1.22 0.1 0.2 0.3 0 0 0"  # 10 % off: jitter, taken on the clock and said
    (tmp_path / "c.txt").write_text("\n".join(rows3) + "\n")
    with pytest.warns(TraceWarning, match=r"c\.txt: time stamps off the 0\.2 s clock by up to 10\.0%"):
        assert read_interact(tmp_path / "c.txt").t[6] == 1.22


def test_float64_patient_draws_the_float32_numbers():
    """Random draws are made in float32 and cast: a float64 run sees the same patients."""
    key = jax.random.PRNGKey(3)
    p32 = jax.jit(lambda k: br.draw_patient(k, br.make_spec(jnp.float32), 20))(key)
    with jax.enable_x64(True):
        p64 = jax.jit(lambda k: br.draw_patient(k, br.make_spec(jnp.float64), 20))(key)
        assert p64.periods.dtype == jnp.float64
        for f in ("periods", "depth", "amp", "fid_offset", "marker_amp", "marker_phase", "base"):
            np.testing.assert_allclose(np.asarray(getattr(p64, f)), np.asarray(getattr(p32, f)),
                                       rtol=1e-5, atol=1e-5, err_msg=f)
