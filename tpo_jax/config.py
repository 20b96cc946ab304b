"""Configuration: one base equal to the paper's Table 2, presets, per-env diffs, CLI overrides.

    config = configs.make("ant", preset="paper", overrides={"seed": 3})

Resolution order: `BASE` (Table 2) <- preset <- per-env diff (of that preset) <- overrides.
Derived sizes (iterations, minibatches per epoch, the switch iteration) are properties, never
written back. Settings are flat everywhere outside this module (`FIELDS`): overrides, presets,
config.json and the command line name `num_simulations`, which lives in `Config.search`.
`validate` checks each field's declared range, divisibility and raises `ConfigError` with one line
that names the field and the valid choices; it runs before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from tpo_jax import envs, settings
from tpo_jax.search_config import SearchConfig, SearchConfigError
from tpo_jax.settings import at_least, positive, setting, within


class ConfigError(ValueError):
  """A bad configuration value; the message is one line meant for the user."""


@dataclasses.dataclass(frozen=True)
class Config:
  """A run's settings. Each field's meaning and range are declared beside it (settings.py); the
  tree search's are `search`'s own (SearchConfig), flat on the command line, in config.json and
  in `FIELDS` (`num_simulations`, never `search.num_simulations`)."""

  # What to train.
  env: str = setting("ant", "the task (tpo_jax/envs.py)")
  preset: str = setting("paper", "the preset the config starts from")
  seed: int = setting(0, "random seed of the run", at_least(0))
  num_seeds: int = setting(
    1, "seeds trained side by side in one vmapped program (seed, seed+1, ...)", positive()
  )
  total_steps: int = setting(
    4_000_000, "env steps per seed, both phases together (accepts 4e6)", positive()
  )
  # Rollout: the paper's horizon T is num_envs * unroll_length transitions per iteration.
  num_envs: int = setting(
    128, "parallel envs B; the horizon T is num_envs * unroll_length", positive()
  )
  unroll_length: int = setting(16, "steps each env plays per iteration", positive())
  episode_length: int = setting(1000, "time limit of an episode, in env steps", positive())
  # MuJoCo's opt.iterations / opt.ls_iterations for the MJX tasks (docs/fidelity.md, "MJX
  # solver"); the pure-JAX tasks have no solver and ignore them.
  solver_iterations: int = setting(
    0, "MJX constraint-solver iterations (0: the task's XML value)", at_least(0)
  )
  solver_ls_iterations: int = setting(
    0, "MJX line-search iterations per solver iteration (0: the task's XML value)", at_least(0)
  )
  # Optimisation (Table 2).
  num_epochs: int = setting(10, "SGD passes over each iteration's T transitions", positive())
  minibatch_size: int = setting(
    128, "transitions per SGD step; must divide the horizon T", positive()
  )
  learning_rate: float = setting(3e-4, "Adam step size", positive())
  anneal_learning_rate: bool = setting(
    False,
    "both phases' Adam steps fall linearly with the run's iteration, from their value at the"
    " first to 1/N of it at the last (CleanRL's anneal_lr; off: constant, the paper's)",
  )
  max_grad_norm: float = setting(0.5, "global gradient-norm clip", positive())
  clip_eps: float = setting(
    0.2,
    "clip of PPO's probability ratio (Eq. 7) and of the value update",
    positive(),
    "PPO's epsilon",
  )
  gae_lambda: float = setting(0.95, "GAE lambda", within(0, 1))
  value_coef: float = setting(
    0.5,
    "c1 = c3, weight of the value loss (scales the value gradient before the global clip)",
    at_least(0),
    "c1",
  )
  normalize_advantages: bool = setting(True, "standardise advantages per minibatch")
  normalize_rewards: bool = setting(
    True, "divide rewards by the running std of the return (VecNormalize)"
  )
  reward_clip: float = setting(10.0, "|scaled reward| bound when normalize_rewards", positive())
  hidden_sizes: tuple[int, ...] = setting(
    (64, 64), "hidden layer widths of both MLPs, each positive, e.g. 64,64"
  )
  init_std: float = setting(1.0, "initial policy standard deviation", positive())
  # TPO phase (Algorithm 1, Eq. 8).
  switch_ratio: float = setting(
    0.5, "rho: the first rho*N iterations are PPO, the rest TPO", within(0, 1), "rho"
  )
  sigma_coef: float = setting(1.0, "c2, weight of the sigma term of Eq. (8)", at_least(0), "c2")
  log_sigma_loss: bool = setting(False, "Eq. (8) on log sigma instead of sigma (the paper's)")
  tpo_learning_rate: float = setting(
    3e-4, "Adam's step in the TPO phase (Table 2: 3e-4 and 9e-4)", positive()
  )
  replay_iterations: int = setting(
    2,
    "M, past TPO iterations replayed beside the current one (0: only the current one, Algorithm"
    " 1's synchronous reading)",
    at_least(0),
  )
  tpo_num_epochs: int = setting(
    0,
    "SGD passes of Eq. (9) over the TPO phase's replay each iteration (0: num_epochs, as in"
    " the PPO phase; Table 2 gives one epoch count)",
    at_least(0),
  )
  mean_play_fraction: float = setting(
    0.0,
    "share of each batch's envs that play the policy's mean instead of the search's pick; their"
    " states are searched and fitted as the others' (the targets on the mean actor's own states),"
    " and their episodes are left out of train/return (0: the search plays every env, the paper)",
    within(0, 1, open_high=True),
  )
  tpo_ppo_coef: float = setting(
    0.0,
    "weight of PPO's clipped surrogate on the search's played actions in the TPO phase"
    " (0: Eq. 9 alone, the paper's)",
    at_least(0),
  )
  tpo_ppo_gae_lambda: float = setting(
    1.0,
    "GAE lambda of the TPO phase's PPO term (1: real returns, no critic at the played child)",
    within(0, 1),
  )
  policy_average: float = setting(
    0.0,
    "decay per iteration of a moving average of the parameters, kept beside them and evaluated"
    " as eval_avg/* next to eval/*; training never reads it (0: none kept)",
    within(0, 1, open_high=True),
  )
  # Tree search (Table 2; docs/search.md), discount and sigma_TS included.
  search: SearchConfig = SearchConfig()
  # Devices (tpo_jax/parallel.py).
  num_devices: int = setting(
    0, "devices to split the env batch over", at_least(0, "0: all local devices")
  )
  # Host loop.
  num_evals: int = setting(
    2, "deterministic evaluations, evenly spaced, the last at the end (0: none)", at_least(0)
  )
  num_eval_envs: int = setting(16, "episodes per evaluation", positive())
  eval_seed: int = setting(
    10_000,
    "PRNG seed of the evaluation episodes: every seed and branch of every run is evaluated on"
    " the same episodes",
    at_least(0),
  )
  checkpoint_every: int = setting(
    50, "iterations between checkpoints (the switch and the end always save)", positive()
  )
  max_to_keep: int = setting(
    3, "checkpoints kept (the newest ones, plus the switch point's)", positive()
  )
  run_dir: str = setting("runs", "folder that holds the runs")

  # -- derived -----------------------------------------------------------------------------
  @property
  def horizon(self) -> int:
    return self.num_envs * self.unroll_length

  @property
  def num_iterations(self) -> int:
    return self.total_steps // self.horizon

  @property
  def switch_iteration(self) -> int:
    """Iterations with index < this (0-based) are PPO: Algorithm 1's `iteration <= ρ·N`.

    That is floor(ρ·N) PPO iterations (1-based i <= ρ·N); the epsilon keeps products that are
    whole in exact arithmetic (0.3 * 10 = 2.9999999999999996) from losing one.
    """
    return int(math.floor(self.switch_ratio * self.num_iterations + 1e-9))

  @property
  def num_minibatches(self) -> int:
    return self.horizon // self.minibatch_size

  @property
  def discount(self) -> float:
    """gamma: one value for the search's backups, GAE and the reward scale (`search.discount`)."""
    return self.search.discount

  def to_dict(self) -> dict[str, Any]:
    """The flat settings, config.json's form: `search`'s fields in its place."""
    out = {}
    for name, value in dataclasses.asdict(self).items():
      out.update(value if name == "search" else {name: value})
    return out

  def get(self, name: str) -> Any:
    """The value of the flat setting `name` (a `FIELDS` key)."""
    return getattr(self.search if name in SEARCH_FIELDS else self, name)


