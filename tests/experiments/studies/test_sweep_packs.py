"""Packed sweep conditions (``sweep.pack = true``, off by default): conditions that share their
predictor programs run in one call per predictor (a parameter set per trace where the conditions'
parameters differ).
Reference: the same sweep unpacked (one call per condition, the CPU default); per-trial RMSEs
agree to 1e-5 relative (float32 rounding of the same arithmetic in other vector lanes)."""
import numpy as np
import pytest

from mocomp.experiments import runner
from mocomp.experiments.studies import sweep


def test_condition_packs_group_equal_signatures_up_to_the_chunk():
    sigs = ["a", "a", "b", "a", "b"]
    assert sweep.condition_packs(sigs, 10, 30, True) == [[0, 1, 3], [2, 4]]
    assert sweep.condition_packs(sigs, 10, 20, True) == [[0, 1], [2, 4], [3]]
    assert sweep.condition_packs(sigs, 10, 19, True) == [[0], [1], [2], [3], [4]]
    assert sweep.condition_packs(sigs, 10, 30, False) == [[0], [1], [2], [3], [4]]


def _run(tmp_path, small_sweep, name, chunk, pack, lines):
    _, res = runner.run_study(small_sweep(name, 3, chunk, pack), tmp_path / name, log=lines.append)
    return res


def test_packed_sweep_equals_the_unpacked_one(tmp_path, monkeypatch, small_sweep):
    from mocomp.experiments import evaluation

    plain_lines, packed_lines = [], []
    plain = _run(tmp_path, small_sweep, "plain", 9, False, plain_lines)  # chunk 9, not packed: the default
    evaluation.batch_checked_fn.cache_clear()
    real, built = evaluation.batch_checked_fn, set()

    def recording(pred, *a, per_trace=False, **k):
        built.add((pred.name, per_trace))
        return real(pred, *a, per_trace=per_trace, **k)

    monkeypatch.setattr(evaluation, "batch_checked_fn", recording)
    packed = _run(tmp_path, small_sweep, "packed", 9, True, packed_lines)
    assert any("conditions 1-3/3" in line for line in packed_lines), packed_lines
    assert not any("conditions" in line for line in plain_lines)
    # one program per predictor for the pack, nothing per condition: the unpacked program where
    # the conditions share the parameters, the per-trace one for the EKF (sigma_R = the noise)
    assert real.cache_info().currsize == 5
    assert built == {("ar", False), ("fading_ar", False), ("wflc", False), ("last_cycle", False), ("ekf", True)}
    a, b = plain.arrays["_trials"], packed.arrays["_trials"]
    assert sorted(a) == sorted(b) and len(a) == 15
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=0, err_msg=k)
    ta, tb = plain.tables[""], packed.tables[""]
    assert list(ta["predictor"]) == list(tb["predictor"]) and list(ta["value"]) == list(tb["value"])
    np.testing.assert_allclose(tb["rmse_mean_mm"], ta["rmse_mean_mm"], rtol=1e-5)


def test_an_interrupted_packed_sweep_resumes_to_the_uninterrupted_csv(small_sweep, stop_and_resume):
    """chunk 6 of 3 trials: packs of two conditions ([1, 2], [3]); stopped after the first."""
    seen = stop_and_resume(small_sweep("packs", 3, 6, True), "packs", ["packs.csv"], n_first=1)
    assert [k for k, _ in seen] == ["c0000-0001_t000000000", "c0002_t000000000"]


def test_per_trace_parameters_need_the_xla_backend():
    from mocomp.models.predictors import batch_rmse_checked, make_predictor

    pred = make_predictor("ekf", 28.0)
    with pytest.raises(ValueError, match="per-trace parameters need backend='xla'"):
        batch_rmse_checked(pred, pred.default_params(), np.zeros((2, 400)), np.zeros((2, 400)), 300, 1,
                           backend="kernel", per_trace=True)
