"""Resume, faults and the CLI around a run (issue 15), on the tiny point env, in seconds each."""

import errno
import json
import os
import shutil
import sys
import warnings

import pytest
from cli_child import ROOT, interrupt_train

from tpo_jax import checkpoint, cli, evaluate, logger, train
from tpo_jax import config as config_lib

SMALL = [
  "--env",
  "point",
  "--preset",
  "smoke",
  "--num_envs",
  "8",
  "--unroll_length",
  "8",
  "--minibatch_size",
  "32",
  "--num_epochs",
  "1",
  "--num_evals",
  "1",
  "--num_eval_envs",
  "2",
  "--checkpoint_every",
  "1",
  # A PPO run keeps no rollout; M = 0 makes the finished run below a PPO checkpoint of another
  # replay size than the TPO runs' (M = 2), for the restore test.
  "--replay_iterations",
  "0",
  "--no-progress",
]
IT = 8 * 8  # env steps per iteration


def _main(capsys, *argv):
  rc = train.main(list(argv))
  out, err = capsys.readouterr()
  return rc, out, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
  """A finished 3-iteration ppo run under <root>/r (checkpoints 1, 2, 3)."""
  root = tmp_path_factory.mktemp("runs")
  assert (
    train.main(
      [*SMALL, "--mode", "ppo", "--total_steps", str(3 * IT), "--run_dir", str(root), "--name", "r"]
    )
    == 0
  )
  return root


@pytest.fixture
def run(finished, tmp_path):
  """A private copy of the finished run: (run_dir root, run dir)."""
  shutil.copytree(finished / "r", tmp_path / "r")
  return tmp_path, tmp_path / "r"


def _rows(run_dir):
  return logger.read_jsonl(os.path.join(run_dir, "metrics.jsonl"))


# ---- 1, 2: a resume takes every setting from the run's own config.json ---------------------------


def test_resume_takes_the_runs_own_config_and_may_extend_it(run, capsys):
  root, run_dir = run
  # No env, preset or mode on the command line: all of it comes from runs/r/config.json.
  rc, out, err = _main(
    capsys,
    "--resume",
    "--name",
    "r",
    "--run_dir",
    str(root),
    "--total_steps",
    str(5 * IT),
    "--no-progress",
  )
  assert rc == 0, err
  assert "resume: total_steps 192 -> 320" in out
  saved = json.load(open(run_dir / "config.json"))
  assert (saved["env"], saved["preset"], saved["mode"], saved["total_steps"]) == (
    "point",
    "smoke",
    "ppo",
    5 * IT,
  )
  assert saved["resumes"][0]["changed"] == {"total_steps": [3 * IT, 5 * IT]}
  assert checkpoint.latest_complete(str(run_dir / "checkpoints")) == 5
  assert [r["train/iteration"] for r in _rows(run_dir)] == [1, 2, 3, 4, 5]
  # The end of a run says where the results are and what to run next.
  assert "results: " in out and "python -m tpo_jax.evaluate" in out
  assert "make tensorboard RUN=" in out


@pytest.mark.parametrize(
  "flags, words",
  [
    (["--learning_rate", "0.1"], "learning_rate (0.0003 there, 0.1 here)"),
    (["--env", "point", "--preset", "paper"], "preset ('smoke' there, 'paper' here)"),
    (["--mode", "tpo"], "mode (ppo there, tpo here)"),
    (["--seed", "3", "--c_puct", "1"], "c_puct (3.0 there, 1.0 here), seed (0 there, 3 here)"),
  ],
)
def test_resume_refuses_flags_that_change_the_run(run, capsys, flags, words):
  root, run_dir = run
  before = (run_dir / "config.json").read_text()
  rc, _, err = _main(capsys, "--resume", "--name", "r", "--run_dir", str(root), *flags)
  assert rc == 2 and words in err and err.count("\n") == 1, err
  assert "only total_steps, checkpoint_every, max_to_keep, num_devices may change" in err
  assert (run_dir / "config.json").read_text() == before


