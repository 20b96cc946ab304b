"""A run packed into bounded parts, unpacked elsewhere and resumed: the loop that carries long
GPU runs across short device calls (benchmarks/gpu_run.sh), checked on CPU with `point`."""

import functools
import json
import os
import shutil
import subprocess
import sys

import pytest

from tpo_jax import archive

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _make_run(tmp_path):
  run = tmp_path / "runs" / "r1"
  (run / "checkpoints" / "3").mkdir(parents=True)
  (run / "config.json").write_text(json.dumps({"env": "point"}))
  (run / "checkpoints" / "3" / "blob").write_bytes(os.urandom(50_000))  # incompressible
  return run


def test_pack_cuts_parts_and_unpack_restores_every_byte(tmp_path):
  run = _make_run(tmp_path)
  paths = archive.pack(str(run), str(tmp_path / "out"), max_bytes=20_000)
  parts = [p for p in paths if ".tar.gz." in p]
  assert len(parts) >= 3 and all(os.path.getsize(p) <= 20_000 for p in parts)
  target = archive.unpack(str(tmp_path / "out"), str(tmp_path / "elsewhere"))
  for rel in ("config.json", "checkpoints/3/blob"):
    assert open(os.path.join(target, rel), "rb").read() == (run / rel).read_bytes()
  with pytest.raises(archive.ArchiveError, match="already exists"):
    archive.unpack(str(tmp_path / "out"), str(tmp_path / "elsewhere"))


def test_unpack_refuses_a_missing_or_damaged_part_before_writing(tmp_path):
  run = _make_run(tmp_path)
  paths = archive.pack(str(run), str(tmp_path / "out"), max_bytes=20_000)
  part = next(p for p in paths if p.endswith(".001"))
  data = open(part, "rb").read()
  open(part, "wb").write(data[:-1] + bytes([data[-1] ^ 1]))
  with pytest.raises(archive.ArchiveError, match="damaged"):
    archive.unpack(str(tmp_path / "out"), str(tmp_path / "elsewhere"))
  os.remove(part)
  with pytest.raises(archive.ArchiveError, match="missing"):
    archive.unpack(str(tmp_path / "out"), str(tmp_path / "elsewhere"))
  assert not (tmp_path / "elsewhere").exists()


def test_slim_pack_keeps_the_newest_and_the_switch_checkpoints(tmp_path):
  run = tmp_path / "runs" / "pair"
  record = {"env": "point", "num_envs": 2, "unroll_length": 4, "total_steps": 80}
  record["switch_ratio"] = 0.5
  run.mkdir(parents=True)
  (run / "config.json").write_text(json.dumps(record))  # 10 iterations, the switch at 5
  steps = {"ppo": (2, 5, 7, 9), "tpo": (6, 8)}
  for branch, numbers in steps.items():
    for step in numbers:
      (run / branch / "checkpoints" / str(step)).mkdir(parents=True)
      (run / branch / "checkpoints" / str(step) / "state").write_bytes(os.urandom(100))
    (run / branch / "metrics.jsonl").write_text("{}\n")
  archive.pack(str(run), str(tmp_path / "out"), slim=True)
  target = archive.unpack(str(tmp_path / "out"), str(tmp_path / "elsewhere"))
  kept = {b: sorted(os.listdir(os.path.join(target, b, "checkpoints"))) for b in steps}
  assert kept == {"ppo": ["5", "9"], "tpo": ["8"]}
  for rel in (
    "config.json",
    "ppo/metrics.jsonl",
    "tpo/checkpoints/8/state",
    "ppo/checkpoints/5/state",
  ):
    assert open(os.path.join(target, rel), "rb").read() == (run / rel).read_bytes()
  archive.pack(str(run), str(tmp_path / "full"))  # without --slim, every step
  full = archive.unpack(str(tmp_path / "full"), str(tmp_path / "again"))
  assert sorted(os.listdir(os.path.join(full, "ppo", "checkpoints"))) == ["2", "5", "7", "9"]


def _gpu_run(tmp_path, call, *flags, cwd=ROOT):
  """One device call of benchmarks/gpu_run.sh, on CPU. Outside the repository (`cwd`, a clone)
  it finds the run's parts where a clone has them, experiments/inflight/loop/."""
  out = tmp_path / f"out{call}"
  env = {
    **os.environ,
    "NO_WHEELS": "1",
    "PYTHON": sys.executable,
    "PYTHONPATH": ROOT,
    "OUT": str(out),
    "RUNS": str(tmp_path / f"runs{call}"),
    "JAX_PLATFORMS": "cpu",
  }
  if cwd == ROOT:
    env["PARTS"] = str(tmp_path / f"carry{call}")
  proc = subprocess.run(
    ["bash", os.path.join(ROOT, "benchmarks", "gpu_run.sh"), "loop", "300", *flags],
    cwd=cwd,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
  return out


def _rows(path):
  with open(path) as f:
    return [json.loads(line) for line in f]


def test_a_run_continues_across_calls_bit_for_bit(tmp_path):
  flags = [
    "--env",
    "point",
    "--preset",
    "smoke",
    "--mode",
    "ppo",
    "--num_evals",
    "0",
    "--checkpoint_every",
    "2",
  ]
  # Call 1 trains 6 iterations; its parts are committed as a run in flight
  # (benchmarks/inflight.sh) in a repository, which is cloned afresh; call 2 runs in the clone,
  # resumes on a fresh folder and extends the run to 12. The result must equal one
  # uninterrupted 12-iteration run.
  out1 = _gpu_run(tmp_path, 1, *flags, "--total_steps", str(6 * 128))
  repo, clone = tmp_path / "repo", tmp_path / "clone"
  (repo / "benchmarks").mkdir(parents=True)
  shutil.copy(os.path.join(ROOT, "benchmarks", "inflight.sh"), repo / "benchmarks")
  git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "init.defaultBranch=main"]
  run = functools.partial(subprocess.run, check=True, capture_output=True, text=True)
  run([*git, "init", "-q", str(repo)])
  env = {**os.environ, "PYTHON": sys.executable, "PYTHONPATH": ROOT}
  run(["bash", "benchmarks/inflight.sh", "loop", str(out1)], cwd=repo, env=env)
  run([*git, "commit", "-qm", "loop: slice 1"], cwd=repo)
  run([*git, "clone", "-q", str(repo), str(clone)])
  assert (clone / "experiments" / "inflight" / "loop" / "loop.manifest.json").exists()
  _gpu_run(tmp_path, 2, "--total_steps", str(12 * 128), cwd=clone)
  _gpu_run(tmp_path, 3, *flags, "--total_steps", str(12 * 128))
  resumed = _rows(tmp_path / "runs2" / "loop" / "metrics.jsonl")
  straight = _rows(tmp_path / "runs3" / "loop" / "metrics.jsonl")
  keys = ["train/return", "ppo/policy_loss", "ppo/value_loss", "env_steps"]
  assert [[r.get(k) for k in keys] for r in resumed] == [[r.get(k) for k in keys] for r in straight]
  assert len(straight) == 12
