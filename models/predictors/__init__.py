"""The five predictors of Yuen et al. (2009) behind one init/step/predict protocol.

>>> from models.predictors import make_predictor, PREDICTORS
>>> ekf = make_predictor("ekf", rate_hz=28.0, harmonics=8, n_init=280)
>>> params = ekf.default_params()
"""
from __future__ import annotations

from dataclasses import fields

from .ar import ARParams, ARPredictor, ARState
from .base import (Predictor, batch_prediction_table, batch_rmse_checked, prediction_table, rmse, rmse_checked,
                   rollout, rollout_state, scan_steps, state_is_sound)
from .ekf import EKFParams, EKFState, FourierEKF
from .last_cycle import LastCycle, LastCycleParams, LastCycleState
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

# Continuous parameters with their allowed ranges (lo, hi, lo_inclusive, hi_inclusive).
PARAM_RANGES = {
    "ar": {"fading": (0.0, 1.0, False, True)},
    "fading_ar": {"fading": (0.0, 1.0, False, True)},
    "ekf": {"sigma_r": (0.0, 100.0, False, True), "sigma1_sq": (0.0, 1e4, False, True),
            "sigma_omega_sq": (0.0, 100.0, False, True), "q_omega": (0.0, 10.0, True, True),
            "q_c": (0.0, 100.0, True, True), "q_r": (0.0, 100.0, True, True),
            "q_theta": (0.0, 10.0, True, True), "p_theta": (0.0, 10.0, False, True)},
    "wflc": {"mu0": (0.0, 1.0, True, True), "mu1": (0.0, 1.0, True, True),
             "mu_b": (0.0, 1.0, True, True)},
    "last_cycle": {},
}

# Static (shape-determining) options with their allowed integer ranges.
STATIC_RANGES = {
    "ar": {"order": (1, 200)},
    "fading_ar": {"order": (1, 200)},
    "ekf": {"harmonics": (1, 30), "n_init": (16, 100000), "nfft": (0, 1 << 20)},
    "wflc": {"harmonics": (1, 30), "n_init": (16, 100000), "nfft": (0, 1 << 20)},
    "last_cycle": {"n_fft": (16, 100000), "nfft": (0, 1 << 20)},
}


def make_predictor(name: str, rate_hz: float, **static) -> Predictor:
    """Build predictor ``name`` for sample rate ``rate_hz`` with static options ``static``."""
    if name not in PREDICTORS:
        raise KeyError(f"unknown predictor {name!r}; choose one of {sorted(PREDICTORS)}")
    cls, defaults = PREDICTORS[name]
    allowed = {f.name for f in fields(cls)} - {"name", "rate_hz", "default_fading"}
    unknown = set(static) - allowed
    if unknown:
        raise KeyError(f"{name}: unknown option(s) {sorted(unknown)}; allowed {sorted(allowed)}")
    return cls(rate_hz=float(rate_hz), **defaults, **static)


__all__ = [
    "ARParams", "ARPredictor", "ARState", "EKFParams", "EKFState", "FourierEKF", "LastCycle",
    "LastCycleParams", "LastCycleState", "PARAM_RANGES", "PREDICTORS", "Predictor",
    "STATIC_RANGES", "WFLC", "batch_prediction_table", "batch_rmse_checked", "prediction_table", "WFLCParams", "WFLCState", "make_predictor", "rmse", "rmse_checked",
    "rollout_state", "state_is_sound",
    "rollout", "scan_steps",
]
