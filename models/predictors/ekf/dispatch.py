"""Which fused kernel runs a batch of EKF rollouts (the ``"kernel"`` backend of
``models.predictors.batch_rmse_checked`` / ``batch_prediction_table``).

On a GPU the Pallas/Triton kernel (``gpu``); on a CPU the C++ kernel (``cpu``) where it compiled
(without a working compiler it warns once and the caller runs XLA); the dense reference form
(``structured = false``) and other platforms have none.  Imports run one way:
``covariance``, ``model`` -> ``gpu``, ``cpu`` -> ``dispatch``.
"""
from __future__ import annotations

import jax

from .model import EKFParams, FourierEKF


def kernel_module(ekf: FourierEKF):
    """The kernel module (``gpu`` or ``cpu``) that applies to ``ekf`` here, or None.

    The kernels hold no re-locking (``relock_every > 0``): such a filter is refused, not run
    without it."""
    reason = ekf.kernel_refusal()
    if reason:
        raise ValueError(reason)
    if not ekf.structured:
        return None
    platform = jax.default_backend()
    if platform == "gpu":
        from . import gpu

        return gpu
    if platform == "cpu":
        from . import cpu

        return cpu if cpu.available() else None
    return None


def rmse_checked_batch(ekf: FourierEKF, params: EKFParams, z: jax.Array, y: jax.Array, n_init: int,
                       horizon: int):
    """Per-trace (RMSE, sound) through ``kernel_module(ekf)``, or None where none applies."""
    kernel = kernel_module(ekf)
    return None if kernel is None else kernel.rmse_checked_batch(ekf, params, z, y, n_init, horizon)


def prediction_table_batch(ekf: FourierEKF, params: EKFParams, z: jax.Array, n0: int, k_max: int):
    """``base.prediction_table`` of every trace through ``kernel_module(ekf)``, or None."""
    kernel = kernel_module(ekf)
    return None if kernel is None else kernel.prediction_table_batch(ekf, params, z, n0, k_max)
