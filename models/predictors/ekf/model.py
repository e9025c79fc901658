"""EKF on the time-varying Fourier series (Yuen et al. 2009, Section 4.1.3; Parker & Anderson 1990).

Model, eq. (5):  y(t) = c(t) + sum_{i=1..m} r_i(t) sin(theta_i(t)),  theta_i = i * int(omega) + phi_i.
State x = [c, r_1..r_m, omega, theta_1..theta_m] (2m + 2 entries); random walk in c, r_i, omega,
phi_i, so x(t + dt) = F x(t) + mu with F = I except F[theta_i, omega] = i dt.

Recursion (Section 4.1.3):
    P- = F P F^T + Q,  S = sigma_R^2 + H P- H^T,  K = P- H^T / S,
    x  = F x + K (z - h(F x)),  P = (I - K H) P-,
    H  = [1, sin theta_i, 0, r_i cos theta_i] evaluated at F x.

Initialisation: FFT peak (Hamming window, 0.5-2.5 Hz) of the first N measurements, least squares
of eq. (6), then P(T|T) = diag[sigma_R^2/N, sigma_1^2, sigma_1^2/2^2, .., sigma_1^2/m^2, sigma_w^2,
0.02 rad^2, ..]; Q diagonal, 1e-4 everywhere except q_omega.  Any history after the first N
samples is filtered by ``step``.

Numerics: P is symmetrised after every update and theta is wrapped to [-pi, pi) (h and H are
2*pi-periodic in theta, so wrapping changes nothing but float32 resolution over long runs).  The
update ``P = P- - u u^T / S`` (u = P- H^T) is (I - K H) P- written without the asymmetric product.

Re-locking (an option, off by default: ``relock_every = 0``): the EKF linearises h about its own
phase, so a rate estimate that has drifted far from the heart rate (a skipped or extra beat, a fast
rate change) is not pulled back -- the filter keeps a wrong omega and predicts out of phase
("lost lock").  With ``relock_every = K > 0`` the filter keeps the last ``relock_window = W``
measurements and, every K samples, applies the paper's rate estimate to them (the Hamming-windowed
in-band FFT peak w_dft of Section 4.1.3, ``spectral.dominant_frequency``).  Where
|omega - w_dft| > ``relock_tol_pct`` / 100 * w_dft it re-initialises exactly as at the start (least squares of
eq. (6) on the W samples at w_dft, P(T|T) as above with N = W); otherwise the state is untouched.
The fused kernels do not implement it and refuse it (``dispatch``).

Why the filter loses lock on RR-modulated traces (measured, ``experiments/fig11_ablation.py``):
not a slow drift but a *subharmonic* lock.  Within the first second after the start
(sigma_w^2 = 1, q_omega = 5e-3 of Figs. 9B / 11) the first innovations move omega by 20-50 % and the
filter settles at omega/2, omega/3 or omega/4: there its harmonics 2, 4, 6, 8 (3, 6, ...) fit the
signal's 1st-4th, a stable fixed point of the linearised update (omega x 2 is not: it loses the
fundamental).  On the five Fig. 11 synthetic subjects (40 trials each, ``fig11_ablation`` part E)
all 47 lost trials sit at or below omega/2 over the evaluated span (median ratio: 23 in 0.4-0.6,
24 below 0.4) and every one first left the 10 % band within 0.4 s of the filter's start.  So the
check needs a tolerance above the in-band FFT's own error on a 3-5 s window of a variable rate and
below the nearest subharmonic (50 %): ``relock_tol_pct = 30`` (the default) with ``relock_every = 14``,
``relock_window = 140`` (the default), chosen on synthetic subjects + nsr2db (300 trials each, the lowest
worst-subject lost-lock rate) and checked on nsrdb_nn (``experiments/fig11_ablation.py`` part C;
10 % re-starts the filter on ordinary FFT errors: synthetic subject 2's RMSE 1.41 -> 2.92 mm).
What still loses lock on the real records is a window with an irregular beat or a fast rate
change (a missed or removed beat, a pause, a premature beat, a slowing to half the rate within two
beats: part D): omega swings far from the rate for 2-4 s until a check re-initialises it.

Batch backends: ``"xla"`` (the vmapped scan of ``step``) and ``"kernel"`` (the fused kernels of
this package, ``gpu`` and ``cpu``, chosen by ``dispatch``); the backend is an argument of
``models.predictors.batch_rmse_checked`` / ``batch_prediction_table``, not part of the model.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from ..base import scan_steps
from ..options import OptionSpec, flag, param, static
from ..spectral import dominant_frequency, fourier_lstsq, harmonic_init


class EKFParams(NamedTuple):
    sigma_r: jax.Array         # measurement noise std sigma_R (mm)
    sigma1_sq: jax.Array       # sigma_1^2, initial amplitude variance of the 1st harmonic (mm^2)
    sigma_omega_sq: jax.Array  # sigma_w^2, initial heart-rate variance ((rad/s)^2)
    q_omega: jax.Array         # process noise of omega ((rad/s)^2)
    q_c: jax.Array             # process noise of the offset c (mm^2)
    q_r: jax.Array             # process noise of each amplitude r_i (mm^2)
    q_theta: jax.Array         # process noise of each phase theta_i (rad^2)
    p_theta: jax.Array         # initial phase variance (rad^2), 0.02 in the paper


class EKFState(NamedTuple):
    x: jax.Array  # (2m+2,)
    cov: jax.Array  # (2m+2, 2m+2)
    buf: jax.Array | None = None    # (W,) last W measurements, oldest first (re-locking only)
    count: jax.Array | None = None  # int32 samples absorbed since the last rate check (re-locking only)


def wrap_angle(theta: jax.Array) -> jax.Array:
    return jnp.mod(theta + jnp.pi, 2.0 * jnp.pi) - jnp.pi


@dataclass(frozen=True)
class FourierEKF:
    """Extended Kalman filter on an m-harmonic time-varying Fourier series."""

    harmonics: int = 8
    n_init: int = 280
    rate_hz: float = 28.0
    nfft: int = 4096  # zero-padded FFT length of the rate search (0: bare N-point FFT)
    structured: bool = True  # O(n^2) predict exploiting F = I + dt e_theta e_omega^T (else dense)
    relock_every: int = 0  # K: rate check every K samples (0: off, the paper's filter)
    relock_window: int = 140  # W: samples of the rate check and of the re-initialisation (5 s)
    relock_tol_pct: int = 30  # re-initialise where |omega - w_dft| > tol_pct / 100 * w_dft
    name: str = "ekf"

    backends: ClassVar[tuple[str, ...]] = ("xla", "kernel")

    @classmethod
    def options(cls) -> dict[str, OptionSpec]:
        """Static options, flags and the params of ``EKFParams`` with their ranges (Section 4.1.3)."""
        return {
            "harmonics": static(1, 30, "m, harmonics of eq. (5)"),
            "n_init": static(16, 100000, "N, samples of the FFT + least-squares start"),
            "nfft": static(0, 1 << 20, "zero-padded FFT length of the rate search (0: N points)"),
            "structured": flag("O(n^2) structured F P F^T (false: the dense product)"),
            "relock_every": static(0, 100000, "K, samples between in-band FFT rate checks (0: off)"),
            "relock_window": static(16, 100000, "W, samples of the rate check / re-initialisation"),
            "relock_tol_pct": static(1, 100, "rate difference (% of w_dft) that re-initialises"),
            "fused": flag("run batches through the fused kernel (GPU: Triton, CPU: C++)", backend="kernel"),
            "sigma_r": param(0.0, 100.0, False, True, "log", "measurement noise std sigma_R (mm)"),
            "sigma1_sq": param(0.0, 1e4, False, True, "log", "initial variance of r_1 (mm^2)"),
            "sigma_omega_sq": param(0.0, 100.0, False, True, "log", "initial variance of omega ((rad/s)^2)"),
            "q_omega": param(0.0, 10.0, True, True, "log", "process noise of omega ((rad/s)^2)"),
            "q_c": param(0.0, 100.0, True, True, "log", "process noise of c (mm^2)"),
            "q_r": param(0.0, 100.0, True, True, "log", "process noise of each r_i (mm^2)"),
            "q_theta": param(0.0, 10.0, True, True, "log", "process noise of each theta_i (rad^2)"),
            "p_theta": param(0.0, 10.0, False, True, "log", "initial phase variance (rad^2)"),
        }

    def default_params(self) -> EKFParams:
        f = jnp.asarray
        return EKFParams(sigma_r=f(1.3), sigma1_sq=f(2.0), sigma_omega_sq=f(0.11),
                         q_omega=f(1e-3), q_c=f(1e-4), q_r=f(1e-4), q_theta=f(1e-4),
                         p_theta=f(0.02))

    def min_history(self) -> int:
        return max(self.n_init, self.relock_window) if self.relock_every else self.n_init

    def __post_init__(self):
        if self.relock_every and self.relock_window > self.n_init:
            raise ValueError(f"ekf: relock_window = {self.relock_window} exceeds n_init = {self.n_init}; "
                             f"allowed 16 <= relock_window <= n_init")
        if self.relock_every < 0:
            raise ValueError(f"ekf: relock_every = {self.relock_every}; allowed >= 0 (0: off)")

    def kernel_refusal(self) -> str | None:
        """Why the fused kernels cannot run this filter (None: they can)."""
        if self.relock_every:
            return (f"ekf: relock_every = {self.relock_every} is not implemented in the fused kernels; "
                    f"set fused = false (the XLA filter) or relock_every = 0")
        return None

    @property
    def dim(self) -> int:
        return 2 * self.harmonics + 2

    def _harm(self, dtype):
        return jnp.arange(1, self.harmonics + 1, dtype=dtype)

    def init_from_samples(self, params: EKFParams, z: jax.Array) -> EKFState:
        """x(T|T) and P(T|T) from exactly N samples (the FFT + least-squares start)."""
        omega, c0, a, b = harmonic_init(z, self.harmonics, self.rate_hz, self.nfft)
        state = self.state_from_fit(params, z.shape[0], omega, c0, a, b)
        if not self.relock_every:
            return state
        return state._replace(buf=z[-self.relock_window:], count=jnp.zeros((), jnp.int32))

    def state_from_fit(self, params: EKFParams, n: int, omega, c0, a, b) -> EKFState:
        """x(T|T) and P(T|T) from the rate and the least-squares coefficients of N = n samples."""
        m, dtype = self.harmonics, c0.dtype
        x = jnp.concatenate([c0[None], jnp.sqrt(a * a + b * b), omega[None], jnp.arctan2(b, a)])
        i = self._harm(dtype)
        p_diag = jnp.concatenate([
            (params.sigma_r ** 2 / n)[None].astype(dtype),
            (params.sigma1_sq / i ** 2).astype(dtype),
            jnp.asarray(params.sigma_omega_sq, dtype)[None],
            jnp.full((m,), params.p_theta, dtype),
        ])
        return EKFState(x=x.astype(dtype), cov=jnp.diag(p_diag))

    def init(self, params: EKFParams, history: jax.Array) -> EKFState:
        state = self.init_from_samples(params, history[:self.n_init])
        rest = history[self.n_init:]
        if rest.shape[0] == 0:
            return state
        return scan_steps(self, params, state, rest)[0]

    def transition(self, dtype) -> jax.Array:
        """F(dt): identity with F[theta_i, omega] = i dt."""
        m, n = self.harmonics, self.dim
        f_mat = jnp.eye(n, dtype=dtype)
        rows = m + 2 + jnp.arange(m)
        return f_mat.at[rows, m + 1].set(self._harm(dtype) / self.rate_hz)

    def process_noise(self, params: EKFParams, dtype) -> jax.Array:
        m = self.harmonics
        return jnp.concatenate([
            jnp.asarray(params.q_c, dtype)[None], jnp.full((m,), params.q_r, dtype),
            jnp.asarray(params.q_omega, dtype)[None], jnp.full((m,), params.q_theta, dtype)])

    def measurement(self, x: jax.Array):
        """h(x) from eq. (5) and its Jacobian H."""
        m = self.harmonics
        r, theta = x[1:m + 1], x[m + 2:]
        s, c = jnp.sin(theta), jnp.cos(theta)
        h = x[0] + jnp.sum(r * s)
        jac = jnp.concatenate([jnp.ones((1,), x.dtype), s, jnp.zeros((1,), x.dtype), r * c])
        return h, jac

    def _propagate(self, params: EKFParams, state: EKFState):
        """x- = F x and P- = F P F^T + Q.

        Structured form: F = I + dt e w^T with w the unit vector of omega and e[theta_i] = i, so
        F P F^T = P + dt (e v^T + v e^T) + dt^2 P_ww e e^T with v = P w (the omega column):
        O(n^2) instead of two dense O(n^3) products; equal to rounding (tested).
        """
        dtype = state.x.dtype
        q = self.process_noise(params, dtype)
        if not self.structured:
            f_mat = self.transition(dtype)
            return f_mat @ state.x, f_mat @ state.cov @ f_mat.T + jnp.diag(q)
        m, dt = self.harmonics, 1.0 / self.rate_hz
        e = jnp.zeros((self.dim,), dtype).at[m + 2:].set(self._harm(dtype))
        v = state.cov[:, m + 1]
        x_pred = state.x + (dt * state.x[m + 1]) * e
        p_pred = (state.cov + dt * (jnp.outer(e, v) + jnp.outer(v, e))
                  + (dt * dt * v[m + 1]) * jnp.outer(e, e) + jnp.diag(q))
        return x_pred, p_pred

    def step(self, params: EKFParams, state: EKFState, z: jax.Array) -> EKFState:
        x_pred, p_pred = self._propagate(params, state)
        h, jac = self.measurement(x_pred)
        u = p_pred @ jac
        s = params.sigma_r ** 2 + jac @ u
        x = x_pred + u * ((z - h) / s)
        cov = p_pred - jnp.outer(u, u) / s
        cov = 0.5 * (cov + cov.T)
        m = self.harmonics
        x = x.at[m + 2:].set(wrap_angle(x[m + 2:]))
        if not self.relock_every:
            return EKFState(x=x, cov=cov)
        return self.relock(params, EKFState(x=x, cov=cov, buf=jnp.concatenate([state.buf[1:], z[None]]),
                                            count=state.count + 1))

    def rate_check(self, buf: jax.Array, omega: jax.Array):
        """(w_dft, re-initialise?): the in-band FFT peak of ``buf`` (Section 4.1.3's rate estimate)
        and whether ``omega`` lies more than ``relock_tol_pct`` % away from it."""
        w_dft = dominant_frequency(buf, self.rate_hz, nfft=self.nfft)
        return w_dft, jnp.abs(omega - w_dft) > (self.relock_tol_pct / 100.0) * w_dft

    def relock(self, params: EKFParams, state: EKFState) -> EKFState:
        """Every ``relock_every`` samples: the rate check of ``rate_check`` on the buffer, and where
        it fails the start of Section 4.1.3 (eq. (6) at w_dft, P(T|T)) on the buffer's samples."""
        m = self.harmonics
        due = state.count >= self.relock_every

        def check(st: EKFState):
            w_dft, off = self.rate_check(st.buf, st.x[m + 1])
            c0, a, b = fourier_lstsq(st.buf, w_dft, m, 1.0 / self.rate_hz)
            fresh = self.state_from_fit(params, self.relock_window, w_dft, c0, a, b)
            return jnp.where(off, fresh.x, st.x), jnp.where(off, fresh.cov, st.cov)

        # A branch, not a select: ``count`` starts as a constant and depends on nothing else, so
        # under vmap it stays unbatched and the FFT + least squares run only every K samples
        # (``mocomp bench predictors`` row ekf_relock; tests/models/test_ekf_relock.py).
        x, cov = jax.lax.cond(due, check, lambda st: (st.x, st.cov), state)
        return EKFState(x=x, cov=cov, buf=state.buf, count=jnp.where(due, 0, state.count).astype(jnp.int32))

    def kernel_rmse_checked(self, params: EKFParams, z: jax.Array, y: jax.Array, n_init: int,
                            horizon: int):
        """Per-trace (RMSE, sound) of a batch through the fused kernel (``dispatch``), or None
        where none applies (dense reference, no kernel for this machine)."""
        from . import dispatch  # the kernels import this module: reached at call time only

        return dispatch.rmse_checked_batch(self, params, z, y, n_init, horizon)

    def kernel_prediction_table(self, params: EKFParams, z: jax.Array, n0: int, k_max: int):
        """``base.prediction_table`` of every trace of ``z`` (B, T) through the fused kernel, or
        None where none applies (as ``kernel_rmse_checked``)."""
        from . import dispatch

        return dispatch.prediction_table_batch(self, params, z, n0, k_max)

    def rate_track(self, params: EKFParams, z: jax.Array, n0: int) -> jax.Array:
        """omega(t|t) after absorbing each of ``z[n0:]`` (started on ``z[:n0]``): (len(z) - n0,)."""
        state = self.init(params, z[:n0])
        m = self.harmonics

        def body(s, zz):
            s = self.step(params, s, zz)
            return s, s.x[m + 1]

        return jax.lax.scan(body, state, z[n0:])[1]

    def predict(self, params: EKFParams, state: EKFState, k: int) -> jax.Array:
        """y(t + k dt) = h(F^k x): every theta_i advances by i * omega * k * dt."""
        m = self.harmonics
        x = state.x
        theta = x[m + 2:] + self._harm(x.dtype) * x[m + 1] * (k / self.rate_hz)
        return x[0] + jnp.sum(x[1:m + 1] * jnp.sin(theta))


LOCK_TOL, LOCK_S = 0.10, 2.0  # lost lock: rate estimate > 10 % off the true rate for > 2 s


def lost_lock(omega_hat: jax.Array, omega_true: jax.Array, rate_hz: float, tol: float = LOCK_TOL,
              max_s: float = LOCK_S) -> jax.Array:
    """True where the rate estimate stays more than ``tol`` (relative) away from the true
    instantaneous rate for more than ``max_s`` seconds (more than ``max_s * rate_hz`` consecutive
    samples) anywhere along the last axis; batched over leading axes."""
    off = jnp.abs(omega_hat - omega_true) > tol * omega_true

    def body(run, o):
        run = jnp.where(o, run + 1, 0)
        return run, run

    _, runs = jax.lax.scan(body, jnp.zeros(off.shape[:-1], jnp.int32), jnp.moveaxis(off, -1, 0))
    return jnp.max(runs, axis=0) > max_s * rate_hz
