"""Config resolution and the one-line errors for bad input (before anything compiles)."""

import dataclasses
import glob
import json
import os
import re

import pytest

from tpo_jax import config
from tpo_jax import train as train_cli
from tpo_jax.search_config import SearchConfig


def test_base_is_table_2():
  c = config.make("ant")
  s = c.search
  assert (s.num_simulations, s.num_actions, s.c_puct, s.temperature) == (32, 32, 3.0, 5.0)
  assert (s.dirichlet_alpha, s.dirichlet_weight) == (1.75, 0.5)
  assert c.hidden_sizes == (64, 64) and c.learning_rate == 3e-4 and c.horizon == 2048
  assert (c.switch_ratio, c.clip_eps, c.num_epochs, c.minibatch_size) == (0.5, 0.2, 10, 128)
  assert (c.max_grad_norm, c.discount, c.gae_lambda) == (0.5, 0.99, 0.95)
  assert c.total_steps == 4_000_000 and c.num_iterations == 1953 and c.switch_iteration == 976


def test_env_diff_and_overrides():
  c = config.make("point", overrides={"seed": "3", "total_steps": "1e5"})
  assert c.episode_length == 50 and c.seed == 3 and c.total_steps == 100_000


@pytest.mark.parametrize(
  "argv, words",
  [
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
    # Search settings are checked in every mode, before anything is built.
    (["--mode", "ppo", "--c_puct", "-1"], "c_puct must be >= 0"),
    (["--mode", "ppo", "--temperature", "-1"], "temperature must be >= 0"),
    (["--temperature_mode", "softmax", "--temperature", "0"], "temperature must be > 0"),
    (["--mode", "ppo", "--virtual_loss", "-5"], "virtual_loss must be >= 0"),
    (
      ["--target_baseline", "uniform", "--clip_targets", "true"],
      "target_baseline needs the unclipped",
    ),
    (["--max_grad_norm", "-1"], "max_grad_norm must be positive"),
    (["--clip_eps", "-0.2"], "clip_eps (PPO's epsilon) must be positive"),
    (["--value_coef", "-1"], "value_coef (c1) must be >= 0"),
    (["--sigma_coef", "-1"], "sigma_coef (c2) must be >= 0"),
    (["--init_std", "0"], "init_std must be positive"),
    (["--learning_rate", "inf"], "learning_rate must be a finite number"),
    (["--name", "a/../../b"], "--name 'a/../../b': use letters"),
  ],
)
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


def test_search_settings_come_from_one_place():
  """Config.search is a SearchConfig (its defaults, the ones that train); its fields are flat in
  overrides, config.json and the command line, as before they were nested."""
  names = SearchConfig.field_names()
  assert config.BASE.search == SearchConfig() and set(names) <= set(config.FIELDS)
  assert not set(names) & {f.name for f in dataclasses.fields(config.Config)}  # no duplicates
  c = config.make("point", overrides={"c_puct": "1.5", "expand": "lazy", "q_transform": "none"})
  assert (c.search.c_puct, c.search.expand, c.search.q_transform) == (1.5, "lazy", "none")
  flat = c.to_dict()
  assert "search" not in flat and set(flat) == set(config.FIELDS) and flat["c_puct"] == 1.5
  assert config.from_dict(json.loads(json.dumps(flat))) == c  # config.json round trip
  assert c.discount == c.search.discount == 0.99
  _, parsed = train_cli.parse(["--env", "point", "--num_simulations", "8", "--discount", "0.9"])
  assert (parsed.search.num_simulations, parsed.discount) == (8, 0.9)


def test_one_rule_per_range():
  """discount's range is one rule, (0, 1], for training and the search alike."""
  for bad in (0.0, 1.5):
    with pytest.raises(config.ConfigError, match=r"discount must be in \(0, 1\]"):
      config.make("point", overrides={"discount": bad})
    with pytest.raises(ValueError, match=r"discount must be in \(0, 1\]"):
      SearchConfig(discount=bad)


def test_bad_search_setting_is_one_line_and_creates_nothing(tmp_path, capsys):
  """SearchConfig's rules run in config.validate: one line, before the run directory exists."""
  argv = ["--env", "point", "--c_puct", "-1", "--run_dir", str(tmp_path / "runs"), "--name", "x"]
  assert train_cli.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert err == "error: c_puct must be >= 0, got -1.0"
  assert not (tmp_path / "runs").exists()


