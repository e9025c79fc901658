"""Calibration of the synthetic RR population (``mocap.rr_synth.DEFAULT_POPULATION``) and its check
on held-out records.

Targets: the quartiles (25 %, 50 %, 75 %) of the 5-minute window statistics mean NN, SDNN, RMSSD
and LF/HF (``mocap.hrv``) of a *reference population* made of two equal halves:

* the 5-minute windows of the nsr2db 24-hour RR records (``nsr2db_rr``) of every subject that is
  not held out (``split``), and
* the published short-term norms for healthy adults of Nunan et al. (2010, Pacing Clin
  Electrophysiol 33(11):1407-1417; ``NUNAN_2010``: mean +- s.d. over 44 studies, 21,438 people),
  each taken as the log-normal with that mean and s.d.

Their mixture (``mixture_quantiles``, weight ``PRIOR_WEIGHT`` on the norms) gives the quartiles.
24-hour Holter windows include sleep and activity (faster, more LF-dominated hearts than a rested
5-minute recording); the norms pull the target towards resting short-term recordings.

Split (by subject, so that no held-out subject is calibrated on): the held-out references are
the 25 nsrdb segments (``nsrdb_nn``, 5 other subjects of another database) and the WFDB
annotations of ``nsr2db_wfdb`` (nsr001, nsr004); these two subjects' text records are dropped
from the calibration set.  ``check`` compares fresh synthetic subjects (another seed, more of
them) with every reference and writes ``results/rr_generalisation.csv``.

Unknowns: the eight log-normal parameters of ``Population`` (log-median and log-std of mean RR,
HF std, LF/HF power ratio and VLF/HF std ratio).  Each statistic is steered mainly by one
parameter pair (mean NN <- mean RR, RMSSD <- HF std, LF/HF <- power ratio, SDNN <- VLF/HF ratio),
so a damped fixed-point iteration converges: medians move by the log-ratio of target to
simulated median (VLF by the variance difference), log-stds by the ratio of the log
inter-quartile ranges.  The same subject keys are used in every iteration (common random
numbers), so the map is deterministic and the iteration settles instead of chasing Monte Carlo
noise.

    python -m mocomp.experiments.calibrate_rr [DATA_ROOT [OUT_DIR]]

DATA_ROOT holds nsr2db_rr/, nsrdb_nn/ and nsr2db_wfdb/ (default: the data root, ``$MOCOMP_DATA``);
writes OUT_DIR/rr_calibration.json and OUT_DIR/rr_generalisation.csv (default ``results``).
The printed ``Population(...)`` literal is what ``mocap/rr_synth.py`` holds as its default.
"""
from __future__ import annotations


from mocomp.experiments.xla_flags import configure  # noqa: E402

configure()

import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from mocomp.mocap.hrv import hrv_stats, split_windows, window_stats  # noqa: E402
from mocomp.mocap.io import TraceWarning  # noqa: E402
from mocomp.mocap.rr import list_records, read_rr  # noqa: E402
from mocomp.mocap.rr_synth import (Population, draw_subject, population_from_log,  # noqa: E402
                                   subject_rr)

from .config import ConfigError  # noqa: E402

# Starting point of the iteration (so that a rerun reproduces the default exactly): rough values
# from the README reference statistics -- SDNN ~55 ms, RMSSD ~38 ms, LF/HF ~2.7 -- with RMSSD^2 ~
# 2 (0.69 sd_hf^2 + 0.12 sd_lf^2) for beats at ~0.8 s sampling 0.25 Hz / 0.1 Hz oscillations.
INITIAL = Population(mean_rr_med_s=0.8622, mean_rr_lsd=0.1896, sd_hf_med_s=0.02427, sd_hf_lsd=0.4466,
                     lf_hf_med=2.729, lf_hf_lsd=0.5007, vlf_hf_med=0.75, vlf_hf_lsd=0.3)

# Held at INITIAL, not fitted: the log-std of the VLF/HF ratio (index 7) is not identified by
# the quartiles.  Measured with 256 subjects: raising it from 0 to 1.1 widens the synthetic SDNN
# quartile ratio only from 1.96 to 2.09 (real nsrdb: 2.10) while the upper tail explodes (95th
# percentile of 5-min SDNN 170 ms against 121 ms in the real segments); a free fit drifts there.
FIXED = (7,)

CAL_STATS = ("mean_nn_ms", "sdnn_ms", "rmssd_ms", "lf_hf")
QUARTILES = (25.0, 50.0, 75.0)

