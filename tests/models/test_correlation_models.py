"""The correlation-model protocol and registry (``models.correlation_models``).

Every registered model is checked against a plain NumPy restatement of its construction on a
small synthetic case, float64: the deformation model of Schweikard et al. (2000)
("Computation of a Deformation Model": closest point on the external polyline, its arc-length
lambda on every internal polyline; or the closest segment's local parameter, the per-segment
variant), the weighted least-squares polynomials of the Synchrony-style comparators, the lagged
models' ridge fits with their brute-force leave-one-out choice, end-exhale gating and the static
plan.  Tolerance: 1e-12 mm, plus for the least-squares fits the
round-off bound of their normal equations, 16 eps kappa max|y| (y: the snapshots' internal
positions and the predictions, which extrapolate; kappa the normal equations' largest condition
number: a dual fit whose branch holds fewer than degree + 1 snapshots leans on the other
branch's weight 1e-3 and is ill-conditioned).  The case covers the three ways a state is made: ``init`` on more
snapshots than the FIFO holds, ``update`` (the earliest dropped), and ``rebuild`` of a table
refilled after a clear (fewer real snapshots than slots).  The same functions are then vmapped
over patients under ``jax.jit`` and compared with the one-patient results.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mocomp
from mocomp.models import resp_comparators
from mocomp.models.correlation import RefitOnFifo, Snapshot, External, Table, clear, push
from mocomp.models.correlation_models import (CORRELATION_MODELS, CorrelationModel, ModelEntry,
                                              make_correlation_model)
from test_lagged_correlation import np_lagged   # the lagged models' NumPy reference (this folder)

NAMES = list(CORRELATION_MODELS)
K = 5          # FIFO size of the case
TOL_MM = 1e-12


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


# ---- the synthetic case ----------------------------------------------------------------------

def make_case(seed, n=12, m=2, n_read=11):
    """``n`` snapshots at random breathing phases (external motion mostly along one axis, two
    internal markers moving nonlinearly with the phase) and ``n_read`` IR readings."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, n)
    off = rng.normal(size=3) * 10.0
    ext = np.stack([8 * np.cos(ph), 2 * np.sin(ph), 0.3 * rng.normal(size=n)], 1) + off
    vel = np.stack([-8 * np.sin(ph), 2 * np.cos(ph), 0.1 * rng.normal(size=n)], 1)
    a, b = rng.normal(size=(2, m, 3)) * [[5.0], [2.0]]
    internal = (np.cos(ph)[:, None, None] * a + np.cos(ph)[:, None, None] ** 2 * b
                + np.sin(ph)[:, None, None] * 0.5 * b + 0.2 * rng.normal(size=(n, m, 3)))
    pr = rng.uniform(0, 2 * np.pi, n_read)
    xs = np.stack([8.5 * np.cos(pr), 2 * np.sin(pr), 0.3 * rng.normal(size=n_read)], 1) + off
    vs = np.stack([-8 * np.sin(pr), 2 * np.cos(pr), np.zeros(n_read)], 1)
    return ext, vel, internal, xs, vs


def to_snaps(ext, vel, internal):
    return Snapshot(jnp.arange(ext.shape[0], dtype=jnp.float64), jnp.asarray(ext), jnp.asarray(vel),
                    jnp.asarray(internal))


def run(model, params, ext, vel, internal, xs, vs):
    """(predictions (3, R, M, 3), beams (3, R)) after init on snapshots 0..6, after update with
    7 and 8, and after rebuilding a cleared table refilled with 9..11."""
    s = to_snaps(ext, vel, internal)
    pick = lambda j: jax.tree.map(lambda a: a[j], s)          # noqa: E731
    st_init = model.init(params, jax.tree.map(lambda a: a[:7], s))
    st_upd = model.update(params, model.update(params, st_init, pick(7)), pick(8))
    tab = clear(st_upd.table)
    for j in (9, 10, 11):
        tab = push(tab, pick(j))
    st_re = model.rebuild(params, tab)

    def at(st):
        ex = External(xs, vs)
        return (jax.vmap(lambda e: model.predict(params, st, e))(ex),
                jax.vmap(lambda e: model.beam(params, st, e))(ex))

    outs = [at(st) for st in (st_init, st_upd, st_re)]
    return jnp.stack([o[0] for o in outs]), jnp.stack([o[1] for o in outs])


