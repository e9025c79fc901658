"""EKF on the time-varying Fourier series (Yuen et al. 2009, Section 4.1.3), as a package.

* ``model``: ``FourierEKF``, ``EKFParams``, ``EKFState`` and the equations (the XLA filter);
* ``covariance``: the fused kernels' layout (``cov_upper`` / ``cov_from_upper``, ``noise_vector``);
* ``gpu``: the fused GPU kernel (Pallas/Triton); ``cpu``: the fused CPU kernel (C++ through the
  XLA FFI, ``cpu.cc`` beside its loader);
* ``dispatch``: which kernel runs the ``"kernel"`` backend of the batch functions.

Imports run one way: covariance, model -> gpu, cpu -> dispatch (the kernels are imported lazily,
so importing the package needs neither Pallas nor a compiler).
"""
from .covariance import cov_from_upper, cov_upper, noise_vector
from .model import LOCK_S, LOCK_TOL, EKFParams, EKFState, FourierEKF, lost_lock, wrap_angle

__all__ = ["LOCK_S", "LOCK_TOL", "EKFParams", "EKFState", "FourierEKF", "cov_from_upper", "cov_upper", "lost_lock", "noise_vector", "wrap_angle"]