# Nunan, Sandercock & Brodie (2010), "A quantitative systematic review of normal values for
# short-term heart rate variability in healthy adults", Pacing Clin Electrophysiol
# 33(11):1407-1417: mean +- s.d. of short-term (5-min) values across the included studies.
NUNAN_2010 = {"mean_nn_ms": (926.0, 90.0), "sdnn_ms": (50.0, 16.0), "rmssd_ms": (42.0, 15.0),
              "lf_hf": (2.8, 2.6)}
PRIOR_WEIGHT = 0.5   # share of the published norms in the reference population (the rest: nsr2db)

CAL_SEED, CAL_SUBJECTS = 0, 256        # the fit's common random numbers
CHECK_SEED, CHECK_SUBJECTS = 1, 1024   # fresh subjects for the check (never seen by the fit)


# ---- reference populations ---------------------------------------------------------------------

def real_window_stats(folder_or_files, fmt: str = "auto", out_of_range: str = "split") -> dict:
    """5-minute window statistics of every record, concatenated (arrays keyed by statistic).

    Intervals outside the loaders' range are dropped as gaps (``out_of_range='split'``); the
    loaders' warnings about them are silenced here (the counts are in each ``RRSeries``).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceWarning)
        per = [window_stats(s.rr_s, s.run_start) for s in
               (read_rr(p, fmt, out_of_range=out_of_range) for p in list_records(folder_or_files, fmt))]
    return {k: np.concatenate([p[k] for p in per]) for k in per[0]}


def quartiles(stats: dict) -> dict:
    return {k: np.percentile(stats[k], QUARTILES).tolist() for k in CAL_STATS}


def lognormal_from_moments(mean: float, sd: float) -> tuple[float, float]:
    """(mu, sigma) of the log-normal with the given mean and s.d.: sigma^2 = ln(1 + (sd/mean)^2),
    mu = ln(mean) - sigma^2 / 2."""
    if not (mean > 0 and sd > 0):
        raise ValueError(f"log-normal needs mean > 0 and sd > 0, got mean={mean}, sd={sd}")
    s2 = math.log1p((sd / mean) ** 2)
    return math.log(mean) - 0.5 * s2, math.sqrt(s2)


def lognormal_quantiles(mean: float, sd: float, q=QUARTILES) -> list[float]:
    """Percentiles ``q`` (in %) of that log-normal: exp(mu + sigma z_q)."""
    from statistics import NormalDist

    mu, sigma = lognormal_from_moments(mean, sd)
    return [math.exp(mu + sigma * NormalDist().inv_cdf(p / 100.0)) for p in q]


def mixture_quantiles(samples: np.ndarray, prior: tuple[float, float], weight: float,
                      q=QUARTILES, n_bisect: int = 200) -> list[float]:
    """Percentiles of the mixture (1 - weight) * empirical(samples) + weight * log-normal(prior).

    F(x) = (1 - w) #{samples <= x} / n + w Phi((ln x - mu) / sigma) is monotone; each quantile
    is found by bisection on ln x (``n_bisect`` halvings of a bracket holding every sample and
    the log-normal's 1e-9..1-1e-9 range).
    """
    from statistics import NormalDist

    x = np.sort(np.asarray(samples, float))
    if x.size == 0 or np.any(x <= 0):
        raise ValueError("mixture_quantiles: samples must be positive and non-empty")
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"mixture weight must lie in [0, 1], got {weight}")
    mu, sigma = lognormal_from_moments(*prior)
    nd = NormalDist()

    def cdf(lx):
        return (1 - weight) * np.searchsorted(x, math.exp(lx), side="right") / x.size \
            + weight * nd.cdf((lx - mu) / sigma)

    lo = min(math.log(x[0]), mu - 6 * sigma)
    hi = max(math.log(x[-1]), mu + 6 * sigma)
    out = []
    for p in q:
        a, b = lo, hi
        for _ in range(n_bisect):
            m = 0.5 * (a + b)
            a, b = (m, b) if cdf(m) < p / 100.0 else (a, m)
        out.append(math.exp(b))
    return out


class Split(NamedTuple):
    """Which records calibrate and which check (paths; subject names of the held-out nsr2db)."""

    calibration: tuple[Path, ...]
    held_out: dict            # reference name -> folder or files
    held_out_subjects: tuple[str, ...]


def split(root: str | Path) -> Split:
    """Calibration = nsr2db_rr subjects absent from nsr2db_wfdb; held out = nsrdb_nn, nsr2db_wfdb."""
    root = Path(root)
    for sub in ("nsr2db_rr", "nsrdb_nn", "nsr2db_wfdb"):
        if not (root / sub).is_dir():
            raise ConfigError(f"{root / sub}: no such folder (the data root must hold nsr2db_rr/, "
                              f"nsrdb_nn/ and nsr2db_wfdb/)")
    held = tuple(sorted(p.stem for p in (root / "nsr2db_wfdb").glob("*.hea")))
    cal = tuple(p for p in list_records(root / "nsr2db_rr", "nsr2db_rr") if p.name.split("_")[0] not in held)
    if not cal:
        raise ConfigError(f"{root / 'nsr2db_rr'}: no subject left for calibration after holding out {held}")
    return Split(cal, {"nsrdb_nn": root / "nsrdb_nn", "nsr2db_wfdb": root / "nsr2db_wfdb"}, held)


def calibration_target(cal_stats: dict, weight: float = PRIOR_WEIGHT) -> dict:
    """Quartiles of the reference population: nsr2db windows mixed with the published norms."""
    return {k: mixture_quantiles(cal_stats[k], NUNAN_2010[k], weight) for k in CAL_STATS}


# ---- synthetic subjects ------------------------------------------------------------------------

_batch = jax.jit(jax.vmap(lambda ks, kr, pop_theta, base: subject_rr(
    kr, draw_subject(ks, population_from_log_traced(pop_theta, base)), 300.0), in_axes=(0, 0, None, None)),
    static_argnums=(3,))


def population_from_log_traced(theta, base: Population) -> Population:
    """``population_from_log`` with traced values (inside jit)."""
    e = jax.numpy.exp
    a = jax.numpy.abs
    return base._replace(mean_rr_med_s=e(theta[0]), mean_rr_lsd=a(theta[1]), sd_hf_med_s=e(theta[2]),
                         sd_hf_lsd=a(theta[3]), lf_hf_med=e(theta[4]), lf_hf_lsd=a(theta[5]),
                         vlf_hf_med=e(theta[6]), vlf_hf_lsd=a(theta[7]))


def synthetic_window_stats(pop: Population, n_subjects: int = CAL_SUBJECTS, seed: int = CAL_SEED) -> dict:
    """Statistics of the first 5-minute window of ``n_subjects`` subjects (fixed keys)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 2 * n_subjects).reshape(2, n_subjects, -1)
    base = pop._replace(**{f: 0.0 for f in ("mean_rr_med_s", "mean_rr_lsd", "sd_hf_med_s", "sd_hf_lsd",
                                            "lf_hf_med", "lf_hf_lsd", "vlf_hf_med", "vlf_hf_lsd")})
    rr = np.asarray(_batch(keys[0], keys[1], pop.log_params(), base), float)
    rows = [hrv_stats(split_windows(r)[0]) for r in rr]
    return {k: np.asarray([r[k] for r in rows]) for k in rows[0]}


