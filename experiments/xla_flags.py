"""XLA flags set before JAX starts (import this, and call it, before importing jax).

``--xla_cpu_use_fusion_emitters=false`` was measured here to speed up scanned filters and MJX
rollouts on the CPU by one to two orders of magnitude with jaxlib 0.10 (a 6-DOF MJX arm: 2.8e3 ->
2.9e5 steps/s at batch 256, compile 98 s -> 5 s).  jaxlib 0.11 no longer knows the flag and
aborts at start-up if it is given, so it is only set for jaxlib <= 0.10, and never over a value
the user set.
"""
from __future__ import annotations

import os
from importlib.metadata import PackageNotFoundError, version

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def cpu_flags() -> str:
    """The flags suited to the installed jaxlib ('' when none apply)."""
    try:
        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return ""
    return CPU_FLAG if (major, minor) <= (0, 10) else ""


def configure_cpu_flags() -> None:
    if "XLA_FLAGS" not in os.environ and cpu_flags():
        os.environ["XLA_FLAGS"] = cpu_flags()