# ---- NumPy references --------------------------------------------------------------------------

def np_table(idx, k=K):
    """Slots of the FIFO holding snapshots ``idx`` in order: the last k, the oldest repeated in
    front while fewer are held; and the mask of the real ones."""
    idx = list(idx)[-k:]
    slots = [idx[0]] * (k - len(idx)) + idx
    return np.asarray(slots), np.arange(k) >= k - len(idx)


def np_deformation(ext, internal, x, per_segment):
    best, bi, bmu = np.inf, 0, 0.0
    for i in range(len(ext) - 1):
        d = ext[i + 1] - ext[i]
        mu = 0.0 if d @ d == 0 else min(1.0, max(0.0, (x - ext[i]) @ d / (d @ d)))
        dist = np.linalg.norm(ext[i] + mu * d - x)
        if dist < best:
            best, bi, bmu = dist, i, mu
    if per_segment:
        return internal[bi] + bmu * (internal[bi + 1] - internal[bi])
    lengths = [np.linalg.norm(ext[i + 1] - ext[i]) for i in range(len(ext) - 1)]
    lam = (sum(lengths[:bi]) + bmu * lengths[bi]) / sum(lengths)
    out = []
    for mk in range(internal.shape[1]):
        c = internal[:, mk]
        seg = [np.linalg.norm(c[i + 1] - c[i]) for i in range(len(c) - 1)]
        target, acc = lam * sum(seg), 0.0
        for i in range(len(seg)):
            if acc + seg[i] >= target or i == len(seg) - 1:
                mu = 0.0 if seg[i] == 0 else min(1.0, (target - acc) / seg[i])
                out.append(c[i] + mu * (c[i + 1] - c[i]))
                break
            acc += seg[i]
    return np.asarray(out)


def np_signal(ext, valid, floor=1e-6):
    """Principal axis of the real snapshots' external positions, (axis, mean, scale)."""
    w = valid / valid.sum()
    x = ext - (w[:, None] * ext).sum(0)
    cov = (w[:, None] * x).T @ x + floor * np.eye(3)
    axis = np.linalg.eigh(cov)[1][:, -1]
    axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
    s = ext @ axis
    mean = (w * s).sum()
    return axis, mean, np.sqrt((w * (s - mean) ** 2).sum()) + floor


def np_polyfit(s, y, w, degree, ridge):
    """(coefficients (degree + 1, D) of min sum w (V c - y)^2 + ridge |c|^2, condition number)."""
    v = np.stack([s ** p for p in range(degree + 1)], 1)
    a = v.T @ (w[:, None] * v) + ridge * np.eye(degree + 1)
    return np.linalg.solve(a, v.T @ (w[:, None] * y)), np.linalg.cond(a)


