"""Why the EKF loses at sigma_R = 0.3 mm in Fig. 9A (Yuen et al. 2009, Section 4.2, first study).

An ablation at the Fig. 9A condition (60 bpm, 28 Hz, 30 s to initialise, 10 s evaluated,
1-sample-ahead, ``trials`` Monte Carlo traces of seed 0, the same traces for every predictor):

* template: the default 12-harmonic template, the same truncated to 9 harmonics (what a 24 Hz
  recording at 76 bpm can hold, Nyquist) and to 8 (the EKF's model: no model error), and
  ``nyquist9``, the template designed anew with 9 harmonics (same targets and constraints;
  ``mocap.template``);
* EKF Q / R: the paper's Q (1e-4 per sample for c, r_i, theta_i), Q read as a density per second
  (1e-4 * dt), Q scaled with sigma_R^2 / 1.3^2, no phase noise (q_theta = 0), Q / 10, Q / 100;
* EKF model order m = 8 (paper), 9, 12;
* initialisation: the paper's P(T|T) and two variants (p_theta = 0.002, sigma_w^2 = 0.011).

Writes ``<out>/fig9a_ablation.csv`` (template, template_harmonics, variant, predictor,
rmse_mean_mm, rmse_sem_mm, n, sigma_mm).  Run: ``python -m mocomp.experiments.fig9a_ablation [--trials 100] [--out results]``.
The conclusion is in ``results/fig9a_ablation.md``.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

SIGMA = 0.3
FS = 28.0
PAPER = {"sigma1_sq": 2.0, "sigma_omega_sq": 0.11, "q_omega": 1e-3}


def ekf_variants(sigma: float, fs: float) -> list[tuple[str, int, dict]]:
    """(label, harmonics m, EKFParams overrides) of the EKF variants."""
    s2 = (sigma / 1.3) ** 2
    return [
        ("paper", 8, {}),
        ("m9", 9, {}),
        ("m12", 12, {}),
        ("Q_per_second", 8, {"q_c": 1e-4 / fs, "q_r": 1e-4 / fs, "q_theta": 1e-4 / fs}),
        ("Q_scaled_sigmaR2", 8, {"q_c": 1e-4 * s2, "q_r": 1e-4 * s2, "q_theta": 1e-4 * s2}),
        ("q_theta_0", 8, {"q_theta": 0.0}),
        ("Q_div10", 8, {"q_c": 1e-5, "q_r": 1e-5, "q_theta": 1e-5}),
        ("Q_div100", 8, {"q_c": 1e-6, "q_r": 1e-6, "q_theta": 1e-6}),
        ("Q_per_second_m9", 9, {"q_c": 1e-4 / fs, "q_r": 1e-4 / fs, "q_theta": 1e-4 / fs}),
        ("init_p_theta_0.002", 8, {"p_theta": 0.002}),
        ("init_sigma_w2_0.011", 8, {"sigma_omega_sq": 0.011}),
    ]


#: The templates of the ablation: name -> (built-in template, harmonics kept).
TEMPLATES = {"default": ("default", None), "default_cut9": ("default", 9), "default_cut8": ("default", 8),
             "nyquist9": ("nyquist9", None)}


def run(trials: int = 100, sigma: float = SIGMA, seed: int = 0, templates=tuple(TEMPLATES), variants=None):
    """Rows (template, harmonics, variant, predictor, mean RMSE, its SEM, n) for the named
    ``templates`` and EKF ``variants`` (labels of ``ekf_variants``; None: all)."""
    import jax
    import jax.numpy as jnp

    from mocomp.mocap.sensor import sample_times
    from mocomp.mocap.template import CycleTemplate, named_template
    from mocomp.mocap.traces import cardiac_batch, make_condition
    from mocomp.models.predictors import batch_rmse_checked, make_predictor

    t = sample_times(40.0, FS)
    n_init = int(30.0 * FS)
    keys = jax.random.split(jax.random.PRNGKey(seed), trials)
    cond = make_condition(60.0, 0.0, 30.0, 0.0, sigma)
    rows = []

    def score(pred, params, y, z):
        r, ok = jax.jit(lambda p, zz, yy: batch_rmse_checked(pred, p, zz, yy, n_init, 1))(params, z, y)
        r = np.asarray(r, float)[np.asarray(ok)]
        return float(r.mean()), float(r.std(ddof=1) / math.sqrt(r.size)), int(r.size)

    for tname in templates:
        base, keep = TEMPLATES[tname]
        tpl0 = named_template(base)
        m_tpl = keep or tpl0.amp.shape[0]
        tpl = CycleTemplate(tpl0.offset, tpl0.amp[:m_tpl], tpl0.phase[:m_tpl])
        y, z = jax.jit(lambda k, tpl=tpl: cardiac_batch(k, t, tpl, cond, 40.0, 80.0))(keys)
        others = [("last_cycle", {}, {}), ("ar", {"order": 30}, {}), ("fading_ar", {"order": 30}, {"fading": 0.985}),
                  ("wflc", {"harmonics": 8, "n_init": 280}, {"mu0": 7e-6, "mu1": 0.03})]
        for name, static, pv in others:
            pred = make_predictor(name, FS, **static)
            params = pred.default_params()._replace(**{k: jnp.float32(v) for k, v in pv.items()
                                                       if k in pred.default_params()._fields})
            rows.append((tname, m_tpl, "paper", name, *score(pred, params, y, z)))
        for label, m, kw in ekf_variants(sigma, FS):
            if variants is not None and label not in variants:
                continue
            pred = make_predictor("ekf", FS, harmonics=m, n_init=280)
            vals = {"sigma_r": sigma, **PAPER, **kw}
            params = pred.default_params()._replace(**{k: jnp.float32(v) for k, v in vals.items()})
            rows.append((tname, m_tpl, label, "ekf", *score(pred, params, y, z)))
        print(tname, [f"{r[2]}/{r[3]}={r[4]:.4f}" for r in rows if r[0] == tname], flush=True)
    return rows


def main(argv=None) -> None:
    import pandas as pd

    from .checkpoint import atomic_write

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--out", default="results")
    a = ap.parse_args(argv)
    rows = run(a.trials)
    df = pd.DataFrame(rows, columns=["template", "template_harmonics", "variant", "predictor",
                                     "rmse_mean_mm", "rmse_sem_mm", "n"])
    df["sigma_mm"] = SIGMA
    out = Path(a.out) / "fig9a_ablation.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda p: df.to_csv(p, index=False, float_format="%.6g", lineterminator="\n"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
