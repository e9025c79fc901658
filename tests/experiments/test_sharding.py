"""Sharded sweeps equal unsharded ones (issue 8).

The device count must be fixed before JAX starts, so the sweep runs in a subprocess with
``--xla_force_host_platform_device_count=4``: once over 4 CPU devices, once over 1 (the unsharded
path), with a chunk (7 trials) that is not a multiple of the device count, so padding is exercised.

Exact: on CPUs the sweep computes every call with ``sharding.CPU_BLOCK`` trials per device (the
last block padded), so every trial is computed by a program of one shape and XLA's CPU code is
the same for all of them (with per-device blocks of other sizes, float32 results differed by up to
3.3e-5 relative: other vectorisation, remainder loops and multiply-add contraction).  Per-trial
RMSEs must be equal bit for bit in float32 and float64, and every trial must be present once.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from mocomp.experiments.sharding import CPU_BLOCK
from mocomp.experiments.xla_flags import cpu_flags

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
from pathlib import Path
import jax, numpy as np
from mocomp.experiments.runner import load_config, run_study
from mocomp.experiments.sharding import shard_trials, trial_mesh
from mocomp.experiments.xla_flags import configure_compile_cache

configure_compile_cache()  # the suite's persistent cache: a second run of this test compiles nothing
out = Path(sys.argv[1])
for dt in ("float32", "float64"):
  cfg = load_config(sys.argv[2].replace("float32", dt), ["eval.trials=10", "eval.chunk=7", "eval.eval_s=3",
                                                        "eval.init_s=12"])[1]
  for name, nd in (("d4", None), ("d1", 1)):
    run_study(cfg, out / f"{name}_{dt}", log=lambda msg: None, n_devices=nd)
# both conditions in one call per predictor, over the 4 devices
cfg = load_config(sys.argv[2], ["eval.trials=10", "eval.chunk=20", "eval.eval_s=3", "eval.init_s=12",
                                "sweep.pack=true"])[1]
run_study(cfg, out / "d4p_float32", log=lambda msg: None)
x, n = shard_trials(jax.random.split(jax.random.PRNGKey(0), 7), trial_mesh())
info = {"devices": jax.device_count(), "shards": len(x.sharding.device_set), "padded": x.shape[0], "n": n}
print(json.dumps(info))
"""


def test_sharded_sweep_equals_unsharded(tmp_path):
    text = (ROOT / "configs" / "fig9a_noise.toml").read_text()
    # two noise levels, 10 trials, 15 s traces keep the subprocess to seconds
    text = text.replace("values = [0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4, 2.7, 3.0]", "values = [0.6, 2.1]")
    (tmp_path / "small_float64.toml").write_text(text.replace('dtype = "float32"', 'dtype = "float64"'))
    cfg = tmp_path / "small_float32.toml"
    cfg.write_text(text)
    env = dict(os.environ, XLA_FLAGS=f"{cpu_flags()} --xla_force_host_platform_device_count=4".strip(),
               PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(cfg)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info == {"devices": 4, "shards": 4, "padded": 4 * CPU_BLOCK, "n": 7}
    for dt, rtol in (("float32", 0.0), ("float64", 0.0)):
        a = np.load(tmp_path / f"d4_{dt}" / "fig9a_noise_trials.npz")
        b = np.load(tmp_path / f"d1_{dt}" / "fig9a_noise_trials.npz")
        assert sorted(a.files) == sorted(b.files) and len(a.files) == 10  # 5 predictors x 2 conditions
        for k in a.files:
            assert a[k].shape == (10,) and np.all(np.isfinite(a[k]))
            np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=0, err_msg=f"{dt} {k}")
    # packed conditions (sweep.pack) with a parameter set per trace, over 4 devices: the same
    # arithmetic per trace in other vector lanes, so equal to float32 rounding (1e-5 relative)
    a = np.load(tmp_path / "d4p_float32" / "fig9a_noise_trials.npz")
    b = np.load(tmp_path / "d1_float32" / "fig9a_noise_trials.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=0, err_msg=f"packed {k}")