def calibrate(target: dict, start: Population = INITIAL, n_subjects: int = CAL_SUBJECTS,
              n_iter: int = 25, seed: int = CAL_SEED, damping: float = 0.7, log=print) -> tuple[Population, dict]:
    """Fit the population so that synthetic quartiles match ``target`` ({stat: [q25, q50, q75]})."""
    theta = np.asarray(start.log_params(), float)
    pairs = {"mean_nn_ms": (0, 1), "rmssd_ms": (2, 3), "lf_hf": (4, 5), "sdnn_ms": (6, 7)}
    history = []
    for it in range(n_iter + 1):
        pop = population_from_log(theta, start)
        sim = quartiles(synthetic_window_stats(pop, n_subjects, seed))
        err = {k: math.log(sim[k][1] / target[k][1]) for k in CAL_STATS}
        history.append({"iter": it, "theta": theta.tolist(), "sim": sim, "log_median_error": err})
        log(f"iter {it:2d} " + " ".join(f"{k}={sim[k][1]:.3g}[{sim[k][0]:.3g},{sim[k][2]:.3g}]"
                                        for k in CAL_STATS))
        if it == n_iter:
            break
        new = theta.copy()
        for k, (im, il) in pairs.items():
            t_iqr = math.log(target[k][2] / target[k][0])
            s_iqr = math.log(sim[k][2] / sim[k][0])
            if il not in FIXED:
                new[il] = abs(theta[il]) * (t_iqr / s_iqr) ** damping
            if k == "sdnn_ms":  # VLF variance makes up the SDNN^2 not explained by LF + HF
                sd_vlf = math.exp(theta[im] + theta[2])  # theta[2]: log median HF std (s)
                vlf2 = sd_vlf ** 2 + 1e-6 * (target[k][1] ** 2 - sim[k][1] ** 2)
                goal = 0.5 * math.log(max(vlf2, 1e-8)) - new[2]
                new[im] = theta[im] + damping * (goal - theta[im])
            else:
                new[im] = theta[im] - damping * err[k]
        theta = new
    return population_from_log(theta, start), {"history": history, "final": history[-1]}


