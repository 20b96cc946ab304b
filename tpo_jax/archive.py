"""A run directory as a few bounded files, and back: long runs continued across short sessions.

    python -m tpo_jax.archive pack runs/<name> OUT_DIR [--max_mb 15] [--slim]  # <name>.tar.gz.*
    python -m tpo_jax.archive unpack PARTS_DIR RUN_ROOT       # RUN_ROOT/<name>/ again

A machine lent for minutes at a time (the GPU device: ten-minute commands, files back of at most
16 MB each) trains for a bounded wall time, stops cleanly (Ctrl-C saves a checkpoint), packs the
run, and the next session unpacks it and continues with `--resume`, bit for bit
(benchmarks/gpu_run.sh). The archive is a gzipped tar of the run folder cut into numbered parts;
`unpack` checks that every part is there (the manifest lists them with their sizes and SHA-256)
before it writes anything, and refuses to overwrite an existing run folder.

`--slim` leaves out the checkpoints a resume does not read: of each `checkpoints/` folder it keeps
the newest step and the switch iteration's (the PPO checkpoint a TPO branch starts from), so a
5-seed hopper pair in flight is 8 MB instead of 21.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import tarfile

MANIFEST = "manifest.json"


class ArchiveError(RuntimeError):
  """A missing, damaged or mismatched archive; one line for the user."""


def _switch_iteration(run_dir: str) -> int | None:
  """The run's switch iteration from its config.json (None where it has none to read)."""
  # Imported here: the config reads the envs (jax, MJX); packing and unpacking need neither.
  from tpo_jax import config as config_lib
  from tpo_jax import run_dir as run_dir_lib

  try:
    return config_lib.from_dict(run_dir_lib.read_record(run_dir), check=False).switch_iteration
  except (ValueError, KeyError, OSError):
    return None


def _resume_steps(dirs: list[str], switch: int | None) -> list[str]:
  """Of a `checkpoints/` folder's entries, what a resume reads: the newest step, the switch's,
  and anything that is not a step."""
  steps = [int(d) for d in dirs if d.isdigit()]
  keep = {max(steps), switch} if steps else set()
  return [d for d in dirs if not d.isdigit() or int(d) in keep]


def pack(run_dir: str, out_dir: str, max_bytes: int = 15 * 2**20, slim: bool = False) -> list[str]:
  """Writes `run_dir` as <name>.tar.gz.000, .001, ... (each <= max_bytes) and <name>.manifest.json
  into `out_dir`; `slim` leaves out the checkpoints a resume does not read. Returns the paths
  written."""
  run_dir = os.path.abspath(run_dir)
  name = os.path.basename(run_dir)
  if not os.path.isdir(run_dir):
    raise ArchiveError(f"run directory {run_dir} does not exist")
  switch = _switch_iteration(run_dir) if slim else None
  buffer = io.BytesIO()
  with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
    for root, dirs, files in os.walk(run_dir):
      if slim and os.path.basename(root) == "checkpoints":
        dirs[:] = _resume_steps(dirs, switch)
      dirs.sort()
      for entry in [root] + [os.path.join(root, f) for f in sorted(files)]:
        rel = os.path.relpath(entry, run_dir)
        tar.add(entry, arcname=name if rel == "." else os.path.join(name, rel), recursive=False)
  data = buffer.getvalue()
  os.makedirs(out_dir, exist_ok=True)
  parts, paths = [], []
  for index, start in enumerate(range(0, max(len(data), 1), max_bytes)):
    chunk = data[start : start + max_bytes]
    path = os.path.join(out_dir, f"{name}.tar.gz.{index:03d}")
    with open(path, "wb") as f:
      f.write(chunk)
    parts.append(
      {
        "file": os.path.basename(path),
        "bytes": len(chunk),
        "sha256": hashlib.sha256(chunk).hexdigest(),
      }
    )
    paths.append(path)
  manifest = os.path.join(out_dir, f"{name}.{MANIFEST}")
  with open(manifest, "w") as f:
    json.dump({"name": name, "parts": parts}, f, indent=2)
  return [manifest] + paths


def unpack(parts_dir: str, run_root: str) -> str:
  """Rebuilds the run folder under `run_root` from the archive in `parts_dir`; returns its path."""
  manifests = [f for f in os.listdir(parts_dir) if f.endswith("." + MANIFEST)]
  if len(manifests) != 1:
    raise ArchiveError(f"{parts_dir} must hold exactly one *.{MANIFEST}, found {len(manifests)}")
  with open(os.path.join(parts_dir, manifests[0])) as f:
    manifest = json.load(f)
  name = manifest["name"]
  if os.path.basename(name) != name or name in ("", ".", ".."):
    raise ArchiveError(f"archive names an unsafe run folder {name!r}")
  chunks = []
  for part in manifest["parts"]:
    path = os.path.join(parts_dir, part["file"])
    if not os.path.isfile(path):
      raise ArchiveError(f"archive part {path} is missing")
    with open(path, "rb") as f:
      chunk = f.read()
    if len(chunk) != part["bytes"] or hashlib.sha256(chunk).hexdigest() != part["sha256"]:
      raise ArchiveError(f"archive part {path} is damaged (size or checksum differs)")
    chunks.append(chunk)
  target = os.path.join(os.path.abspath(run_root), name)
  if os.path.exists(target):
    raise ArchiveError(f"{target} already exists; unpack into another folder")
  os.makedirs(run_root, exist_ok=True)
  with tarfile.open(fileobj=io.BytesIO(b"".join(chunks)), mode="r:gz") as tar:
    for member in tar.getmembers():  # nothing may land outside <run_root>/<name>/
      if (
        not (member.name == name or member.name.startswith(name + "/"))
        or member.issym()
        or member.islnk()
      ):
        raise ArchiveError(f"archive member {member.name!r} is outside the run folder")
    tar.extractall(run_root, filter="data")
  return target


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m tpo_jax.archive", description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="command", required=True)
  pk = sub.add_parser("pack", help="run folder -> bounded parts")
  pk.add_argument("run_dir")
  pk.add_argument("out_dir")
  pk.add_argument("--max_mb", type=float, default=15.0, help="largest part, MiB (default 15)")
  pk.add_argument(
    "--slim", action="store_true", help="only the checkpoints a resume reads (newest, switch)"
  )
  up = sub.add_parser("unpack", help="bounded parts -> run folder")
  up.add_argument("parts_dir")
  up.add_argument("run_root")
  args = p.parse_args(argv)
  try:
    if args.command == "pack":
      for path in pack(args.run_dir, args.out_dir, int(args.max_mb * 2**20), args.slim):
        print(path)
    else:
      print(unpack(args.parts_dir, args.run_root))
  except (ArchiveError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
