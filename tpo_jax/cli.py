"""What the three commands (train, evaluate, sweep) share: the parser, config flags, the cache.

- `Parser`: argparse with one-line errors, and negative numbers that parse as values in both
  `--learning_rate -1e-3` and `--learning_rate=-1e-3` (argparse alone takes `-1e-3` for a flag).
- `add_config_flags`: one flag per setting (`config.FIELDS`), each with its meaning, its valid
  values (both declared beside the field, settings.py) and the preset values that differ from
  the paper's base; `add_search_flags`, the search's alone (evaluate, bench_search).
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
from tpo_jax import settings
from tpo_jax.search_config import SearchConfig

# ------------------------------------------------------------------------------------------------
# Parser.


def _is_number(text: str) -> bool:
  try:
    float(text)
  except ValueError:
    return False
  return True


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
  """argparse's, with a boolean field's switch shown as `--name [BOOL], --no-name`."""

  def _format_action_invocation(self, action):
    if isinstance(action, _Switch):
      on = [s for s in action.option_strings if not s.startswith("--no-")]
      off = [s for s in action.option_strings if s.startswith("--no-")]
      return ", ".join([*(f"{s} [{action.metavar}]" for s in on), *off])
    return super()._format_action_invocation(action)


class Parser(argparse.ArgumentParser):
  """One-line errors (ConfigError), negative numbers accepted as option values, and
  `HelpFormatter` unless another is given."""

  def __init__(self, *args, **kwargs):
    kwargs.setdefault("formatter_class", HelpFormatter)
    super().__init__(*args, **kwargs)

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


def _show(value) -> str:
  if isinstance(value, tuple):
    return ",".join(map(str, value))
  return str(value).lower() if isinstance(value, bool) else str(value)


def field_help(name: str) -> str:
  """`meaning, range (default X; fast: Y; smoke: Z)`: the field's own declaration (settings.py),
  with presets shown only where they differ."""
  meaning = settings.meaning(config_lib.FIELDS[name])
  base = config_lib.BASE.get(name)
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
  return f"{meaning} ({'; '.join(values)})"


def _metavar(name: str) -> str:
  kind = type(config_lib.FIELDS[name].default)
  return {bool: "BOOL", int: "INT", float: "FLOAT", tuple: "INTS"}.get(kind, "TEXT")


class _Switch(argparse.Action):
  """A boolean field's flag: `--name` (true), `--name true|false` or `--no-name` (false); the
  namespace holds the string "true" or "false" (or None: not given), as a `--name VALUE` does."""

  def __init__(self, option_strings, dest, **kwargs):
    super().__init__(option_strings, dest, nargs="?", const=None, **kwargs)

  def __call__(self, parser, namespace, values, option_string=None):
    if option_string and option_string.startswith("--no-"):
      if values is not None:
        parser.error(f"{option_string} takes no value (it means {self.dest} false)")
      values = "false"
    setattr(namespace, self.dest, "true" if values is None else values)


def add_field_flag(group, name: str, help_text: str, aliases: tuple[str, ...] = ()) -> None:
  """`--<name> VALUE` for the field `name` (default None: not given); a boolean field is a switch
  (`_Switch`: `--name`, `--name BOOL`, `--no-name`)."""
  flags = [f"--{name}", *aliases]
  if type(config_lib.FIELDS[name].default) is bool:
    flags.append(f"--no-{name}")
  group.add_argument(
    *flags,
    dest=name,
    default=None,
    metavar=_metavar(name),
    help=help_text.replace("%", "%%"),
    **({"action": _Switch} if _metavar(name) == "BOOL" else {}),
  )


def add_config_flags(
  parser: argparse.ArgumentParser,
  skip: tuple[str, ...] = (),
  title: str = "config fields (override the preset; see tpo_jax/config.py)",
) -> None:
  """One `--<field>` per setting (`config.FIELDS`; default None: not given), with its help."""
  group = parser.add_argument_group(title)
  for name in config_lib.FIELDS:
    if name in skip:
      continue
    aliases = ("--lr",) if name == "learning_rate" else ()
    add_field_flag(group, name, field_help(name), aliases)


def add_search_flags(
  parser: argparse.ArgumentParser,
  defaults: dict[str, str],
  otherwise: str,
  aliases: dict[str, tuple[str, ...]] | None = None,
  skip: tuple[str, ...] = (),
) -> None:
  """One `--<field>` per SearchConfig field (default None: not given); `search_overrides` reads
  them. `defaults` are the values taken when a flag is not given, `otherwise` names the rest's
  (e.g. "the saved config's"); `aliases` adds option strings (a script's older flag names);
  `skip` leaves fields out."""
  group = parser.add_argument_group(f"search settings (default: {otherwise})")
  for field in dataclasses.fields(SearchConfig):
    if field.name in skip:
      continue
    given = f" (default {_show(defaults[field.name])})" if field.name in defaults else ""
    add_field_flag(
      group, field.name, f"{settings.meaning(field)}{given}", (aliases or {}).get(field.name, ())
    )


def search_overrides(args: argparse.Namespace, defaults: dict[str, str]) -> dict[str, object]:
  """{field: value} of the search flags given (`add_search_flags`), over `defaults`; values
  coerced to each field's type (ConfigError, one line, for one that is not)."""
  names = SearchConfig.field_names()
  given = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
  return {n: config_lib.coerce(n, v) for n, v in {**defaults, **given}.items()}


def fast_steps() -> str:
  """The fast preset's budget in words ("50M"): a run 12x the paper's, meant for a GPU."""
  return f"{config_lib.PRESETS['fast']['total_steps'] / 1e6:g}M"


def presets_text() -> str:
  """The presets and what each changes, for --help."""
  lines = ["presets (each changes the paper base, Table 2):"]
  notes = {
    "paper": "the paper's Table 2: 4M steps, T = 2048 = 128 envs x 16 steps",
    "fast": f"GPU throughput: {fast_steps()} steps per seed, many envs",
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
