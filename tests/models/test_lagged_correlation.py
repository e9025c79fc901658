"""The state-augmented (lagged) correlation model (``models.lagged_correlation``).

References: the ridge least squares in closed form with NumPy (normal equations solved by
``np.linalg.solve``), and its leave-one-out score by brute force (each snapshot left out, the
model refitted on the others) -- independent of the hat-matrix formula the model uses.
Tolerances: float64 1e-9 mm (the cases are well conditioned: a few standardised terms, at least
eight snapshots); float32 against float64 1e-3 mm on 10-mm motion.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.models.correlation import External, Snapshot, Table, table_from
from mocomp.models.correlation_models import make_correlation_model
from mocomp.models.lagged_correlation import DRIFT_FADE_S, LEVEL_FADE_S, LEVEL_SHAPE_FADE_S, LOO_GATE_MM, RIDGES

TOL_MM = 1e-9


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def breathing(t):
    """A non-sinusoidal 1-D external signal (two harmonics and a slow drift), mm."""
    return 8 * np.sin(2 * np.pi * t / 4.1) + 2.5 * np.sin(2 * np.pi * t / 1.7 + 0.4) + 0.05 * t


def case(seed, n=12, tau=0.4, noise=0.3):
    """Snapshots at random times: external along x (plus small y, z), velocity the backward
    difference over ``tau``, two internal markers linear in e(t) and e(t - tau) plus noise."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 60, n))
    e, e_lag = breathing(t), breathing(t - tau)
    ext = np.stack([e, 0.2 * e + 0.1 * rng.normal(size=n), 0.05 * rng.normal(size=n)], 1) + 30.0
    lag = np.stack([e_lag, 0.2 * e_lag, np.zeros(n)], 1) + 30.0
    vel = (ext - lag) / tau
    internal = (0.6 * e[:, None, None] * np.array([[0.2, 1.0, 0.4], [0.1, 0.9, 0.3]])
                + 0.5 * e_lag[:, None, None] * np.array([[0.0, 1.0, -0.2], [0.1, 0.8, 0.0]])
                + noise * rng.normal(size=(n, 2, 3)))
    tr = np.sort(rng.uniform(0, 60, 9))
    er, er_lag = breathing(tr), breathing(tr - tau)
    xs = np.stack([er, 0.2 * er, np.zeros(9)], 1) + 30.0
    vs = (xs - (np.stack([er_lag, 0.2 * er_lag, np.zeros(9)], 1) + 30.0)) / tau
    return t, ext, vel, internal, xs, vs


def snaps_of(t, ext, vel, internal, dtype=jnp.float64):
    return Snapshot(*(jnp.asarray(a, dtype) for a in (t, ext, vel, internal)))


# ---- NumPy reference ----------------------------------------------------------------------------

def np_terms(ext, vel, valid, n_terms, floor=1e-6):
    w = valid / valid.sum()
    c = (w[:, None] * ext).sum(0)
    x = ext - c
    axis = np.linalg.eigh((w[:, None] * x).T @ x + floor * np.eye(3))[1][:, -1]
    axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
    s_all = ext @ axis
    mean = (w * s_all).sum()
    scale = np.sqrt((w * (s_all - mean) ** 2).sum()) + floor

    def terms(p, v):
        s = (p @ axis - mean) / scale
        sv = (v @ axis) / scale
        return np.stack([s, sv, s * s, s * sv], -1)[..., :n_terms]
    return terms


def np_fit(z, y, w, ridge):
    """Ridge LS, intercept last and unpenalised: (coef, design function of raw terms)."""
    a = np.c_[z, np.ones(len(z))]
    r = np.diag([ridge] * z.shape[1] + [0.0])
    return np.linalg.solve(a.T @ (w[:, None] * a) + r, a.T @ (w[:, None] * y))


