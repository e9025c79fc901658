"""Studies, sweeps, tuning, benchmarks and the CLI of mocomp.

Importing the package sets the CPU XLA options (``xla_flags.configure_cpu_flags``: the fusion-
emitter flag on jaxlib <= 0.10 and ``PJRT_NPROC`` on machines with < 8 CPUs, without which
batched LAPACK calls of several devices can deadlock a small thread pool) before JAX starts its
backend, so library users get them too, not only the CLI."""
from .xla_flags import configure_cpu_flags

configure_cpu_flags()
