"""What a test needs to run `python -m tpo_jax.train` (or another entry point) as a child
process: the repository root and the child's environment (CPU, this checkout on the path, the
tests' persistent compile cache)."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def child_env(**extra: str) -> dict[str, str]:
  """os.environ plus the settings every CLI child of the tests runs with, then `extra`."""
  return {
    **os.environ,
    "PYTHONPATH": ROOT,
    "JAX_PLATFORMS": "cpu",
    "TPO_JAX_CACHE": os.path.join(ROOT, ".cache", "jax-tests"),
    **extra,
  }
