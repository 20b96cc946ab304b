"""What the three commands (train, evaluate, sweep) share: the parser, config flags, the cache.

- `Parser`: argparse with one-line errors, and negative numbers that parse as values in both
  `--learning_rate -1e-3` and `--learning_rate=-1e-3` (argparse alone takes `-1e-3` for a flag).
- `add_config_flags`: one flag per `Config` field, each with its meaning, its valid values and
  the preset values that differ from the paper's base.
- `enable_compilation_cache`: one persistent XLA cache for every command.
- `silence_import_noise`: drops the import messages known to be harmless (MuJoCo's optional
  Warp backend not installed, brax's maintenance notice) and nothing else.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import re
import sys
import textwrap
import warnings

import jax

from tpo_jax import config as config_lib

# ------------------------------------------------------------------------------------------------
# Parser.


def _is_number(text: str) -> bool:
  try:
    float(text)
  except ValueError:
    return False
  return True


class Parser(argparse.ArgumentParser):
  """One-line errors (ConfigError), and negative numbers accepted as option values."""

  def error(self, message):  # one line, not argparse's usage block
    raise config_lib.ConfigError(f"{message} (see --help)")

  def _takes_value(self, option: str) -> bool:
    actions = self._option_string_actions
    matches = [a for s, a in actions.items() if s == option] or [
      a for s, a in actions.items() if s.startswith(option) and s.startswith("--")
    ]
    return (
      len({id(a) for a in matches}) == 1
      and matches[0].nargs is None
      and (
        matches[0].option_strings
        and not isinstance(
          matches[0], (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)
        )
      )
    )

  def parse_known_args(self, args=None, namespace=None):
    args = list(sys.argv[1:] if args is None else args)
    joined, i = [], 0
    while i < len(args):
      token = args[i]
      if (
        token.startswith("--")
        and "=" not in token
        and i + 1 < len(args)
        and args[i + 1].startswith("-")
        and _is_number(args[i + 1])
        and self._takes_value(token)
      ):
        joined.append(f"{token}={args[i + 1]}")  # "--lr -1e-3" -> "--lr=-1e-3"
        i += 2
      else:
        joined.append(token)
        i += 1
    return super().parse_known_args(joined, namespace)


# ------------------------------------------------------------------------------------------------
# Config flags and their help.

# Meaning and valid values of each Config field, for --help. A field missing here falls back to
# the comment beside it in config.py.
FIELD_HELP: dict[str, str] = {
  "seed": "random seed of the run, an integer >= 0",
  "num_seeds": "seeds trained side by side in one vmapped program (seed, seed+1, ...), >= 1",
  "total_steps": "env steps per seed, both phases together, > 0 (accepts 4e6)",
  "num_envs": "parallel envs B; the horizon T is num_envs * unroll_length, > 0",
  "unroll_length": "steps each env plays per iteration, > 0",
  "episode_length": "time limit of an episode, in env steps, > 0",
  "num_epochs": "SGD passes over each iteration's T transitions, > 0",
  "minibatch_size": "transitions per SGD step; must divide the horizon T",
  "learning_rate": "Adam step size, > 0",
  "max_grad_norm": "global gradient-norm clip, > 0",
  "clip_eps": "PPO's ratio clip epsilon, > 0",
  "discount": "gamma, in (0, 1]",
  "gae_lambda": "GAE lambda, in [0, 1]",
  "value_coef": "c1 = c3, weight of the value loss, >= 0",
  "normalize_advantages": "standardise advantages per minibatch: true or false",
  "hidden_sizes": "hidden layer widths of both MLPs, e.g. 64,64",
  "init_std": "initial policy standard deviation, > 0",
  "switch_ratio": "rho: the first rho*N iterations are PPO, the rest TPO, in [0, 1]",
  "sigma_coef": "c2, weight of the sigma term of Eq. (8), >= 0",
  "log_sigma_loss": "Eq. (8) on log sigma instead of sigma: true or false",
  "replay_iterations": "M, past TPO iterations replayed beside the current one, >= 0",
  "num_simulations": "S, simulations per decision of the tree search, >= 1",
  "num_actions": "K, children sampled per node, >= 1",
  "c_puct": "exploration constant of PUCT (Eq. 1), >= 0",
  "dirichlet_alpha": "root noise Dir(alpha), > 0",
  "dirichlet_weight": "omega, weight of the root noise, in [0, 1]",
  "temperature": "tau: a visit-count threshold (threshold mode, >= 0) or a softmax "
  "temperature (softmax mode, > 0)",
  "temperature_mode": "how the played action is picked from the visits: threshold, softmax "
  "or greedy",
  "prior": "root and node priors: density (softmax of log pi) or uniform",
  "expand": "all (step the K children at expansion) or lazy (step an edge when entered)",
  "state_storage": "edges (keep children states) or nodes (keep node states only)",
  "parallel_simulations": "P leaves per search round (virtual loss); must divide S; 1 is "
  "paper-exact",
  "virtual_loss": "pending visits per in-flight simulation (P > 1 only), >= 0",
  "num_devices": "devices to split the env batch over, >= 0 (0: all local devices)",
  "num_evals": "deterministic evaluations, evenly spaced, the last at the end, >= 0",
  "num_eval_envs": "episodes per evaluation, > 0",
  "checkpoint_every": "iterations between checkpoints, > 0 (the switch and the end always save)",
  "max_to_keep": "checkpoints kept (the newest ones, plus the switch point's), > 0",
  "run_dir": "folder that holds the runs",
}


def _field_comments() -> dict[str, str]:
  """`name: type = value  # comment` lines of config.py's Config, as {name: comment}."""
  try:
    with open(config_lib.__file__) as f:
      source = f.read()
  except OSError:
    return {}
  return dict(re.findall(r"^  (\w+): [^=\n]+= [^#\n]*#\s*(.+)$", source, flags=re.M))


