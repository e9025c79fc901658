"""Studies, sweeps, tuning, benchmarks and the CLI of mocomp.

Importing the package sets the XLA options (``xla_flags.configure``: the fusion-emitter flag on
jaxlib <= 0.10, ``PJRT_NPROC`` on machines with < 8 CPUs, without which batched LAPACK calls of
several devices can deadlock a small thread pool, and no up-front reservation of GPU memory)
before JAX starts its backend, so library users get them too, not only the CLI."""
from .xla_flags import configure

configure()
