"""Plain NumPy loops of the paper's equations: the independent references for the JAX predictors.

Each function returns the horizon-h predictions of samples n_init .. T-1 of one trace, with the
same alignment as ``models.predictors.rollout``: the predictor starts on z[:n_init - h + 1] and
the prediction of sample s uses measurements up to s - h only.  They are written for clarity,
straight from Yuen et al. (2009) Section 4.1 and Riviere et al. (1998), not for speed.  At the
end, the arm's forward kinematics by MuJoCo's C library (the reference of the MJX rollouts' focus).
"""
from __future__ import annotations

import numpy as np


def _align(n_init, h):
    return n_init - h + 1


# ---- AR / fading AR: eqs (1)-(3) as the weighted least-squares problem they solve ----------

def ar_reference(z, n_init, h, order, f, ridge=1e-6):
    """At every step solve R[k] a = r[k] from scratch (no recursion, no Sherman-Morrison).

    R[k] = sum_j f^(k-j) Z_j^T Z_j + f^(k-k0) delta I, r[k] = sum_j f^(k-j) Z_j^T z_j, which is
    what eqs. (2)-(3) with fading factor f compute; delta is the start-up ridge of the
    implementation (ridge * trace(R)/n at the start).
    """
    z = np.asarray(z, float)
    start = _align(n_init, h)
    rows = np.array([z[k - order:k] for k in range(order, len(z))])
    targets = z[order:]

    def solve_at(k_last):  # windows Z_j with target index j <= k_last
        m = k_last - order + 1
        w = f ** np.arange(m - 1, -1, -1)
        r_mat = (rows[:m] * w[:, None]).T @ rows[:m]
        return r_mat, (rows[:m] * w[:, None]).T @ targets[:m]

    r0, _ = solve_at(start - 1)
    delta = ridge * np.trace(r0) / order
    preds = []
    for s in range(n_init, len(z)):
        last = s - h  # newest measurement available
        r_mat, rhs = solve_at(last)
        r_mat = r_mat + f ** (last - (start - 1)) * delta * np.eye(order)
        a = np.linalg.solve(r_mat, rhs)
        window = list(z[last - order + 1:last + 1])
        for _ in range(h):
            window.append(float(np.dot(window[-order:], a)))
        preds.append(window[-1])
    return np.array(preds)


# ---- EKF on the time-varying Fourier series (Section 4.1.3) --------------------------------

def _fft_omega(z, rate, nfft=4096):
    n = len(z)
    nfft = max(n, nfft)
    spec = np.abs(np.fft.rfft((z - z.mean()) * np.hamming(n), nfft)) ** 2
    freqs = np.fft.rfftfreq(nfft, 1.0 / rate)
    band = (freqs >= 0.5) & (freqs <= 2.5)
    return 2 * np.pi * freqs[np.flatnonzero(band)[np.argmax(spec[band])]]


def _lsq(z, omega, m, dt):
    n = len(z)
    t = (np.arange(n) - (n - 1)) * dt
    cols = [np.ones(n)] + [np.sin(i * omega * t) for i in range(1, m + 1)] + \
           [np.cos(i * omega * t) for i in range(1, m + 1)]
    a_mat = np.stack(cols, 1)
    coef = np.linalg.solve(a_mat.T @ a_mat + 1e-6 * n * np.eye(2 * m + 1), a_mat.T @ z)
    return coef[0], coef[1:m + 1], coef[m + 1:]


def ekf_reference(z, n_init, h, m, n0, rate, sigma_r, sigma1_sq, sigma_w_sq, q_omega,
                  q=1e-4, p_theta=0.02):
    z = np.asarray(z, float)
    dt = 1.0 / rate
    start = _align(n_init, h)
    omega = _fft_omega(z[:n0], rate)
    c0, a, b = _lsq(z[:n0], omega, m, dt)
    x = np.concatenate([[c0], np.hypot(a, b), [omega], np.arctan2(b, a)])
    i = np.arange(1, m + 1)
    p = np.diag(np.concatenate([[sigma_r ** 2 / n0], sigma1_sq / i ** 2, [sigma_w_sq],
                                np.full(m, p_theta)]))
    dim = 2 * m + 2
    f_mat = np.eye(dim)
    for k in range(m):
        f_mat[m + 2 + k, m + 1] = (k + 1) * dt
    qd = np.full(dim, q)
    qd[m + 1] = q_omega
    q_mat = np.diag(qd)

    def h_of(xv):
        return xv[0] + np.sum(xv[1:m + 1] * np.sin(xv[m + 2:]))

    def step(x, p, zk):
        xp = f_mat @ x
        pp = f_mat @ p @ f_mat.T + q_mat
        hj = np.concatenate([[1.0], np.sin(xp[m + 2:]), [0.0], xp[1:m + 1] * np.cos(xp[m + 2:])])
        s = sigma_r ** 2 + hj @ pp @ hj
        k_gain = pp @ hj / s
        x_new = xp + k_gain * (zk - h_of(xp))
        p_new = (np.eye(dim) - np.outer(k_gain, hj)) @ pp
        return x_new, p_new

    for zk in z[n0:start]:
        x, p = step(x, p, zk)
    preds = []
    for s_idx in range(start, start + len(z) - n_init):
        xk = x.copy()
        xk[m + 2:] = x[m + 2:] + i * x[m + 1] * h * dt
        preds.append(h_of(xk))
        x, p = step(x, p, z[s_idx])
    return np.array(preds), (x, p)


