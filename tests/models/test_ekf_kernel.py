"""The fused GPU EKF kernel (``models.predictors.ekf.gpu``) equals the XLA EKF.

On the CPU the kernel runs through Pallas' interpreter (the same kernel body, executed by JAX);
on a GPU it is compiled by Triton (measured there by ``experiments/bench.py``).  Reference: the
vmapped ``rmse_checked`` of ``FourierEKF`` (itself tested against the NumPy loop of the paper's
equations in test_predictors.py).  Tolerances: 1e-12 mm in float64, 2e-5 mm in float32 (the
kernel sums P H^T in another order).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.mocap.sensor import sample_times
from mocomp.mocap.template import default_template
from mocomp.mocap.traces import cardiac_batch, make_condition
from mocomp.models.predictors import batch_rmse_checked, make_predictor, rmse_checked
from mocomp.models.predictors.ekf.gpu import rmse_checked_batch

RATE = 28.0
# the traces as one program per shape (called eagerly, the generator compiles some 80 small ones)
_cardiac_batch = jax.jit(cardiac_batch, static_argnums=(4, 5))


def _batch(dtype, n=5, steps=380):
    t = sample_times(steps / RATE, RATE, dtype)
    tpl = jax.tree.map(lambda a: jnp.asarray(a, dtype), default_template())
    return _cardiac_batch(jax.random.split(jax.random.PRNGKey(3), n), t, tpl,
                         make_condition(bpm=75.0, sigma_mm=0.9, dtype=dtype), steps / RATE, 90.0)


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-12), ("float32", 2e-5)])
@pytest.mark.parametrize("horizon,trig", [(1, "libdevice"), (3, "libdevice"), (3, "poly")])
def test_fused_kernel_equals_xla_ekf(dtype, tol, horizon, trig):
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE, harmonics=4, n_init=252)
        params = jax.tree.map(lambda v: jnp.asarray(v, dt), ekf.default_params()._replace(sigma_r=jnp.asarray(0.9)))
        y, z = _batch(dt)
        z = z.at[4, 300].set(jnp.nan)  # a diverged trace must be flagged by both
        n_init = 280
        ref_r, ref_ok = jax.jit(jax.vmap(lambda zz, yy: rmse_checked(ekf, params, zz, yy, n_init, horizon)))(z, y)
        r, ok = rmse_checked_batch(ekf, params, z, y, n_init, horizon, block=4, interpret=True, trig=trig)
        assert r.dtype == dt
        np.testing.assert_array_equal(np.asarray(ok), np.asarray(ref_ok))
        assert list(np.asarray(ok)) == [True, True, True, True, False]
        np.testing.assert_allclose(np.asarray(r[:4]), np.asarray(ref_r[:4]), rtol=0, atol=tol)


def test_batch_rmse_checked_uses_xla_unless_kernel():
    """backend="xla" (the default) is the vmapped rmse_checked, exactly; backend="kernel" takes a
    kernel on a GPU and on a CPU with the C++ kernel (tests/models/test_ekf_cpu.py); the dense reference
    form has none."""
    from mocomp.models.predictors.ekf import cpu, dispatch

    ekf = make_predictor("ekf", RATE, harmonics=4, n_init=252)
    params = ekf.default_params()
    y, z = _batch(jnp.float32, n=3)
    if jax.default_backend() == "cpu":
        assert (dispatch.kernel_module(ekf) is None) == (not cpu.available())
        assert (ekf.kernel_rmse_checked(params, z, y, 280, 1) is None) == (not cpu.available())
    dense = make_predictor("ekf", RATE, harmonics=4, n_init=252, structured=False)
    assert dense.kernel_rmse_checked(params, z, y, 280, 1) is None
    a = batch_rmse_checked(ekf, params, z, y, 280, 1)
    b = jax.vmap(lambda zz, yy: rmse_checked(ekf, params, zz, yy, 280, 1))(z, y)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))


def test_backend_is_no_part_of_the_model():
    """``fused`` is a run option: make_predictor leaves it out of the model (same predictor, same
    hash, same jit key) and backend_for turns it into backend="kernel"; a predictor without a
    kernel refuses "kernel", and an unknown backend is refused by name."""
    from mocomp.models.predictors import backend_for

    on = make_predictor("ekf", RATE, fused=True)
    off = make_predictor("ekf", RATE)
    assert on == off and hash(on) == hash(off) and "fused" not in on.__dataclass_fields__
    assert backend_for("ekf", {"fused": True}) == "kernel"
    assert backend_for("ekf", (("fused", False), ("harmonics", 8))) == "xla"
    assert backend_for("ar", {}) == "xla"
    ar = make_predictor("ar", RATE)
    y, z = _batch(jnp.float32, n=2)
    with pytest.raises(ValueError, match="ar: backend 'kernel'"):
        batch_rmse_checked(ar, ar.default_params(), z, y, 280, 1, backend="kernel")
    with pytest.raises(ValueError, match="backend = 'triton'"):
        batch_rmse_checked(off, off.default_params(), z, y, 280, 1, backend="triton")


@pytest.mark.parametrize("dtype,tol", [("float64", 1e-11), ("float32", 5e-5)])
@pytest.mark.parametrize("n0,trig", [(252, "libdevice"), (300, "libdevice"), (300, "poly")])
def test_fused_prediction_table_equals_xla(dtype, tol, n0, trig):
    """The table kernel equals ``prediction_table`` (vmapped XLA scan): every prediction 1..k_max
    samples ahead after every measurement, including the first row (the state after z[:n0]).
    n0 = n_init: no silent steps before the first row."""
    from mocomp.models.predictors import prediction_table
    from mocomp.models.predictors.ekf.gpu import prediction_table_batch

    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        ekf = make_predictor("ekf", RATE, harmonics=4, n_init=252)
        params = jax.tree.map(lambda v: jnp.asarray(v, dt), ekf.default_params()._replace(sigma_r=jnp.asarray(0.9)))
        _, z = _batch(dt, n=3, steps=330)
        k_max = 7
        ref = jax.jit(jax.vmap(lambda zz: prediction_table(ekf, params, zz, n0, k_max)))(z)
        got = prediction_table_batch(ekf, params, z, n0, k_max, block=4, interpret=True, trig=trig)
        assert got.shape == ref.shape == (3, 330 - n0 + 1, k_max) and got.dtype == dt
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=tol)


@pytest.mark.parametrize("dtype,tol", [("float32", 2.5e-7), ("float64", 5e-16)])
def test_poly_sincos_against_numpy(dtype, tol):
    """The kernels' branch-free sin/cos (``trig="poly"``) against NumPy's float64 sin/cos on
    [-60, 60] rad (the kernels' angles lie within a few cycles of [-pi, pi)).  Tolerances:
    2.5e-7 in float32 (a few ulp at 1; measured 1.9e-7), 5e-16 in float64 (measured 3.3e-16)."""
    from mocomp.models.predictors.ekf.gpu import _poly_sincos

    with jax.enable_x64(dtype == "float64"):
        a = jnp.asarray(np.linspace(-60.0, 60.0, 200_001), dtype)
        s, c = jax.jit(_poly_sincos)(a)
        exact = np.asarray(a, np.float64)
        assert s.dtype == c.dtype == jnp.dtype(dtype)
        np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(exact), rtol=0, atol=tol)
        np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(exact), rtol=0, atol=tol)


def test_unknown_trig_is_refused():
    from mocomp.models.predictors.ekf.gpu import _Unrolled

    with pytest.raises(ValueError, match="trig must be one of"):
        _Unrolled(4, 1 / RATE, jnp.zeros(8), trig="fast")


def test_state_read_and_written_by_block_equals_by_rows():
    """``io="block"`` (the default: one load and one store per state array, the rows taken from and
    put into registers) and ``io="rows"`` (one memory op per row) are the same kernel arithmetic:
    masked sums of one nonzero term and selects, so the RMSEs, the final state and the prediction
    table are bitwise equal (float64, Pallas interpreter); an unknown ``io`` is refused."""
    from mocomp.models.predictors.ekf.gpu import prediction_table_batch

    with jax.enable_x64(True):
        ekf = make_predictor("ekf", RATE, harmonics=3, n_init=252)
        params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), ekf.default_params())
        y, z = _batch(jnp.float64, n=3, steps=300)
        got = {io: rmse_checked_batch(ekf, params, z, y, 280, 2, block=4, interpret=True, io=io)
               for io in ("block", "rows")}
        np.testing.assert_array_equal(np.asarray(got["block"][0]), np.asarray(got["rows"][0]))
        assert bool(np.all(np.asarray(got["block"][1])))
        tab = {io: prediction_table_batch(ekf, params, z, 260, 4, block=4, interpret=True, io=io)
               for io in ("block", "rows")}
        np.testing.assert_array_equal(np.asarray(tab["block"]), np.asarray(tab["rows"]))
        with pytest.raises(ValueError, match="io must be one of"):
            rmse_checked_batch(ekf, params, z, y, 280, 2, block=4, interpret=True, io="scatter")
