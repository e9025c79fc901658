"""Loading MJCF models for differentiable MJX rollouts (shared by the MCI and the robot arm).

``jax.grad`` through ``mjx.step`` fails in the constraint solver's while-loop whenever a model has
constraint rows (any limited joint, contact, equality or frictionloss, active or not), so the
differentiable variant removes them all; the models put limits and friction back as smooth forces.
"""
from __future__ import annotations

import contextlib
import io
import os
import sys
from pathlib import Path

import jax
import mujoco


def impl() -> str:
    """The MJX implementation: ``"jax"`` (pure JAX, the one with autodiff; the tested default), or
    what ``MOCOMP_MJX_IMPL`` names, e.g. ``"warp"`` for MuJoCo Warp on an NVIDIA GPU where
    ``warp-lang`` and ``mujoco-warp`` are installed (forward rollouts only: no gradients)."""
    return os.environ.get("MOCOMP_MJX_IMPL", "jax")


#: What ``mujoco.mjx`` prints on stdout when MuJoCo Warp is not installed.
_WARP_NOTICES = ("Failed to import warp", "Failed to import mujoco_warp")


def _import_mjx():
    """``mujoco.mjx``, imported with its print-outs kept off stdout (the CLI's output): the notice
    that MuJoCo Warp is absent goes to stderr only where ``impl()`` asks for Warp, anything else
    to stderr.  The models import ``mjx`` from here."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        from mujoco import mjx
    for line in out.getvalue().splitlines():
        if impl() == "warp" or not line.startswith(_WARP_NOTICES):
            print(line, file=sys.stderr)
    return mjx


mjx = _import_mjx()


def load_model(xml_path: str | Path, differentiable: bool = True) -> mujoco.MjModel:
    """The MjModel of ``xml_path``; ``differentiable`` removes every constraint row."""
    m = mujoco.MjModel.from_xml_path(str(xml_path))
    if differentiable:
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        m.jnt_limited[:] = 0
        m.dof_frictionloss[:] = 0.0
    return m


def put_model(m: mujoco.MjModel) -> mjx.Model:
    """MJX model on the default device, in the implementation ``impl()`` names."""
    return mjx.put_model(m, impl=impl())


#: ``mjx.step`` and ``mjx.forward`` as jitted calls, for the rollouts to use.  Inside a rollout
#: each becomes a nested call whose traced program JAX keeps by its arguments' structure, shapes
#: and dtypes, so the rollouts of one process over models of the same structure trace MJX's step
#: once, not once each (the arm variants of tests/test_arm_fast.py: tracing and lowering 40 -> 22 s
#: on 2 CPU cores).  XLA inlines the calls: the compiled rollouts are bitwise those of the bare
#: functions (tests/models/test_mci.py; the arm's rollouts measured bitwise equal too).
step = jax.jit(mjx.step)
forward = jax.jit(mjx.forward)
