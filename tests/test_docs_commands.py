"""Every command README.md and docs/**/*.md print runs as printed, checked without running anything.

The commands are the lines of their ```bash blocks and indented code blocks that invoke `make`,
`python -m tpo_jax...` (`.venv/bin/python`, `python3`), `python experiments/...` or
`python benchmarks/...`. Each is checked as far as it can be without training or compiling:

- `make ...`: `make -n` (its recipe, run from a scratch folder laid out as the checkout), then
  every python command of the recipe, as below;
- `python -m tpo_jax.train | evaluate | sweep ...`: the command itself with `--dry-run` (every
  flag, spec, checkpoint and run folder is checked, nothing is made);
- another `-m tpo_jax...` module: `--help`; a script with a `build_parser()`: its parser on the
  printed arguments (an unknown flag fails); `NO_PARSER`'s scripts: that they compile;
- every argument that names a file of the checkout (`experiments/...`, `benchmarks/...`) must
  exist, except where the command writes it (`--out`, `--render`, `--video`).

Placeholders (`<name>`, `<run>`) name fixture runs made in the scratch folder: config.json and
metadata-only checkpoints, enough for a dry run. All python commands run in one child process
(forced to 8 CPU devices, as for docs/multi_gpu.md's `--num_devices 4`), so the whole check takes
seconds. `test_a_broken_command_fails` proves the check fails on what would fail as printed.

Run as a script (`python tests/test_docs_commands.py CHECKS.json RESULTS.json`) it is that child.
"""

from __future__ import annotations

import contextlib
import glob
import io
import json
import os
import re
import shlex
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = [
  "README.md",
  *sorted(os.path.relpath(p, ROOT) for p in glob.glob(f"{ROOT}/docs/**/*.md", recursive=True)),
]
PYTHONS = ("python", "python3", ".venv/bin/python")
DRY_RUN_MODULES = ("tpo_jax.train", "tpo_jax.evaluate", "tpo_jax.sweep")
# Scripts with no parser to check the arguments against (the spec path is still checked).
NO_PARSER = {"experiments/branch_ablation.py": "reads sys.argv itself (a spec, --only, --table)"}
OUTPUT_FLAGS = ("--out", "--render", "--video")
CHECKOUT_DIRS = ("experiments/", "benchmarks/", "tests/", "docs/", "tpo_jax/")

# Placeholder -> fixture run under the scratch folder's runs/ (per document where the docs mean
# another kind of run by the same placeholder).
PLACEHOLDERS = {"<name>": "docs-pair", "<run>": "docs-ppo"}
PLACEHOLDERS_IN = {"docs/watch.md": {"<name>": "docs-tpo"}}  # `make eval RUN=runs/<name>`: tpo mode
# Results folders that a command printed before (the sweep of this spec, its `out`) writes: made
# (one run.json) in the scratch folder.
WRITTEN_BEFORE = {"experiments/results/mujoco/table3": "experiments/table3.json"}
ANT_SIZES = (27, 8)  # ant's observation and action sizes (README's Table 1)
# Commands the docs print that fail as printed, left to the docs' owners: {command: why}. Strict
# xfails, so a fixed one says so and its entry goes. (This test found three: README's
# `make sweep SPEC=experiments/cpu_suite*.json` met results of older defaults in their folders,
# until each spec named its own `out`.)
KNOWN_BROKEN: dict[str, str] = {}


# ------------------------------------------------------------------------------------------------
# The commands the docs print.


def _code_lines(text: str) -> list[tuple[int, str]]:
  """(line number, line) of every ```bash block's and indented code block's lines, a line ending
  in a backslash joined with the next."""
  raw, fence, indented, blank = [], None, False, True
  for number, line in enumerate(text.splitlines(), 1):
    if line.startswith("```"):
      fence = None if fence is not None else line[3:].strip()
      indented = False
    elif fence is not None:
      if fence in ("bash", "sh", "shell"):
        raw.append((number, line.strip()))
    elif line.startswith("    ") and (indented or blank):
      indented = True
      raw.append((number, line.strip()))
    elif line.strip():
      indented = False
    blank = not line.strip()
  joined, last = [], None
  for number, line in raw:
    if joined and joined[-1][1].endswith("\\") and last == number - 1:
      joined[-1] = (joined[-1][0], joined[-1][1][:-1] + " " + line)
    else:
      joined.append((number, line))
    last = number
  return joined


def _split(line: str) -> list[list[str]]:
  """The shell words of `line` (comments dropped), one list per `;` or `&&` command."""
  lexer = shlex.shlex(line, posix=True, punctuation_chars=";&")
  lexer.whitespace_split, lexer.commenters = True, "#"
  commands, current = [], []
  try:
    tokens = list(lexer)
  except ValueError:  # not shell (an indented formula): no command of ours
    return [line.split()]
  for token in tokens:
    if token in (";", "&&", "&"):
      commands.append(current)
      current = []
    else:
      current.append(token)
  return [c for c in commands + [current] if c]


