"""Spread the Monte Carlo axis over every device (``jax.sharding``), one host or several.

Every trial of a study is independent, so the batch axis is the one to split: the trial keys of
a chunk are placed on a one-axis mesh over all devices (``NamedSharding(mesh, P("trials"))``) and
the jitted trace generator and predictors, which are ``vmap``\\ s over that axis, are partitioned
by XLA with no communication.  On CPUs a chunk is computed in calls of ``CPU_BLOCK`` trials per
device (``trial_blocks``), the last padded with copies of its last key and the padding cut off
the results: every call then has the same shape, so XLA's CPU code (its vectorisation, remainder
loops, multiply-add contraction) is the same for every trial, and results are bit-identical
whatever the number of devices and the chunk size (tested with forced host devices,
``tests/test_sharding.py``, and chunked vs unchunked, ``tests/test_sweep.py``).  On GPUs a chunk
is one call, padded to ``LANES`` trials per device (not verified bit for bit across device
counts: only one-GPU machines were available).

Several machines: start one process per machine with the same config and call
``initialize_distributed`` first (``mocomp run --distributed [--coordinator HOST:PORT
--num-processes N --process-id I]``; on SLURM and other detected clusters the three may be left
out).  The mesh then spans every process's devices, every process derives the same keys from the
config, results are gathered with ``multihost_utils.process_allgather``, and only process 0
writes files.  On CPUs the processes exchange through gloo.  Tested with two CPU processes on one
machine (``tests/test_distributed.py``); not yet on several machines.
"""
from __future__ import annotations

import functools

import jax
import numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec

AXIS = "trials"


@functools.lru_cache(maxsize=None)
def trial_mesh(n_devices: int | None = None) -> jax.sharding.Mesh:
    """A one-axis mesh named ``trials`` over the first ``n_devices`` devices (default: all)."""
    devices = jax.devices()
    n = len(devices) if n_devices is None else n_devices
    if not 1 <= n <= len(devices):
        raise ValueError(f"n_devices must be in [1, {len(devices)}], got {n}")
    return jax.make_mesh((n,), (AXIS,), axis_types=(AxisType.Auto,), devices=devices[:n])


LANES = 16       # trials per device are padded to a multiple of this (the widest CPU vector: 16 float32)
CPU_BLOCK = 128  # on CPUs, trials per device per call: every call has the same shape


def _unit(mesh: jax.sharding.Mesh) -> int:
    per_device = CPU_BLOCK if mesh.devices.flat[0].platform == "cpu" else LANES
    return per_device * mesh.devices.size


def padded_size(n: int, mesh: jax.sharding.Mesh) -> int:
    """``n`` rounded up to a whole number of units: ``CPU_BLOCK`` (CPUs) or ``LANES`` (other
    backends) trials per device."""
    d = _unit(mesh)
    return -(-n // d) * d


def trial_blocks(n: int, mesh: jax.sharding.Mesh) -> list[tuple[int, int]]:
    """The (lo, hi) slices of ``n`` trials computed one call each.  On CPUs a call takes
    ``CPU_BLOCK`` trials per device (the last one padded), so every trial is computed by a
    program of one shape whatever the chunk size and device count: XLA's CPU code is then the
    same for every trial (with other shapes it may vectorise, unroll or contract multiply-adds
    differently, which changes float32 results in the last bits).  Elsewhere: one call."""
    if mesh.devices.flat[0].platform != "cpu":
        return [(0, n)]
    step = _unit(mesh)
    return [(lo, min(n, lo + step)) for lo in range(0, n, step)]


def trial_sharding(mesh: jax.sharding.Mesh) -> NamedSharding | None:
    """The layout of trial arrays: the leading axis split over ``mesh``; None on one device of
    one process (arrays then stay where JAX puts them)."""
    if mesh.devices.size == 1 and jax.process_count() == 1:
        return None
    return NamedSharding(mesh, PartitionSpec(AXIS))


def place_trials(x, mesh: jax.sharding.Mesh):
    """``x`` (leading axis = trials) laid out as ``trial_sharding`` (no copy where it already is)."""
    sharding = trial_sharding(mesh)
    return x if sharding is None else jax.device_put(x, sharding)


def shard_trials(x, mesh: jax.sharding.Mesh):
    """Pad ``x`` (leading axis = trials) to ``padded_size`` with copies of its last row, and lay
    it out over ``mesh``; returns (sharded array, original length)."""
    n = x.shape[0]
    pad = padded_size(n, mesh) - n
    if pad:
        x = jax.numpy.concatenate([x, jax.numpy.repeat(x[-1:], pad, axis=0)])
    return place_trials(x, mesh), n


def shard_over_trials(f, mesh: jax.sharding.Mesh, split_params: bool = False):
    """``f(params, *batched)`` run per device on its block of trials (``jax.shard_map``):
    params replicated (``split_params``: split like the rest, one set per trial), every other
    argument and every output split on its leading axis.  Used around predictor rollouts, which
    may be custom kernels XLA cannot partition by itself."""
    spec = PartitionSpec(AXIS)
    pspec = spec if split_params else PartitionSpec()

    def wrapped(params, *batched):
        return jax.shard_map(f, mesh=mesh, in_specs=(pspec,) + (spec,) * len(batched),
                             out_specs=spec, check_vma=False)(params, *batched)

    return wrapped


def gather_trials(x, n: int) -> np.ndarray:
    """The first ``n`` rows of a trial-sharded result as one host array (every process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        x = multihost_utils.process_allgather(x, tiled=True)
    return np.asarray(x)[:n]


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> None:
    """``jax.distributed.initialize`` with CPU collectives through gloo (GPUs use NCCL); call it
    before anything touches a device.  Arguments left None are detected from the cluster
    environment (SLURM, ...) or ``JAX_COORDINATOR_ADDRESS``."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def is_writer() -> bool:
    """Only process 0 writes result files when several processes share a study."""
    return jax.process_index() == 0
