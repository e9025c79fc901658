"""The one protocol every predictor follows, and the rollout shared by all of them.

A predictor is a frozen dataclass holding its *static* hyper-parameters (model order, number of
harmonics, sample rate) and three pure functions over pytrees:

    init(params, history)  -> state     history: (N,) measurements used to start the filter
    step(params, state, z) -> state     absorb one new measurement
    predict(params, state, k) -> y_hat  position k samples after the last absorbed measurement

``params`` is a NamedTuple of array leaves (the continuous, tunable parameters), so a sweep can
``jax.vmap`` any predictor over traces and over parameter grids alike, and ``jax.grad`` flows
through ``params``.  ``k`` is a static Python int.
"""
from __future__ import annotations

from typing import Any, ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp

BACKENDS = ("xla", "kernel")


class Predictor(Protocol):
    """The protocol above, plus the batch backends a predictor offers.

    ``backends`` lists the backends of ``batch_rmse_checked`` / ``batch_prediction_table`` that
    the predictor accepts: every predictor runs ``"xla"`` (the vmapped scan of ``step`` and
    ``predict``); one that also lists ``"kernel"`` (the EKF) implements ``kernel_rmse_checked``
    and ``kernel_prediction_table``, its fused batch paths.  Those return None where no kernel
    applies on the machine (no GPU and no compiled CPU kernel), and the XLA path runs instead.
    """

    name: str
    rate_hz: float
    backends: ClassVar[tuple[str, ...]]

    @classmethod
    def options(cls) -> dict: ...

    def default_params(self) -> NamedTuple: ...

    def min_history(self) -> int: ...

    def init(self, params: Any, history: jax.Array) -> Any: ...

    def step(self, params: Any, state: Any, z: jax.Array) -> Any: ...

    def predict(self, params: Any, state: Any, k: int) -> jax.Array: ...

    def kernel_rmse_checked(self, params: Any, z: jax.Array, y: jax.Array, n_init: int,
                            horizon: int) -> tuple[jax.Array, jax.Array] | None: ...

    def kernel_prediction_table(self, params: Any, z: jax.Array, n0: int, k_max: int) -> jax.Array | None: ...


class XLAOnly:
    """Mixin of the predictors without a fused kernel: only the ``"xla"`` backend."""

    backends: ClassVar[tuple[str, ...]] = ("xla",)

    def kernel_rmse_checked(self, params, z, y, n_init, horizon):
        raise NotImplementedError(f"{self.name} has no kernel backend")

    def kernel_prediction_table(self, params, z, n0, k_max):
        raise NotImplementedError(f"{self.name} has no kernel backend")


def check_backend(predictor: Predictor, backend: str) -> None:
    """Refuse a backend outside ``BACKENDS`` or one the predictor does not offer (the rule:
    ``"kernel"`` is an error for a predictor without a kernel, never silently XLA)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}; choose one of {list(BACKENDS)}")
    if backend not in predictor.backends:
        raise ValueError(f"{predictor.name}: backend {backend!r} is not offered (only the EKF has a "
                         f"fused kernel); allowed {list(predictor.backends)}")


def scan_steps(predictor: Predictor, params, state, zs: jax.Array, horizon: int = 0):
    """Absorb the measurements ``zs`` one after the other: (final state, predictions).

    With ``horizon`` k >= 1 the predictions are those k samples ahead made *before* absorbing
    each measurement (shape ``zs.shape``); with 0 there are none (None).  The one scan behind
    ``rollout`` and the predictors' own start-up filtering.
    """
    if horizon:
        def body(s, z):
            return predictor.step(params, s, z), predictor.predict(params, s, horizon)
    else:
        def body(s, z):
            return predictor.step(params, s, z), None

    return jax.lax.scan(body, state, zs)


def rollout(predictor: Predictor, params, z: jax.Array, n_init: int, horizon: int) -> jax.Array:
    """Horizon-``horizon`` predictions of samples ``n_init .. len(z) - 1`` of one trace.

    The predictor is initialised on ``z[:n_init - horizon + 1]``; then, for every later sample
    ``s``, the prediction of ``s`` uses only ``z[:s - horizon + 1]`` (measurements up to
    ``s - horizon``).  Returns an array of length ``len(z) - n_init``.
    """
    return rollout_state(predictor, params, z, n_init, horizon)[0]


def rollout_state(predictor: Predictor, params, z: jax.Array, n_init: int, horizon: int):
    """``rollout`` that also returns the predictor's final state."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 sample, got {horizon}")
    start = n_init - horizon + 1
    if start < predictor.min_history():
        raise ValueError(
            f"{predictor.name}: initialisation needs at least {predictor.min_history()} samples, "
            f"got {start} (n_init={n_init}, horizon={horizon})")
    state = predictor.init(params, z[:start])
    n_out = z.shape[0] - n_init
    # The prediction emitted before absorbing z[j] targets sample j - 1 + horizon.
    state, preds = scan_steps(predictor, params, state, z[start:start + n_out], horizon)
    return preds, state


def rmse(predictor: Predictor, params, z: jax.Array, y: jax.Array, n_init: int,
         horizon: int) -> jax.Array:
    """Root-mean-square error of the predictions of samples ``n_init ..`` against truth ``y``."""
    preds = rollout(predictor, params, z, n_init, horizon)
    err = preds - y[n_init:]
    return jnp.sqrt(jnp.mean(err * err))