def doc_commands() -> list[tuple[str, list[str], dict[str, str]]]:
  """(where, words from the command word on, env assignments) of every command to check."""
  found = []
  for doc in DOCS:
    with open(os.path.join(ROOT, doc)) as f:
      text = f.read()
    for number, line in _code_lines(text):
      for words in _split(line):
        env, start = {}, 0
        while start < len(words) and re.match(r"^[A-Z_][A-Z0-9_]*=", words[start]):
          key, _, value = words[start].partition("=")
          env[key] = value
          start += 1
        # A wrapper (srun ...) before the command word is left out.
        at = next((k for k in range(start, len(words)) if words[k] in ("make", *PYTHONS)), None)
        if at is None:
          continue
        words = words[at:]
        if words[0] != "make" and not _is_ours(words):
          continue
        if any(w.startswith("[") for w in words):  # a usage synopsis, not a command
          continue
        found.append((f"{doc}:{number}", words, env))
  return found


def _is_ours(words: list[str]) -> bool:
  """`python -m tpo_jax...` or `python experiments/... | benchmarks/...`."""
  if len(words) > 2 and words[1] == "-m":
    return words[2].startswith("tpo_jax")
  return len(words) > 1 and words[1].startswith(("experiments/", "benchmarks/"))


def _substitute(words: list[str], where: str) -> list[str]:
  """Placeholders -> fixture runs; `...` (the rest as above) dropped."""
  doc = where.split(":")[0]
  table = {**PLACEHOLDERS, **PLACEHOLDERS_IN.get(doc, {})}
  out = []
  for word in words:
    if word == "...":
      continue
    for placeholder, value in table.items():
      word = word.replace(placeholder, value)
    out.append(word)
  return out


# ------------------------------------------------------------------------------------------------
# From a command to the checks of its python commands.


def _python_checks(words: list[str], env: dict) -> list[dict]:
  """The child's checks of one python command (words from the python on)."""
  if words[1] == "-m":
    module, argv = words[2], words[3:]
    if module in DRY_RUN_MODULES and "--help" not in argv and "--dry-run" not in argv:
      argv = [*argv, "--dry-run"]
    elif module not in DRY_RUN_MODULES and "--help" not in argv:
      argv = ["--help"]
    return [{"kind": "module", "target": module, "argv": argv, "env": env}]
  script, argv = words[1], words[2:]
  kind = "compile" if script in NO_PARSER else "parser"
  return [{"kind": kind, "target": script, "argv": argv, "env": env}]


def _missing_inputs(words: list[str], cwd: str) -> list[str]:
  """Arguments naming a checkout file (not an output) that is not there."""
  missing = []
  for k, word in enumerate(words):
    value = word.partition("=")[2] if re.match(r"^[A-Z_]+=", word) else word
    if not value.startswith(CHECKOUT_DIRS) or (k and words[k - 1] in OUTPUT_FLAGS):
      continue
    if not os.path.exists(os.path.join(cwd, value)):
      missing.append(value)
  return missing


def _make_recipe(words: list[str], cwd: str, env: dict) -> tuple[int, str, list[list[str]]]:
  """`make -n`'s exit code, output and the python commands of the recipe."""
  run = subprocess.run(
    ["make", "-n", "-f", os.path.join(ROOT, "Makefile"), *words[1:]],
    cwd=cwd,
    env={**os.environ, **env},
    capture_output=True,
    text=True,
  )
  pythons = []
  for line in run.stdout.replace("\\\n", " ").splitlines():
    for command in _split(line):
      if command[0] in PYTHONS and _is_ours(command):
        pythons.append(command)
  return run.returncode, run.stdout + run.stderr, pythons


def check_commands(commands, cwd: str, tmp: str) -> dict[str, str]:
  """{where: ""} for each command that would run as printed, else {where: why not}."""
  problems, checks, owners = {}, [], []
  for where, words, env in commands:
    words = _substitute(words, where)
    problems[where] = ""
    missing = _missing_inputs(words, cwd)
    if missing:
      problems[where] = f"no such file: {', '.join(missing)}"
      continue
    pythons = [words]
    if words[0] == "make":
      rc, output, pythons = _make_recipe(words, cwd, env)
      if rc:
        problems[where] = f"make -n exit {rc}: {output.strip()[-500:]}"
        continue
    for python in pythons:
      missing = _missing_inputs(python, cwd)
      if missing:
        problems[where] = f"no such file: {', '.join(missing)} in {shlex.join(python)}"
        break
      for check in _python_checks(python, env):
        checks.append(check)
        owners.append(where)
  results = run_child(checks, cwd, tmp)
  for where, check, (rc, output) in zip(owners, checks, results, strict=True):
    if rc and not problems[where]:
      argv = shlex.join(check["argv"])
      problems[where] = f"{check['target']} {argv}: exit {rc}: {output.strip()[-800:]}"
  return problems


