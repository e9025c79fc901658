"""The known-rate EKF (``ekf.known_rate``, the Section 7 ablation) against a NumPy loop of the
same equations (Section 4.1.3 with omega overwritten by the true rate and zero omega covariance);
float32 and float64; and the check that it beats the normal EKF on a variable-rate trace."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

import reference as ref
from mocomp.mocap.heart import phase_from_rr, rate_from_rr
from mocomp.mocap.template import default_template, position
from mocomp.models.predictors import make_predictor, rmse
from mocomp.models.predictors.ekf.known_rate import known_rate_rollout

FS = 28.0


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _trace(seed=0, n=600, sigma=1.3):
    rng = np.random.default_rng(seed)
    rr = 60.0 / rng.normal(75.0, 6.0, 40)
    t = np.arange(n) / FS
    y = np.asarray(position(jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), default_template()),
                            phase_from_rr(jnp.asarray(t), jnp.asarray(rr), 0.2)))
    w = np.asarray(rate_from_rr(jnp.asarray(t), jnp.asarray(rr), 0.2))
    return y, y + sigma * rng.standard_normal(n), w


def np_known_rate(z, w, n_init, h, m, n0, sigma_r, sigma1_sq, sigma_w_sq, q=1e-4, p_theta=0.02):
    """NumPy loop: paper start on z[:n0], then per sample omega := w[j-1], omega row/col of P := 0,
    the EKF update of Section 4.1.3 (q_omega = 0), omega := w[j]; predictions as ``rollout``."""
    dt, dim = 1.0 / FS, 2 * m + 2
    omega = ref._fft_omega(z[:n0], FS)
    c0, a, b = ref._lsq(z[:n0], omega, m, dt)
    i = np.arange(1, m + 1)
    x = np.concatenate([[c0], np.hypot(a, b), [omega], np.arctan2(b, a)])
    p = np.diag(np.concatenate([[sigma_r ** 2 / n0], sigma1_sq / i ** 2, [sigma_w_sq], np.full(m, p_theta)]))
    f_mat = np.eye(dim)
    f_mat[m + 2:, m + 1] = i * dt
    qd = np.full(dim, q)
    qd[m + 1] = 0.0

    def known(x, p, wk):
        x, p = x.copy(), p.copy()
        x[m + 1] = wk
        p[m + 1, :] = 0.0
        p[:, m + 1] = 0.0
        return x, p

    x, p = known(x, p, w[n0 - 1])
    preds = {}
    for j in range(n0, len(z)):
        xk = x.copy()
        xk[m + 2:] += i * x[m + 1] * h * dt
        preds[j - 1 + h] = xk[0] + np.sum(xk[1:m + 1] * np.sin(xk[m + 2:]))
        x, p = known(x, p, w[j - 1])
        xp, pp = f_mat @ x, f_mat @ p @ f_mat.T + np.diag(qd)
        hj = np.concatenate([[1.0], np.sin(xp[m + 2:]), [0.0], xp[1:m + 1] * np.cos(xp[m + 2:])])
        s = sigma_r ** 2 + hj @ pp @ hj
        k_gain = pp @ hj / s
        x = xp + k_gain * (z[j] - (xp[0] + np.sum(xp[1:m + 1] * np.sin(xp[m + 2:]))))
        p = (np.eye(dim) - np.outer(k_gain, hj)) @ pp
        x[m + 2:] = np.mod(x[m + 2:] + np.pi, 2 * np.pi) - np.pi
        x, p = known(x, p, w[j])
    return np.array([preds[s] for s in range(n_init, len(z))])


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-8), (jnp.float32, 2e-3)])
@pytest.mark.parametrize("horizon", [1, 3])
def test_known_rate_rollout_matches_numpy(dtype, tol, horizon):
    _, z, w = _trace()
    ekf = make_predictor("ekf", FS, harmonics=8, n_init=280)
    p = ekf.default_params()._replace(sigma_r=1.3, sigma_omega_sq=1.0)
    p = jax.tree.map(lambda v: jnp.asarray(v, dtype), p)
    got = np.asarray(known_rate_rollout(ekf, p, jnp.asarray(z, dtype), jnp.asarray(w, dtype), 420, horizon))
    want = np_known_rate(z, w, 420, horizon, 8, 280, 1.3, 2.0, 1.0)
    assert got.shape == want.shape == (len(z) - 420,)
    np.testing.assert_allclose(got, want, atol=tol * 10, rtol=tol)


def test_known_rate_beats_the_estimated_rate_on_variable_rate():
    """The split the ablation reports: with the true rate the error is lower than with omega
    estimated (75 +- 6 bpm per beat, sigma_R 1.3 mm, 1 sample ahead, 5 seeds)."""
    ekf = make_predictor("ekf", FS, harmonics=8, n_init=280)
    p = ekf.default_params()._replace(sigma_r=jnp.asarray(1.3), sigma_omega_sq=jnp.asarray(1.0),
                                      q_omega=jnp.asarray(5e-3))
    known, est = [], []
    for seed in range(5):
        y, z, w = _trace(seed, 840)
        pk = known_rate_rollout(ekf, p, jnp.asarray(z), jnp.asarray(w), 560, 1)
        known.append(float(np.sqrt(np.mean((np.asarray(pk) - y[560:]) ** 2))))
        est.append(float(rmse(ekf, p, jnp.asarray(z), jnp.asarray(y), 560, 1)))
    assert np.mean(known) < np.mean(est)
    assert np.mean(known) < 1.3


def test_known_rate_refuses_relock_and_short_history():
    _, z, w = _trace()
    p = make_predictor("ekf", FS).default_params()
    with pytest.raises(ValueError, match="relock_every must be 0"):
        known_rate_rollout(make_predictor("ekf", FS, relock_every=28), p, jnp.asarray(z), jnp.asarray(w), 420, 1)
    with pytest.raises(ValueError, match="< N = 280"):
        known_rate_rollout(make_predictor("ekf", FS), p, jnp.asarray(z), jnp.asarray(w), 200, 1)