# ---- WFLC (Riviere, Rader & Thakor 1998) ------------------------------------------------

def wflc_reference(z, n_init, h, m, n0, rate, mu0, mu1, mu_b):
    z = np.asarray(z, float)
    start = _align(n_init, h)
    omega = _fft_omega(z[:n0], rate)
    c0, a, b = _lsq(z[:n0], omega, m, 1.0 / rate)
    w = np.concatenate([a, b])
    wb, w0, phi = c0, omega / rate, 0.0
    r = np.arange(1, m + 1)

    def ref(ph):
        return np.concatenate([np.sin(r * ph), np.cos(r * ph)])

    def step(w, wb, w0, phi, s):
        phi = phi + w0
        x = ref(phi)
        eps = s - w @ x - wb
        w0_new = w0 + 2 * mu0 * eps * np.sum(r * (w[:m] * x[m:] - w[m:] * x[:m]))
        return w + 2 * mu1 * eps * x, wb + 2 * mu_b * eps, w0_new, phi

    for s in z[n0:start]:
        w, wb, w0, phi = step(w, wb, w0, phi, s)
    preds = []
    for s_idx in range(start, start + len(z) - n_init):
        preds.append(w @ ref(phi + h * w0) + wb)
        w, wb, w0, phi = step(w, wb, w0, phi, z[s_idx])
    return np.array(preds)


# ---- Last cycle ------------------------------------------------------------------------

def last_cycle_reference(z, n_init, h, rate, n_fft=280, min_p=0.4, max_p=2.0, window_s=1.0):
    z = np.asarray(z, float)
    start = _align(n_init, h)
    lo, hi = max(2, int(np.floor(min_p * rate))), int(np.ceil(max_p * rate))
    win = max(2, int(round(window_s * rate)))
    p0 = 2 * np.pi * rate / _fft_omega(z[start - n_fft:start], rate)

    def period(newest):  # newest: index of the newest available sample
        best, best_cost, costs = None, np.inf, {}
        for lag in range(lo - 1, hi + 2):
            seg = z[newest - win + 1:newest + 1]
            costs[lag] = np.mean((z[newest - win + 1 - lag:newest + 1 - lag] - seg) ** 2)
        for lag in range(lo, hi + 1):
            if 0.6 * p0 <= lag <= 1.5 * p0 and costs[lag] < best_cost:
                best, best_cost = lag, costs[lag]
        cm, c0, cp = costs[best - 1], costs[best], costs[best + 1]
        curv = cm - 2 * c0 + cp
        delta = 0.5 * (cm - cp) / curv if curv > 0 else 0.0
        return best + np.clip(delta, -0.5, 0.5)

    preds = []
    for s in range(n_init, len(z)):
        newest = s - h
        p = period(newest)
        back = np.ceil(h / p) * p - h
        pos = newest - back
        i0 = int(np.floor(pos))
        frac = pos - i0
        preds.append((1 - frac) * z[i0] + frac * z[min(i0 + 1, newest)])
    return np.array(preds)


# ---- Arm: forward kinematics by MuJoCo's C library -------------------------------------------

def site_positions(m, site: int, q):
    """World position (..., 3) of site ``site`` of the MjModel ``m`` at the joint angles ``q``
    (..., nq), by ``mujoco.mj_kinematics`` in float64."""
    import mujoco

    d = mujoco.MjData(m)
    q = np.asarray(q, float)
    out = np.empty(q.shape[:-1] + (3,))
    for i in np.ndindex(q.shape[:-1]):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        out[i] = d.site_xpos[site]
    return out