def test_the_printed_resume_command_resumes_exactly(run, capsys):
  root, run_dir = run
  rc, _, err = _main(
    capsys,
    *SMALL,
    "--mode",
    "ppo",
    "--total_steps",
    str(3 * IT),
    "--run_dir",
    str(root),
    "--name",
    "r",
  )
  assert rc == 2 and "already exists" in err
  command = f"python -m tpo_jax.train --resume --name r --run_dir {root}"
  assert command in err and "--env" not in err  # nothing but the name and where it is
  args, config = train.parse(command.split()[3:])
  saved = json.load(open(run_dir / "config.json"))
  saved = {k: v for k, v in saved.items() if k not in train.RECORD_KEYS}
  assert args.mode == "ppo" and config == config_lib.from_dict({**saved, "run_dir": str(root)})


# ---- 3: every field's range is checked before anything is created -------------------------------
# (tests/test_config.py holds the per-field cases.)


def test_a_bad_search_setting_is_refused_in_every_mode_before_a_folder_exists(tmp_path, capsys):
  for mode in ("ppo", "tpo", "pair"):
    rc, _, err = _main(
      capsys, *SMALL, "--mode", mode, "--c_puct", "-1", "--run_dir", str(tmp_path), "--name", "x"
    )
    assert rc == 2 and err == "error: c_puct must be >= 0, got -1.0\n"
  assert os.listdir(tmp_path) == []


# ---- 4: Ctrl-C on an iteration that saves anyway -------------------------------------------------


def test_ctrl_c_on_a_checkpoint_iteration_saves_once_and_exits_130(tmp_path):
  rc, _, err = interrupt_train(
    *SMALL,
    "--num_evals",
    "0",
    "--mode",
    "ppo",
    "--total_steps",
    str(100_000 * IT),
    "--run_dir",
    str(tmp_path),
    "--name",
    "int",
    when=tmp_path / "int" / "metrics.jsonl",
  )
  assert rc == 130, err[-2000:]
  assert "Traceback" not in err and "StepAlreadyExists" not in err
  # The line names the checkpoint, where a resume continues, and a command that runs as printed.
  step = checkpoint.latest_complete(str(tmp_path / "int" / "checkpoints"))
  assert step is not None
  assert f"interrupted: checkpoint {step} saved in {tmp_path / 'int'}" in err
  assert f"a resume continues from checkpoint {step}: " in err
  # The venv's python, as the child (run from the repository root) prints it.
  with_python = os.path.relpath(sys.executable, ROOT)
  if with_python.startswith(".."):
    with_python = sys.executable
  assert f"{with_python} -m tpo_jax.train --resume --name int --run_dir {tmp_path}" in err


# ---- 5: damaged checkpoints are found before compiling; resume falls back ---------------------


def _truncate_an_array_file(step_dir):
  data = [
    os.path.join(r, f)
    for r, _, fs in os.walk(os.path.join(step_dir, "state"))
    for f in fs
    if os.sep + "d" + os.sep in os.path.join(r, f)
  ]
  path = max(data, key=os.path.getsize)
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)
  return os.path.relpath(path, step_dir)


def test_damage_is_reported_in_one_line_without_reading_the_arrays(run):
  _, run_dir = run
  step = run_dir / "checkpoints" / "3"
  rel = _truncate_an_array_file(step)
  with pytest.raises(checkpoint.CheckpointError) as e:
    checkpoint.read_meta(str(step))
  assert f"checkpoint {step} is corrupt: {rel} is" in str(e.value) and "\n" not in str(e.value)


def test_resume_falls_back_to_the_newest_intact_checkpoint(run, capsys):
  root, run_dir = run
  _truncate_an_array_file(run_dir / "checkpoints" / "3")
  rc, out, err = _main(capsys, "--resume", "--name", "r", "--run_dir", str(root), "--no-progress")
  assert rc == 0, err
  assert "is corrupt" in out and "falling back to checkpoint 2" in out
  assert "Event loop is closed" not in err
  assert os.path.isdir(run_dir / "damaged_checkpoints" / "3")  # set aside, not deleted
  assert checkpoint.latest_complete(str(run_dir / "checkpoints")) == 3  # iteration 3 again
  assert [r["train/iteration"] for r in _rows(run_dir)] == [1, 2, 3]