def np_lagged(model, params, table_ext, table_vel, table_int, valid, xs, vs, t=None):
    """(predictions (R, M, 3), LOO RMSE of the chosen candidate, its term count, its ridge).

    ``t`` (K,): the slots' times (needed for fading weights and the drift term).  A plain loop of
    the fit: weights w_j = exp(-(t_n - t_j) / fade_s) on the real slots, the terms standardised
    with those weights, with drift the column (t_j - t_n) / 60 s, ridge normal equations solved
    per candidate, leave-one-out by refitting without each real slot."""
    ridges = np.asarray(params.ridges, float)
    fade = float(params.fade_s)
    if t is None:
        if model.drift or np.isfinite(fade):
            raise ValueError("np_lagged: the slots' times t are needed for fading or drift")
        t = np.zeros(len(valid))
    t = np.asarray(t, float)
    t_n = t[valid].max()
    w_level = valid * np.exp(-(t_n - t) / fade)
    shape = getattr(model, "shape_fade_s", None)
    w = w_level if shape is None else valid * np.exp(-(t_n - t) / shape)
    terms = np_terms(table_ext, table_vel, valid.astype(float), model.max_terms)
    f = terms(table_ext, table_vel)
    y = table_int.reshape(len(f), -1)
    m = table_int.shape[1]
    wn = w / w.sum()
    mu = (wn[:, None] * f).sum(0)
    sd = np.sqrt((wn[:, None] * (f - mu) ** 2).sum(0)) + 1e-6
    tau = np.where(valid, (t - t_n) / 60.0, 0.0)
    best = None
    for n in range(1, model.max_terms + 1):
        for ridge in ridges:
            z = ((f - mu) / sd)[:, :n]
            if model.drift:
                z = np.c_[z, tau]
            coef = np_fit(z, y, w, ridge)
            # brute-force leave-one-out (the standardisation and the weights kept from the whole
            # table, as the closed form does)
            real = np.flatnonzero(w > 0)
            sq = []
            for i in real:
                keep = w.copy()
                keep[i] = 0.0
                if np.linalg.matrix_rank(np.c_[z, np.ones(len(z))][keep > 0]) < z.shape[1] + 1 and ridge == 0:
                    sq = None
                    break
                c_i = np_fit(z, y, keep, ridge)
                r = (y[i] - np.r_[z[i], 1.0] @ c_i).reshape(m, 3).mean(0)
                sq.append(w[i] * r @ r)
            score = np.inf if sq is None or len(real) < 2 else np.sqrt(np.sum(sq) / w.sum())
            if best is None or score < best[0]:
                best = (score, n, ridge, coef)
    score, n, ridge, coef = best
    if shape is not None:
        # two time scales: the level (trend, intercept) re-fitted to the terms' residuals under
        # the level weights, ridge on the trend only
        z = ((f - mu) / sd)[:, :n]
        res = y - z @ coef[:n]
        lev = np.c_[tau, np.ones(len(z))] if model.drift else np.ones((len(z), 1))
        r = np.diag([ridge] * (lev.shape[1] - 1) + [0.0])
        coef = np.r_[coef[:n], np.linalg.solve(lev.T @ (w_level[:, None] * lev) + r, lev.T @ (w_level[:, None] * res))]
    zx = ((terms(xs, vs) - mu) / sd)[:, :n]
    if model.drift:
        zx = np.c_[zx, np.zeros(len(zx))]          # the trend at the newest snapshot
    pred = (np.c_[zx, np.ones(len(zx))] @ coef).reshape(len(xs), m, 3)
    return pred, score, n, ridge


# ---- tests --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, k, n", [("lagged", 12, 12), ("lagged", 10, 8), ("lagged_gated", 12, 12)])
def test_matches_numpy_closed_form_and_brute_force_loo(x64, name, k, n):
    """A full table (k = n) and one still filling (k > n: empty slots weigh nothing)."""
    model = make_correlation_model(name, k)
    params = model.default_params()
    t, ext, vel, internal, xs, vs = case(3, n)
    st = model.init(params, snaps_of(t, ext, vel, internal))
    pred = jax.vmap(lambda p, v: model.predict(params, st, External(p, v)))(jnp.asarray(xs), jnp.asarray(vs))
    tab = st.table
    valid = np.arange(k) >= k - n
    want, score, n_terms, ridge = np_lagged(model, params, np.asarray(tab.ext), np.asarray(tab.ext_vel),
                                            np.asarray(tab.internal), valid, xs, vs)
    np.testing.assert_allclose(np.asarray(pred), want, rtol=0, atol=TOL_MM)
    assert float(st.loo_mm) == pytest.approx(score, rel=1e-9)
    assert (int(st.n_terms), float(st.ridge)) == (n_terms, ridge)