def state_is_sound(state, sym_tol: float = 1e-4) -> jax.Array:
    """True when every leaf of ``state`` is finite and its covariance (a ``cov`` field, if any)
    is symmetric to ``sym_tol`` relative to its largest entry and positive definite (its
    Cholesky factor is finite)."""
    leaves = jax.tree.leaves(state)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves])) if leaves else jnp.bool_(True)
    cov = getattr(state, "cov", None)
    if cov is not None:
        scale = jnp.max(jnp.abs(cov))
        sym = jnp.max(jnp.abs(cov - cov.T)) <= sym_tol * scale
        pd = jnp.all(jnp.isfinite(jnp.linalg.cholesky(cov)))
        ok = ok & sym & pd
    return ok


def rmse_checked(predictor: Predictor, params, z: jax.Array, y: jax.Array, n_init: int,
                 horizon: int):
    """(RMSE, sound): ``sound`` is False when the prediction error or the final state is not
    finite or the final covariance lost symmetry or positivity -- a diverged trace, which
    sweeps count and leave out of their averages."""
    preds, state = rollout_state(predictor, params, z, n_init, horizon)
    err = preds - y[n_init:]
    r = jnp.sqrt(jnp.mean(err * err))
    return r, jnp.isfinite(r) & state_is_sound(state)


def batch_rmse_checked(predictor: Predictor, params, z: jax.Array, y: jax.Array, n_init: int,
                       horizon: int, *, backend: str = "xla", per_trace: bool = False):
    """``rmse_checked`` for every trace of ``z``, ``y`` (B, T).

    ``backend="xla"``: ``jax.vmap`` of ``rmse_checked``.  ``backend="kernel"`` (predictors that
    list it in ``backends``, the EKF): the same numbers through its fused kernel (the Triton
    kernel on a GPU, the C++ kernel on a CPU where it compiled), else XLA (the CPU kernel warns
    once).  A predictor without a kernel refuses ``"kernel"`` (``check_backend``).

    ``per_trace=True``: every leaf of ``params`` has a leading axis of B, one parameter set per
    trace (several conditions of a sweep in one call); XLA only.
    """
    check_backend(predictor, backend)
    block = cpu_block(predictor)
    if per_trace:
        if backend != "xla":
            raise ValueError(f"{predictor.name}: per-trace parameters need backend='xla', got {backend!r}")
        return blocked_vmap(lambda p, zz, yy: rmse_checked(predictor, p, zz, yy, n_init, horizon),
                            (params, z, y), block)
    if backend == "kernel":
        out = predictor.kernel_rmse_checked(params, z, y, n_init, horizon)
        if out is not None:
            return out
    return blocked_vmap(lambda zz, yy: rmse_checked(predictor, params, zz, yy, n_init, horizon), (z, y), block)


def cpu_block(predictor: Predictor) -> int | None:
    """Traces per block of a batch on the CPU: the predictor's ``cpu_traces_per_block`` (None: the
    whole batch at once), used only when JAX's default backend is the CPU."""
    block = getattr(predictor, "cpu_traces_per_block", None)
    return block if block and jax.default_backend() == "cpu" else None


def blocked_vmap(f, batched: tuple, block: int | None):
    """``jax.vmap(f)(*batched)``, or, with ``block`` and more than two blocks' worth of traces,
    the same over consecutive blocks of ``block`` traces one after the other (``jax.lax.map``;
    the remainder as one smaller block): the same per-trace arithmetic with a working set a CPU
    cache holds.  A predictor whose per-trace state is large, the AR's 30 x 30 square root, ran
    1.6-1.8x faster at 10^4 traces on the 2-core CPU; at 10^3 (two blocks) nothing was gained, so
    a batch of up to two blocks runs whole."""
    n = jax.tree.leaves(batched)[0].shape[0]
    if block is None or n <= 2 * block:
        return jax.vmap(f)(*batched)
    return jax.lax.map(lambda a: f(*a), batched, batch_size=block)


def prediction_table(predictor: Predictor, params, z: jax.Array, n0: int, k_max: int) -> jax.Array:
    """T[u, k-1]: prediction of sample j + k made after absorbing z[:j + 1], j = n0 - 1 + u.

    The predictor starts on z[:n0]; every later measurement is absorbed on arrival.  Shape
    (len(z) - n0 + 1, k_max).  (What a servo loop reads: the freshest predictions of every
    sample it will need.)
    """
    state = predictor.init(params, z[:n0])

    def preds(s):
        return jnp.stack([predictor.predict(params, s, k) for k in range(1, k_max + 1)])

    def body(s, z_new):
        s = predictor.step(params, s, z_new)
        return s, preds(s)

    _, rest = jax.lax.scan(body, state, z[n0:])
    return jnp.concatenate([preds(state)[None], rest], axis=0)


def batch_prediction_table(predictor: Predictor, params, z: jax.Array, n0: int, k_max: int, *,
                           backend: str = "xla") -> jax.Array:
    """``prediction_table`` for every trace of ``z`` (B, T): (B, T - n0 + 1, k_max).

    ``backend`` as in ``batch_rmse_checked``: ``"kernel"`` runs the EKF's fused kernel where one
    applies, else the vmapped ``prediction_table``.
    """
    check_backend(predictor, backend)
    if backend == "kernel":
        out = predictor.kernel_prediction_table(params, z, n0, k_max)
        if out is not None:
            return out
    return jax.vmap(lambda zz: prediction_table(predictor, params, zz, n0, k_max))(z)