@pytest.mark.parametrize("seeds", ["1", "2"])
def test_tpo_restores_a_ppo_checkpoint_saved_with_another_replay_size(
  finished, tmp_path, capsys, seeds
):
  # The PPO run keeps M = 0 (a buffer of one empty slot); the TPO run replays M = 2. The search
  # of the mode-tpo test below (S = K = 2: its program with one seed), no evaluation.
  search = ["--num_simulations", "2", "--num_actions", "2", "--num_evals", "0"]
  common = [*SMALL, *search, "--num_seeds", seeds, "--run_dir", str(tmp_path)]
  if seeds == "1":  # the module's finished PPO run (M = 0, 3 iterations)
    shutil.copytree(finished / "r", tmp_path / "p")
    start = 3
  else:
    ppo = ["--mode", "ppo", "--replay_iterations", "0", "--total_steps", str(IT), "--name", "p"]
    assert _main(capsys, *common, *ppo)[0] == 0
    start = 1
  assert json.load(open(tmp_path / "p" / "config.json"))["replay_iterations"] == 0
  rc, out, err = _main(
    capsys,
    *common,
    "--mode",
    "tpo",
    "--restore",
    str(tmp_path / "p"),
    "--replay_iterations",
    "2",
    "--total_steps",
    str((start + 2) * IT),
    "--name",
    "t",
  )
  assert rc == 0, err
  assert [r["train/iteration"] for r in _rows(tmp_path / "t")] == [start + 1, start + 2]
  state = checkpoint.restore_raw(str(tmp_path / "t" / "checkpoints"))[0]
  valid = state["replay"]["valid"]
  assert valid.shape == ((3,) if seeds == "1" else (2, 3))
  assert valid.sum() == 2 * int(seeds)  # the two TPO iterations' rollouts, M + 1 = 3 slots


def test_restore_from_a_damaged_checkpoint_is_refused_before_anything(run, tmp_path, capsys):
  _, run_dir = run
  _truncate_an_array_file(run_dir / "checkpoints" / "3")
  rc, _, err = _main(
    capsys,
    *SMALL,
    "--mode",
    "tpo",
    "--restore",
    str(run_dir),
    "--run_dir",
    str(tmp_path / "new"),
    "--name",
    "x",
  )
  assert rc == 2 and "is corrupt" in err and err.count("\n") == 1
  assert not os.path.exists(tmp_path / "new")


# ---- 6: a crash before the first checkpoint; refused runs leave nothing --------------------------


def test_a_run_that_died_before_its_first_checkpoint_resumes_from_the_beginning(run, capsys):
  root, run_dir = run
  shutil.rmtree(run_dir / "checkpoints")  # what a crash during the first iterations leaves
  os.remove(run_dir / "final_metrics.json")
  rc, _, err = _main(
    capsys,
    *SMALL,
    "--mode",
    "ppo",
    "--total_steps",
    str(3 * IT),
    "--run_dir",
    str(root),
    "--name",
    "r",
  )
  assert rc == 2 and "--resume --name r" in err
  rc, out, err = _main(capsys, "--resume", "--name", "r", "--run_dir", str(root), "--no-progress")
  assert rc == 0, err
  assert "no checkpoint in" in out and "from the beginning with its saved config" in out
  assert [r["train/iteration"] for r in _rows(run_dir)] == [1, 2, 3]


@pytest.mark.parametrize(
  "flags",
  [
    ["--num_devices", "8"],
    ["--restore", "/nowhere"],
    ["--temperature_mode", "softmax", "--temperature", "0"],
  ],
)
def test_a_refused_run_leaves_no_folder(tmp_path, capsys, flags):
  rc, _, _ = _main(capsys, *SMALL, "--mode", "tpo", *flags, "--run_dir", str(tmp_path))
  assert rc == 2 and os.listdir(tmp_path) == []