def np_reference(name, params, ext, vel, internal, xs, vs):
    """(predictions, beams) of ``run`` from the NumPy constructions above, and the tolerance
    (mm) that their round-off allows."""
    model = make_correlation_model(name, K)
    p = {k: float(v) for k, v in params._asdict().items() if np.ndim(v) == 0}
    tables = [np_table(range(7)), np_table(range(9)), np_table(range(9, 12))]
    preds, beams, kappa = [], [], 0.0
    for stage, (slots, valid) in enumerate(tables):
        e, v, y = ext[slots], vel[slots], internal[slots]
        if name.startswith("deformation"):
            pr = [np_deformation(e, y, x, model.per_segment) for x in xs]
            bm = [True] * len(xs)
        elif name.startswith("lagged"):
            pr, score, _, _ = np_lagged(model, params, e, v, y, valid, xs, vs, t=slots.astype(float))
            bm = [bool(np.isinf(p["loo_gate_mm"]) or score <= p["loo_gate_mm"])] * len(xs)
        elif name == "none":
            aim = internal[:7].mean(0) if stage < 2 else y[valid].mean(0)   # init plan; kept by update
            pr, bm = [aim] * len(xs), [True] * len(xs)
        else:
            axis, mean, scale = np_signal(e, valid.astype(float))
            s = (e @ axis - mean) / scale
            sx = (xs @ axis - mean) / scale
            if name == "gating":
                sv = np.sort(s[valid])
                lo_s, hi_s, med = sv[0], sv[-1], sv[(valid.sum() - 1) // 2]
                width = p["window"] * (hi_s - lo_s)
                lo, hi = (lo_s, lo_s + width) if med - lo_s <= hi_s - med else (hi_s - width, hi_s)
                inside = valid & (s >= lo) & (s <= hi)
                pr = [y[inside].mean(0)] * len(xs)
                bm = list((sx >= lo) & (sx <= hi))
            else:
                flat = y.reshape(K, -1)
                if model.dual:
                    inhale = v @ axis > 0
                    fits = [np_polyfit(s, flat, valid * np.where(inhale == br, 1.0, p["other_weight"]),
                                       model.degree, p["ridge"]) for br in (False, True)]
                else:
                    fits = [np_polyfit(s, flat, valid.astype(float), model.degree, p["ridge"])] * 2
                coef = [c for c, _ in fits]
                kappa = max(kappa, *(k for _, k in fits))
                if np.isfinite(p["clip_margin"]):
                    pad = p["clip_margin"] * (s[valid].max() - s[valid].min())
                    sx = np.clip(sx, s[valid].min() - pad, s[valid].max() + pad)
                br = (vs @ axis > 0).astype(int) if model.dual else np.zeros(len(xs), int)
                pr = [(sx[r] ** np.arange(model.degree + 1)) @ coef[br[r]] for r in range(len(xs))]
                pr = [q.reshape(y.shape[1:]) for q in pr]
                bm = [True] * len(xs)
        preds.append(np.stack(pr))
        beams.append(np.asarray(bm))
    preds = np.stack(preds)
    scale = max(np.abs(internal).max(), np.abs(preds).max())
    return preds, np.stack(beams), TOL_MM + 16 * np.finfo(float).eps * kappa * scale


# ---- the protocol and the registry ----------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_every_registered_model_follows_the_protocol(name):
    model = make_correlation_model(name, table_size=7)
    assert isinstance(model, CorrelationModel)
    assert model.name == name and model.table_size == 7
    with pytest.raises(Exception):         # static fields: frozen, hashable (a jit static argument)
        model.table_size = 3
    hash(model)
    params = model.default_params()
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(params))
    ext, vel, internal, _, _ = make_case(0)
    state = model.init(params, to_snaps(ext, vel, internal))
    assert isinstance(state[0], Table) and state.table.t.shape == (7,)


@pytest.mark.parametrize("name", NAMES)
def test_refit_models_share_one_init_and_update(name):
    """Models refit from the table at every FIFO change take init/update from RefitOnFifo; the
    static plan (``none``) is the one that does not."""
    cls = CORRELATION_MODELS[name].cls
    shared = cls.init is RefitOnFifo.init and cls.update is RefitOnFifo.update
    assert shared == (name != "none")


