"""``mocomp mci-characterize`` (experiments.mci_characterize): its measurements against the linear
model of the discrete 1 kHz loop (``models.mci.loop_response``, an independent closed form), and
its table of quantities with the as-built / no-noise / linear readings."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mocomp.experiments import mci_characterize as mc
from mocomp.models import mci


@pytest.fixture(scope="module")
def servo():
    sv, info = mci.make_servo(jnp.float32, pot_lsb_mm=mci.POT_LSB_MM, force_droop=mci.FORCE_DROOP)
    return sv, info


def test_linear_swept_sine_matches_the_discrete_loop_model(servo):
    """Without quantisation and noise, the MJX swept-sine gain equals the closed-form discrete
    loop response (latency 0) within 0.3 dB in magnitude and 3 degrees in phase up to 80 Hz; the
    droop of the force constant at +-0.2 mm around mid-stroke is ~1e-5 and not visible."""
    sv, info = servo
    linear = sv._replace(phys=sv.phys._replace(pot_lsb=jnp.zeros_like(sv.phys.pot_lsb)))
    run = jax.jit(lambda s, r, n, q0: mci.batch_rollout(s, r, n, q0, latency=0))
    freqs = np.array([2.0, 10.0, 20.0, 40.0, 80.0])
    g = mc.frequency_response(run, linear, freqs, info["dt_s"], None, 1)
    h = mci.loop_response(info["mass_kg"], sv.gains, info["dt_s"], freqs, 0)
    assert np.allclose(20 * np.log10(np.abs(g)), 20 * np.log10(np.abs(h)), atol=0.3)
    dphase = np.degrees(np.angle(g / h))
    assert np.all(np.abs(dphase) < 3.0)


def test_noise_average_converges_and_dithers_the_reading(servo):
    """Averaged over noisy runs, the step response of the quantised loop has the linear loop's
    rise; a single noise-free run of the quantised loop ends within one count of the step."""
    sv, info = servo
    run = jax.jit(lambda s, r, n, q0: mci.batch_rollout(s, r, n, q0, latency=0))
    step = np.array([0.2]) * mci.MM
    q_noisy = mc.step_responses(run, sv, step, jax.random.PRNGKey(1), 8)[0]
    q_plain = mc.step_responses(run, sv, step, None, 8)[0]
    assert q_noisy.shape == q_plain.shape == (600,)
    lsb = float(sv.phys.pot_lsb)
    assert abs(q_plain[-1] - step[0]) <= lsb
    # 10-90 % rise within 3 ms of each other (16 ms nominal)
    rise = [(np.argmax(q >= 0.9 * step[0]) - np.argmax(q >= 0.1 * step[0])) for q in (q_noisy, q_plain)]
    assert abs(rise[0] - rise[1]) <= 3


def test_table_has_every_reading(tmp_path):
    t = mc.characterize(out_dir=tmp_path, n_freqs=10, n_rep=2, n_rep_step=8).set_index("quantity")
    for q in ("f_3db_hz", "rolloff_db_per_decade", "step_overshoot_pct"):
        for suffix in ("", "_no_noise", "_linear"):
            assert np.isfinite(t.loc[q + suffix, "value"]), q + suffix
    assert abs(t.loc["f_3db_hz_linear", "value"] - 20.6) <= 0.02 * 20.6  # the fit's target
    assert t.loc["step_overshoot_pct_linear", "value"] < 1.0             # overdamped (Section 3)
    assert (tmp_path / "mci_characteristics.json").exists() and (tmp_path / "mci_bode.png").exists()


def test_overshoot_against_the_second_order_closed_form():
    """(peak - final) / step of y = 1 - e^{-z w t} (cos w_d t + z / sqrt(1 - z^2) sin w_d t) is
    exp(-pi z / sqrt(1 - z^2)) (16.3 % at z = 0.5); an overdamped response has none; a final value
    off the command (a quantised loop settling half a count high) is not overshoot."""
    t = np.arange(0.0, 1.0, 1e-3)
    w = 2 * np.pi * 10.0
    for z in (0.3, 0.5, 0.7):
        wd = w * np.sqrt(1 - z * z)
        y = 1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t))
        assert abs(mc.overshoot_pct(y) - 100 * np.exp(-np.pi * z / np.sqrt(1 - z * z))) < 0.05
    y_over = 1 - np.exp(-w * t) * (1 + w * t)          # critically damped
    assert mc.overshoot_pct(y_over) < 1e-6
    assert mc.overshoot_pct(1.03 * y_over) < 1e-6     # settled 3 % high: no overshoot


@pytest.mark.parametrize("args,needle", [(["--seed", "-1"], "--seed = -1 is out of range"),
                                         (["--seed", str(2 ** 32)], "allowed [0, 4294967295]")])
def test_bad_seed_or_out_exits_2_before_computing(tmp_path, capsys, args, needle):
    from mocomp.experiments.cli import main

    out = tmp_path / "o"
    assert main(["mci-characterize", "--out", str(out), *args]) == 2
    assert needle in capsys.readouterr().err and not out.exists()
    (tmp_path / "afile").write_text("")
    assert main(["mci-characterize", "--out", str(tmp_path / "afile")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