def test_recovers_a_known_lag(x64):
    """internal = a e(t - tau) + b exactly (no noise): the model's predictions reproduce it at new
    readings, and leave-one-out picks position and velocity (the lag form), not s alone."""
    tau = 0.4
    model = make_correlation_model("lagged", 10)
    params = model.default_params()._replace(ridges=jnp.asarray([1e-12]))
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0, 40, 10))
    tr = rng.uniform(0, 40, 25)
    a, b = np.array([0.3, 1.2, -0.5]), np.array([4.0, -2.0, 7.0])

    def pair(tt):
        e, e_lag = breathing(tt), breathing(tt - tau)
        p = np.stack([e, 0 * e, 0 * e], 1)
        v = (p - np.stack([e_lag, 0 * e, 0 * e], 1)) / tau
        return p, v, e_lag[:, None] * a + b

    p, v, y = pair(t)
    st = model.init(params, snaps_of(t, p, v, y[:, None, :]))
    px, vx, yx = pair(tr)
    pred = jax.vmap(lambda q, w: model.predict(params, st, External(q, w)))(jnp.asarray(px), jnp.asarray(vx))
    np.testing.assert_allclose(np.asarray(pred)[:, 0], yx, rtol=0, atol=1e-6)
    assert int(st.n_terms) == 2 and float(st.loo_mm) < 1e-6
    # the linear model in e(t) alone cannot: the lag leaves a phase error
    lin = make_correlation_model("linear", 10)
    lst = lin.init(lin.default_params(), snaps_of(t, p, v, y[:, None, :]))
    lin_pred = jax.vmap(lambda q, w: lin.predict(lin.default_params(), lst, External(q, w)))(
        jnp.asarray(px), jnp.asarray(vx))
    assert np.abs(np.asarray(lin_pred)[:, 0] - yx).max() > 0.5


def test_float32_agrees_with_float64():
    t, ext, vel, internal, xs, vs = case(7, 10)
    model = make_correlation_model("lagged", 10)
    out = {}
    for dt in (jnp.float32, jnp.float64):
        with jax.enable_x64(dt is jnp.float64):
            params = jax.tree.map(lambda a: jnp.asarray(a, dt), model.default_params())
            st = jax.jit(model.init)(params, snaps_of(t, ext, vel, internal, dt))
            out[dt] = (np.asarray(jax.vmap(lambda p, v: model.predict(params, st, External(p, v)))(
                jnp.asarray(xs, dt), jnp.asarray(vs, dt)), float), int(st.n_terms), float(st.ridge))
            assert out[dt][0].dtype == np.float64 and st.coef.dtype == dt
    np.testing.assert_allclose(out[jnp.float32][0], out[jnp.float64][0], rtol=0, atol=1e-3)
    assert out[jnp.float32][1] == out[jnp.float64][1]                        # same candidate
    assert out[jnp.float32][2] == pytest.approx(out[jnp.float64][2], rel=1e-6)


def test_gate_and_fast_initialisation(x64):
    """Gated: beam off while the LOO RMSE is above LOO_GATE_MM (noisy snapshots, a table of two)
    or unknown (one snapshot), on for clean ones; ungated: always on."""
    gated, free = make_correlation_model("lagged_gated", 10), make_correlation_model("lagged", 10)
    gp, fp = gated.default_params(), free.default_params()
    assert float(gp.loo_gate_mm) == LOO_GATE_MM and np.isinf(float(fp.loo_gate_mm))
    assert tuple(np.asarray(gp.ridges)) == RIDGES
    reading = External(jnp.asarray([30.0, 0, 0]), jnp.zeros(3))
    for noise, on in ((0.05, True), (3.0, False)):
        t, ext, vel, internal, _, _ = case(11, 10, noise=noise)
        s = snaps_of(t, ext, vel, internal)
        st = gated.init(gp, s)
        assert (float(st.loo_mm) <= LOO_GATE_MM) == on
        assert bool(gated.beam(gp, st, reading)) == on
        assert bool(free.beam(fp, free.init(fp, s), reading))
    one = jax.tree.map(lambda a: a[:1], s)
    st = gated.init(gp, one)
    assert np.isinf(float(st.loo_mm)) and not bool(gated.beam(gp, st, reading))
    pred = gated.predict(gp, st, External(one.ext[0], one.ext_vel[0]))
    np.testing.assert_allclose(np.asarray(pred), np.asarray(one.internal[0]), rtol=0, atol=1e-9)
    # two snapshots: each left-out one is predicted by the other alone (the ridge shrinks every
    # slope to nothing), so the score is their distance, far above the gate
    two = jax.tree.map(lambda a: a[:2], s)
    st = gated.init(gp, two)
    apart = np.linalg.norm(np.asarray(two.internal[1] - two.internal[0]).mean(0))
    assert float(st.loo_mm) == pytest.approx(apart, rel=1e-2) and not bool(gated.beam(gp, st, reading))


