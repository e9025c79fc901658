"""Shared test set-up.

XLA_FLAGS must be set before JAX is imported (measured large CPU speed-ups for scans, README).
The tests share the CLI's persistent compilation cache (``~/.cache/mocomp/jax``).
Real data lives in ../shared/data beside the checkout; tests that need it use the
``shared_data`` fixture and are skipped, with the reason, when it is absent.
"""
import os

from mocomp.experiments.xla_flags import configure, configure_compile_cache  # noqa: E402

configure()
# the persistent compilation cache the CLI uses: the CLI runs of the kill-and-resume tests and the
# in-process runs of the same tiny configs then compile each large program once per machine
configure_compile_cache()

from pathlib import Path  # noqa: E402

# --jax-timing CSV: each test's wall time beside JAX's trace / lower / compile seconds (jax_timing.py)
pytest_plugins = ["jax_timing"]

import pytest  # noqa: E402

SHARED_DATA = Path(os.environ.get("MOCOMP_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (set MOCOMP_SHARED_DATA to point at it)")
    return SHARED_DATA