def test_main_exits_nonzero_with_one_line(capsys):
  assert train_cli.main(["--env", "nope"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: unknown env 'nope'") and "\n" not in err


@pytest.mark.parametrize(
  "iterations, ratio, ppo_iterations",
  [
    (7, 0.5, 3),
    (15, 0.1, 1),
    (1953, 0.5, 976),
    (1955, 0.5, 977),
    (10, 0.3, 3),
    (10, 0.7, 7),
    (10, 1.0, 10),
    (10, 0.0, 0),
  ],
)
def test_switch_is_algorithm_1s_floor(iterations, ratio, ppo_iterations):
  """Algorithm 1 plays PPO for the 1-based iterations i <= rho*N: floor(rho*N) of them."""
  c = config.make("point", overrides={"total_steps": iterations * 2048, "switch_ratio": ratio})
  assert c.num_iterations == iterations and c.switch_iteration == ppo_iterations


# Fields where a negative value means something (none today). A new numeric field must either be
# range-checked in config.validate or be listed here.
NEGATIVE_ALLOWED: tuple[str, ...] = ()


def test_every_numeric_field_is_range_checked():
  unchecked = []
  for name, value in config.BASE.to_dict().items():
    if isinstance(value, bool) or not isinstance(value, (int, float, tuple)):
      continue
    if name in NEGATIVE_ALLOWED:
      continue
    bad = (-1,) if isinstance(value, tuple) else -1
    try:
      config.make("point", overrides={name: bad})
    except config.ConfigError:
      continue
    unchecked.append(name)
  assert unchecked == []


@pytest.mark.parametrize(
  "argv",
  [
    ["--learning_rate", "-1e-3"],
    ["--learning_rate=-1e-3"],
    ["--lr", "-1e-3"],
    ["--lr=-1e-3"],
    ["--learning_r", "-1e-3"],
  ],
)
def test_negative_numbers_parse_in_both_forms(argv):
  with pytest.raises(config.ConfigError, match="learning_rate must be positive, got -0.001"):
    train_cli.parse(["--env", "point", *argv])
  _, c = train_cli.parse(["--env", "point", "--lr", "1e-3"])
  assert c.learning_rate == 1e-3


def test_help_gives_each_flag_its_meaning_and_shows_presets_envs_and_modes():
  parser = train_cli.build_parser()
  fields = set(config.FIELDS) - {"env", "preset"}
  helps = {a.dest: a.help for a in parser._actions if a.dest in fields}
  assert set(helps) == fields
  for name, text in helps.items():
    assert not text.startswith("(default"), name  # a meaning before the default
  assert "smoke: 8" in helps["num_envs"] and "fast: 2048" in helps["num_envs"]
  assert ">= 0" in helps["c_puct"] and "must divide" in helps["minibatch_size"]
  flat = " ".join(parser.format_help().split())
  for words in (
    "smoke a whole run in a minute on CPU",
    "fast GPU throughput: 50M steps per seed, many envs",
    "ant, cartpole_swingup, halfcheetah, hopper, humanoid, inverted_double_pendulum, reacher, "
    "swimmer, walker2d, "
    "mountaincar, pendulum, point",
    "pair PPO for the whole budget",
    "only these may change: total_steps",
  ):
    assert words in flat, words


def test_help_names_each_symbol_once():
  """A meaning that starts with its symbol is not prefixed again ("rho: rho: ...", "c2: c2,")."""
  parser = train_cli.build_parser()
  for action in parser._actions:
    text = action.help or ""
    assert not re.match(r"([\w']+(?: [\w']+)?)[:,] \1\b", text), (action.dest, text)
  helps = {a.dest: a.help for a in parser._actions}
  assert helps["switch_ratio"].startswith("rho: the first rho*N iterations")
  assert helps["sigma_coef"].startswith("c2, weight of the sigma term")
  assert helps["value_coef"].startswith("c1 = c3, weight of the value loss")
  assert helps["num_simulations"].startswith("S: simulations per decision")


@pytest.mark.parametrize(
  "flags, value",
  [
    ([], False),
    (["--mean_child"], True),
    (["--mean_child", "true"], True),
    (["--mean_child=1"], True),
    (["--mean_child", "false"], False),
    (["--mean_child", "--no-mean_child"], False),
    (["--no-mean_child", "--mean_child"], True),
  ],
)
def test_boolean_fields_are_switches(flags, value):
  """`--mean_child` alone is true, `--no-mean_child` false; `--mean_child BOOL` still parses."""
  _, c = train_cli.parse(["--env", "point", *flags, "--seed", "3"])
  assert c.search.mean_child is value and c.seed == 3
  _, c = train_cli.parse(["--env", "point", "--no-normalize_rewards", "--anneal_learning_rate"])
  assert (c.normalize_rewards, c.anneal_learning_rate) == (False, True)
  with pytest.raises(config.ConfigError, match="--no-mean_child takes no value"):
    train_cli.parse(["--env", "point", "--no-mean_child", "true"])
  flat = " ".join(train_cli.build_parser().format_help().split())
  assert "--mean_child [BOOL], --no-mean_child child 0 of every node" in flat


def test_config_file_and_env_flag_must_agree(tmp_path):
  path = tmp_path / "c.json"
  path.write_text(json.dumps({"env": "point", "num_envs": 8}))
  with pytest.raises(
    config.ConfigError, match="sets env 'point' and the command line --env 'ant'; give it once"
  ):
    train_cli.parse(["--config", str(path), "--env", "ant"])
  _, c = train_cli.parse(["--config", str(path)])
  assert (c.env, c.num_envs, c.episode_length) == ("point", 8, 50)  # point's own diff applies
  _, c = train_cli.parse(["--config", str(path), "--env", "point", "--num_envs", "16"])
  assert c.num_envs == 16  # the command line overrides the file


CONFIG_FILES = sorted(
  glob.glob(os.path.join(os.path.dirname(__file__), "..", "experiments", "configs", "*.json"))
)


@pytest.mark.parametrize("path", CONFIG_FILES, ids=os.path.basename)
def test_the_documented_config_files_load_and_set_what_they_say(path):
  """Every `--config experiments/configs/<name>.json` (README, docs/fidelity.md: paper_literal,
  no_replay_policy_sigma) parses, and each field it names takes the file's value."""
  _, c = train_cli.parse(["--env", "pendulum", "--config", path])
  for field, value in json.load(open(path)).items():
    assert c.get(field) == value, field
  assert c != config.make("pendulum")


def test_dry_run_checks_what_a_start_checks_and_makes_nothing(tmp_path, capsys):
  """--dry-run prints the config and the plan, exits 0 and creates nothing; what a start would
  refuse (a bad flag, an existing run without --resume, a missing --resume or --restore) it
  refuses too, with the same one line."""
  root = tmp_path / "runs"
  argv = ["--env", "point", "--run_dir", str(root), "--name", "x", "--dry-run"]
  assert train_cli.main(argv) == 0
  out = capsys.readouterr().out.splitlines()
  assert json.loads(out[0])["env"] == "point" and json.loads(out[0])["mode"] == "pair"
  assert out[1].startswith("dry run: mode pair, point (preset paper), from the beginning: 40 it")
  assert "PPO 40 + TPO 20 iterations" in out[1] and "not created" in out[1]
  assert not root.exists()
  for extra, words in (
    (["--frobnicate", "1"], "unrecognized arguments: --frobnicate"),
    (["--resume"], "--resume: run directory"),
    (["--mode", "tpo", "--restore", str(tmp_path / "none")], "does not exist"),
    (["--num_devices", "64"], "num_devices 64 is more than"),
  ):
    assert train_cli.main([*argv, *extra]) == 2
    assert words in capsys.readouterr().err
  (root / "x").mkdir(parents=True)
  (root / "x" / "config.json").write_text("{}")
  assert train_cli.main(argv) == 2
  assert "already exists; continue it with --resume" in capsys.readouterr().err


def test_gpu_check_fails_clearly_without_a_gpu(capsys, monkeypatch):
  """`make gpu-check` on the tests' CPU: the backend and devices on stdout, exit 1, and why."""
  from tpo_jax import gpu_check

  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  assert gpu_check.main([]) == 1
  out, err = capsys.readouterr()
  assert out.startswith("jax ") and "backend cpu" in out
  assert "jax sees no GPU" in err and "JAX_PLATFORMS=cpu" in err
