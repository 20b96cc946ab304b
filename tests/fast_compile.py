"""How the tests compile: XLA:CPU's cheap settings everywhere, full ones where a test runs long.

The suite compiles far more than it runs: a fresh clone's `make test` on 2 cores spent 599 s of
its 1102 s of tests in XLA's backend compile (2026-12-21, `jax.monitoring`'s compile events).
`configure`, called by conftest.py before jax starts, sets two things that every test and every
child process of the tests (they inherit the environment) compiles with:

- `jax_disable_most_optimizations` (JAX_DISABLE_MOST_OPTIMIZATIONS=1): LLVM's cheap level;
- `--xla_cpu_use_fusion_emitters=false`: XLA:CPU's elemental emitters for fusions instead of its
  MLIR fusion emitters.

Together they compile a point-env TPO train step in 8.8 s instead of 18.7 s, with the same
parameters to the bit after an iteration; the cheap level alone gave 13.5 s, the emitters alone
17.7 s. The program then runs about 4x slower, which costs milliseconds on the tests' tiny
batches. A test whose program runs long compiles that program with `FULL` instead
(`jax.jit(..., compiler_options=FULL)`): the cartpole guard's eight MJX TPO iterations take 33 s
at full optimisation and 100 s at the cheap level. Training and the benchmarks never use any of
this.
"""

import os

FLAGS = "--xla_cpu_use_fusion_emitters=false"
# Per-program options that override the cheap level (XLA's defaults for these two).
FULL = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}


def configure(environ=os.environ) -> None:
  """Puts the cheap settings into `environ` (before jax starts); keeps what the caller set."""
  flags = environ.get("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
  if "xla_cpu_use_fusion_emitters" not in flags:
    flags = f"{flags} {FLAGS}"
  environ["XLA_FLAGS"] = flags
  environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
