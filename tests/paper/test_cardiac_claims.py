"""The cardiac claims of Yuen et al. (2009) as tests that can fail (``experiments.claims``).

Every *prediction* claim is asserted at the reduced, seeded size of ``mocomp reproduce``; the
ones that do not hold today are listed in ``OPEN`` as strict expected failures (an improvement
that makes one hold fails the suite until it is moved out of the list).  For each kind of claim a
negative control reruns its study with a perturbed predictor or parameter and checks that the
claim then fails.
"""
import pytest

from mocomp.experiments import claims

OPEN = {  # prediction claims that do not hold today, with the measured reason (README)
    "Y-9A-ekf": "EKF above σR at σR = 0.3 mm (the template's harmonics 9-12 and Q read per sample: fig9a_ablation)",
    "Y-9A-best": "AR(30) beats the EKF at σR = 0.3 mm",
    "Y-9A-fading": "fading AR at 0.77 σR at σR = 3 mm, below the 0.8 σR band",
    "Y-11-ar": "the subjects' beat-to-beat variability is above the AR's crossing of σR (fig11_ablation A)",
    "Y-9B-wflc": "the WFLC is 1.28x the EKF at ΔHR = 0 (100 trials), above the 1.2x band",
    "Y-6-added": "the simulated instrument adds 0.013-0.037 mm (paper 0.14 mm)",
    "Y-6-mci-3.3": "the MCI's error at σR = 3.3 mm (held out of the sensor fit) is 1.04 mm, 15.8 % below "
                   "the paper's 1.23 mm",
    "Y-54-ekf": "the EKF's rate estimation: 1.6x at σHR 2 bpm, 2.6x at 4 with re-locking; 1.3x with the rate known (fig11_ablation B)",
    "Y-9A-fading-below": "fading AR at 1.10 σR at σR = 0.3 mm (the paper lists it among the filters below σR)",
    "Y-9A-fading-lc": "fading AR (f = 0.985) above the last cycle at σR = 0.3 mm",
    "Y-11-lc": "the last cycle beats the AR on 3 of the 5 (seed-1) synthetic subjects",
}

SLOW = {"servo", "servo_hr", "mci"}  # minutes on a 2-core CPU: run by `mocomp reproduce`


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("claims")


@pytest.fixture(scope="session")
def files_of(work):
    cache = {}

    def get(key):
        if key not in cache:
            cache[key] = claims.run_source(key, work)
        return cache[key]

    return get


def _cases():
    for c in claims.CLAIMS:
        if c.kind != "prediction" or c.source in SLOW:
            continue
        marks = [pytest.mark.xfail(strict=True, reason=OPEN[c.id])] if c.id in OPEN else []
        yield pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("claim", list(_cases()))
def test_prediction_holds(claim, files_of):
    ours, holds = claim.evaluate(files_of(claim.source))
    assert holds, f"{claim.id}: {claim.text}: paper {claim.paper_value}, ours {ours}"


def test_every_claim_has_a_kind_and_a_source():
    assert len({c.id for c in claims.CLAIMS}) == len(claims.CLAIMS)
    for c in claims.CLAIMS:
        assert c.kind in claims.KINDS and c.source in claims.SOURCES, c.id
    assert set(OPEN) <= {c.id for c in claims.CLAIMS if c.kind == "prediction"}


# ---- negative controls: a perturbed predictor or parameter makes the claim fail ------------------

def _perturbed(work, key, overrides, name):
    claims.SOURCES[name] = claims.SOURCES[key]
    try:
        return claims.run_source(name, work, overrides=overrides)
    finally:
        del claims.SOURCES[name]


def _claim(cid):
    return next(c for c in claims.CLAIMS if c.id == cid)


def test_negative_control_below_sigma(work):
    """An AR of order 1 cannot predict the cardiac motion: 'AR below σR' must fail."""
    files = _perturbed(work, "fig9a", ("eval.trials=20", "predictors.ar.order=1"), "neg_fig9a")
    assert not _claim("Y-9A-ar").evaluate(files)[1]


def test_negative_control_ordering(work):
    """A one-harmonic EKF is no longer the best filter after a rate step."""
    files = _perturbed(work, "fig9b", ("eval.trials=20", "predictors.ekf.harmonics=1",
                                       "predictors.fading_ar.fading=1.0",
                                       "sweep.values=[-6.0, 0.0, 6.0]"), "neg_fig9b")
    assert not _claim("Y-9B-best").evaluate(files)[1]
    assert not _claim("Y-9B-ekf").evaluate(files)[1]
    # ... nor the only one below σR for most steps; and a fading AR that does not fade (f = 1,
    # the AR itself) is not less accurate than the AR, nor comparable to the last cycle after a step
    assert not _claim("Y-9B-only").evaluate(files)[1]
    assert not _claim("Y-9B-fading-cost").evaluate(files)[1]
    assert not _claim("Y-9B-lc").evaluate(files)[1]
    # the one-harmonic EKF is far from the AR at ΔHR = 0, and is not slow only above 4 bpm: the
    # ratio and the threshold checks read the perturbed filter
    assert not claims.ratio_at("ekf", "ar", 0.0, 1.2)(files)[1]
    assert not claims.above_sigma_where("ar", lambda v: v <= 0)(files)[1]


def test_negative_control_per_subject(work):
    """A WFLC with frozen gains is not the worst predictor of every subject ... and an EKF whose
    rate cannot move is not the best of every subject."""
    files = _perturbed(work, "fig11", ("eval.trials=10", "predictors.ekf.q_omega=0.0",
                                       "predictors.ekf.sigma_omega_sq=1e-8"), "neg_fig11")
    assert not _claim("Y-11-ekf").evaluate(files)[1]


def test_negative_control_in_phase(work):
    """The paper's EKF without mocomp's re-locking loses lock at σHR = 4 bpm (fig11_ablation B:
    on a quarter of the trials): 'EKF remains in phase' must fail for it (20 trials of 10 s, the EKF only,
    free space)."""
    ekf = ("predictors={ekf = {harmonics = 8, n_init = 280, sigma1_sq = 2.0, sigma_omega_sq = 0.11, "
           "q_omega = 1e-3}}")
    files = _perturbed(work, "servo_hr", ("eval.trials=20", "eval.eval_s=10.0", "motion.sigma_hr_bpm=[4.0]",
                                          "contact.enabled=false", ekf), "neg_servo_hr")
    ours, holds = _claim("Y-54-phase").evaluate(files)
    assert not holds, ours
