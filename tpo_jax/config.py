"""Configuration: one base equal to the paper's Table 2, presets, per-env diffs, CLI overrides.

    config = configs.make("ant", preset="paper", overrides={"seed": 3})

Resolution order: `BASE` (Table 2) <- preset <- per-env diff (of that preset) <- overrides.
Derived sizes (iterations, minibatches per epoch, the switch iteration) are properties, never
written back. `validate` checks ranges and divisibility and raises `ConfigError` with one line
that names the field and the valid choices; it runs before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from tpo_jax import envs
from tpo_jax.search_config import SearchConfig, SearchConfigError


class ConfigError(ValueError):
  """A bad configuration value; the message is one line meant for the user."""


@dataclasses.dataclass(frozen=True)
class Config:
  # What to train.
  env: str = "ant"
  preset: str = "paper"
  seed: int = 0
  num_seeds: int = 1  # seeds vmapped in one program
  total_steps: int = 4_000_000  # env steps per seed, both phases together
  # Rollout: the paper's horizon T is num_envs * unroll_length transitions per iteration.
  num_envs: int = 128
  unroll_length: int = 16
  episode_length: int = 1000
  # Optimisation (Table 2).
  num_epochs: int = 10
  minibatch_size: int = 128
  learning_rate: float = 3e-4
  max_grad_norm: float = 0.5
  clip_eps: float = 0.2
  discount: float = 0.99
  gae_lambda: float = 0.95
  value_coef: float = 0.5  # c1 = c3; only scales the value gradient before the global clip
  normalize_advantages: bool = True
  normalize_rewards: bool = True  # divide rewards by the running std of the return (VecNormalize)
  reward_clip: float = 10.0  # |scaled reward| bound when normalize_rewards
  hidden_sizes: tuple[int, ...] = (64, 64)
  init_std: float = 1.0
  # TPO phase (Algorithm 1, Eq. 8).
  switch_ratio: float = 0.5  # ρ: iterations <= ρ·total are PPO
  sigma_coef: float = 1.0  # c2
  log_sigma_loss: bool = False  # Eq. (8) on σ (paper) or on log σ
  sigma_target: str = "policy"  # σ_TS: policy | visits | smoothed | unbiased (docs/fidelity.md)
  clip_targets: bool = False  # μ_TS of the actions the env plays, clipped to [-1, 1]
  tpo_learning_rate: float = 3e-4  # Adam's step in the TPO phase (Table 2: 3e-4 and 9e-4)
  replay_iterations: int = 0  # M: past TPO iterations kept beside the current one
  # Tree search (Table 2; see docs/search.md): the fields named as SearchConfig's make `search`.
  num_simulations: int = 32
  num_actions: int = 32
  c_puct: float = 3.0
  dirichlet_alpha: float = 1.75
  dirichlet_weight: float = 0.5
  temperature: float = 5.0
  temperature_mode: str = "threshold"
  prior: str = "density"
  q_transform: str = "minmax"  # Q in PUCT: minmax (the tree's [0, 1]) | none (raw, paper)
  expand: str = "all"
  state_storage: str = "edges"
  parallel_simulations: int = 1
  virtual_loss: float = 1.0
  # Devices (tpo_jax/parallel.py): the env batch is split over this many; 0 means all of them.
  num_devices: int = 0
  # Host loop.
  num_evals: int = 2  # deterministic evaluations, evenly spaced, the last at the end (0: none)
  num_eval_envs: int = 16
  checkpoint_every: int = 50  # iterations
  max_to_keep: int = 3
  run_dir: str = "runs"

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
  def search(self) -> SearchConfig:
    """The tree search's settings: this config's fields of the same names. Raises ConfigError."""
    try:
      return SearchConfig(**{name: getattr(self, name) for name in SearchConfig.field_names()})
    except SearchConfigError as e:
      raise ConfigError(e.reason) from None

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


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
  "point": {
    "*": {"episode_length": 50},
    "paper": {"total_steps": 2048 * 40, "num_envs": 64, "unroll_length": 32},
  },
}


def _apply(config: Config, updates: dict[str, Any], source: str) -> Config:
  fields = {f.name: f for f in dataclasses.fields(Config)}
  clean = {}
  for name, value in updates.items():
    if name not in fields:
      raise ConfigError(f"unknown config field {name!r} in {source}; valid: {', '.join(fields)}")
    clean[name] = _coerce(name, value, type(getattr(BASE, name)))
  return dataclasses.replace(config, **clean)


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


def from_dict(d: dict[str, Any]) -> Config:
  """Rebuilds a saved config (e.g. from a checkpoint's config.json)."""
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

  for name in (
    "total_steps",
    "num_envs",
    "unroll_length",
    "episode_length",
    "num_epochs",
    "minibatch_size",
    "num_seeds",
    "num_eval_envs",
    "checkpoint_every",
    "max_to_keep",
  ):
    need(getattr(c, name) > 0, f"{name} must be positive, got {getattr(c, name)}")
  need(0.0 <= c.switch_ratio <= 1.0, f"switch_ratio (rho) must be in [0, 1], got {c.switch_ratio}")
  need(
    c.horizon % c.minibatch_size == 0,
    f"minibatch_size {c.minibatch_size} must divide the horizon num_envs*unroll_length "
    f"= {c.horizon}",
  )
  need(
    c.num_iterations >= 1,
    f"total_steps {c.total_steps} is less than one iteration ({c.horizon} steps)",
  )
  need(0.0 < c.discount <= 1.0, f"discount must be in (0, 1], got {c.discount}")
  need(0.0 <= c.gae_lambda <= 1.0, f"gae_lambda must be in [0, 1], got {c.gae_lambda}")
  need(c.learning_rate > 0, f"learning_rate must be positive, got {c.learning_rate}")
  need(c.tpo_learning_rate > 0, f"tpo_learning_rate must be positive, got {c.tpo_learning_rate}")
  need(c.reward_clip > 0, f"reward_clip must be positive, got {c.reward_clip}")
  need(c.replay_iterations >= 0, f"replay_iterations must be >= 0, got {c.replay_iterations}")
  need(c.num_evals >= 0, f"num_evals must be >= 0, got {c.num_evals}")
  need(c.num_devices >= 0, f"num_devices must be >= 0 (0: all devices), got {c.num_devices}")
  need(
    c.num_devices == 0 or c.num_envs % c.num_devices == 0,
    f"num_envs {c.num_envs} must be divisible by num_devices {c.num_devices}",
  )
  need(
    len(c.hidden_sizes) >= 1 and all(h > 0 for h in c.hidden_sizes),
    f"hidden_sizes must be positive widths, got {c.hidden_sizes}",
  )
  # Optimisation and losses.
  need(c.seed >= 0, f"seed must be >= 0, got {c.seed}")
  need(c.max_grad_norm > 0, f"max_grad_norm must be positive, got {c.max_grad_norm}")
  need(c.clip_eps > 0, f"clip_eps (PPO's epsilon) must be positive, got {c.clip_eps}")
  need(c.value_coef >= 0, f"value_coef (c1) must be >= 0, got {c.value_coef}")
  need(c.init_std > 0, f"init_std must be positive, got {c.init_std}")
  need(c.sigma_coef >= 0, f"sigma_coef (c2) must be >= 0, got {c.sigma_coef}")
  # Tree search: through SearchConfig's own rules, in every mode, so that a bad value never
  # reaches a compile (or, in pair mode, the end of the PPO branch).
  c.search  # noqa: B018  (raises ConfigError)
  for name, value in dataclasses.asdict(c).items():
    if isinstance(value, float) and not math.isfinite(value):
      raise ConfigError(f"{name} must be a finite number, got {value}")


def with_overrides(config: Config, overrides: dict[str, Any], source: str = "overrides") -> Config:
  """`config` with `overrides` applied (coerced like the CLI's strings), validated."""
  config = _apply(config, overrides, source)
  validate(config)
  return config
