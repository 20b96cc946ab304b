"""tpo_jax: Tree Search Policy Optimization as one JAX program (see README.md)."""

import os as _os

# XLA:CPU's concurrency-optimized scheduler deadlocks (every thread idle, the program never
# finishes) on vmapped seeds of an MJX task whose solver runs one iteration (hopper at
# solver_iterations=1, num_seeds=2: measured on jax 0.10.2). Turning it off changes no result
# (the pendulum suite reruns to the same metrics); it must be set before JAX starts its CPU
# backend. Other backends ignore it. See docs/fidelity.md ("MJX solver").
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if "xla_cpu_enable_concurrency_optimized_scheduler" not in _os.environ.get("XLA_FLAGS", ""):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
