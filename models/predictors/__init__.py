"""The five predictors of Yuen et al. (2009) behind one init/step/predict protocol.

>>> from mocomp.models.predictors import make_predictor, PREDICTORS
>>> ekf = make_predictor("ekf", rate_hz=28.0, harmonics=8, n_init=280)
>>> params = ekf.default_params()

Every predictor class declares its options (static fields, flags, params with ranges and tuning
transforms) in ``options()``; ``option_specs(name)`` reads them for a registry name.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import fields
from typing import Mapping

from .ar import ARParams, ARPredictor, ARState
from .base import (BACKENDS, Predictor, batch_prediction_table, batch_rmse_checked, check_backend,
                   prediction_table, rmse, rmse_checked, rollout, rollout_state, scan_steps, state_is_sound)
from .ekf import EKFParams, EKFState, FourierEKF
from .last_cycle import LastCycle, LastCycleParams, LastCycleState
from .options import OptionSpec
from .wflc import WFLC, WFLCParams, WFLCState

# name -> (class, defaults that distinguish it).  The AR and fading AR filters are one estimator
# with different fading factors (Section 4.1.2).
PREDICTORS = {
    "ar": (ARPredictor, {"name": "ar", "default_fading": 1.0}),
    "fading_ar": (ARPredictor, {"name": "fading_ar", "default_fading": 0.985}),
    "ekf": (FourierEKF, {"name": "ekf"}),
    "wflc": (WFLC, {"name": "wflc"}),
    "last_cycle": (LastCycle, {"name": "last_cycle"}),
}


def option_specs(name: str) -> dict[str, OptionSpec]:
    """{option: OptionSpec} of registry predictor ``name`` (its class's ``options()``)."""
    if name not in PREDICTORS:
        raise KeyError(f"unknown predictor {name!r}; choose one of {sorted(PREDICTORS)}")
    return dict(PREDICTORS[name][0].options())


def run_flags(name: str) -> dict[str, str]:
    """{flag: backend} of ``name``'s run options: flags that pick a batch backend and are no
    field of the model (the EKF's ``fused`` -> ``"kernel"``)."""
    return {k: s.backend for k, s in option_specs(name).items() if s.backend is not None}


def backend_for(name: str, options: Mapping | tuple) -> str:
    """The batch backend that ``name``'s options (a mapping or (key, value) pairs, e.g. a
    config's static options) ask for: the backend of a true run flag, else ``"xla"``."""
    opts = dict(options)
    chosen = [b for k, b in run_flags(name).items() if opts.get(k)]
    return chosen[0] if chosen else "xla"


def make_predictor(name: str, rate_hz: float, **static) -> Predictor:
    """Build predictor ``name`` for sample rate ``rate_hz`` with static options ``static``.

    Run flags (``run_flags``: the EKF's ``fused``) are accepted and left out of the model: they
    choose the backend of the batch functions, ``backend_for(name, static)``.
    """
    if name not in PREDICTORS:
        raise KeyError(f"unknown predictor {name!r}; choose one of {sorted(PREDICTORS)}")
    cls, defaults = PREDICTORS[name]
    run = run_flags(name)
    allowed = ({f.name for f in fields(cls)} - {"name", "rate_hz", "default_fading"}) | set(run)
    unknown = set(static) - allowed
    if unknown:
        raise KeyError(f"{name}: unknown option(s) {sorted(unknown)}; allowed {sorted(allowed)}")
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, numbers.Real) or not 0 < rate_hz < math.inf:
        raise ValueError(f"{name}: rate_hz = {rate_hz!r} must be a finite number > 0 (Hz)")
    specs = option_specs(name)
    for key, value in static.items():
        spec = specs.get(key)
        if spec is None:
            continue
        typed = isinstance(value, bool) if spec.kind == "flag" else (
            isinstance(value, numbers.Integral) and not isinstance(value, bool))
        if not typed or not spec.admits(value):
            what = "true or false" if spec.kind == "flag" else f"an integer in {spec.describe()}"
            raise ValueError(f"{name}: {key} = {value!r} must be {what}")
    model = cls(rate_hz=float(rate_hz), **defaults, **{k: v for k, v in static.items() if k not in run})
    if backend_for(name, static) == "kernel":  # a run flag the model cannot honour: refused here
        reason = getattr(model, "kernel_refusal", lambda: None)()
        if reason:
            raise ValueError(reason)
    return model


def __getattr__(attr: str):
    # the fused kernels' modules under their former names (loaded on first use: Pallas, compiler)
    if attr in ("ekf_cpu", "ekf_kernel"):
        import importlib

        return importlib.import_module({"ekf_cpu": ".ekf.cpu", "ekf_kernel": ".ekf.gpu"}[attr], __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


__all__ = [
    "ARParams", "ARPredictor", "ARState", "BACKENDS", "EKFParams", "EKFState", "FourierEKF", "LastCycle",
    "LastCycleParams", "LastCycleState", "OptionSpec", "PREDICTORS", "Predictor", "WFLC", "WFLCParams",
    "WFLCState", "backend_for", "batch_prediction_table", "batch_rmse_checked", "check_backend",
    "make_predictor", "option_specs", "prediction_table", "rmse", "rmse_checked", "rollout",
    "rollout_state", "run_flags", "scan_steps", "state_is_sound",
]
