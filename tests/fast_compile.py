"""Compile cheaply for one module (test_evaluate, test_sweep, test_reliability, test_envs).

XLA CPU's compile of a train step or an MJX episode is mostly LLVM's optimisation passes; these
tests run their programs for milliseconds, so `jax_disable_most_optimizations` (LLVM's cheap
level: the same HLO program, compiled faster) saves far more than it costs. It is set for the
module that asks and put back after it, so other modules compile as they always do.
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
