import os

import fast_compile

# Tests run on CPU, deterministic, with a persistent compile cache so a second run is quick, and
# compile at XLA:CPU's cheap settings (tests/fast_compile.py), as do their child processes.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
fast_compile.configure()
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

# pytest-xdist's --dist loadfile hands each worker whole modules in collection order (with
# --no-loadscope-reorder, as `make test` runs it). The slowest modules go first, so the two
# workers of the CI machine finish together instead of one starting the guards last. Measured on a
# fresh clone (2026-12-20); a module not listed runs after these, in file order.
_SLOWEST_FIRST = (
  "test_guards.py",
  "test_train.py",
  "test_parallel.py",
  "test_envs.py",
  "test_search.py",
  "test_resume.py",
  "test_evaluate.py",
)


def pytest_collection_modifyitems(session, config, items):
  def rank(item):
    name = item.path.name
    return _SLOWEST_FIRST.index(name) if name in _SLOWEST_FIRST else len(_SLOWEST_FIRST)

  items.sort(key=rank)  # stable: each module's own order is kept
