"""MJX throughput benchmark (experiments/bench_mjx.py): not a timing test.  Each system's benchmarked
jitted function computes what the library / study code computes on the same inputs, the rows
count the physics steps right and have a positive finite rate, and the CLI writes its CSV."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from mocomp.experiments import bench_mjx
from mocomp.experiments.runner import run_study
from mocomp.experiments.studies import servo as servo_study
from mocomp.experiments.studies.servo import ServoBaseline
from mocomp.models import arm, mci

B = 2


def _check_row(row, system, steps):
    assert row["system"] == system and row["batch"] == B and row["dtype"] == "float32"
    assert row["sim_steps_per_trace"] == steps
    assert math.isfinite(row["steps_per_s"]) and row["steps_per_s"] > 0
    assert row["run_s"] > 0 and row["compile_plus_first_s"] >= row["run_s"]
    assert row["steps_per_s"] == pytest.approx(B * steps / row["run_s"])
    assert math.isfinite(row["tracking_rmse_mm"])


def test_mci_bench_equals_library_rollout():
    case = bench_mjx.mci_case(B, 0.2)
    row = bench_mjx.run_case(case, repeat=1)
    _check_row(row, "mci", 200)
    q, f = row["_out"]
    assert q.shape == (B, 200)
    inf = case.info
    y = inf["target_m"]
    q_ref, f_ref = jax.jit(mci.batch_rollout, static_argnums=4)(inf["servo"], y, inf["noise_m"], y[:, 0],
                                                                inf["latency"], y)
    np.testing.assert_allclose(np.asarray(q), np.asarray(q_ref), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(f), np.asarray(f_ref), rtol=1e-5, atol=1e-6)
    assert row["tracking_rmse_mm"] == pytest.approx(
        float(np.sqrt(np.mean((np.asarray(q_ref) - np.asarray(y)) ** 2))) / mci.MM, rel=1e-5)


def test_servo_bench_equals_servo_study(tmp_path):
    """The fused loop's tracking error is the study's mci_rmse_mm for the same (reduced) config,
    computed by the servo study itself (through the run skeleton)."""
    # the benchmark measures with white noise: the study's tracker error model is switched off
    base = servo_study.load_servo_config(bench_mjx.SERVO_CONFIG)
    white = dataclasses.replace(base.sensor, segmentation_sigma_mm=0.0, coloured_frac=0.0,
                                velocity_gain_ms=0.0, smear_frac=0.0, jitter_ms=0.0)
    case = bench_mjx.servo_case(B, 0.5, config=dataclasses.replace(base, sensor=white))
    row = bench_mjx.run_case(case, repeat=1)
    _check_row(row, "servo", 500)
    assert 0 < row["predictor_s"] and 0 < row["predictor_frac"] < 1
    cmd, q = row["_out"]
    assert cmd.shape == q.shape == (B, 500)
    cfg = dataclasses.replace(case.info["config"], baseline=ServoBaseline((75.0,)))
    assert cfg.eval.trials == B and not cfg.contact.enabled and [p.name for p in cfg.predictors] == ["ekf"]
    df = run_study(cfg, tmp_path, log=lambda msg: None)[1].tables[""]
    comp = df[df["condition"] == "compensated"]
    assert len(comp) == 1
    assert row["tracking_rmse_mm"] == pytest.approx(float(comp["mci_rmse_mm"].iloc[0]), rel=1e-4)


def test_arm_bench_equals_library_rollout():
    case = bench_mjx.arm_case(B, 0.2)
    row = bench_mjx.run_case(case, repeat=1)
    _check_row(row, "arm", 50)
    inf = case.info
    # the library's call (jitted as is, which JAX's compilation cache shares with the benchmark)
    ref = jax.jit(arm.batch_rollout)(inf["arm"], inf["target_m"], inf["q0"], inf["gains"], inf["center"])
    for got, want, width in zip(row["_out"], ref, (3, 6, 6)):
        assert got.shape == (B, 50, width)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    err = np.linalg.norm(np.asarray(ref[0]) - np.asarray(inf["target_m"]), axis=-1) / arm.MM
    assert row["tracking_rmse_mm"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-5)
    assert row["tracking_rmse_mm"] < 20.0  # the focus follows a <= 10 mm motion


@pytest.mark.parametrize("fast", [False, True])
def test_arm_step_bench_equals_mujoco_c_loop(fast):
    """``arm_step`` (mjx.step alone) against MuJoCo's own C ``mj_step`` loop on the same
    model, float64, 50 steps (0.2 s) from the same start; the focus drifts under the fixed
    treatment pose's gravity torque (the start is offset from that pose), so the comparison is
    not vacuous."""
    import mujoco

    with jax.enable_x64(True):
        case = bench_mjx.arm_step_case(B, 0.2, jnp.float64, fast=fast)
        row = bench_mjx.run_case(case, repeat=1)
    assert row["system"] == "arm_step" and row["sim_steps_per_trace"] == 50
    x = np.asarray(row["_out"])
    assert x.shape == (B, 50, 3)
    mj = arm.load_model(differentiable=True)  # what put_model got: no contact, no constraint rows
    focus = arm.ids(mj).focus
    for b in range(B):
        d = mujoco.MjData(mj)
        d.qpos[:] = np.asarray(case.info["q0"][b])
        d.ctrl[:] = np.asarray(case.info["ctrl"])
        mujoco.mj_forward(mj, d)
        ref = []
        for _ in range(50):
            mujoco.mj_kinematics(mj, d)  # FK of the joint angles before the step
            ref.append(d.site_xpos[focus].copy())
            mujoco.mj_step(mj, d)
        ref = np.asarray(ref)
        np.testing.assert_allclose(x[b], ref, rtol=0, atol=1e-9)  # m, measured 9e-16
    assert np.max(np.abs(x[:, -1] - x[:, 0])) / arm.MM > 1.0  # it moved (measured 7 mm)
    assert row["tracking_rmse_mm"] > 0


def test_cli_writes_csv(tmp_path, capsys):
    """One float64 run of the CLI (the x64 context is entered and left again)."""
    assert bench_mjx.main(["--systems", "mci", "--batch", str(B), "--seconds", "0.1", "--repeat", "1",
                           "--dtype", "float64", "--out", str(tmp_path)]) == 0
    path = tmp_path / f"mjx_{jax.devices()[0].platform}_float64.csv"
    df = pd.read_csv(path)
    assert list(df.columns) == bench_mjx.COLUMNS
    assert df["system"].tolist() == ["mci"] and df["batch"].tolist() == [B]
    assert df["sim_steps_per_trace"].tolist() == [100] and (df["dtype"] == "float64").all()
    assert (df["steps_per_s"] > 0).all() and np.isfinite(df["steps_per_s"]).all()
    assert df["device"].iloc[0].startswith(jax.devices()[0].platform)
    out = capsys.readouterr().out
    assert "steps_per_s" in out and f"wrote {path}" in out
    assert jnp.asarray(0.0).dtype == jnp.float32  # x64 is off again


def test_cli_arm_ik_every_rows(tmp_path):
    """``--arm-ik-every 1 3``: one arm row per K, the lower-rate IK named in the variant, the
    arm_step row once (it has no controller); 0 is refused."""
    assert bench_mjx.main(["--systems", "arm", "arm_step", "--batch", str(B), "--seconds", "0.02",
                           "--repeat", "1", "--arm-ik-every", "1", "3", "--out", str(tmp_path)]) == 0
    df = pd.read_csv(tmp_path / f"mjx_{jax.devices()[0].platform}_float32.csv")
    assert df["system"].tolist() == ["arm", "arm", "arm_step"]
    assert df["variant"].tolist() == ["default", "default_ik3", "default"]
    assert (df["sim_steps_per_trace"] == 5).all() and np.isfinite(df["tracking_rmse_mm"]).all()
    assert bench_mjx.arm_case(B, 0.02, ik_every=3).info["arm"].opts.ik_every == 3
    with pytest.raises(SystemExit):
        bench_mjx.main(["--systems", "arm", "--arm-ik-every", "0", "--out", str(tmp_path)])


def test_cli_arm_substeps_rows(tmp_path):
    """``--arm-substeps 1 2``: a row per S (here arm_step's; arm's and arm_replay's go through the
    same loop, their step counts are checked in the replay test), the S-step model named in the
    variant, S times the physics steps counted; 0 is refused."""
    assert bench_mjx.main(["--systems", "arm_step", "--batch", str(B), "--seconds", "0.02",
                           "--repeat", "1", "--arm-substeps", "1", "2", "--out", str(tmp_path)]) == 0
    df = pd.read_csv(tmp_path / f"mjx_{jax.devices()[0].platform}_float32.csv")
    assert df["system"].tolist() == ["arm_step", "arm_step"]
    assert df["variant"].tolist() == ["default", "default_s2"]
    assert df["sim_steps_per_trace"].tolist() == [5, 10] and np.isfinite(df["tracking_rmse_mm"]).all()
    with pytest.raises(SystemExit):
        bench_mjx.main(["--systems", "arm", "--arm-substeps", "0", "--out", str(tmp_path)])


def test_arm_replay_is_the_closed_loop_without_its_controller():
    """``arm_replay``: the closed loop's recorded torques through ``mjx.step`` alone give back its
    focus path (no end stop engages on the benchmark's motion: the end-stop torque, the loop's
    only other input, is zero), to float32 rounding, here with 2 substeps; the row counts the
    same physics steps as the loop's."""
    for s in (2,):  # (S = 1 is the same code with a repeat of one)
        case = bench_mjx.arm_replay_case(B, 0.3, substeps=s)
        out = jax.block_until_ready(case.fn(*case.args))
        assert out.shape == (B, 75 * s, 3) and case.steps_per_trace == 75 * s
        assert case.error_mm(out) < 1e-3  # mm; float32 rounding of positions near 1.7 m is 1e-4 mm
        x = np.asarray(case.info["x_loop"])
        assert np.max(np.abs(x - x[:, :1])) > 1e-4  # m: the loop's focus moved by far more


