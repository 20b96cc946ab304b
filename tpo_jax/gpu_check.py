"""`python -m tpo_jax.gpu_check` (`make gpu-check`): the backend and devices jax sees; exit 1 and
say why when it sees no GPU.

    make gpu-check EXTRAS=dev,cuda     # installs jax[cuda12] into .venv first

`make train EXTRAS=dev,cuda` (and every other target given a cuda EXTRAS) runs this check first,
so a run meant for a GPU does not start on the CPU. It prints one line: jax's version, the default
backend and every device, and a note where this jax differs from the one BENCHMARKS.md's GPU
figures were measured with.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import sys

from tpo_jax import cli

# The jax of every GPU figure in BENCHMARKS.md (on Python 3.12); the cuda extra pins
# pyproject.toml's, which runs on Python 3.11 too.
MEASURED_JAX = "0.11.2"
CUDA_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin")  # the cuda extra's; newer jax's


def _why_no_gpu() -> str:
  """The likeliest reason jax sees no GPU, and what to do."""
  platforms = os.environ.get("JAX_PLATFORMS", "")
  if platforms and "cuda" not in platforms and "gpu" not in platforms:
    return f"JAX_PLATFORMS={platforms} keeps jax off the GPU; unset it"
  if not any(importlib.util.find_spec(name) for name in CUDA_PLUGINS):
    return (
      "this venv's jax has no CUDA plugin: install it with `make gpu-check EXTRAS=dev,cuda` "
      "(jax[cuda12], pyproject.toml's cuda extra)"
    )
  visible = os.environ.get("CUDA_VISIBLE_DEVICES")
  hint = f" (CUDA_VISIBLE_DEVICES={visible!r})" if visible is not None else ""
  return (
    f"the CUDA plugin is installed but finds no GPU{hint}: check `nvidia-smi` and the driver "
    "(CUDA 12 needs driver >= 525)"
  )


def main(argv: list[str] | None = None) -> int:
  parser = cli.Parser(prog="python -m tpo_jax.gpu_check", description=__doc__.split("\n\n")[0])
  parser.parse_args(sys.argv[1:] if argv is None else argv)
  import jax

  try:
    devices = jax.devices()
    backend = jax.default_backend()
  except Exception as e:  # e.g. JAX_PLATFORMS=cuda and no GPU: one line, not a traceback
    reason = (str(e).splitlines() or [type(e).__name__])[0]
    print(f"error: jax {jax.__version__} starts no backend: {reason}", file=sys.stderr)
    print(f"error: {_why_no_gpu()}", file=sys.stderr)
    return 1
  kinds = ", ".join(f"{d.platform}:{d.id} {d.device_kind}" for d in devices)
  print(
    f"jax {jax.__version__} on Python {platform.python_version()}: backend {backend}, "
    f"{len(devices)} device(s): {kinds}"
  )
  if not any(d.platform == "gpu" for d in devices):
    print(f"error: jax sees no GPU; {_why_no_gpu()}", file=sys.stderr)
    return 1
  if jax.__version__ != MEASURED_JAX:
    print(
      f"note: BENCHMARKS.md's GPU figures were measured with jax {MEASURED_JAX} (Python 3.12); "
      f"this is jax {jax.__version__}, so timings may differ"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
