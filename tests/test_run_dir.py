"""A run's folder (tpo_jax/run_dir.py, issue 21): one owner, refused starts that leave nothing,
hints that run as printed, one definition of done, and the interrupt that stops at once."""

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from cli_child import ROOT, child_env

from tpo_jax import config as config_lib
from tpo_jax import evaluate, run_dir, train


def _config(tmp_path, **kw):
  return config_lib.make("point", "smoke", {"run_dir": str(tmp_path), **kw})


def _holder(path, *code):
  """A child process that holds the lock of `path` until killed; returns it once it holds it."""
  script = (
    f"from tpo_jax import run_dir; o = run_dir.lock({str(path)!r}); print('held', flush=True)"
  )
  proc = subprocess.Popen(
    [sys.executable, "-c", script + "; import sys, time; sys.stdout.flush(); time.sleep(600)"],
    env=child_env(),
    cwd=ROOT,
    stdout=subprocess.PIPE,
    text=True,
  )
  assert proc.stdout.readline().strip() == "held"
  return proc


# ---- 1: one owner ------------------------------------------------------------------------------


def test_a_second_owner_is_refused_naming_the_first_and_kill_9_frees_it(tmp_path, capsys):
  c = _config(tmp_path)
  owner = run_dir.prepare(c, "r", resume=False)
  run_dir.write_record(owner.run_dir, {**c.to_dict(), "mode": "ppo"})
  owner.release()
  holder = _holder(tmp_path / "r")
  try:
    rc = train.main(["--resume", "--name", "r", "--run_dir", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert f"is in use by another process (pid {holder.pid})" in err
  finally:
    holder.send_signal(signal.SIGKILL)  # the kernel drops the lock with the process
    holder.wait()
  run_dir.lock(str(tmp_path / "r")).release()


def test_one_process_holds_one_lock_at_a_time(tmp_path):
  first = run_dir.lock(str(tmp_path))
  with pytest.raises(run_dir.RunError, match=f"pid {os.getpid()}"):
    run_dir.lock(str(tmp_path))
  first.release()
  with run_dir.own(str(tmp_path / "new")):
    assert os.path.isfile(tmp_path / "new" / run_dir.LOCK)


# ---- 2: hints that run as printed ----------------------------------------------------------------


def test_every_hint_names_this_python_not_a_bare_one(tmp_path):
  python = run_dir.python_command()
  assert os.access(python, os.X_OK) and os.path.samefile(python, sys.executable)
  hints = [
    run_dir.resume_command(str(tmp_path / "r")),
    run_dir.next_steps(str(tmp_path / "r"), "pair"),
    train.build_parser().format_help(),
  ]
  for text in hints:
    assert not re.search(r"(?<![\w/.])python -m tpo_jax", text), text
    assert f"{python} -m tpo_jax." in text


def test_the_readme_runs_python_from_the_venv():
  readme = open(os.path.join(ROOT, "README.md")).read()
  assert not re.search(r"(?<![\w/.])python -m tpo_jax", readme)
  assert "source .venv/bin/activate" in readme


# ---- 3: refused starts leave nothing, and their leftovers block nothing -------------------------


def test_a_full_disk_at_start_leaves_nothing(tmp_path, capsys, monkeypatch):
  real = open

  class Full:
    def __init__(self, f):
      self.f = f

    def __enter__(self):
      return self

    def write(self, _):
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __exit__(self, *exc):
      self.f.close()

  monkeypatch.setattr(run_dir, "open", lambda p, *a, **k: Full(real(p, *a, **k)), raising=False)
  rc = train.main(
    ["--env", "point", "--preset", "smoke", "--run_dir", str(tmp_path), "--name", "x"]
  )
  err = capsys.readouterr().err
  assert rc == 2 and "No space left on device" in err and err.count("\n") == 1
  assert os.listdir(tmp_path) == []


def test_leftovers_of_a_refused_start_block_neither_command(tmp_path):
  path = tmp_path / "x"
  path.mkdir()
  for name in (run_dir.LOCK, f"{run_dir.PROBE}123", "config.json.tmp"):
    (path / name).write_text("")
  run_dir.check_reusable(str(path), resume=False)  # the plain command starts the run
  with pytest.raises(train.TrainError, match="holds no config.json; nothing to resume"):
    run_dir.read_record(str(path))  # and --resume says to start it plainly


# ---- 5: interrupts ---------------------------------------------------------------------------


def test_a_second_ctrl_c_stops_at_once_inside_a_long_jitted_call(tmp_path):
  # A jitted loop of about a minute stands for a TPO iteration: Python gets no control back.
  script = """
import jax, sys
from jax import lax
from tpo_jax import train
inner = lambda i, x: lax.fori_loop(0, 10**4, lambda j, y: y * 1.0000001 + 1e-9, x)
f = jax.jit(lambda n: lax.fori_loop(0, n, inner, 0.0))
f(1).block_until_ready()
with train.SigintGuard(lambda: "the note"):
  print("ready", flush=True)
  f(10**6).block_until_ready()
"""
  proc = subprocess.Popen(
    [sys.executable, "-c", script],
    env=child_env(),
    cwd=ROOT,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  try:
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    start = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
  assert proc.returncode == -signal.SIGINT and time.time() - start < 10  # the shell's 130
  assert "stopping after this iteration's checkpoint; Ctrl-C again stops at once" in err
  assert "(the note)" in err


def _done_branch(path, iteration, checkpoints=()):
  os.makedirs(path, exist_ok=True)
  (path / run_dir.FINAL).write_text(json.dumps({"train/iteration": iteration}))
  for step in checkpoints:
    os.makedirs(path / "checkpoints" / str(step))
    (path / "checkpoints" / str(step) / "commit_success.txt").write_text("ok")


def test_the_interrupted_note_names_the_checkpoint_a_resume_continues_from(tmp_path):
  c = _config(tmp_path, total_steps=8 * 128)  # 8 iterations, the switch at 4
  assert (c.num_iterations, c.switch_iteration) == (8, 4)
  _done_branch(tmp_path / "ppo", 8, (4, 8))
  note = run_dir.interrupted_note(str(tmp_path), "pair", c)
  assert "ppo checkpoint 8 saved" in note
  assert "a resume continues the TPO branch from PPO's checkpoint 4" in note
  os.makedirs(tmp_path / "tpo" / "checkpoints" / "6")
  (tmp_path / "tpo" / "checkpoints" / "6" / "commit_success.txt").write_text("ok")
  note = run_dir.interrupted_note(str(tmp_path), "pair", c)
  assert "ppo checkpoint 8 and tpo checkpoint 6 saved" in note
  assert "the TPO branch from its checkpoint 6" in note


# ---- one definition of done --------------------------------------------------------------------


def test_done_is_the_last_iterations_final_metrics(tmp_path):
  _done_branch(tmp_path / "ppo", 8, (8,))
  assert run_dir.status(str(tmp_path), "pair", 8) == "resume"  # tpo/ has not started
  _done_branch(tmp_path / "tpo", 8)
  assert run_dir.status(str(tmp_path), "pair", 8) == "done"
  assert run_dir.status(str(tmp_path), "pair", 10) == "resume"  # extended: not done at 8
  assert run_dir.status(str(tmp_path / "none"), "ppo", 8) == "new"


# ---- 6: evaluate on a full disk ----------------------------------------------------------------


def test_evaluate_on_a_full_disk_is_one_line_and_leaves_no_file(tmp_path, capsys, monkeypatch):
  out = tmp_path / "eval.json"
  real = json.dump

  def dump(obj, f, *a, **k):
    if "eval.json" in getattr(f, "name", ""):
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return real(obj, f, *a, **k)

  monkeypatch.setattr(json, "dump", dump)
  with pytest.raises(OSError):
    evaluate._write_json(str(out), {"policy": {}})
  assert os.listdir(tmp_path) == []  # no 0-byte eval.json, no temporary


# ---- 7: output and docs ------------------------------------------------------------------------


def test_make_eval_usage_names_a_branch_of_a_pair_run():
  makefile = open(os.path.join(ROOT, "Makefile")).read()
  usage = re.search(r"usage: make eval RUN=([^\s\]]+)", makefile).group(1)
  assert "tpo" in usage, usage


def test_docs_figures_agree_with_the_specs_and_the_dry_run():
  from tpo_jax import sweep

  text = open(os.path.join(ROOT, "docs", "sweeps.md")).read()
  spec = sweep.load_spec(os.path.join(ROOT, "experiments", "table3.json"))
  assert spec.vmap_seeds and "default `false`" not in text.split("`vmap_seeds`")[1][:200]
  hours = sum(sweep.estimate(r.config, r.mode).seconds for r in sweep.plan(spec, "/nonexistent"))
  assert f"`table3.json` is ~{hours / 3600:.0f} h" in text
  readme = open(os.path.join(ROOT, "README.md")).read()
  minutes = set(re.findall(r"about (\d+) min(?:utes)? on (?:two shared CPU cores|2 cores)", readme))
  assert len(minutes) == 1, minutes


# ---- 8: the TPO phase's estimate --------------------------------------------------------------


def test_the_tpo_estimate_offers_cheaper_settings_when_long(tmp_path):
  c = config_lib.make("ant", "paper", {"run_dir": str(tmp_path)})
  note = train.tpo_eta_note(118.0, 977, c)
  assert note.startswith("TPO phase: 118.0 s per iteration, about 32.0 h for the 977")
  assert "--num_simulations 8 --num_actions 8 (now S = 32, K = 32)" in note
  assert "--parallel_simulations 4" in note
  assert "cheaper" not in train.tpo_eta_note(0.1, 10, c)