def test_servo_rejects_too_short_span():
    with pytest.raises(ValueError, match="seconds"):
        bench_mjx.servo_config(B, 0.1)


def test_compile_first_gives_the_serial_rows(tmp_path):
    """``--compile-first`` (every program compiled side by side before any is timed; arm_replay
    in a second wave, after the loop it replays) writes the rows of the serial run: the same
    systems and variants in the same order, the same simulated motion (``tracking_rmse_mm``, the
    same compiled arithmetic), a positive rate."""
    argv = ["--systems", "mci", "arm_step", "arm_replay", "--batch", str(B), "--seconds", "0.02", "--repeat", "1",
            "--arm-substeps", "2"]
    tables = []
    for extra, out in (([], tmp_path / "serial"), (["--compile-first"], tmp_path / "first")):
        assert bench_mjx.main([*argv, *extra, "--out", str(out)]) == 0
        tables.append(pd.read_csv(out / f"mjx_{jax.devices()[0].platform}_float32.csv"))
    serial, first = tables
    assert first["system"].tolist() == serial["system"].tolist() == ["mci", "arm_step", "arm_replay"]
    assert first["variant"].tolist() == serial["variant"].tolist()
    assert first["sim_steps_per_trace"].tolist() == serial["sim_steps_per_trace"].tolist()
    np.testing.assert_array_equal(first["tracking_rmse_mm"], serial["tracking_rmse_mm"])
    assert (first["steps_per_s"] > 0).all() and (first["compile_plus_first_s"] >= first["run_s"]).all()
