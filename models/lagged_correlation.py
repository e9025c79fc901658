"""State-augmented linear correlation models with an online, leave-one-out choice of their terms.

Schweikard et al. (2000), "Computation of a Deformation Model": the internal marker positions
are a function of the external (IR) reading, fitted to the FIFO of X-ray snapshots ("Practical
Improvements": the earliest snapshot is dropped when a new X-ray pair arrives and the model is
rebuilt).  The paper's piecewise-linear curves cannot tell inhale from exhale at the same
external position -- the hysteresis of its Introduction ("inhalation can result in a curve
motion that differs from the exhalation curve").  This model augments the external state with its
recent past:

    internal(t) = A [s(t), s(t - tau), 1]                                    (lag form)
                = A' [s(t), s'(t), 1]      s'(t) = (s(t) - s(t - tau)) / tau  (velocity form)

(the two forms span the same functions: ``External.vel`` is the backward difference of the IR
signal over the study's velocity window tau), optionally with the quadratic terms s^2 and
s s' of the Synchrony-style polynomial models (amplitude nonlinearity; phase-dependent
hysteresis).  s is the external centre of mass projected on the principal direction of the
table's snapshots (``resp_comparators.principal_projection``), s' the velocity on that axis.

Fit (every FIFO change): weighted ridge least squares on the standardised terms (intercept not
penalised), closed form

    c = (A^T W A + R)^-1 A^T W Y,          R = diag(ridge, ..., ridge, 0)

Online choice of the model (never from evaluation samples): every candidate -- the nested term
sets ``TERMS[:n]`` for n = 1..``max_terms`` crossed with the ``ridges`` grid -- is fitted to the
same table, and the one with the smallest weighted leave-one-out RMSE over the table's snapshots
is used.  The leave-one-out residual of snapshot i has the closed form r_i / (1 - h_ii), h_ii =
w_i a_i^T (A^T W A + R)^-1 a_i (the hat matrix of the ridge fit; Golub, Heath & Wahba 1979);
it is taken on the target (the centre of mass of the internal markers), the quantity the studies
score.  A candidate with h_ii >= 1 - 1e-6 for some snapshot (more terms than the snapshots
support) has an infinite score, so a table that is still filling picks the smaller models
("fast initialisation": fit with the snapshots available, grow to the FIFO size).

Beam check (``gated``): the beam is on only while the chosen model's leave-one-out RMSE over the
FIFO is at most ``loo_gate_mm`` (default ``LOO_GATE_MM`` = 1.5 mm, fixed a priori: 1.5 times the
about 1 mm correlation error that Synchrony reports clinically).  Ungated (``gated = False``), the
beam is never turned off by the model.  Fading (``fade_s``, default inf = none, the FIFO is the
only forgetting, as in the paper): snapshot weights exp(-age / fade_s).

Drift (``drift = True``, registry name ``lagged_drift``): the internal-external baseline wanders
over minutes (the IntERAct pairs: the residual of one fit to a whole recording is mostly slower
than 20 s), and a FIFO of equally weighed snapshots lags behind it.  The drift model adds a local
linear trend in time to the design and fades the snapshot weights (``fade_s``):

    internal(t) = A [s(t), s'(t), 1] + b (t - t_n),     weights exp(-(t_n - t_j) / fade_s)

with t_n the newest snapshot's time and (t - t_n) in minutes (``DRIFT_UNIT_S``), unstandardised
and penalised by the same ridge as the other terms.  The prediction takes the trend at t = t_n:
the fitted level at the newest X-ray, free of the lag a weighted mean of the table has on a
trend (the end point of a local linear fit), and no extrapolation of the slope into the interval
that follows (the protocol's ``External`` carries no time; on the tuning pairs below extrapolating
it was worse).  So a pair with internal = a e(t) + b t + c exactly is predicted exactly at the
newest X-ray and b (t - t_n) off at t: the test's closed form.

Level (``shape_fade_s`` set, registry name ``lagged_level``): two time scales.  The dense
reference (``experiments/resp_ceiling.py``, results/resp_correlation_ceiling.md) shows the
relation changing within tens of seconds, faster than a FIFO of X-rays 10 s apart can follow with
all of its coefficients.  So the terms (gain on s, s') are fitted, as above, over the FIFO with
weights exp(-age / ``shape_fade_s``) -- many snapshots for the shape -- and then the level alone
(intercept, and the trend with ``drift``) is re-fitted by weighted least squares to the residuals
of the terms under the short weights exp(-age / ``fade_s``) -- few snapshots for one or two
numbers:

    c = argmin sum_j w_j^shape |y_j - A c|^2,   then   [b, c_0] = argmin sum_j w_j^level |y_j - A_terms c_terms - b tau_j - c_0|^2

(ridge on b, none on c_0).  The leave-one-out choice of terms and ridge scores the first fit.
Settings chosen on the tuning pairs (below) by ``experiments/resp_level_grid.py``, with the
correlation study's recommendation rule (lowest mean RMSE over the tuning five, each pair's
RMSE the mean over the study's X-ray offsets): drift on, ``fade_s`` = ``LEVEL_FADE_S`` = 20 s and
``shape_fade_s`` = ``LEVEL_SHAPE_FADE_S`` = 150 s (of 10/20/30/45 s and inf/150 s, with and
without drift), FIFO 30 (results/resp_correlation_level_grid.md; the best five candidates'
tuning means lie within 0.02 mm of each other).  Its terms weigh the whole FIFO (150 s fades
them by e^-3 only after 450 s), so its memory (``experiments.correlate.first_beam_snapshots``)
is the full FIFO, or the snapshots of an initialisation stage before it.

Design choices of the drift model, made on a tuning subset of the real pairs only: the shared
IntERAct LARK set (9 pairs after removing the duplicate, sorted by name) split by position --
even positions (1.Mean_motion_1_092, 3.High_complexity_102, 5.Mean_complexity_high_motion_113,
Test_motion_101, Test_motion_112) tune, odd positions (2.Medium_complexity_093,
4.Mean_motion_2_111, Test_motion_091, Test_motion_103) are held out.  Chosen on the tuning five
(X-ray every 10 s, detection off): the trend evaluated at t_n (not extrapolated), ``fade_s`` =
``DRIFT_FADE_S`` = 45 s (of 20, 30, 45, 60, 90 s) and a FIFO of 30 snapshots (of 10-40; the
fading makes the older ones weigh little).  The other ridge/term choices are the lagged model's.

All functions are pure JAX over NamedTuple pytrees (vmappable, jit-able); the float32 default
and float64 agree to the round-off of the normal equations (tests/models/test_lagged_correlation).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .correlation import External, RefitOnFifo, Table, valid_mask
from .resp_comparators import Projection, principal_projection, signal

#: The candidate terms, in the order they enter (nested sets ``TERMS[:n]``).
TERMS = ("s", "s_vel", "s^2", "s*s_vel")

#: Ridge grid (on standardised terms; units of snapshot weight) searched by leave-one-out.
RIDGES = (1e-3, 1e-2, 1e-1, 1.0)

#: Beam check of the gated model: leave-one-out RMSE over the FIFO at most this (mm).
LOO_GATE_MM = 1.5

#: 1 - h_ii below this: the snapshot is fitted exactly, its leave-one-out residual is unknown.
HAT_MARGIN = 1e-6

#: Forgetting time constant (s) of the drift model's snapshot weights (chosen on the tuning pairs).
DRIFT_FADE_S = 45.0

#: Level and terms time constants (s) of the two-time-scale model (``lagged_level``; chosen on the
#: tuning pairs by experiments/resp_level_grid.py, results/resp_correlation_level_grid.csv).
LEVEL_FADE_S = 20.0
LEVEL_SHAPE_FADE_S = 150.0

#: Unit (s) of the drift term's time: minutes, so its slope is mm/min, of the order of the others.
DRIFT_UNIT_S = 60.0


class LaggedParams(NamedTuple):
    ridges: jax.Array       # (R,) ridge candidates
    fade_s: jax.Array       # () forgetting time constant of the snapshot weights (inf: none)
    loo_gate_mm: jax.Array  # () beam on while the chosen model's LOO RMSE <= this (inf: always)


class LaggedState(NamedTuple):
    table: Table
    proj: Projection
    mean: jax.Array     # (F,) weighted mean of each term over the table
    scale: jax.Array    # (F,) its weighted standard deviation (plus a floor)
    coef: jax.Array     # (F + 1 [+ 1], M * 3) of the chosen candidate (masked terms zero), [drift,]
    #                     intercept last
    loo_mm: jax.Array   # () its leave-one-out RMSE of the target over the table (inf: none)
    n_terms: jax.Array  # () int32 terms of the chosen candidate
    ridge: jax.Array    # () its ridge


def raw_terms(proj: Projection, pos: jax.Array, vel: jax.Array, n: int) -> jax.Array:
    """(..., n) the first ``n`` of ``TERMS`` for positions/velocities (..., 3)."""
    s = signal(proj, pos)
    v = (vel @ proj.axis) / proj.scale
    return jnp.stack([s, v, s * s, s * v], axis=-1)[..., :n]


def weighted_standardise(f: jax.Array, w: jax.Array, floor: float = 1e-6):
    """(mean (F,), scale (F,)) of the columns of ``f`` (K, F) under weights ``w`` (K,)."""
    wn = w / jnp.sum(w)
    mean = jnp.sum(wn[:, None] * f, axis=0)
    scale = jnp.sqrt(jnp.sum(wn[:, None] * (f - mean) ** 2, axis=0)) + floor
    return mean, scale


def design(f: jax.Array, mean: jax.Array, scale: jax.Array, mask: jax.Array) -> jax.Array:
    """(..., F + 1) standardised terms with the masked-out ones zero, and the intercept 1."""
    z = (f - mean) / scale * mask
    return jnp.concatenate([z, jnp.ones(z.shape[:-1] + (1,), z.dtype)], axis=-1)


def with_drift(a: jax.Array, tau: jax.Array) -> jax.Array:
    """(..., F + 2) the design ``a`` (..., F + 1) with the drift column ``tau`` (...,) before its
    intercept."""
    tau = jnp.broadcast_to(tau, a.shape[:-1]).astype(a.dtype)
    return jnp.concatenate([a[..., :-1], tau[..., None], a[..., -1:]], axis=-1)


def drift_time(table: Table, w: jax.Array) -> jax.Array:
    """(K,) (t_j - t_n) / ``DRIFT_UNIT_S`` of each slot, t_n the newest weighed (``w`` > 0) one's
    time; 0 for the empty slots."""
    t_n = jnp.max(jnp.where(w > 0, table.t, -jnp.inf))
    return jnp.where(w > 0, (table.t - t_n) / DRIFT_UNIT_S, 0.0)


def ridge_fit_loo(a: jax.Array, y: jax.Array, w: jax.Array, ridge, mask: jax.Array):
    """Weighted ridge fit and its leave-one-out residuals (closed form).

    ``a`` (K, F + 1) design, ``y`` (K, D), ``w`` (K,) weights (0: empty slot), ``mask`` (F,)
    terms in use (a masked term has a zero column and a unit diagonal: coefficient 0).  Returns
    (coef (F + 1, D), LOO residuals (K, D), 1 - h (K,))."""
    diag = jnp.concatenate([jnp.where(mask > 0, ridge, 1.0), jnp.zeros((1,), a.dtype)])
    aw = a * w[:, None]
    g = aw.T @ a + jnp.diag(diag.astype(a.dtype))
    ginv_at = jnp.linalg.solve(g, a.T)                    # (F + 1, K)
    coef = ginv_at @ (w[:, None] * y)
    h = w * jnp.einsum("kf,fk->k", a, ginv_at)
    one_minus_h = 1.0 - h
    res = (y - a @ coef) / jnp.maximum(one_minus_h, HAT_MARGIN)[:, None]
    return coef, res, one_minus_h


def loo_rmse(res_target: jax.Array, w: jax.Array, one_minus_h: jax.Array) -> jax.Array:
    """Weighted leave-one-out RMSE (mm) of the target over the real slots (``w`` > 0); inf when
    some real slot is fitted exactly (1 - h_ii < ``HAT_MARGIN``) or fewer than 2 are real."""
    real = w > 0
    exact = jnp.any(real & (one_minus_h < HAT_MARGIN))
    mse = jnp.sum(w * jnp.sum(res_target ** 2, axis=-1)) / jnp.sum(w)
    return jnp.where(exact | (jnp.sum(real) < 2), jnp.inf, jnp.sqrt(mse))


@dataclass(frozen=True)
class LaggedLinearModel(RefitOnFifo):
    """Internal = A [terms of s(t), s'(t), 1] over the FIFO, the terms and the ridge chosen by
    leave-one-out on the table (module docstring).  ``max_terms``: the largest nested term set
    (1: linear in s alone; 2: position and velocity, the lag form; 4: with s^2 and s s');
    ``gated``: the beam check on the leave-one-out RMSE; ``drift``: the local linear trend in
    time (taken at the newest snapshot); ``fade_s``: the default of ``LaggedParams.fade_s``
    (> 0 s, inf: no forgetting); ``shape_fade_s`` (None: off): two time scales (module
    docstring, "Level"), the terms weighed over ``shape_fade_s`` and the level (intercept, and
    the trend with ``drift``) re-fitted to their residuals over ``fade_s``."""

    max_terms: int = 2
    gated: bool = False
    drift: bool = False
    fade_s: float = float("inf")
    shape_fade_s: float | None = None
    table_size: int = 5
    name: str = "lagged"

    def __post_init__(self):
        for flag in ("gated", "drift"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{self.name}: {flag} = {getattr(self, flag)!r} must be true or false")
        if isinstance(self.max_terms, bool) or not isinstance(self.max_terms, int) \
                or not 1 <= self.max_terms <= len(TERMS):
            raise ValueError(f"{self.name}: max_terms = {self.max_terms!r} must be in [1, {len(TERMS)}]")
        fade = self.fade_s
        if isinstance(fade, bool) or not isinstance(fade, (int, float)) or not fade > 0:
            raise ValueError(f"{self.name}: fade_s = {self.fade_s!r} must be a number of seconds > 0 "
                             "(inf: no forgetting)")
        sf = self.shape_fade_s
        if sf is not None and (isinstance(sf, bool) or not isinstance(sf, (int, float)) or not sf > 0):
            raise ValueError(f"{self.name}: shape_fade_s = {sf!r} must be a number of seconds > 0 "
                             "(inf: the terms weigh every FIFO snapshot alike), or absent (one time scale)")

    def default_params(self) -> LaggedParams:
        return LaggedParams(ridges=jnp.asarray(RIDGES), fade_s=jnp.asarray(float(self.fade_s)),
                            loo_gate_mm=jnp.asarray(LOO_GATE_MM if self.gated else jnp.inf))

    def weights(self, params: LaggedParams, table: Table, fade_s=None) -> jax.Array:
        """(K,) snapshot weights: 0 for empty slots, exp(-age / fade_s) for the real ones
        (``fade_s`` default: ``params.fade_s``).  A cleared table (``count`` 0, after a detected
        patient motion) still holds its last snapshots: they are all weighed (as the deformation
        model uses them), so its state stays finite while the beam is off and the FIFO refills."""
        k = table.t.shape[0]
        valid = valid_mask(table._replace(count=jnp.where(table.count == 0, k, table.count)))
        valid = valid.astype(table.ext.dtype)
        age = jnp.max(jnp.where(valid > 0, table.t, -jnp.inf)) - table.t
        fade = params.fade_s if fade_s is None else fade_s
        return valid * jnp.exp(-jnp.maximum(age, 0.0) / fade)

    def relevel(self, coef: jax.Array, a: jax.Array, y: jax.Array, w: jax.Array, ridge) -> jax.Array:
        """``coef`` with its level rows (the trend with ``drift``, and the intercept) re-fitted by
        weighted ridge least squares (``ridge`` on the trend, none on the intercept) to the
        residuals y - (terms part of a) coef under the weights ``w``."""
        n_level = 2 if self.drift else 1
        nt = a.shape[1] - n_level
        res = y - a[:, :nt] @ coef[:nt]
        lev = a[:, nt:]
        diag = jnp.concatenate([jnp.full((n_level - 1,), ridge, a.dtype), jnp.zeros((1,), a.dtype)])
        g = (lev * w[:, None]).T @ lev + jnp.diag(diag)
        return coef.at[nt:].set(jnp.linalg.solve(g, (lev * w[:, None]).T @ res))

    def rebuild(self, params: LaggedParams, table: Table) -> LaggedState:
        f_n = self.max_terms
        k = table.t.shape[0]
        proj = principal_projection(table._replace(count=jnp.where(table.count == 0, k, table.count)))
        w_level = self.weights(params, table)
        w = w_level if self.shape_fade_s is None else self.weights(
            params, table, jnp.asarray(self.shape_fade_s, table.ext.dtype))
        f = raw_terms(proj, table.ext, table.ext_vel, f_n)
        mean, scale = weighted_standardise(f, w)
        y = table.internal.reshape(table.internal.shape[0], -1)
        m = table.internal.shape[1]
        tau = drift_time(table, w)

        def full_design(mask):
            a = design(f, mean, scale, mask)
            return with_drift(a, tau) if self.drift else a

        def candidate(n, ridge):
            mask = (jnp.arange(f_n) < n).astype(f.dtype)
            a = full_design(mask)
            if self.drift:
                mask = jnp.concatenate([mask, jnp.ones((1,), f.dtype)])
            coef, res, omh = ridge_fit_loo(a, y, w, ridge, mask)
            res_target = res.reshape(-1, m, 3).mean(axis=1)
            return coef, loo_rmse(res_target, w, omh)

        ns = jnp.repeat(jnp.arange(1, f_n + 1), params.ridges.shape[0])
        rs = jnp.tile(params.ridges, f_n)
        coefs, scores = jax.vmap(candidate)(ns, rs)
        best = jnp.argmin(scores)      # ties (all inf while filling): the first, s alone
        coef = coefs[best]
        if self.shape_fade_s is not None:
            # the chosen candidate's level re-fitted over fade_s (its unused terms have zero
            # coefficients, so the design with every term gives the same residuals)
            coef = self.relevel(coef, full_design(jnp.ones((f_n,), f.dtype)), y, w_level, rs[best])
        return LaggedState(table, proj, mean, scale, coef, scores[best],
                           ns[best].astype(jnp.int32), rs[best])

    def predict(self, params: LaggedParams, state: LaggedState, external: External) -> jax.Array:
        f = raw_terms(state.proj, external.pos, external.vel, self.max_terms)
        a = design(f, state.mean, state.scale, jnp.ones_like(state.mean))
        if self.drift:
            a = with_drift(a, jnp.zeros((), a.dtype))     # the trend at the newest snapshot
        return (a @ state.coef).reshape(state.table.internal.shape[1:])

    def beam(self, params: LaggedParams, state: LaggedState, external: External) -> jax.Array:
        return jnp.isinf(params.loo_gate_mm) | (state.loo_mm <= params.loo_gate_mm)