def test_registry_entries_and_aliases():
    for name, entry in CORRELATION_MODELS.items():
        assert isinstance(entry, ModelEntry)
        assert entry.doc.strip() and "\n" not in entry.doc
        model = make_correlation_model(name)
        assert all(getattr(model, k) == v for k, v in entry.defaults.items())
        assert resp_comparators.make_estimator(name, 6) == make_correlation_model(name, 6)
    assert resp_comparators.METHODS == tuple(CORRELATION_MODELS)
    assert mocomp.CORRELATION_MODELS is CORRELATION_MODELS
    assert mocomp.make_correlation_model is make_correlation_model


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(KeyError, match="unknown method 'kalman'") as err:
        make_correlation_model("kalman")
    assert all(repr(n) in str(err.value) for n in NAMES)


@pytest.mark.parametrize("size", [1, 0, -3, 2.5, "5", True, None])
def test_table_size_refused_with_field_and_range(size):
    with pytest.raises(ValueError, match=r"table_size = .* must be an integer >= 2"):
        make_correlation_model("linear", size)


def test_options_fixed_by_the_name_or_unknown_are_refused():
    with pytest.raises(KeyError, match=r"linear: unknown option\(s\) \['degree'\] \(degree = 1 fixed by the name\)"):
        make_correlation_model("linear", degree=2)
    with pytest.raises(KeyError, match=r"gating: unknown option\(s\) \['window'\]; allowed \[\]"):
        make_correlation_model("gating", window=0.5)


# ---- the numbers ----------------------------------------------------------------------------------

_jitted = {}


def jitted(name):
    """(model, jit of ``run``, jit of ``run`` vmapped over patients), compiled once per name."""
    if name not in _jitted:
        model = make_correlation_model(name, K)
        one = jax.jit(lambda p, *a: run(model, p, *a))
        many = jax.jit(jax.vmap(lambda p, *a: run(model, p, *a), in_axes=(None, 0, 0, 0, 0, 0)))
        _jitted[name] = (model, one, many)
    return _jitted[name]


@pytest.mark.parametrize("name", NAMES)
def test_matches_numpy_reference(name):
    model, one, _ = jitted(name)
    params = model.default_params()
    case = make_case(1)
    pred, beam = one(params, *map(jnp.asarray, case))
    want_pred, want_beam, tol = np_reference(name, params, *case)
    assert pred.shape == want_pred.shape == (3, 11, 2, 3)
    np.testing.assert_allclose(np.asarray(pred), want_pred, rtol=0, atol=tol)
    np.testing.assert_array_equal(np.asarray(beam), want_beam)
    if name == "gating":                  # the case exercises the gate both ways
        assert want_beam.any() and not want_beam.all()


def test_clip_margin_matches_numpy_reference():
    model, one, _ = jitted("dual_quadratic")
    params = model.default_params()._replace(clip_margin=jnp.asarray(0.05))
    case = make_case(2)
    pred, _ = one(params, *map(jnp.asarray, case))
    want, _, tol = np_reference("dual_quadratic", params, *case)
    np.testing.assert_allclose(np.asarray(pred), want, rtol=0, atol=tol)
    free, _, _ = np_reference("dual_quadratic", model.default_params(), *case)
    assert np.abs(free - want).max() > 1e-3          # some readings lie beyond the clip


@pytest.mark.parametrize("name", NAMES)
def test_vmap_over_patients_under_jit_matches_one_by_one(name):
    model, one, many = jitted(name)
    params = model.default_params()
    cases = [make_case(10 + b) for b in range(3)]
    stacked = [jnp.asarray(np.stack(parts)) for parts in zip(*cases)]
    pred, beam = many(params, *stacked)
    assert pred.shape == (3, 3, 11, 2, 3) and beam.shape == (3, 3, 11)
    for b, case in enumerate(cases):
        p1, b1 = one(params, *map(jnp.asarray, case))
        tol = np_reference(name, params, *case)[2]      # batched solves round differently
        np.testing.assert_allclose(np.asarray(pred[b]), np.asarray(p1), rtol=0, atol=tol)
        np.testing.assert_array_equal(np.asarray(beam[b]), np.asarray(b1))