def test_nonfinite_stop_says_what_is_really_kept(tmp_path, monkeypatch):
  import jax.numpy as jnp

  from tpo_jax import losses

  real = losses.ppo_loss
  monkeypatch.setattr(
    losses, "ppo_loss", lambda *a, **k: (real(*a, **k)[0] * jnp.nan, real(*a, **k)[1])
  )
  c = config_lib.make(
    "point",
    "smoke",
    {
      "num_envs": 8,
      "unroll_length": 8,
      "num_evals": 0,
      "minibatch_size": 32,
      "checkpoint_every": 100,
      "total_steps": 2 * IT,
      "run_dir": str(tmp_path),
    },
  )
  os.makedirs(tmp_path / "r")
  with pytest.raises(train.NonFiniteError, match="no checkpoint was saved before it"):
    train.train(c, str(tmp_path / "r"), ("ppo",), progress=False)


# ---- 7: filesystem faults ----------------------------------------------------------------------


def test_a_name_that_leaves_run_dir_is_refused(tmp_path, capsys):
  root = tmp_path / "runs"
  for name in ("a/../../b", "..", "/tmp/x", "-x"):
    rc, _, err = _main(capsys, *SMALL, "--run_dir", str(root), f"--name={name}")
    assert rc == 2 and "--name" in err and err.count("\n") == 1, (name, err)
  assert os.listdir(tmp_path) == []


