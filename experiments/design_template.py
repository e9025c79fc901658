"""How the default mitral-annulus template (mocap/template.py) was designed.

Yuen et al. (2009) Section 2 gives statistics, not the trajectory: at 76 bpm about 20 mm total
travel, peak speed about 210 mm/s, peak acceleration about 3.8 m/s^2, major components at the
1st, 2nd and 4th harmonic with further components decreasing in amplitude, and a rapid recoil
(most of the travel within about 100 ms, Fig. 8).  This script fits the amplitudes r_i and phases
phi_i of an m-harmonic series (12 for the default template, 9 for ``nyquist9``) to those targets by
minimising

    (travel/20 - 1)^2 + (v_max/210 - 1)^2 + (a_max/3800 - 1)^2 + (recoil/0.80 - 1)_-^2
    + ordering penalties (r1 > r2 > r4 > r3, r4 > r5 > ... > r12; r_{i+1} >= 0.4 r_i)

from several random starts (Powell), and prints the coefficients and statistics.  Run:
``python -m mocomp.experiments.design_template``.

The problem is under-determined: four targets and inequality penalties for 2m unknowns, so many
coefficient sets reach an objective of ~1e-25, and which one Powell returns from the same seed
depends on the NumPy / SciPy build (the committed ``mocap.template._DEFAULT_AMP/_DEFAULT_PHASE``
came from the first run, rounded to 4 digits; NumPy 2.4 / SciPy 1.17 return another exact
solution).  The templates are therefore fixed by the committed numbers, not by re-running this
script; ``objective(committed_parameters(name))`` checks that they meet the targets
(tests/mocap/test_mocap.py, with the statistics measured independently by
``mocap.template.cycle_statistics``).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

M = 12  # harmonics of the default template (``--harmonics 9``: the nyquist9 template)
BPM = 76.0
#: Starting amplitudes (mm) of the random starts, by harmonic.
BASE = (8, 5, 1.0, 2.5, 1.5, 1, .7, .5, .35, .25, .18, .12)
TARGET = {"travel": 20.0, "vmax": 210.0, "amax": 3800.0, "recoil": 0.80}
N = 1000


def _traj(p, n=N):
    m = p.size // 2
    f = BPM / 60.0
    w = 2 * np.pi * f
    t = np.arange(n) / (n * f)
    r, ph = np.exp(p[:m]), p[m:]
    i = np.arange(1, m + 1)
    arg = np.outer(t, i * w) + ph
    return np.sin(arg) @ r, (np.cos(arg) * i * w) @ r, (-np.sin(arg) * (i * w) ** 2) @ r


def _recoil(y, window_s=0.1):
    n = y.size
    w = int(round(window_s * BPM / 60.0 * n))
    yy = np.concatenate([y, y[:w]])
    win = np.lib.stride_tricks.sliding_window_view(yy, w + 1)[:n]
    return (win.max(1) - win.min(1)).max() / (y.max() - y.min())


def objective(p):
    """The design objective of the parameters ``p`` = (log r_1..r_m, phi_1..phi_m)."""
    m = p.size // 2
    r = np.exp(p[:m])
    y, v, a = _traj(p)
    j = ((y.max() - y.min()) / TARGET["travel"] - 1) ** 2
    j += (np.abs(v).max() / TARGET["vmax"] - 1) ** 2 + (np.abs(a).max() / TARGET["amax"] - 1) ** 2
    j += min(0.0, _recoil(y) / TARGET["recoil"] - 1) ** 2
    order = [(0, 1), (1, 3), (3, 2), (3, 4)] + [(k, k + 1) for k in range(4, m - 1)]
    for hi, lo in order:
        j += 10 * max(0.0, np.log(r[lo] * 1.2 / r[hi])) ** 2
    for k in range(m - 1):  # no harmonic vanishes: each at least 40 % of the next lower one
        j += 10 * max(0.0, np.log(0.4 * r[k] / r[k + 1])) ** 2
    return j


def committed_parameters(name: str = "default") -> np.ndarray:
    """A built-in template's coefficients in the optimiser's parametrisation (log r, phi)."""
    from mocomp.mocap.template import TEMPLATES

    amp, phase = TEMPLATES[name]
    return np.concatenate([np.log(amp), phase])


def design(seed: int = 0, restarts: int = 8, m: int = M):
    rng = np.random.default_rng(seed)
    base = np.array(BASE[:m])
    best = None
    for _ in range(restarts):
        p0 = np.concatenate([np.log(base * rng.uniform(.7, 1.3, m)), rng.uniform(-np.pi, np.pi, m)])
        res = minimize(objective, p0, method="Powell", options={"maxiter": 20000, "xtol": 1e-5})
        if best is None or res.fun < best.fun:
            best = res
    return np.exp(best.x[:m]), np.mod(best.x[m:] + np.pi, 2 * np.pi) - np.pi, best.fun


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--harmonics", type=int, default=M, choices=range(5, len(BASE) + 1), metavar="M",
                    help=f"harmonics of the series, 5-{len(BASE)} (default {M}; 9: the nyquist9 template)")
    amp, phase, j = design(m=ap.parse_args().harmonics)
    p = np.concatenate([np.log(amp), phase])
    y, v, a = _traj(p, 4000)
    print(f"objective {j:.3e}")
    print(f"travel {y.max() - y.min():.2f} mm, v_max {np.abs(v).max():.1f} mm/s, "
          f"a_max {np.abs(a).max() / 1e3:.2f} m/s^2, recoil in 100 ms {_recoil(y):.2f}")
    print("amp   =", tuple(round(float(x), 4) for x in amp))
    print("phase =", tuple(round(float(x), 4) for x in phase))
