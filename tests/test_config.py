"""Config resolution and the one-line errors for bad input (before anything compiles)."""

import json

import pytest

from tpo_jax import config
from tpo_jax import train as train_cli


def test_base_is_table_2():
  c = config.make("ant")
  assert (c.num_simulations, c.num_actions, c.c_puct, c.temperature) == (32, 32, 3.0, 5.0)
  assert (c.dirichlet_alpha, c.dirichlet_weight) == (1.75, 0.5)
  assert c.hidden_sizes == (64, 64) and c.learning_rate == 3e-4 and c.horizon == 2048
  assert (c.switch_ratio, c.clip_eps, c.num_epochs, c.minibatch_size) == (0.5, 0.2, 10, 128)
  assert (c.max_grad_norm, c.discount, c.gae_lambda) == (0.5, 0.99, 0.95)
  assert c.total_steps == 4_000_000 and c.num_iterations == 1953 and c.switch_iteration == 976


def test_env_diff_and_overrides():
  c = config.make("point", overrides={"seed": "3", "total_steps": "1e5"})
  assert c.episode_length == 50 and c.seed == 3 and c.total_steps == 100_000


@pytest.mark.parametrize("argv, words", [
    (["--env", "antt"], "unknown env 'antt'; valid envs: ant"),
    (["--preset", "huge"], "unknown preset 'huge'; valid presets: paper, fast, smoke"),
    (["--switch_ratio", "1.5"], "switch_ratio (rho) must be in [0, 1]"),
    (["--num_actions", "0"], "num_actions (K) must be >= 1"),
    (["--num_simulations", "0"], "num_simulations (S) must be >= 1"),
    (["--minibatch_size", "100"], "minibatch_size 100 must divide the horizon"),
    (["--total_steps", "0"], "total_steps must be positive"),
    (["--total_steps", "-5"], "total_steps must be positive"),
    (["--num_envs", "3.5"], "num_envs='3.5' is not a valid int"),
    (["--frobnicate", "1"], "unrecognized arguments: --frobnicate 1"),
    (["--mode", "both"], "unknown mode 'both'"),
    (["--prior", "flat"], "prior must be one of density, uniform"),
])
def test_bad_input_is_one_clear_line(argv, words):
  with pytest.raises(config.ConfigError) as e:
    train_cli.parse(argv)
  assert words in str(e.value) and "\n" not in str(e.value)


def test_config_file_that_does_not_parse(tmp_path):
  path = tmp_path / "bad.json"
  path.write_text("{num_envs: 3")
  with pytest.raises(config.ConfigError, match="does not parse"):
    train_cli.parse(["--config", str(path)])
  path.write_text(json.dumps({"num_envs": 8, "unknown_field": 1}))
  with pytest.raises(config.ConfigError, match="unknown config field 'unknown_field'"):
    train_cli.parse(["--config", str(path)])


def test_main_exits_nonzero_with_one_line(capsys):
  assert train_cli.main(["--env", "nope"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: unknown env 'nope'") and "\n" not in err


@pytest.mark.parametrize("iterations, ratio, ppo_iterations", [
    (7, 0.5, 3), (15, 0.1, 1), (1953, 0.5, 976), (1955, 0.5, 977), (10, 0.3, 3), (10, 0.7, 7),
    (10, 1.0, 10), (10, 0.0, 0),
])
def test_switch_is_algorithm_1s_floor(iterations, ratio, ppo_iterations):
  """Algorithm 1 plays PPO for the 1-based iterations i <= rho*N: floor(rho*N) of them."""
  c = config.make("point", overrides={"total_steps": iterations * 2048, "switch_ratio": ratio})
  assert c.num_iterations == iterations and c.switch_iteration == ppo_iterations