def test_an_unwritable_run_dir_is_one_line(tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("not a folder")
  rc, _, err = _main(capsys, *SMALL, "--run_dir", str(blocker), "--name", "x")
  assert rc == 2 and err.startswith("error: cannot write to run directory") and err.count("\n") == 1


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_run_dir_is_one_line(tmp_path, capsys):
  os.chmod(tmp_path, 0o555)
  try:
    rc, _, err = _main(capsys, *SMALL, "--run_dir", str(tmp_path), "--name", "x")
  finally:
    os.chmod(tmp_path, 0o755)
  assert rc == 2 and "Permission denied" in err


def test_a_full_disk_during_a_save_keeps_the_previous_step(tmp_path, monkeypatch):
  import orbax.checkpoint as ocp

  real = ocp.CheckpointManager.save

  def save(self, step, *args, **kwargs):
    if step == 2:  # half a save, then the disk is full
      os.makedirs(os.path.join(str(self.directory), "2.orbax-checkpoint-tmp-1", "state"))
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return real(self, step, *args, **kwargs)

  monkeypatch.setattr(ocp.CheckpointManager, "save", save)
  c = config_lib.make(
    "point",
    "smoke",
    {
      "num_envs": 8,
      "unroll_length": 8,
      "num_evals": 0,
      "minibatch_size": 32,
      "num_epochs": 1,  # SMALL's two: the program of the runs above
      "replay_iterations": 0,
      "checkpoint_every": 1,
      "run_dir": str(tmp_path),
    },
  )
  os.makedirs(tmp_path / "r")
  with pytest.raises(checkpoint.CheckpointError) as e:
    train.train(c, str(tmp_path / "r"), ("ppo",), progress=False)
  assert "could not save checkpoint 2" in str(e.value)
  assert "No space left on device" in str(e.value) and "checkpoint 1 is kept" in str(e.value)
  assert sorted(os.listdir(tmp_path / "r" / "checkpoints")) == ["1"]
  checkpoint.read_meta(str(tmp_path / "r" / "checkpoints" / "1"))  # still intact


# ---- 8: the CLI ----------------------------------------------------------------------------------


def test_metrics_csv_has_every_column(run):
  _, run_dir = run
  import csv

  with open(run_dir / "metrics.csv", newline="") as f:
    rows = list(csv.DictReader(f))
  assert "eval/return" in rows[0] and rows[-1]["eval/return"] not in ("", None)
  assert rows[0]["eval/return"] == ""  # no evaluation at iteration 1


def test_evaluate_keeps_earlier_results(run, capsys):
  _, run_dir = run
  for _ in range(2):
    assert evaluate.main([str(run_dir), "--mode", "policy", "--episodes", "2"]) == 0
  assert sorted(n for n in os.listdir(run_dir) if n.startswith("eval-")) == [
    "eval-3-2.json",
    "eval-3.json",
  ]


def test_the_progress_bar_shows_sps_once_known(tmp_path, capsys):
  c = config_lib.make(
    "point",
    "smoke",
    {
      "num_envs": 8,
      "unroll_length": 8,
      "num_evals": 0,
      "minibatch_size": 32,
      "num_epochs": 1,  # SMALL's two: the program of the runs above
      "replay_iterations": 0,
      "total_steps": 2 * IT,
      "checkpoint_every": 100,
      "run_dir": str(tmp_path),
    },
  )
  os.makedirs(tmp_path / "r")
  train.train(c, str(tmp_path / "r"), ("ppo",), progress=True)
  out = capsys.readouterr().out
  assert "sps=0 " not in out and "sps=…" in out


def test_only_known_harmless_import_noise_is_dropped():
  text = (
    "Failed to import warp: No module named 'warp'\n"
    "Failed to import mujoco_warp: No module named 'warp'\n"
    "Failed to import warp: CUDA driver too old\n"
    "something else\n"
  )
  assert cli.drop_harmless_lines(text) == (
    "Failed to import warp: CUDA driver too old\nsomething else\n"
  )
  with warnings.catch_warnings(record=True) as seen:
    warnings.simplefilter("always")
    cli.silence_import_noise()
    warnings.warn(
      "Brax System, piplines and environments are not actively being maintained. Please see MJX",
      UserWarning,
      stacklevel=1,
    )
    warnings.warn("a real warning", UserWarning, stacklevel=1)
  assert [str(w.message) for w in seen] == ["a real warning"]


# ---- issue 21: --restore is checked before anything is made; a resume names its checkpoint ------


@pytest.mark.parametrize(
  "flags, words",
  [
    (["--num_envs", "16", "--minibatch_size", "64"], "num_envs is 8 there, 16 here"),
    (["--total_steps", str(3 * IT)], "is at iteration 3, and total_steps 192 ends the run"),
  ],
)
def test_a_refused_restore_leaves_nothing(run, tmp_path, capsys, flags, words):
  _, run_dir = run
  new = tmp_path / "new"
  rc, _, err = _main(
    capsys, *SMALL, "--mode", "ppo", "--restore", str(run_dir), *flags, "--run_dir", str(new)
  )
  assert rc == 2 and words in err and err.count("\n") == 1, err
  assert not os.path.exists(new)
  if "total_steps" in flags:
    assert "pass --total_steps above 192" in err


def test_a_resume_says_which_checkpoint_it_continues_from(run, capsys):
  root, _ = run
  rc, out, err = _main(capsys, "--resume", "--name", "r", "--run_dir", str(root), "--no-progress")
  assert rc == 0, err
  assert "resume: continuing from checkpoint 3 (" in out


def test_mode_tpo_keeps_its_switch_checkpoint_prints_plain_lines_and_the_tpo_estimate(
  tmp_path, capsys
):
  # 4 iterations, the switch at 2; --max_to_keep 1 keeps the newest and the switch's.
  flags = [a for a in SMALL if a != "--no-progress"]
  rc, out, err = _main(
    capsys,
    *flags,
    "--mode",
    "tpo",
    "--num_simulations",
    "2",
    "--num_actions",
    "2",
    "--replay_iterations",
    "2",  # the restore test's TPO program
    "--max_to_keep",
    "1",
    "--total_steps",
    str(4 * IT),
    "--run_dir",
    str(tmp_path),
    "--name",
    "t",
  )
  assert rc == 0, err
  assert sorted(os.listdir(tmp_path / "t" / "checkpoints")) == ["2", "4"]
  assert "\r" not in out and "[1/4] ppo steps=64 sps=…" in out and "[4/4] tpo" in out
  assert "TPO phase: " in out and "for the 1 iterations left" in out