def _flat_fields() -> dict[str, dataclasses.Field]:
  out = {}
  for field in dataclasses.fields(Config):
    if field.name == "search":
      out.update({f.name: f for f in dataclasses.fields(SearchConfig)})
    else:
      out[field.name] = field
  return out


# Every setting by its flat name (the command line's, config.json's), in Config's order.
FIELDS: dict[str, dataclasses.Field] = _flat_fields()
SEARCH_FIELDS = frozenset(SearchConfig.field_names())
BASE = Config()

PRESETS: dict[str, dict[str, Any]] = {
  # The paper's budget: 4M steps, T = 2048 transitions per iteration, minibatch 128.
  # 128 envs x 16 steps: MJX's batched step is launch-bound (~60 ms whether 1 or 8k envs),
  # so 2M PPO steps cost 15.6k sequential steps, and each env still plays 31 whole episodes.
  "paper": {},
  # GPU throughput: many envs, larger minibatches (same number of minibatches per epoch).
  "fast": {
    "num_envs": 2048,
    "unroll_length": 16,
    "minibatch_size": 2048,
    "total_steps": 50_000_000,
    "num_epochs": 4,
    "num_eval_envs": 128,
    "checkpoint_every": 20,
  },
  # A few minutes on CPU: the whole pipeline, tiny numbers.
  "smoke": {
    "num_envs": 8,
    "unroll_length": 16,
    "minibatch_size": 32,
    "total_steps": 8 * 16 * 4,
    "num_epochs": 2,
    "num_simulations": 4,
    "num_actions": 4,
    "episode_length": 32,
    "num_evals": 1,
    "num_eval_envs": 2,
    "checkpoint_every": 2,
  },
}

