"""The test-time budget's report (tests/budget_plugin.py): one line within the budget, a loud
warning naming the slow test past it, and never a failure."""

import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _run_pytest(tmp_path, *ini: str) -> subprocess.CompletedProcess:
  (tmp_path / "test_tiny.py").write_text(
    "import time\n\ndef test_quick():\n  pass\n\ndef test_slow():\n  time.sleep(0.3)\n"
  )
  (tmp_path / "conftest.py").write_text("from budget_plugin import *  # noqa: F403\n")
  args = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist"]
  for option in ini:
    args += ["-o", option]
  env = {**os.environ, "PYTHONPATH": HERE}
  return subprocess.run(
    args + [str(tmp_path)], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120
  )


def test_within_the_budget_one_summary_line(tmp_path):
  done = _run_pytest(tmp_path, "suite_budget_s=600", "test_budget_s=60")
  assert done.returncode == 0, done.stdout + done.stderr
  assert "test time:" in done.stdout and "against a budget of 600 s" in done.stdout
  assert "WARNING" not in done.stdout


def test_past_the_budget_a_loud_warning_names_the_slow_test_and_the_run_still_passes(tmp_path):
  done = _run_pytest(tmp_path, "suite_budget_s=0", "test_budget_s=0.2")
  assert done.returncode == 0, done.stdout + done.stderr  # a warning, never a failure
  assert "WARNING: over the test-time budget (not a failure)" in done.stdout
  assert "test_tiny.py::test_slow" in done.stdout
  assert "test_tiny.py::test_quick" not in done.stdout.split("WARNING")[1]


def test_the_suite_compiles_at_the_cheap_settings_and_keeps_the_callers_flags():
  """tests/fast_compile.py: this process compiles at LLVM's cheap level without MLIR fusion
  emitters, its children inherit both, and `configure` adds to a caller's XLA_FLAGS once."""
  import fast_compile
  import jax

  assert jax.config.read("jax_disable_most_optimizations")
  assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "1"
  assert fast_compile.FLAGS in os.environ["XLA_FLAGS"].split()
  mine = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
  fast_compile.configure(mine)
  fast_compile.configure(mine)
  assert mine["XLA_FLAGS"].split() == [
    "--xla_force_host_platform_device_count=4",
    fast_compile.FLAGS,
  ]
  assert mine["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "1"
  off = {"JAX_DISABLE_MOST_OPTIMIZATIONS": "0"}
  fast_compile.configure(off)
  assert off["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "0"  # a caller's choice stands
