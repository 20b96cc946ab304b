"""What a test needs to run `python -m tpo_jax.train` (or another entry point) as a child
process: the repository root, the child's environment (CPU, this checkout on the path, the
tests' persistent compile cache), and the harness that interrupts a training child."""

import os
import signal
import subprocess
import sys
import time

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


def start_train(*args: str, **popen) -> subprocess.Popen:
  """`python -m tpo_jax.train ARGS` as a child (text pipes unless `popen` says otherwise)."""
  options = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **popen}
  return subprocess.Popen(
    [sys.executable, "-m", "tpo_jax.train", *args], env=child_env(), cwd=ROOT, **options
  )


def wait_for(path, proc: subprocess.Popen | None = None, timeout: float = 120) -> None:
  """Waits until `path` exists and is not empty (or the child ends, or `timeout` s pass)."""
  deadline = time.time() + timeout
  while time.time() < deadline and not (os.path.exists(path) and os.path.getsize(path) > 0):
    if proc is not None and proc.poll() is not None:
      return
    time.sleep(0.02)


def interrupt_train(*args: str, when, signals=(signal.SIGINT,), timeout: float = 120):
  """Starts a training child, sends `signals` once the file `when` is written, and returns
  (returncode, stdout, stderr): the SIGINT / SIGKILL harness of the fault tests."""
  proc = start_train(*args)
  wait_for(when, proc, timeout)
  for sig in signals:
    proc.send_signal(sig)
  out, err = proc.communicate(timeout=timeout)
  return proc.returncode, out, err