# Per-env diffs, by preset ("*" applies to every preset).
ENV_DIFFS: dict[str, dict[str, dict[str, Any]]] = {
  # The proving ground (gymnax): the Gym tasks' own time limits.
  "pendulum": {"*": {"episode_length": 200}, "smoke": {"episode_length": 32}},
  # 999-step episodes: 32 envs x 64 steps keeps T = 2048 and finishes an episode of every env
  # each 16 iterations (128 x 16 would take 62, so a 100-iteration run would end few).
  "mountaincar": {
    "*": {"episode_length": 999},
    "paper": {"num_envs": 32, "unroll_length": 64},
    "smoke": {"episode_length": 32},
  },
  # MJX solver: brax's hopper.xml asks for 4 iterations / 50 line-search steps; 1 / 4 (what
  # brax's own MJX ant and humanoid use) is 10x cheaper per step on an H100 and 7x on CPU, and
  # PPO learns as well on it (docs/fidelity.md, "MJX solver": 3 seeds, 1M steps, judged on the
  # XML's physics). --solver_iterations 4 --solver_ls_iterations 50 gives the XML's back.
  "hopper": {"*": {"solver_iterations": 1, "solver_ls_iterations": 4}},
  # Small MJX tasks of the proving ground (docs/fidelity.md, "New proving-ground tasks"). Their
  # XMLs leave MuJoCo's default solver caps (100 / 50); 2 / 5 played the same 128 x 1000 random
  # steps bit for bit (uniform, bang-bang and slow actions, with auto-reset; reacher also without),
  # and the trained PPO policies' evaluations to every digit, for 1.6x (IDP) and 2.1x (reacher)
  # less CPU time per step. Reacher: Gym's 50-step episodes. Budget: the suite's 205k steps
  # leave PPO below the good return on both, still learning (2 min per 5-seed PPO run).
  "inverted_double_pendulum": {"*": {"solver_iterations": 2, "solver_ls_iterations": 5}},
  "reacher": {"*": {"episode_length": 50, "solver_iterations": 2, "solver_ls_iterations": 5}},
  # DeepMind Control's swing-up, 10 s at 0.05 s a step; its XML asks for 1 / 4 itself (one joint
  # limit, no contact).
  "cartpole_swingup": {"*": {"episode_length": 200}},
  "point": {
    "*": {"episode_length": 50},
    "paper": {"total_steps": 2048 * 40, "num_envs": 64, "unroll_length": 32},
  },
}


def _apply(config: Config, updates: dict[str, Any], source: str) -> Config:
  """`config` with the flat settings `updates` (coerced); a search value is checked here."""
  top, search = {}, {}
  for name, value in updates.items():
    if name not in FIELDS:
      raise ConfigError(f"unknown config field {name!r} in {source}; valid: {', '.join(FIELDS)}")
    (search if name in SEARCH_FIELDS else top)[name] = coerce(name, value)
  if search:
    try:
      top["search"] = dataclasses.replace(config.search, **search)
    except SearchConfigError as e:
      raise ConfigError(e.reason) from None
  return dataclasses.replace(config, **top)