def _show(value) -> str:
  if isinstance(value, tuple):
    return ",".join(map(str, value))
  return str(value).lower() if isinstance(value, bool) else str(value)


def field_help(name: str, comments: dict[str, str] | None = None) -> str:
  """`meaning (paper: X; fast: Y; smoke: Z)`, with presets shown only where they differ."""
  comments = _field_comments() if comments is None else comments
  meaning = FIELD_HELP.get(name) or comments.get(name) or name.replace("_", " ")
  base = getattr(config_lib.BASE, name)
  values = [f"default {_show(base)}"]
  for preset, diff in config_lib.PRESETS.items():
    if name in diff and diff[name] != base:
      values.append(f"{preset}: {_show(diff[name])}")
  per_env = [
    f"{env}/{preset}"
    for env, diffs in config_lib.ENV_DIFFS.items()
    for preset, diff in diffs.items()
    if name in diff
  ]
  if per_env:
    values.append(f"own value for {', '.join(per_env)}")
  return f"{meaning} ({'; '.join(values)})".replace("%", "%%")


def add_config_flags(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
  """One `--<field>` per Config field (default None: not given), with its help."""
  comments = _field_comments()
  group = parser.add_argument_group("config fields (override the preset; see tpo_jax/config.py)")
  for field in dataclasses.fields(config_lib.Config):
    if field.name in skip:
      continue
    flags = [f"--{field.name}"] + (["--lr"] if field.name == "learning_rate" else [])
    kind = type(getattr(config_lib.BASE, field.name))
    metavar = {bool: "BOOL", int: "INT", float: "FLOAT", tuple: "INTS"}.get(kind, "TEXT")
    group.add_argument(
      *flags, dest=field.name, default=None, metavar=metavar, help=field_help(field.name, comments)
    )


def presets_text() -> str:
  """The presets and what each changes, for --help."""
  lines = ["presets (each changes the paper base, Table 2):"]
  notes = {
    "paper": "the paper's Table 2: 4M steps, T = 2048 = 128 envs x 16 steps",
    "fast": "many envs for GPU throughput",
    "smoke": "a whole run in a minute on CPU",
  }
  for name, diff in config_lib.PRESETS.items():
    changes = ", ".join(f"{k}={_show(v)}" for k, v in diff.items()) or "no changes"
    lines += textwrap.wrap(
      f"{name:<6} {notes.get(name, '')}: {changes}",
      width=94,
      initial_indent="  ",
      subsequent_indent="         ",
    )
  return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# Environment of every command.


def enable_compilation_cache() -> None:
  """The persistent XLA cache ($TPO_JAX_CACHE, default ./.cache/jax), shared by every command."""
  if not jax.config.jax_compilation_cache_dir:
    cache = os.environ.get("TPO_JAX_CACHE", os.path.join(os.getcwd(), ".cache", "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


# MuJoCo prints these when its optional Warp backend is not installed (MJX on JAX never uses it).
_HARMLESS_LINES = re.compile(
  r"^Failed to import (warp|mujoco_warp): No module named '(warp|"
  r"mujoco_warp)[\w.]*'$"
)
# brax's notice on every MJX model load; it says nothing about this program.
BRAX_NOTICE = r"Brax System, piplines and environments are not actively being maintained"


def drop_harmless_lines(text: str) -> str:
  """`text` less the known-harmless import lines (a real import failure stays)."""
  return "".join(
    line for line in text.splitlines(keepends=True) if not _HARMLESS_LINES.match(line.rstrip("\n"))
  )


def silence_import_noise(import_mujoco: bool = False) -> None:
  """Hides brax's maintenance notice; with `import_mujoco`, imports MJX now, quietly.

  Only the exact known-harmless messages are dropped: any other warning or import message is
  shown as usual.
  """
  warnings.filterwarnings("ignore", message=BRAX_NOTICE, category=UserWarning)
  if not import_mujoco or "mujoco.mjx" in sys.modules:
    return
  captured = io.StringIO()
  try:
    with contextlib.redirect_stdout(captured):
      import mujoco.mjx  # noqa: F401  (prints the Warp messages at import)
  except ImportError:
    pass  # the env loader reports a missing MuJoCo in its own words
  finally:
    sys.stdout.write(drop_harmless_lines(captured.getvalue()))