def test_fading_weights(x64):
    """fade_s weighs snapshot j by exp(-(t_newest - t_j) / fade_s); empty slots by 0."""
    model = make_correlation_model("lagged", 6)
    params = model.default_params()._replace(fade_s=jnp.asarray(10.0))
    s = Snapshot(jnp.asarray([0.0, 5.0, 20.0]), jnp.zeros((3, 3)), jnp.zeros((3, 3)), jnp.zeros((3, 1, 3)))
    w = np.asarray(model.weights(params, table_from(s, 6)))
    np.testing.assert_allclose(w, [0, 0, 0, np.exp(-2.0), np.exp(-1.5), 1.0], rtol=1e-12)


def test_a_cleared_table_stays_finite(x64):
    """After a detection ``track`` rebuilds from a cleared table (count 0): the state is the fit
    to the slots it still holds, finite (a NaN there would reach the beam-off samples' errors)."""
    from mocomp.models.correlation import clear

    model = make_correlation_model("lagged", 8)
    params = model.default_params()
    t, ext, vel, internal, xs, vs = case(4, 8)
    tab = table_from(snaps_of(t, ext, vel, internal), 8)
    full, cleared = model.rebuild(params, tab), model.rebuild(params, clear(tab))
    at = lambda st: np.asarray(model.predict(params, st, External(jnp.asarray(xs[0]), jnp.asarray(vs[0]))))  # noqa: E731
    np.testing.assert_allclose(at(cleared), at(full), rtol=0, atol=TOL_MM)
    assert np.isfinite(float(cleared.loo_mm))


def test_max_terms_refused_with_range():
    with pytest.raises(ValueError, match=r"max_terms = 7 must be in \[1, 4\]"):
        make_correlation_model("lagged", 5, max_terms=7)
    with pytest.raises(ValueError, match=r"max_terms = 2.0 must be in \[1, 4\]"):
        make_correlation_model("lagged", 5, max_terms=2.0)
    # a flag is a bool, not any truthy value
    with pytest.raises(ValueError, match="lagged: drift = 'no' must be true or false"):
        make_correlation_model("lagged", 5, drift="no")
    with pytest.raises(ValueError, match="lagged: gated = 1 must be true or false"):
        type(make_correlation_model("lagged", 5))(gated=1)


def test_a_table_is_table():
    model = make_correlation_model("lagged", 5)
    t, ext, vel, internal, _, _ = case(1, 6)
    assert isinstance(model.init(model.default_params(), snaps_of(t, ext, vel, internal, jnp.float32)).table, Table)


# ---- the drift model (lagged_drift) -------------------------------------------------------------

def _matches_np_lagged(model, params, k, n, t, ext, vel, internal, xs, vs):
    """The model's predictions, LOO score and chosen candidate at ``xs``/``vs`` after ``init`` on
    the snapshots equal those of ``np_lagged`` (a table of ``k`` slots, ``n`` of them real)."""
    st = model.init(params, snaps_of(t, ext, vel, internal))
    pred = jax.vmap(lambda p, v: model.predict(params, st, External(p, v)))(jnp.asarray(xs), jnp.asarray(vs))
    tab = st.table
    valid = np.arange(k) >= k - n
    want, score, n_terms, ridge = np_lagged(model, params, np.asarray(tab.ext), np.asarray(tab.ext_vel),
                                            np.asarray(tab.internal), valid, xs, vs, t=np.asarray(tab.t))
    np.testing.assert_allclose(np.asarray(pred), want, rtol=0, atol=TOL_MM)
    assert float(st.loo_mm) == pytest.approx(score, rel=1e-9)
    assert (int(st.n_terms), float(st.ridge)) == (n_terms, ridge)
    return pred


@pytest.mark.parametrize("k, n", [(12, 12), (14, 10)])
def test_drift_model_matches_a_numpy_loop(x64, k, n):
    """lagged_drift (fading weights, the local trend in time) against the NumPy loop of its fit:
    a full table and one still filling."""
    model = make_correlation_model("lagged_drift", k)
    params = model.default_params()
    assert model.drift and float(params.fade_s) == DRIFT_FADE_S
    t, ext, vel, internal, xs, vs = case(6, n)
    internal = internal + 0.8 * t[:, None, None] * np.array([0.1, 1.0, -0.3])   # a baseline drift
    pred = _matches_np_lagged(model, params, k, n, t, ext, vel, internal, xs, vs)


