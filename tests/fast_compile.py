"""Compile cheaply for one module (test_evaluate, test_sweep, test_reliability, test_envs).

XLA CPU's compile of a small train step is mostly LLVM's optimisation passes; these tests run
their programs for milliseconds, so `jax_disable_most_optimizations` (LLVM's cheap level: the
same HLO program, compiled faster) saves more than it costs. On large MJX programs it saves
less: the cartpole guard's TPO step compiled about as slowly with it, and its evaluation ran 14x
slower, so the guards do not use it (2026-12-20). It is set for the module that asks and put
back after it, so other modules compile as they always do.
"""

import jax
import pytest


@pytest.fixture(scope="module", autouse=True)
def fast_compile():
  """jax_disable_most_optimizations for the whole module that imports this fixture."""
  before = jax.config.read("jax_disable_most_optimizations")
  jax.config.update("jax_disable_most_optimizations", True)
  try:
    yield
  finally:
    jax.config.update("jax_disable_most_optimizations", before)
