"""The Fourier-series EKF rollout as one fused GPU kernel (Pallas/Triton): state kept on chip.

Same recursion as ``model.FourierEKF.step`` (Yuen et al. 2009, Section 4.1.3) and the same
prediction (eq. 5 with every theta_i advanced by i omega k dt); only the schedule differs.  Two
kernels share the unrolled step (``_Unrolled``): ``rmse_checked_batch`` (a sweep's per-trace RMSE
at one horizon, ``base.rmse_checked``) and ``prediction_table_batch`` (predictions 1..k_max
samples ahead after every measurement, ``base.prediction_table``, the servo's predictive stage).  The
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
the XLA scan, per-trace RMSEs equal to 6.3e-6 mm.  It is opt-in (``fused = true`` in
``[predictors.ekf]``): cold, its compile (17-22 s on one H200) pays from about 6e9 trace-steps;
the JAX compilation cache keeps it on disk.

Where the compile went.  The kernel used to read and write its state row by row: 576 loads and
stores in its Triton IR at m = 8 (``mocomp bench fused --ir``).  Triton's coalescing pass
(``TritonGPUCoalesce``) costs about the number of memory operations times the size of the
program: 98.6 % of a 10.6 s Triton
compile at m = 4 (Triton 3.9 on a CPU, ``mocomp bench fused --ir --triton-cpu``), and on one H200
the m = 8 kernel spent 132 of its 136 s in XLA's Triton stage before LLVM's 2.9 s and ptxas' 0.7 s
(``mocomp bench fused --timers``, results/bench/h200/lease3).  Now each state array is one load
and one store (``io="block"``: the rows are taken from the loaded block by masked sums and put
back by selects, ``_unstack`` / ``_stack``; bitwise the same arithmetic as ``io="rows"``, which is
kept for the measurement): the compile fell to 21.6 s at 5.70e9 trace-steps/s (was 140.7 s at
5.86e9 on another H200; results/bench/h200/lease3, lease4).  Taking sin/cos by the branch-free
polynomial (``trig="poly"``) changed nothing there, so the default stays ``libdevice``.  The
unrolled step is ~3200 Triton ops with 190 loop-carried (128,) tensors; at 255 registers per
thread ptxas spills ~0.6-1 kB.

Layout: traces on the minor axis (``z``, ``y``: (T, B); state (n, B)), blocks of ``block``
traces per program.  ``interpret=True`` runs the same kernel through JAX on any backend (how the
tests check it on the CPU); compiled, it needs a CUDA GPU.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from ..base import state_is_sound
from .covariance import cov_from_upper, cov_upper, noise_vector
from .model import EKFParams, EKFState, FourierEKF


def _pairs(n: int):
    return [(a, b) for a in range(n) for b in range(a, n)]


def _pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


TRIG = ("libdevice", "poly")                       # how the kernels take sin / cos (_Unrolled.sincos)
DEFAULT_TRIG = "libdevice"
_PI_HI = 3.140625
_PI_MID = 3.141592653589793 - _PI_HI               # exact in float64
_PI_LO = 1.2246467991473532e-16                    # pi - float64(pi)


def _poly_sincos(a):
    """(sin a, cos a) by reduction to r = a - q pi in [-pi/2, pi/2] (q = round(a / pi), pi split
    in three parts so that q times the first is exact) and Taylor polynomials in r, signs (-1)^q: straight-line
    arithmetic, no branch and no Payne-Hanek slow path (libdevice's ``sinf`` inlines one per call).
    Truncation error at |r| = pi/2: float32 (sin to r^11, cos to r^12) 5.7e-8 / 6.4e-9, float64
    (to r^21 / r^20) 1.2e-18 / 1.8e-17, below each type's round-off; measured against NumPy's
    float64 sin/cos on [-60, 60] rad (tests/models/test_ekf_kernel.py): 1.9e-7 in float32 (jnp.sin:
    3e-8), 3.3e-16 in float64.  The states' angles are wrapped to [-pi, pi) and advanced by at most
    a few cycles, so q stays small and the reduction exact to a few ulp."""
    wide = a.dtype == jnp.float64
    q = jnp.floor(a * (1.0 / jnp.pi) + 0.5)
    r = (a - q * _PI_HI) - q * _PI_MID           # pi = _PI_HI (8 bits: q * _PI_HI exact) + _PI_MID + _PI_LO
    if wide:
        r = r - q * _PI_LO
    r2 = r * r
    n_s, n_c = (11, 11) if wide else (6, 7)        # terms: sin r^1..r^(2 n_s - 1), cos r^0..r^(2 n_c - 2)
    s = 1.0
    for k in range(n_s - 1, 0, -1):                # Horner in r^2: 1 - r^2/(2*3) (1 - r^2/(4*5) (...))
        s = 1.0 - r2 * (1.0 / ((2 * k) * (2 * k + 1))) * s
    c = 1.0
    for k in range(n_c - 1, 0, -1):
        c = 1.0 - r2 * (1.0 / ((2 * k - 1) * (2 * k))) * c
    sign = 1.0 - 2.0 * (q - 2.0 * jnp.floor(0.5 * q))
    return sign * (r * s), sign * c


class _Unrolled:
    """The EKF recursion on per-entry values (one per trace of a block), unrolled at trace time.

    ``x`` is a list of the n state entries, ``p`` of the covariance's upper triangle (``pairs``
    order).  Used inside the Pallas kernels; every operation is elementwise over the block."""

    def __init__(self, m: int, dt: float, par_ref, trig: str = "libdevice"):
        if trig not in TRIG:
            raise ValueError(f"trig must be one of {TRIG}, not {trig!r}")
        self.m, self.dt, self.n, self.trig = m, dt, 2 * m + 2, trig
        self.w = m + 1                                   # index of omega
        self.theta = range(m + 2, self.n)
        self.e = [0.0] * self.n
        for i in range(1, m + 1):
            self.e[m + 1 + i] = float(i)                 # F = I + dt e w^T
        self.pairs = _pairs(self.n)
        self.index = {ab: k for k, ab in enumerate(self.pairs)}
        self.r2 = par_ref[0]
        self.q = [par_ref[1]] + [par_ref[2]] * m + [par_ref[3]] + [par_ref[4]] * m  # q_c, q_r, q_omega, q_theta

    def sincos(self, a):
        if self.trig == "poly":
            return _poly_sincos(a)
        return jnp.sin(a), jnp.cos(a)

    def sin(self, a):
        return self.sincos(a)[0] if self.trig == "poly" else jnp.sin(a)

    def pidx(self, a, b):
        return self.index[(a, b) if a <= b else (b, a)]

    def predict(self, x, k: int):
        """h(F^k x): every theta_i advanced by i omega k dt (eq. 5)."""
        m, om = self.m, x[self.w]
        return x[0] + sum(x[1 + i] * self.sin(x[m + 2 + i] + (self.dt * k * (i + 1)) * om) for i in range(m))

    def step(self, x, p, z):
        """One predict + update with measurement ``z``; returns (x, p, h(F x))."""
        m, n, dt, w, e, pairs = self.m, self.n, self.dt, self.w, self.e, self.pairs
        om = x[w]
        xp = list(x)                            # x- = F x: every theta_i advances by i omega dt
        for j in self.theta:
            xp[j] = x[j] + (dt * e[j]) * om
        s, c = zip(*(self.sincos(xp[j]) for j in self.theta))
        h = xp[0] + sum(xp[1 + i] * s[i] for i in range(m))
        # P- = F P F^T + Q = P + dt (e v^T + v e^T) + dt^2 P_ww e e^T + Q, v = P[:, omega]
        v = [p[self.pidx(a, w)] for a in range(n)]
        pww = v[w]
        pp = list(p)
        for k, (a, b) in enumerate(pairs):
            val = p[k]
            if e[a] or e[b]:
                val = val + dt * (e[a] * v[b] + v[a] * e[b]) + (dt * dt * e[a] * e[b]) * pww
            if a == b:
                val = val + self.q[a]
            pp[k] = val
        jac = [None] * n                        # H = [1, sin theta_i, 0, r_i cos theta_i]
        for i in range(m):
            jac[1 + i] = s[i]
            jac[m + 2 + i] = xp[1 + i] * c[i]
        u = []
        for a in range(n):
            acc_u = pp[self.pidx(a, 0)]
            for b in range(1, n):
                if b != w:
                    acc_u = acc_u + pp[self.pidx(a, b)] * jac[b]
            u.append(acc_u)
        s_inn = self.r2 + u[0] + sum(jac[b] * u[b] for b in range(1, n) if b != w)
        inv = 1.0 / s_inn
        gain = (z - h) * inv
        xn = [xp[a] + u[a] * gain for a in range(n)]
        two_pi = 2.0 * jnp.pi
        for j in self.theta:                    # wrap to [-pi, pi)
            xn[j] = xn[j] - two_pi * jnp.floor((xn[j] + jnp.pi) / two_pi)
        pn = [pp[k] - (u[a] * inv) * u[b] for k, (a, b) in enumerate(pairs)]
        return xn, pn, h


STATE_IO = ("block", "rows")   # how the kernels read and write the state (_load_state / _store_state)
DEFAULT_STATE_IO = "block"


def _unstack(block, n: int):
    """The first ``n`` rows of a loaded (R, B) block as (B,) values: masked sums over the rows
    (elementwise and one reduction each; Triton has no row extraction of a register tensor)."""
    row = jax.lax.broadcasted_iota(jnp.int32, block.shape, 0)
    return tuple(jnp.sum(jnp.where(row == a, block, 0.0), axis=0) for a in range(n))


def _stack(values, rows: int):
    """(B,) values as the first rows of an (rows, B) block (zeros below): selects, no memory op."""
    shape = (rows, values[0].shape[0])
    row = jax.lax.broadcasted_iota(jnp.int32, shape, 0)
    out = jnp.zeros(shape, values[0].dtype)
    for a, v in enumerate(values):
        out = jnp.where(row == a, v[None, :], out)
    return out


def _load_state(f: _Unrolled, x_ref, p_ref, io: str = DEFAULT_STATE_IO):
    """The state's n entries and the covariance's upper triangle, one (B,) value each.  ``io``
    "block": one load per array and the rows taken from the registers (``_unstack``); "rows": one
    load per row.  Both give the same values; "block" keeps the kernel's memory operations at a
    handful, which Triton's coalescing pass needs: its cost grows with the number of loads and
    stores times the program's size (by rows: 576 memory ops in the Triton IR at m = 8, 15 by block;
    98.6 % of a 10.6 s Triton compile at m = 4 went to that pass)."""
    if io == "rows":
        return tuple(x_ref[a, :] for a in range(f.n)), tuple(p_ref[k, :] for k in range(len(f.pairs)))
    return _unstack(x_ref[...], f.n), _unstack(p_ref[...], len(f.pairs))


def _store_state(f: _Unrolled, x, p, xo_ref, po_ref, io: str = DEFAULT_STATE_IO):
    if io == "rows":
        for a in range(f.n):
            xo_ref[a, :] = x[a]
        for k in range(len(f.pairs)):
            po_ref[k, :] = p[k]
        return
    xo_ref[...] = _stack(x, xo_ref.shape[0])
    po_ref[...] = _stack(p, po_ref.shape[0])


def _rmse_kernel(par_ref, x_ref, p_ref, z_ref, y_ref, acc_ref, xo_ref, po_ref, *, m: int, n_steps: int,
                 horizon: int, dt: float, trig: str, io: str):
    """Squared prediction errors at ``horizon`` summed over the rollout (``base.rollout``)."""
    f = _Unrolled(m, dt, par_ref, trig)

    def body(t, carry):
        x, p, acc = carry
        pred = f.predict(x, horizon) if horizon > 1 else None
        xn, pn, h = f.step(x, p, z_ref[t, :])
        err = (h if horizon == 1 else pred) - y_ref[t, :]
        return tuple(xn), tuple(pn), acc + err * err

    x0, p0 = _load_state(f, x_ref, p_ref, io)
    x, p, acc = jax.lax.fori_loop(0, n_steps, body, (x0, p0, jnp.zeros_like(x0[0])))
    acc_ref[...] = acc
    _store_state(f, x, p, xo_ref, po_ref, io)


def _table_kernel(par_ref, x_ref, p_ref, z_ref, o_ref, xo_ref, po_ref, *, m: int, n_pre: int, n_rows: int,
                  k_max: int, dt: float, trig: str, io: str):
    """``base.prediction_table``: absorb z[:n_pre] silently, then row 0 = predictions 1..k_max of
    that state and row u = those after absorbing z[n_pre + u - 1].  One loop (the step is
    unrolled once, which halves Triton's compile): step t writes row max(t - n_pre + 1, 0), so
    the silent steps write row 0 and the last of them (or the state before the loop, n_pre = 0)
    leaves the right one."""
    f = _Unrolled(m, dt, par_ref, trig)

    def write(row, x):
        for k in range(1, k_max + 1):
            o_ref[k - 1, row, :] = f.predict(x, k)

    def body(t, carry):
        xn, pn, _ = f.step(carry[0], carry[1], z_ref[t, :])
        write(jnp.maximum(t - n_pre + 1, 0), xn)
        return tuple(xn), tuple(pn)

    x, p = _load_state(f, x_ref, p_ref, io)
    if n_pre == 0:
        write(0, x)
    x, p = jax.lax.fori_loop(0, n_pre + n_rows - 1, body, (x, p))
    _store_state(f, x, p, xo_ref, po_ref, io)


def _lay(a, rows: int, bpad: int, dtype):
    """(B, r) -> (rows, bpad), zero padded: traces on the minor axis."""
    out = jnp.zeros((rows, bpad), dtype)
    return out.at[:a.shape[1], :a.shape[0]].set(a.T)


def _fused_call(ekf: FourierEKF, params: EKFParams, state: EKFState, kernel, inputs, out_rows, bsz: int,
                block: int, interpret: bool, num_warps: int):
    """Run ``kernel`` over blocks of ``block`` traces: inputs (par, x0, p0, *inputs) laid out with
    traces minor; outputs ``out_rows`` (leading shapes) and the final (x, P).  Returns (outputs
    trimmed to the batch, final state as EKFState)."""
    dtype = state.x.dtype
    n = ekf.dim
    pairs = _pairs(n)
    bpad = -(-bsz // block) * block
    npad, kpad = _pow2(n), _pow2(len(pairs))
    x0 = _lay(state.x, npad, bpad, dtype)
    p0 = _lay(cov_upper(state.cov), kpad, bpad, dtype)
    par = jnp.zeros((8,), dtype).at[:5].set(noise_vector(params, dtype))
    ins = [_lay(a, _pow2(a.shape[1]), bpad, dtype) for a in inputs]

    def spec(lead):
        nd = len(lead)
        return pl.BlockSpec((*lead, block), lambda i: (0,) * nd + (i,))

    extra = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        extra["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    outs = pl.pallas_call(
        kernel,
        out_shape=tuple(jax.ShapeDtypeStruct((*lead, bpad), dtype) for lead in (*out_rows, (npad,), (kpad,))),
        grid=(bpad // block,),
        in_specs=[pl.BlockSpec((8,), lambda i: (0,)), spec((npad,)), spec((kpad,))]
                 + [spec(a.shape[:-1]) for a in ins],
        out_specs=tuple(spec(lead) for lead in (*out_rows, (npad,), (kpad,))),
        interpret=interpret, **extra,
    )(par, x0, p0, *ins)
    *res, xo, po = outs
    x = xo[:n, :bsz].T
    return [r[..., :bsz] for r in res], EKFState(x=x, cov=cov_from_upper(po[:len(pairs), :bsz].T, n))


def _check(ekf: FourierEKF, k: int, what: str, io: str = DEFAULT_STATE_IO):
    if ekf.harmonics < 1 or k < 1:
        raise ValueError(f"harmonics and {what} must be >= 1")
    if io not in STATE_IO:
        raise ValueError(f"io must be one of {STATE_IO}, not {io!r}")


@functools.partial(jax.jit, static_argnames=("ekf", "n_init", "horizon", "block", "interpret", "num_warps", "trig",
                                             "io"))
def rmse_checked_batch(ekf: FourierEKF, params: EKFParams, z: jax.Array, y: jax.Array, n_init: int,
                       horizon: int, block: int = 128, interpret: bool = False, num_warps: int = 4,
                       trig: str = DEFAULT_TRIG, io: str = DEFAULT_STATE_IO):
    """(RMSE, sound) per trace of ``z``, ``y`` (B, T): the batched equal of
    ``jax.vmap(models.predictors.rmse_checked)`` for the EKF, through the fused kernel."""
    _check(ekf, horizon, "horizon", io)
    bsz, steps = z.shape
    start = n_init - horizon + 1
    n_out = steps - n_init
    state = jax.vmap(lambda zz: ekf.init(params, zz[:start]))(z)
    kernel = functools.partial(_rmse_kernel, m=ekf.harmonics, n_steps=n_out, horizon=horizon,
                               dt=1.0 / ekf.rate_hz, trig=trig, io=io)
    (acc,), final = _fused_call(ekf, params, state, kernel, [z[:, start:start + n_out], y[:, n_init:]],
                                [()], bsz, block, interpret, num_warps)
    r = jnp.sqrt(acc / n_out)
    return r, jnp.isfinite(r) & jax.vmap(state_is_sound)(final)


@functools.partial(jax.jit, static_argnames=("ekf", "n0", "k_max", "block", "interpret", "num_warps", "trig", "io"))
def prediction_table_batch(ekf: FourierEKF, params: EKFParams, z: jax.Array, n0: int, k_max: int,
                           block: int = 128, interpret: bool = False, num_warps: int = 4,
                           trig: str = DEFAULT_TRIG, io: str = DEFAULT_STATE_IO) -> jax.Array:
    """``models.predictors.prediction_table`` for every trace of ``z`` (B, T), through the fused
    kernel: (B, T - n0 + 1, k_max).  The filter starts from the FFT + least-squares
    initialisation on z[:n_init] (XLA); every later step runs in the kernel."""
    _check(ekf, k_max, "k_max", io)
    if n0 < ekf.n_init:
        raise ValueError(f"n0 = {n0}: the EKF needs n_init = {ekf.n_init} samples to start")
    bsz, steps = z.shape
    n_rows = steps - n0 + 1
    state = jax.vmap(lambda zz: ekf.init_from_samples(params, zz[:ekf.n_init]))(z)
    kernel = functools.partial(_table_kernel, m=ekf.harmonics, n_pre=n0 - ekf.n_init, n_rows=n_rows,
                               k_max=k_max, dt=1.0 / ekf.rate_hz, trig=trig, io=io)
    (tab,), _ = _fused_call(ekf, params, state, kernel, [z[:, ekf.n_init:]],
                            [(_pow2(k_max), _pow2(n_rows))], bsz, block, interpret, num_warps)
    return jnp.transpose(tab[:k_max, :n_rows], (2, 1, 0))
