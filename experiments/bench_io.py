"""What every benchmark shares: naming the device and machine, XLA's memory account, the table.

Each benchmark prints its table with the device, the machine and the jax version above it, and
writes it to ``<out>/<stem>_<platform>_<dtype>.csv`` with ``device`` and ``machine`` columns.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

import jax
import pandas as pd


def device_name() -> str:
    dev = jax.devices()[0]
    return f"{dev.platform}:{dev.device_kind}"


def machine_name() -> str:
    return f"{platform.machine()} {os.cpu_count()} cores"


def xla_memory_mb(compiled) -> float:
    """Arguments + outputs + temporaries of a compiled executable (MB); NaN where unknown."""
    try:
        m = compiled.memory_analysis()
        if m is None:
            return float("nan")
        return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 1e6
    except Exception:  # noqa: BLE001  (some backends raise instead of returning None)
        return float("nan")


def header() -> str:
    return f"device {device_name()}; {machine_name()}; jax {jax.__version__}"


def report(table: pd.DataFrame, out: str | Path, stem: str, dtype_name: str) -> Path:
    """Print ``table`` (under the header) and write it as CSV with device and machine columns."""
    table = table.copy()
    table["device"], table["machine"] = device_name(), machine_name()
    print(header())
    print(table.drop(columns=["device", "machine"]).to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{stem}_{jax.devices()[0].platform}_{dtype_name}.csv"
    table.to_csv(path, index=False, float_format="%.6g")
    print(f"wrote {path}")
    return path