# ---- check on every reference ------------------------------------------------------------------

CHECK_COLUMNS = ("statistic", "reference", "role", "n_windows", "generator_q25", "generator_median",
                 "generator_q75", "reference_q25", "reference_median", "reference_q75",
                 "generator_median_in_reference_iqr")


def check_rows(gen: dict, references: dict) -> list[dict]:
    """One row per statistic x reference: generator quartiles beside the reference's, in-IQR flag.

    ``gen``: {stat: [q25, q50, q75]}; ``references``: name -> (role, n_windows or None for
    published norms, {stat: quartiles}); role is target, calibration, prior or held_out.
    """
    rows = []
    for k in CAL_STATS:
        for name, (role, n, ref) in references.items():
            g, r = gen[k], ref[k]
            rows.append(dict(zip(CHECK_COLUMNS, (k, name, role, n, *g, *r, bool(r[0] <= g[1] <= r[2])))))
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    def fmt(v):
        return f"{v:.6g}" if isinstance(v, float) else "" if v is None else str(v)

    text = ",".join(CHECK_COLUMNS) + "\n" + "".join(",".join(fmt(r[c]) for c in CHECK_COLUMNS) + "\n"
                                                     for r in rows)
    path.write_text(text)


def population_literal(pop: Population) -> str:
    return ("Population(\n    mean_rr_med_s={:.5g}, mean_rr_lsd={:.5g}, sd_hf_med_s={:.5g}, sd_hf_lsd={:.5g},\n"
            "    lf_hf_med={:.5g}, lf_hf_lsd={:.5g}, vlf_hf_med={:.5g}, vlf_hf_lsd={:.5g})").format(*pop[:8])


def run(root: str | Path, out_dir: str | Path = "results", log=print) -> tuple[Population, dict]:
    """Calibrate on the calibration split, check on every reference, write both result files."""
    from .checkpoint import atomic_write
    from .runner import environment, rel

    sp = split(root)
    cal_stats = real_window_stats(sp.calibration, "nsr2db_rr")
    target = calibration_target(cal_stats)
    log("target quartiles: " + str({k: [round(v, 3) for v in q] for k, q in target.items()}))
    pop, info = calibrate(target, log=log)
    log(population_literal(pop))

    gen = quartiles(synthetic_window_stats(pop, CHECK_SUBJECTS, CHECK_SEED))
    n_cal = int(cal_stats["mean_nn_ms"].size)
    refs = {"calibration_target": ("target", n_cal, target),
            "nsr2db_rr_calibration": ("calibration", n_cal, quartiles(cal_stats)),
            "nunan2010": ("prior", None, {k: lognormal_quantiles(*NUNAN_2010[k]) for k in CAL_STATS})}
    for name, src in sp.held_out.items():
        st = real_window_stats(src)
        refs[name] = ("held_out", int(st["mean_nn_ms"].size), quartiles(st))
    rows = check_rows(gen, refs)
    for r in rows:
        log("{statistic:>10} {reference:>22} {role:>11}  generator {generator_median:8.4g} "
            "[{generator_q25:.4g}, {generator_q75:.4g}]  reference {reference_median:8.4g} "
            "[{reference_q25:.4g}, {reference_q75:.4g}]  in IQR: {generator_median_in_reference_iqr}".format(**r))

    out_dir = Path(out_dir)
    record = {
        "split": {"calibration": [rel(p) for p in sp.calibration],
                  "held_out": {k: rel(v) for k, v in sp.held_out.items()},
                  "held_out_subjects": list(sp.held_out_subjects)},
        "prior": {"source": "Nunan, Sandercock & Brodie 2010, Pacing Clin Electrophysiol 33(11):1407-1417",
                  "mean_sd": NUNAN_2010, "weight": PRIOR_WEIGHT, "form": "log-normal with that mean and s.d."},
        "target_quartiles": target, "population": pop._asdict(),
        "synthetic_quartiles": info["final"]["sim"], "history": info["history"],
        "check": {"seed": CHECK_SEED, "n_subjects": CHECK_SUBJECTS, "rows": rows},
        "environment": environment()}
    atomic_write(out_dir / "rr_calibration.json", lambda p: p.write_text(json.dumps(record, indent=2)))
    atomic_write(out_dir / "rr_generalisation.csv", lambda p: write_csv(p, rows))
    log(f"wrote {out_dir / 'rr_calibration.json'} and {out_dir / 'rr_generalisation.csv'}")
    return pop, record


def main(argv=None) -> int:
    from .runner import data_root

    argv = sys.argv[1:] if argv is None else argv
    root = argv[0] if argv else data_root()
    try:
        run(root, argv[1] if len(argv) > 1 else "results")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
