import os

# Tests run on CPU, deterministic, with a persistent compile cache so a second run is quick.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402

jax.config.update(
  "jax_compilation_cache_dir", os.path.join(os.path.dirname(__file__), "..", ".cache", "jax-tests")
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


# `make test`'s time budget: a summary line, and a loud warning past it (tests/budget_plugin.py).
from budget_plugin import (  # noqa: E402, F401
  pytest_addoption,
  pytest_runtest_logreport,
  pytest_sessionstart,
  pytest_terminal_summary,
)