@pytest.mark.parametrize("k, n", [(12, 12), (14, 10)])
def test_level_model_matches_a_numpy_loop(x64, k, n):
    """lagged_level (the terms over the FIFO with weights fading over shape_fade_s, the level and
    trend re-fitted to their residuals over fade_s) against the NumPy loop of its two fits, on a drifting baseline with a
    step: a full table and one still filling."""
    model = make_correlation_model("lagged_level", k)
    params = model.default_params()
    assert model.drift and model.shape_fade_s == LEVEL_SHAPE_FADE_S and float(params.fade_s) == LEVEL_FADE_S
    t, ext, vel, internal, xs, vs = case(9, n)
    internal = internal + (0.8 * t + 2.0 * (t > 40))[:, None, None] * np.array([0.1, 1.0, -0.3])
    pred = _matches_np_lagged(model, params, k, n, t, ext, vel, internal, xs, vs)
    # the re-fit matters: the single-time-scale fit (lagged_drift's form, weights over fade_s)
    # predicts otherwise
    one = make_correlation_model("lagged", k, drift=True, fade_s=LEVEL_FADE_S)
    st1 = one.init(one.default_params(), snaps_of(t, ext, vel, internal))
    pred1 = jax.vmap(lambda p, v: one.predict(one.default_params(), st1, External(p, v)))(jnp.asarray(xs), jnp.asarray(vs))
    assert np.abs(np.asarray(pred1) - np.asarray(pred)).max() > 1e-3


def test_shape_fade_refused_with_field_and_range():
    for bad in (0.0, -1.0, True, "x"):
        with pytest.raises(ValueError, match="shape_fade_s"):
            make_correlation_model("lagged", 10, shape_fade_s=bad)


def test_drift_closed_form_linear_trend(x64):
    """internal = a e(t) + b t + c exactly, X-rays every 10 s: once the FIFO is full the drift
    model reproduces the newest X-ray's reading exactly and is b (t - t_n) off at a later t (the
    trend is taken at the newest snapshot, not extrapolated); its slope is b in mm/min.  The
    lagged model without the trend cannot follow it."""
    k = 10
    drift = make_correlation_model("lagged_drift", k)
    plain = make_correlation_model("lagged", k)
    exact = lambda m: m.default_params()._replace(ridges=jnp.asarray([1e-12]))  # noqa: E731
    a, b, c = np.array([0.4, 1.1, -0.6]), np.array([0.02, 0.05, -0.03]), np.array([3.0, -1.0, 5.0])

    def pair(tt):
        e = breathing(tt)
        p = np.stack([e, 0 * e, 0 * e], 1)
        v = (p - np.stack([breathing(tt - 0.4), 0 * e, 0 * e], 1)) / 0.4
        return p, v, e[:, None] * a + tt[:, None] * b + c

    t = 10.0 * np.arange(14)                      # more X-rays than the FIFO holds
    p, v, y = pair(t)
    snaps = snaps_of(t, p, v, y[:, None, :])
    for model, follows in ((drift, True), (plain, False)):
        params = exact(model)
        st = model.init(params, snaps)
        tq = t[-1] + np.array([0.0, 2.5, 6.0, 9.8])
        pq, vq, yq = pair(tq)
        pred = np.asarray(jax.vmap(lambda q, w: model.predict(params, st, External(q, w)))(
            jnp.asarray(pq), jnp.asarray(vq)))[:, 0]
        if follows:
            np.testing.assert_allclose(pred, yq - (tq - t[-1])[:, None] * b, rtol=0, atol=1e-7)
            assert float(st.loo_mm) < 1e-6
            # the drift coefficient (next to the intercept) is the slope in mm per minute
            np.testing.assert_allclose(np.asarray(st.coef)[-2], 60.0 * b, rtol=1e-7)
        else:
            assert np.abs(pred[0] - yq[0]).max() > 0.05


def test_drift_float32_agrees_with_float64():
    t, ext, vel, internal, xs, vs = case(8, 12)
    model = make_correlation_model("lagged_drift", 12)
    out = {}
    for dt in (jnp.float32, jnp.float64):
        with jax.enable_x64(dt is jnp.float64):
            params = jax.tree.map(lambda a: jnp.asarray(a, dt), model.default_params())
            st = jax.jit(model.init)(params, snaps_of(t, ext, vel, internal, dt))
            out[dt] = np.asarray(jax.vmap(lambda p, v: model.predict(params, st, External(p, v)))(
                jnp.asarray(xs, dt), jnp.asarray(vs, dt)), float)
    np.testing.assert_allclose(out[jnp.float32], out[jnp.float64], rtol=0, atol=1e-3)


@pytest.mark.parametrize("fade", [0, -5.0, float("nan"), "45", True, None])
def test_fade_refused_with_field_and_range(fade):
    with pytest.raises(ValueError, match=r"lagged: fade_s = .* must be a number of seconds > 0"):
        make_correlation_model("lagged", 5, fade_s=fade)
