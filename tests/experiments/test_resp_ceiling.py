"""experiments/resp_ceiling.py: the dense-supervision reference of the real-pair correlation error."""
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from mocomp.experiments import resp_ceiling as rc


def _signal(n=600, rate=5.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    s = 10 * np.sin(2 * np.pi * t / 4.0) ** 2 + 0.5 * np.cumsum(rng.normal(0, 0.05, n))
    return t, s, rate


def test_ridge_predict_is_least_squares_at_zero_ridge():
    """Against numpy.linalg.lstsq on the unstandardised design (the same fit; float64, 1e-9)."""
    rng = np.random.default_rng(1)
    f, y, at = rng.normal(size=(40, 3)), rng.normal(size=(40, 3)), rng.normal(size=3)
    a = np.concatenate([f, np.ones((40, 1))], 1)
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    np.testing.assert_allclose(rc.ridge_predict(f, y, at, 0.0), np.r_[at, 1.0] @ coef, atol=1e-9)


def test_exact_relation_with_a_trend_is_recovered_and_a_smaller_family_is_not():
    """internal = A [s, s', 1] + b t exactly: the pos_vel+drift window fit predicts it to round-off
    (causal, ridge 0); the position-only family on the same data errs by far more (the test can fail)."""
    t, s, rate = _signal()
    f = rc.terms(s, "pos_vel", 2, rate)
    y = f @ np.array([[1.0, 0.5, -0.2], [0.1, 0.3, 0.05]]) + np.array([2.0, -1.0, 0.5]) + np.outer(t / 60, [0.3, 0.0, -0.6])
    fam = rc.Family("pos_vel+drift", "pos_vel", True, 20.0)
    e2 = rc.window_errors(f, y, t, fam, causal=True, start=150, ridge=0.0)
    assert np.sqrt(np.mean(e2)) < 1e-6
    small = rc.window_errors(rc.terms(s, "pos", 2, rate), y, t, rc.Family("pos", "pos", True, 20.0),
                             causal=True, start=150, ridge=0.0)
    assert np.sqrt(np.mean(small)) > 0.05


def test_causal_fit_never_sees_the_evaluated_sample():
    """A spike at sample i: the causal error there is that of a fit to the window's earlier
    samples alone (recomputed here with ``ridge_predict``), and the earlier errors do not change;
    the in-sample fit leans toward the spike."""
    t, s, rate = _signal(seed=2)
    f = rc.terms(s, "pos", 2, rate)
    y = np.stack([s, 0 * s, 0 * s], 1) + np.random.default_rng(3).normal(0, 0.1, (len(s), 3))
    fam, i, start = rc.Family("pos", "pos", False, 10.0), 300, 200
    y2 = y.copy()
    y2[i, 0] += 5.0
    c1 = rc.window_errors(f, y, t, fam, True, start)
    c2 = rc.window_errors(f, y2, t, fam, True, start)
    np.testing.assert_array_equal(c1[:i - start], c2[:i - start])
    lo = int(np.searchsorted(t, t[i] - 10.0 - 1e-9))
    pred = rc.ridge_predict(f[lo:i], y[lo:i], f[i], rc.RIDGE)
    assert c2[i - start] == pytest.approx(np.sum((pred - y2[i]) ** 2), rel=1e-12)
    inside = rc.window_errors(f, y2, t, fam, False, start)[i - start]
    assert inside < c2[i - start] - 1.0


def test_real_pair_rows_and_nested_in_sample_fits(shared_data):
    """One shared IntERAct pair: a row per (family, window, supervision); nested whole-recording
    in-sample fits can only do as well or better (pos_vel <= pos, within 1e-6 mm at this ridge)."""
    from mocomp.mocap.resp_io import interact_pairs, read_interact

    path = interact_pairs(shared_data / "respiratory" / "interact_lark")[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the reader's note on trimmed samples
        tr = read_interact(path)
    fams = (rc.Family("pos", "pos", False, math.inf), rc.Family("pos_vel", "pos_vel", False, math.inf),
            rc.Family("pos_vel+drift", "pos_vel", True, 20.0))
    rows = rc.pair_rows(tr.name, tr.t, tr.internal, tr.external, 31.5, 0.4, fams)
    assert [(r["family"], r["supervision"]) for r in rows] == [
        ("pos", "in-sample"), ("pos_vel", "in-sample"), ("pos_vel+drift", "causal"), ("pos_vel+drift", "in-sample")]
    r = {(x["family"], x["supervision"]): x["rmse_mm"] for x in rows}
    assert r["pos_vel", "in-sample"] <= r["pos", "in-sample"] + 1e-6
    assert all(0 < v < 10 for v in r.values())
    assert rows[0]["n"] == int(np.sum(tr.t - tr.t[0] >= 31.5 - 1e-9))



def test_level_grid_chooses_on_the_tuning_pairs_alone():
    """experiments/resp_level_grid.py: the choice is the lowest tuning mean (the study's
    recommendation rule); a candidate best on the held-out pairs but worse on tuning is not chosen."""
    import pandas as pd

    from mocomp.experiments import resp_level_grid as lg

    rows = []
    for fade, tune, held in ((10.0, 1.5, 0.5), (30.0, 1.0, 2.0)):
        for i in range(3):
            rows.append({"model": "lagged", "drift": True, "fade_s": fade, "shape_fade_s": np.inf,
                         "trace": f"p{i}", "held_out": False, "rmse_mm": tune + 0.1 * i, "beam_on_fraction": 1.0})
        rows.append({"model": "lagged", "drift": True, "fade_s": fade, "shape_fade_s": np.inf,
                     "trace": "h", "held_out": True, "rmse_mm": held, "beam_on_fraction": 1.0})
    rows += [{"model": "lagged_drift", "drift": True, "fade_s": 45.0, "shape_fade_s": np.nan, "trace": tr,
              "held_out": tr == "h", "rmse_mm": 0.1, "beam_on_fraction": 1.0} for tr in ("p0", "p1", "p2", "h")]
    df = pd.DataFrame(rows)   # the reference row (no second time scale) is never chosen
    summ = lg.summarise(df)
    c = lg.chosen(summ, df)
    assert c.fade_s == 30.0 and c.tuning_mean_mm == pytest.approx(1.1)
    assert summ.set_index("fade_s").loc[10.0, "held_out_median_mm"] == 0.5
    assert "**chosen**" in lg.markdown(summ, df, "cmd")


def test_lagged_level_constants_are_the_committed_grid_choice():
    """models.lagged_correlation's LEVEL_FADE_S / LEVEL_SHAPE_FADE_S (the registry's lagged_level)
    are the candidate the committed grid (results/resp_correlation_level_grid.csv) chose."""
    import pandas as pd

    from mocomp.experiments import resp_level_grid as lg
    from mocomp.models.lagged_correlation import LEVEL_FADE_S, LEVEL_SHAPE_FADE_S

    path = Path(__file__).resolve().parents[2] / "results" / "resp_correlation_level_grid.csv"
    df = pd.read_csv(path)
    c = lg.chosen(lg.summarise(df), df)
    assert (bool(c.drift), c.fade_s, c.shape_fade_s) == (True, LEVEL_FADE_S, LEVEL_SHAPE_FADE_S)