def run_child(checks: list[dict], cwd: str, tmp: str) -> list[tuple[int, str]]:
  """Runs `checks` in one child process (this file as a script); [(exit code, output)]."""
  request, answer = os.path.join(tmp, "checks.json"), os.path.join(tmp, "results.json")
  with open(request, "w") as f:
    json.dump(checks, f)
  env = {
    **os.environ,
    "PYTHONPATH": ROOT,
    "JAX_PLATFORMS": "cpu",
    "XLA_FLAGS": "--xla_force_host_platform_device_count=8",
    "TPO_JAX_CACHE": os.path.join(tmp, "cache"),
  }
  run = subprocess.run(
    [sys.executable, os.path.abspath(__file__), request, answer],
    cwd=cwd,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert run.returncode == 0, run.stdout + run.stderr
  with open(answer) as f:
    return [tuple(r) for r in json.load(f)]


# ------------------------------------------------------------------------------------------------
# The scratch folder: the checkout's files by link, fixture runs, results written before.


def _link_children(source: str, target: str, skip=()) -> None:
  os.makedirs(target, exist_ok=True)
  for name in os.listdir(source):
    if name not in skip:
      os.symlink(os.path.join(source, name), os.path.join(target, name))


def _fixture_runs(cwd: str) -> list[dict]:
  """The placeholder runs' config.json files; returns the metadata-only checkpoints to make."""
  from tpo_jax import config as config_lib

  ant = config_lib.make("ant")
  record = ant.to_dict()
  meta = {
    "config": record,
    "env": "ant",
    "observation_size": ANT_SIZES[0],
    "action_size": ANT_SIZES[1],
    "hidden_sizes": list(ant.hidden_sizes),
    "num_envs": ant.num_envs,
    "num_seeds": ant.num_seeds,
  }
  runs = os.path.join(cwd, "runs")
  checkpoints = []
  for name, mode, branches, step in (
    ("docs-pair", "pair", ("ppo", "tpo"), 4),  # a pair run that has saved iteration 4
    ("docs-tpo", "tpo", ("",), 4),  # a run of mode tpo
    ("docs-ppo", "pair", ("ppo",), ant.switch_iteration),  # README's RESTORE=...checkpoints/976
  ):
    os.makedirs(os.path.join(runs, name))
    with open(os.path.join(runs, name, "config.json"), "w") as f:
      json.dump({**record, "mode": mode, "phases": ["ppo", "tpo"]}, f)
    for branch in branches:
      directory = os.path.join(runs, name, branch, "checkpoints")
      checkpoints.append(
        {"directory": directory, "step": step, "meta": {**meta, "iteration": step}}
      )
  return checkpoints


def _real_folder(cwd: str, path: str) -> str:
  """cwd/path as folders of the scratch's own (a linked folder on the way is replaced by a folder
  of links to its children), so that what is made there never lands in the checkout."""
  here = cwd
  for part in path.split("/"):
    here = os.path.join(here, part)
    if os.path.islink(here):
      target = os.readlink(here)
      os.remove(here)
      _link_children(target, here)
    os.makedirs(here, exist_ok=True)
  return here


def make_scratch(tmp: str) -> str:
  """A folder laid out as the checkout (links), with the fixture runs; returns its path."""
  cwd = os.path.join(tmp, "checkout")
  _link_children(ROOT, cwd, skip=("runs", ".venv", ".git", ".cache"))
  for path, spec in WRITTEN_BEFORE.items():
    with open(os.path.join(ROOT, spec)) as f:
      assert json.load(f).get("out") == path, f"{spec} no longer writes {path}"
    with open(os.path.join(_real_folder(cwd, f"{path}/ant/base/seed0"), "run.json"), "w") as f:
      f.write("{}")
  checks = [{"kind": "checkpoint", **c} for c in _fixture_runs(cwd)]
  for rc, output in run_child(checks, cwd, tmp):
    assert rc == 0, output
  return cwd


# ------------------------------------------------------------------------------------------------
# The tests.

COMMANDS = doc_commands()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
  """(the scratch checkout, a folder for the child's files)."""
  tmp = str(tmp_path_factory.mktemp("docs-commands"))
  return make_scratch(tmp), tmp


@pytest.fixture(scope="module")
def checked(scratch):
  """{where: why not} of the docs' commands and (by command) of BROKEN's, from one child."""
  broken = [(command, _split(command)[0], {}) for command in BROKEN]
  return check_commands(COMMANDS + broken, *scratch)


def _param(where, words):
  reason = KNOWN_BROKEN.get(" ".join(words))
  marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
  return pytest.param(where, words, id=where, marks=marks)


@pytest.mark.parametrize("where, words", [_param(w, c) for w, c, _ in COMMANDS])
def test_documented_command_runs_as_printed(checked, where, words):
  assert checked[where] == "", f"{where}: {shlex.join(words)}\n{checked[where]}"


def test_the_docs_print_the_commands_this_test_knows():
  """The extraction finds the docs' commands (a change of format would silently check none)."""
  found = {" ".join(c) for _, c, _ in COMMANDS}
  for command in (
    "make train ENV=ant",
    "make train NAME=<name> ARGS=--resume",
    "python -m tpo_jax.sweep run experiments/table3.json --dry-run",
    "make gpu-check EXTRAS=dev,cuda",
    "make eval RUN=runs/<name>/tpo ARGS=--episodes 10 --render episode.html",
    "python -m tpo_jax.train --distributed --env humanoid --preset fast --num_envs 16384 --name "
    "humanoid-2x8 --run_dir /shared/runs",
  ):
    assert command in found, command
  assert not any("RUN_OR_CHECKPOINT" in c for c in found)  # watch.md's synopsis is no command
  assert set(KNOWN_BROKEN) <= found  # a known failure the docs no longer print goes


BROKEN = {
  'make train ENV=point ARGS="--frobnicate 1"': "unrecognized arguments: --frobnicate 1",
  "make trian ENV=point": "No rule to make target 'trian'",
  "make sweep SPEC=experiments/nope.json": "no such file: experiments/nope.json",
  "python -m tpo_jax.sweep run experiments/cpu_suite.json --frobnicate": "--frobnicate",
  "python -m tpo_jax.sweep run --config experiments/configs/nope.json experiments/cpu_suite.json": (
    "no such file: experiments/configs/nope.json"
  ),
  "python -m tpo_jax.train --env point --num_simulations 0": "num_simulations (S) must be >= 1",
  "python -m tpo_jax.train --env point --mean_child maybe": "mean_child='maybe' is not a valid",
  "make eval RUN=runs/<name>/tpo ARGS='--actors planning'": "invalid choice: 'planning'",
  "python -m tpo_jax.evaluate runs/nowhere": "runs/nowhere does not exist",
  "python benchmarks/bench_scale.py --nope 1": "unrecognized arguments: --nope 1",
  "python experiments/branch_ablation.py experiments/ablations/nope.json": "ablations/nope.json",
  "make report RESULTS=experiments/results/nope": "no such file: experiments/results/nope",
}


def test_a_broken_command_fails(checked):
  """What would fail as printed fails here, saying why: an unknown flag or target, a missing
  spec, config file or checkpoint, a bad value (checked in the docs' commands' child, after
  them)."""
  problems = checked
  for command, words in BROKEN.items():
    assert words in problems[command], (command, problems[command])


# ------------------------------------------------------------------------------------------------
# The child.


def _run_check(check: dict) -> int:
  kind, target, argv = check["kind"], check.get("target"), check.get("argv", [])
  if kind == "checkpoint":
    import numpy as np
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False)
    manager = ocp.CheckpointManager(check["directory"], options=options)
    state = ocp.args.StandardSave({"x": np.zeros(1, np.float32)})
    manager.save(
      check["step"], args=ocp.args.Composite(state=state, meta=ocp.args.JsonSave(check["meta"]))
    )
    manager.wait_until_finished()
    manager.close()
    return 0
  if kind == "module":
    import importlib

    return importlib.import_module(target).main(argv) or 0
  if kind == "compile":
    with open(target) as f:
      compile(f.read(), target, "exec")  # a syntax error fails; nothing is written
    return 0
  import runpy  # kind == "parser"

  script = runpy.run_path(target, run_name="docs_commands_check")
  if "build_parser" in script:
    script["build_parser"]().parse_args(argv)
    return 0
  sys.argv = [target, "--help"]
  runpy.run_path(target, run_name="__main__")
  return 0


def _child(request: str, answer: str) -> None:
  with open(request) as f:
    checks = json.load(f)
  results = []
  for check in checks:
    saved = dict(os.environ)
    os.environ.update(check.get("env", {}))
    out = io.StringIO()
    try:
      with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        rc = _run_check(check)
    except SystemExit as e:  # argparse's --help (0) and its errors
      rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except Exception as e:  # a crash is a failure of that command, not of the others
      rc, out = 1, io.StringIO(f"{out.getvalue()}{type(e).__name__}: {e}")
    finally:
      os.environ.clear()
      os.environ.update(saved)
    results.append((int(rc), out.getvalue()[-2000:]))
  with open(answer, "w") as f:
    json.dump(results, f)


if __name__ == "__main__":
  _child(*sys.argv[1:3])
