"""The Fourier-series EKF rollout as one fused GPU kernel (Pallas/Triton): state kept on chip.

Same recursion as ``ekf.FourierEKF.step`` (Yuen et al. 2009, Section 4.1.3) and the same
prediction (eq. 5 with every theta_i advanced by i omega k dt); only the schedule differs.  The
XLA version, vmapped and scanned, writes each trace's 18 x 18 covariance to HBM and reads it
back several times per time step (1.3 kB per trace in float32), so it is bound by HBM
bandwidth.  Here one GPU thread owns one trace for the whole rollout: state and covariance
(upper triangle, 171 numbers) stay in registers across time steps, and the only memory traffic
per step is the measurement z and the truth y (8 bytes per trace-step).

The structure of the model is unrolled at trace time: F = I + dt e w^T (e[theta_i] = i, w the
omega unit vector), so F P F^T + Q is P plus terms only on the theta rows/columns; H has a 1 for
c and a 0 for omega; the update is the rank-one ``P- - u u^T / S``.  Covariance entries are kept
for a <= b only, so P stays exactly symmetric.

Measured on one H100 (``mocomp bench predictors --predictors ekf ekf_fused --batch 100000``,
10^5 traces x 1120 steps, float32, m = 8; BENCHMARKS.md): 5.0e9 trace-steps/s against 3.1e8 for
the XLA scan, per-trace RMSEs equal to 6.3e-6 mm; but Triton takes ~120 s
to compile the unrolled kernel, so it is opt-in (``fused = true`` in ``[predictors.ekf]``) and
pays off from about 10^9 trace-steps per compile (the JAX compilation cache keeps it on disk).

Layout: traces on the minor axis (``z``, ``y``: (T, B); state (n, B)), blocks of ``block``
traces per program.  ``interpret=True`` runs the same kernel through JAX on any backend (how the
tests check it on the CPU); compiled, it needs a CUDA GPU.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from .base import state_is_sound
from .ekf import EKFParams, EKFState, FourierEKF


def _pairs(n: int):
    return [(a, b) for a in range(n) for b in range(a, n)]


def _pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def _kernel(par_ref, x_ref, p_ref, z_ref, y_ref, acc_ref, xo_ref, po_ref, *, m: int, n_steps: int,
            horizon: int, dt: float):
    n = 2 * m + 2
    w = m + 1                                   # index of omega
    theta = range(m + 2, n)
    e = [0.0] * n
    for i in range(1, m + 1):
        e[m + 1 + i] = float(i)                 # F = I + dt e w^T
    pairs = _pairs(n)
    index = {ab: k for k, ab in enumerate(pairs)}

    def pidx(a, b):
        return index[(a, b) if a <= b else (b, a)]

    r2 = par_ref[0]
    q = [par_ref[1]] + [par_ref[2]] * m + [par_ref[3]] + [par_ref[4]] * m  # q_c, q_r, q_omega, q_theta
    two_pi = 2.0 * jnp.pi

    def body(t, carry):
        x, p, acc = list(carry[0]), list(carry[1]), carry[2]
        om = x[w]
        # x- = F x: every theta_i advances by i omega dt
        xp = list(x)
        for j in theta:
            xp[j] = x[j] + (dt * e[j]) * om
        if horizon == 1:
            s = [jnp.sin(xp[j]) for j in theta]
            c = [jnp.cos(xp[j]) for j in theta]
            h = xp[0] + sum(xp[1 + i] * s[i] for i in range(m))
            pred = h
        else:
            pred = x[0] + sum(x[1 + i] * jnp.sin(x[m + 2 + i] + (dt * horizon * (i + 1)) * om)
                              for i in range(m))
            s = [jnp.sin(xp[j]) for j in theta]
            c = [jnp.cos(xp[j]) for j in theta]
            h = xp[0] + sum(xp[1 + i] * s[i] for i in range(m))
        err = pred - y_ref[t, :]
        acc = acc + err * err
        # P- = F P F^T + Q = P + dt (e v^T + v e^T) + dt^2 P_ww e e^T + Q, v = P[:, omega]
        v = [p[pidx(a, w)] for a in range(n)]
        pww = v[w]
        pp = list(p)
        for k, (a, b) in enumerate(pairs):
            val = p[k]
            if e[a] or e[b]:
                val = val + dt * (e[a] * v[b] + v[a] * e[b]) + (dt * dt * e[a] * e[b]) * pww
            if a == b:
                val = val + q[a]
            pp[k] = val
        jac = [None] * n                        # H = [1, sin theta_i, 0, r_i cos theta_i]
        for i in range(m):
            jac[1 + i] = s[i]
            jac[m + 2 + i] = xp[1 + i] * c[i]
        u = []
        for a in range(n):
            acc_u = pp[pidx(a, 0)]
            for b in range(1, n):
                if b != w:
                    acc_u = acc_u + pp[pidx(a, b)] * jac[b]
            u.append(acc_u)
        s_inn = r2 + u[0] + sum(jac[b] * u[b] for b in range(1, n) if b != w)
        inv = 1.0 / s_inn
        gain = (z_ref[t, :] - h) * inv
        xn = [xp[a] + u[a] * gain for a in range(n)]
        for j in theta:                         # wrap to [-pi, pi)
            xn[j] = xn[j] - two_pi * jnp.floor((xn[j] + jnp.pi) / two_pi)
        pn = [pp[k] - (u[a] * inv) * u[b] for k, (a, b) in enumerate(pairs)]
        return tuple(xn), tuple(pn), acc

    x0 = tuple(x_ref[a, :] for a in range(n))
    p0 = tuple(p_ref[k, :] for k in range(len(pairs)))
    acc0 = jnp.zeros_like(x0[0])
    x, p, acc = jax.lax.fori_loop(0, n_steps, body, (x0, p0, acc0))
    acc_ref[...] = acc
    for a in range(n):
        xo_ref[a, :] = x[a]
    for k in range(len(pairs)):
        po_ref[k, :] = p[k]


@functools.partial(jax.jit, static_argnames=("ekf", "n_init", "horizon", "block", "interpret", "num_warps"))
def rmse_checked_batch(ekf: FourierEKF, params: EKFParams, z: jax.Array, y: jax.Array, n_init: int,
                       horizon: int, block: int = 128, interpret: bool = False, num_warps: int = 4):
    """(RMSE, sound) per trace of ``z``, ``y`` (B, T): the batched equal of
    ``jax.vmap(models.predictors.rmse_checked)`` for the EKF, through the fused kernel."""
    if ekf.harmonics < 1 or horizon < 1:
        raise ValueError("harmonics and horizon must be >= 1")
    bsz, steps = z.shape
    dtype = z.dtype
    start = n_init - horizon + 1
    n_out = steps - n_init
    state = jax.vmap(lambda zz: ekf.init(params, zz[:start]))(z)
    n = ekf.dim
    pairs = _pairs(n)
    rows_a = jnp.asarray([a for a, _ in pairs])
    rows_b = jnp.asarray([b for _, b in pairs])
    bpad = -(-bsz // block) * block
    npad, kpad, tpad = _pow2(n), _pow2(len(pairs)), _pow2(n_out)

    def lay(a, rows):  # (B, r) -> (rows, bpad), zero padded
        out = jnp.zeros((rows, bpad), dtype)
        return out.at[:a.shape[1], :bsz].set(a.T)

    x0 = lay(state.x, npad)
    p0 = lay(state.cov[:, rows_a, rows_b], kpad)
    zt = lay(z[:, start:start + n_out], tpad)
    yt = lay(y[:, n_init:], tpad)
    par = jnp.zeros((8,), dtype).at[:5].set(jnp.stack([
        params.sigma_r ** 2, params.q_c, params.q_r, params.q_omega, params.q_theta]).astype(dtype))
    col = lambda rows: pl.BlockSpec((rows, block), lambda i: (0, i))  # noqa: E731
    kernel = functools.partial(_kernel, m=ekf.harmonics, n_steps=n_out, horizon=horizon,
                               dt=1.0 / ekf.rate_hz)
    extra = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        extra["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    acc, xo, po = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((bpad,), dtype), jax.ShapeDtypeStruct((npad, bpad), dtype),
                   jax.ShapeDtypeStruct((kpad, bpad), dtype)),
        grid=(bpad // block,),
        in_specs=[pl.BlockSpec((8,), lambda i: (0,)), col(npad), col(kpad), col(tpad), col(tpad)],
        out_specs=(pl.BlockSpec((block,), lambda i: (i,)), col(npad), col(kpad)),
        interpret=interpret, **extra,
    )(par, x0, p0, zt, yt)
    r = jnp.sqrt(acc[:bsz] / n_out)
    x = xo[:n, :bsz].T
    upper = jnp.zeros((bsz, n, n), dtype).at[:, rows_a, rows_b].set(po[:len(pairs), :bsz].T)
    cov = upper + jnp.swapaxes(upper, 1, 2) - jnp.eye(n, dtype=dtype) * jnp.diagonal(upper, axis1=1, axis2=2)[:, None, :]
    sound = jax.vmap(lambda xx, cc: state_is_sound(EKFState(x=xx, cov=cc)))(x, cov)
    return r, jnp.isfinite(r) & sound
