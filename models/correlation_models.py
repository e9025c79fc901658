"""The respiratory correlation models behind one protocol, and their registry.

>>> from mocomp.models.correlation_models import CORRELATION_MODELS, make_correlation_model
>>> model = make_correlation_model("deformation", table_size=5)
>>> params = model.default_params()

A correlation model maps an external (infrared) reading to the positions of the internal
markers, fitted to the FIFO of X-ray snapshots (Schweikard et al. 2000, "Computation of a
Deformation Model" and "Practical Improvements").  Like the cardiac predictors
(``models.predictors.base.Predictor``) it is a frozen dataclass of *static* options and pure
functions over pytrees:

    rebuild(params, table)            -> state     fit to a FIFO table (``correlation.Table``)
    init(params, snapshots)           -> state     the fit to the last ``table_size`` snapshots
    update(params, state, snapshot)   -> state     push a new X-ray pair into the FIFO and refit
    predict(params, state, external)  -> (M, 3)    internal marker positions (mm)
    beam(params, state, external)     -> ()        bool, beam on (gating turns it off)

``params`` is a NamedTuple of array leaves (``default_params()``), so ``jax.vmap`` runs any
model over patients and parameter grids; every state carries the FIFO ``table`` first, which
``correlation.track`` / ``track_stream`` push and clear.  Models refit from the whole table at
every FIFO change take ``init`` and ``update`` from ``correlation.RefitOnFifo`` (written once).
"""
from __future__ import annotations

import operator
from dataclasses import fields
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax

from .correlation import BeamAlwaysOn, DeformationModel, External, RefitOnFifo, Snapshot, Table
from .lagged_correlation import DRIFT_FADE_S, LEVEL_FADE_S, LEVEL_SHAPE_FADE_S, LaggedLinearModel
from .resp_comparators import Gating, NoCompensation, PolynomialModel


@runtime_checkable
class CorrelationModel(Protocol):
    """The protocol above.  ``table_size``: FIFO snapshots (K, five in the paper); ``name``: the
    registry name."""

    table_size: int
    name: str

    def default_params(self) -> NamedTuple: ...

    def rebuild(self, params: Any, table: Table) -> Any: ...

    def init(self, params: Any, snapshots: Snapshot) -> Any: ...

    def update(self, params: Any, state: Any, snap: Snapshot) -> Any: ...

    def predict(self, params: Any, state: Any, external: External) -> jax.Array: ...

    def beam(self, params: Any, state: Any, external: External) -> jax.Array: ...


class ModelEntry(NamedTuple):
    """A registry entry: the class, the static fields that distinguish this name, a line of doc."""

    cls: type
    defaults: dict
    doc: str


# name -> (class, defaults that distinguish it, doc).  The order is the studies' order of methods.
CORRELATION_MODELS: dict[str, ModelEntry] = {
    "deformation": ModelEntry(DeformationModel, {"per_segment": False},
                              "Schweikard et al. (2000): closest point on the external polyline, "
                              "its arc-length lambda on every internal polyline"),
    "deformation_segment": ModelEntry(DeformationModel, {"per_segment": True},
                                      "variant: the closest segment and its local parameter "
                                      "carried to the same segment of each internal polyline"),
    "linear": ModelEntry(PolynomialModel, {"degree": 1, "dual": False},
                         "Synchrony-style: internal linear in the projected external signal"),
    "quadratic": ModelEntry(PolynomialModel, {"degree": 2, "dual": False},
                            "Synchrony-style: internal quadratic in the projected external signal"),
    "dual_linear": ModelEntry(PolynomialModel, {"degree": 1, "dual": True},
                              "linear, separate inhale and exhale fits (hysteresis)"),
    "dual_quadratic": ModelEntry(PolynomialModel, {"degree": 2, "dual": True},
                                 "quadratic, separate inhale and exhale fits (hysteresis)"),
    "lagged": ModelEntry(LaggedLinearModel, {"gated": False},
                         "state-augmented linear in the external position and velocity (the lag "
                         "form), terms and ridge chosen online by leave-one-out over the FIFO"),
    "lagged_gated": ModelEntry(LaggedLinearModel, {"gated": True},
                               "lagged, beam on only while its leave-one-out RMSE over the FIFO "
                               "<= loo_gate_mm (1.5 mm a priori)"),
    "lagged_drift": ModelEntry(LaggedLinearModel, {"gated": False, "drift": True, "fade_s": DRIFT_FADE_S},
                               "lagged with a local linear trend in time (the internal-external "
                               "baseline drift, taken at the newest snapshot) and snapshot weights "
                               "fading over 45 s (both chosen on a tuning subset of the real pairs)"),
    "lagged_level": ModelEntry(LaggedLinearModel, {"gated": False, "drift": True, "fade_s": LEVEL_FADE_S,
                                                   "shape_fade_s": LEVEL_SHAPE_FADE_S},
                               "lagged_drift on two time scales: the terms fitted over the FIFO "
                               "(weights fading over 150 s), the level and trend re-fitted to their "
                               "residuals over 20 s (chosen on a tuning subset of the real pairs)"),
    "gating": ModelEntry(Gating, {},
                         "amplitude gating at end-exhale: beam fixed, on inside the window"),
    "none": ModelEntry(NoCompensation, {},
                       "no compensation: beam always on at the initialisation snapshots' mean"),
}


def make_correlation_model(name: str, table_size: int = 5, **options) -> CorrelationModel:
    """Correlation model ``name`` of ``CORRELATION_MODELS`` over a FIFO of ``table_size`` (>= 2)
    snapshots; ``options`` set the class's other static fields (those the name does not fix)."""
    if name not in CORRELATION_MODELS:
        raise KeyError(f"unknown method {name!r}: no correlation model of that name; "
                       f"choose one of {list(CORRELATION_MODELS)}")
    cls, defaults, _ = CORRELATION_MODELS[name]
    try:
        k = operator.index(table_size)
    except TypeError:
        k = None
    if k is None or isinstance(table_size, bool) or k < 2:
        raise ValueError(f"{name}: table_size = {table_size!r} must be an integer >= 2 "
                         "(FIFO snapshots; five in the paper)")
    allowed = {f.name for f in fields(cls)} - {"name", "table_size"} - set(defaults)
    unknown = set(options) - allowed
    if unknown:
        fixed = sorted(unknown & set(defaults))
        why = f" ({', '.join(f'{f} = {defaults[f]!r}' for f in fixed)} fixed by the name)" if fixed else ""
        raise KeyError(f"{name}: unknown option(s) {sorted(unknown)}{why}; allowed {sorted(allowed)}")
    return cls(table_size=k, name=name, **defaults, **options)


__all__ = [
    "BeamAlwaysOn", "CORRELATION_MODELS", "CorrelationModel", "ModelEntry", "RefitOnFifo",
    "make_correlation_model",
]