def coerce(name: str, value: Any) -> Any:
  """`value` (a string of the command line, or JSON's) as the type of the setting `name`."""
  return _coerce(name, value, type(FIELDS[name].default))


def _coerce(name: str, value: Any, kind: type) -> Any:
  try:
    if kind is bool and isinstance(value, str):
      if value.lower() not in ("true", "false", "1", "0"):
        raise ValueError(value)
      return value.lower() in ("true", "1")
    if kind is tuple:
      if isinstance(value, str):
        value = [v for v in value.replace(",", " ").split() if v]
      return tuple(int(v) for v in value)
    if kind is int:
      number = float(value)  # accepts "4e6"; refuses 3.5
      if isinstance(value, bool) or not number.is_integer():
        raise ValueError(value)
      return int(number)
    return kind(value)
  except (TypeError, ValueError):
    raise ConfigError(f"{name}={value!r} is not a valid {kind.__name__}") from None


def make(env: str, preset: str = "paper", overrides: dict[str, Any] | None = None) -> Config:
  """The effective config for `env` under `preset`, with `overrides` applied, validated."""
  try:
    envs.check_name(env)
  except ValueError as e:
    raise ConfigError(str(e)) from None
  if preset not in PRESETS:
    raise ConfigError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
  config = dataclasses.replace(BASE, env=env, preset=preset)
  config = _apply(config, PRESETS[preset], f"preset {preset}")
  diffs = ENV_DIFFS.get(env, {})
  config = _apply(config, diffs.get("*", {}), f"env diff {env}")
  config = _apply(config, diffs.get(preset, {}), f"env diff {env}/{preset}")
  config = _apply(config, overrides or {}, "overrides")
  validate(config)
  return config


def from_dict(d: dict[str, Any], check: bool = True) -> Config:
  """Rebuilds a saved config (e.g. from a checkpoint's config.json, flat). `check=False` reads
  one saved before a Config change as it is: unknown keys dropped, no `validate`."""
  if not check:
    return _apply(BASE, {k: v for k, v in d.items() if k in FIELDS}, "saved config")
  config = _apply(BASE, d, "saved config")
  validate(config)
  return config


def load_file(path: str) -> dict[str, Any]:
  """Reads a JSON file of config overrides; a parse error is one clear line."""
  try:
    with open(path) as f:
      data = json.load(f)
  except FileNotFoundError:
    raise ConfigError(f"config file {path} does not exist") from None
  except json.JSONDecodeError as e:
    raise ConfigError(f"config file {path} does not parse: {e.msg} at line {e.lineno}") from None
  if not isinstance(data, dict):
    raise ConfigError(f"config file {path} must hold a JSON object of field: value")
  return data


def validate(c: Config) -> None:
  """Raises ConfigError (one line) for any impossible or out-of-range setting."""
  envs.check_name(c.env)

  def need(ok: bool, message: str):
    if not ok:
      raise ConfigError(message)

  # Each field's own range (settings.py); the search's were checked when it was built, so a bad
  # value never reaches a compile (or, in pair mode, the end of the PPO branch).
  settings.check(c, ConfigError)
  need(
    c.horizon % c.minibatch_size == 0,
    f"minibatch_size {c.minibatch_size} must divide the horizon num_envs*unroll_length "
    f"= {c.horizon}",
  )
  need(
    c.num_iterations >= 1,
    f"total_steps {c.total_steps} is less than one iteration ({c.horizon} steps)",
  )
  need(
    c.num_devices == 0 or c.num_envs % c.num_devices == 0,
    f"num_envs {c.num_envs} must be divisible by num_devices {c.num_devices}",
  )
  need(
    len(c.hidden_sizes) >= 1 and all(h > 0 for h in c.hidden_sizes),
    f"hidden_sizes must be positive widths, got {c.hidden_sizes}",
  )
  for name, value in c.to_dict().items():
    if isinstance(value, float) and not math.isfinite(value):
      raise ConfigError(f"{name} must be a finite number, got {value}")


def with_overrides(config: Config, overrides: dict[str, Any], source: str = "overrides") -> Config:
  """`config` with `overrides` applied (coerced like the CLI's strings), validated."""
  config = _apply(config, overrides, source)
  validate(config)
  return config
