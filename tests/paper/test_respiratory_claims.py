"""The respiratory claims of Schweikard et al. (2000) (``experiments.claims_resp``).

Their studies take minutes on a 2-core CPU (MJX arm, real traces), so ``mocomp reproduce`` runs
them; here every claim is evaluated on the committed result files, the predictions that hold are
asserted, the ones that do not are strict expected failures (``OPEN``), and each kind of
evaluator has a negative control: the same test on a perturbed method or threshold fails.
"""
from pathlib import Path

import pytest

from mocomp.experiments import claims, claims_resp
from mocomp.experiments.study import ResultFiles

RESULTS = Path(__file__).resolve().parents[2] / "results"
NAMES = {"resp_train": "resp_training_size", "resp_corr": "resp_correlation",
         "resp_pm": "resp_patient_motion", "resp_real": "resp_real", "table1": "table1_robot_lag"}

OPEN = {
    "S-margin": "the paper's deformation model does not halve the uncompensated error on the IntERAct "
                "pairs (x0.56)",
    "S-pm": "the deformation model's own deviation before a shift (p95) is as large as a 5 mm shift's, "
            "so the calibrated δ lets a third of the shifts through",
    "S-breathing_lag_error": "the lag error at 2-4 mm/s comes out below the paper's 1-2 mm",
}


def _files(source):
    files = ResultFiles(RESULTS, NAMES[source])
    if not files.has("", "json"):
        pytest.skip(f"no committed result {NAMES[source]}")
    return files


def _cases():
    for c in claims_resp.CLAIMS:
        if c.kind != "prediction":
            continue
        marks = [pytest.mark.xfail(strict=True, reason=OPEN[c.id])] if c.id in OPEN else []
        yield pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("claim", list(_cases()))
def test_prediction_holds_on_the_committed_results(claim):
    ours, holds = claim.evaluate(_files(claim.source))
    assert holds, f"{claim.id}: {claim.text}: paper {claim.paper_value}, ours {ours}"


def test_margin_claim_counts_the_internal_targets_only():
    """S-margin is about internal targets: its medians are over the IntERAct pairs of the table,
    not its ExtMarker traces (a chest marker predicted from another), computed here by hand."""
    files = _files("resp_real")
    t = files.table()
    pairs = t[~t.trace.str.startswith("extmarker")]
    assert pairs.trace.nunique() < t.trace.nunique()  # the table holds both kinds
    med = pairs.groupby("method").rmse_mm.median()
    ours, _ = claims_resp.margin_reduced()(files)
    assert ours == (f"{med['deformation']:.2f} vs {med['none']:.2f} mm uncompensated "
                    f"(x{med['deformation'] / med['none']:.2f}) on {pairs.trace.nunique()} pairs")


def test_registered_with_the_cardiac_claims():
    ids = {c.id for c in claims.CLAIMS}
    assert {c.id for c in claims_resp.CLAIMS} <= ids and set(claims_resp.SOURCES) <= set(claims.SOURCES)


def test_negative_controls():
    # the training-size test fails for a model whose error keeps falling with more points
    assert not claims_resp.few_points_suffice("synthetic", method="dual_linear")(_files("resp_train"))[1]
    # the margin test fails when 'tracking' is no compensation at all
    assert not claims_resp.margin_reduced(method="none")(_files("resp_real"))[1]
    # the detection test fails for a threshold far above the shift (10 mm for a 5 mm shift)
    t = _files("resp_pm").table()
    row = t[(t.method == "deformation") & (t.shift_mm == 5.0) & (t.delta.astype(str) == "10")]
    assert float(row.tpr_next_xray.iloc[0]) < 0.9
    # the held-out margin test fails for no compensation, and for the paper's model at FIFO 5
    assert not claims_resp.margin_reduced_held_out("none", 5)(_files("resp_corr"))[1]
    assert not claims_resp.margin_reduced_held_out("deformation", 5)(_files("resp_corr"))[1]
    # the regression test fails against a paper value far from ours
    assert not claims_resp.regression_rms("interact", paper=5.0)(_files("resp_corr"))[1]


def test_table1_kinds_are_the_studys_own():
    """The claims' kind of each Table 1 row (from the config's ``paper.fit_to``) is the kind the
    robot-lag study wrote for it: the row fitted to is "fitted", the others predictions."""
    rows = _files("table1").table("_claims").set_index("id").kind
    kinds = {c.id.removeprefix("S-"): c.kind for c in claims_resp.CLAIMS if c.source == "table1"}
    assert kinds and all(rows[rid] == k for rid, k in kinds.items())
    assert sorted(k for k in kinds.values() if k == "fitted") == ["fitted"]


def test_reproduce_only_keeps_the_other_rows(tmp_path):
    """``mocomp reproduce --only``: the re-evaluated rows replace theirs, every other row of the
    committed claims.csv comes back unchanged and in the registered order (round trip to the
    same bytes when nothing changed)."""
    claims._load_respiratory()
    committed = RESULTS / "claims.csv"
    if not committed.is_file():
        pytest.skip("no committed claims.csv")
    old = claims.read_table(committed)
    new = old[old.source == "resp_corr"].assign(ours="changed", holds=False)
    merged = claims.merge_rows(old, new)
    assert list(merged.id) == list(old.id)
    changed = merged.source == "resp_corr"
    assert changed.any() and (merged.ours[changed] == "changed").all() and not merged.holds[changed].any()
    assert merged[~changed].equals(old[~changed])
    out = tmp_path / "claims.csv"
    claims.merge_rows(old, old.iloc[:0]).to_csv(out, index=False, lineterminator="\n")
    assert out.read_bytes() == committed.read_bytes()
