"""Sweeps: a tiny grid runs, reports, skips what is finished and resumes what is not; broken specs
fail before anything runs; the shipped specs plan; the statistics match their definitions."""

import glob
import json
import os
import shutil

import numpy as np
import pytest
import scipy.stats

from tpo_jax import config as config_lib
from tpo_jax import report, stats, sweep

EXPERIMENTS = os.path.join(os.path.dirname(__file__), "..", "experiments")
# 4 iterations of 8 envs x 8 steps, 8-step episodes (so every iteration ends some), a checkpoint
# every iteration (so a killed TPO branch has one to resume from), no evaluation but the last.
TINY = dict(
  num_envs=8,
  unroll_length=8,
  minibatch_size=32,
  num_epochs=1,
  total_steps=8 * 8 * 4,
  num_simulations=2,
  num_evals=0,
  num_eval_envs=2,
  episode_length=8,
  checkpoint_every=1,
)


def _tiny_spec(**changes):
  data = {
    "name": "tiny",
    "envs": ["point"],
    "seeds": 2,
    "mode": "pair",
    "overrides": TINY,
    "axes": {"num_actions": [2, 4]},
  }
  return sweep.parse_spec({**data, **changes})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("sweep") / "tiny")
  results = sweep.run_sweep(_tiny_spec(), out)
  return out, results


def _mtimes(out, name):
  return {p: os.path.getmtime(p) for p in glob.glob(os.path.join(out, "**", name), recursive=True)}


def test_tiny_sweep_runs_every_point_and_reports(tiny):
  out, results = tiny
  assert [o for _, o in results] == ["ran"] * 4
  for run, _ in results:
    with open(os.path.join(run.run_dir, "run.json")) as f:
      assert json.load(f)["config"]["num_actions"] == dict(run.point)["num_actions"]
    for branch in ("ppo", "tpo"):
      for name in ("config.json", "metrics.jsonl", "final_metrics.json"):
        assert os.path.isfile(os.path.join(run.run_dir, branch, name)), (branch, name)
    assert os.path.isfile(os.path.join(run.run_dir, "summary.json"))
    # The critic's explained variance at the switch: the mean of the PPO rows up to it.
    with open(os.path.join(run.run_dir, "ppo", "metrics.jsonl")) as f:
      rows = [json.loads(line) for line in f]
    with open(os.path.join(run.run_dir, "summary.json")) as f:
      summary = json.load(f)
    switch = summary["switch_iteration"]
    expected = np.mean(
      [r["value/explained_variance"] for r in rows if switch - 5 < r["train/iteration"] <= switch]
    )
    assert summary["critic_explained_variance_at_switch"] == pytest.approx(expected)
  made = sorted(os.listdir(os.path.join(out, "report")))
  assert made == [
    "ablation.png",
    "curves_num_actions=2.png",
    "curves_num_actions=4.png",
    "final_returns.md",
    "report.json",
  ]
  for name in made:
    if name.endswith(".png"):
      with open(os.path.join(out, "report", name), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  table = open(os.path.join(out, "report", "final_returns.md")).read()
  rows = [line for line in table.splitlines() if line.startswith("| point |")]
  assert [r.split(" | ")[1] for r in rows] == ["K=2", "K=4"] * 2  # Table 3, then the IQMs
  assert "Min Δ" in table and "P(TPO > PPO)" in table
  numbers = json.load(open(os.path.join(out, "report", "report.json")))["table3"]
  assert all(np.isfinite(r["avg_ppo"]) and np.isfinite(r["avg_tpo"]) for r in numbers)
  assert all(r["seeds"] == {"ppo": 2, "tpo": 2} for r in numbers)


def test_rerun_skips_finished_runs_and_report_regenerates(tiny):
  out, _ = tiny
  before = _mtimes(out, "final_metrics.json")
  results = sweep.run_sweep(_tiny_spec(), out, report=False)
  assert [o for _, o in results] == ["skipped"] * 4
  assert _mtimes(out, "final_metrics.json") == before
  shutil.rmtree(os.path.join(out, "report"))
  assert sweep.main(["report", out]) == 0
  assert os.path.isfile(os.path.join(out, "report", "final_returns.md"))
  assert _mtimes(out, "final_metrics.json") == before


def test_killed_run_resumes_from_its_checkpoint(tiny, capsys):
  out, results = tiny
  run = results[0][0]
  tpo = os.path.join(run.run_dir, "tpo")
  # As if killed during the TPO branch's last iteration: no final metrics, no last checkpoint.
  os.remove(os.path.join(tpo, "final_metrics.json"))
  os.remove(os.path.join(run.run_dir, "summary.json"))
  shutil.rmtree(os.path.join(tpo, "checkpoints", str(run.config.num_iterations)))
  assert sweep.run_status(run) == "resume"
  ppo_metrics = os.path.getmtime(os.path.join(run.run_dir, "ppo", "metrics.jsonl"))
  again = sweep.run_sweep(_tiny_spec(), out, report=False)
  assert [o for _, o in again] == ["resumed"] + ["skipped"] * 3
  n = run.config.num_iterations  # the pair's line names the checkpoint it resumes from
  assert f"TPO branch: resuming its own checkpoint {n - 1}, iterations {n - 1}..{n}" in (
    capsys.readouterr().out
  )
  assert os.path.getmtime(os.path.join(run.run_dir, "ppo", "metrics.jsonl")) == ppo_metrics
  assert sweep.run_status(run) == "done"
  # The re-run iteration is logged twice; the report keeps one row per env step.
  steps = [r["env_steps"] for r in report._rows(os.path.join(tpo, "metrics.jsonl"))]
  assert steps == sorted(set(steps)) and steps[-1] == run.config.total_steps


def test_changed_config_does_not_reuse_a_run_dir(tiny):
  out, _ = tiny
  spec = _tiny_spec(overrides={**TINY, "learning_rate": 1e-3})
  with pytest.raises(config_lib.ConfigError, match="holds a different run.*learning_rate"):
    sweep.plan(spec, out)


@pytest.mark.parametrize(
  "changes, message",
  [
    ({"axes": {"num_action": [2, 4]}}, "unknown axis 'num_action': not a Config field"),
    ({"envs": ["point", "pointy"]}, "unknown env 'pointy'; valid envs: "),
    ({"axes": {"num_actions": []}}, "empty grid: axis 'num_actions' has no values"),
    ({"seeds": []}, "empty grid: seeds has no values"),
    ({"mode": "sac"}, "unknown mode 'sac'; valid modes: pair, tpo, ppo"),
    ({"axes": {"minibatch_size": [32, 48]}}, "minibatch_size 48 must divide the horizon"),
    ({"axes": {"seed": [0, 1]}}, "'seed' cannot be an axis"),
    ({"mode": "ppo"}, "axis 'num_actions' only acts in the TPO phase"),
    ({"colour": "red"}, "unknown key 'colour'"),
  ],
)
def test_broken_spec_fails_before_anything_runs(tmp_path, capsys, changes, message):
  data = {
    "name": "bad",
    "envs": ["point"],
    "seeds": 2,
    "mode": "pair",
    "overrides": TINY,
    "axes": {"num_actions": [2, 4]},
    **changes,
  }
  path = tmp_path / "bad.json"
  path.write_text(json.dumps(data))
  out = tmp_path / "results"
  assert sweep.main(["run", str(path), "--out", str(out)]) == 2
  err = capsys.readouterr().err
  assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
  assert not out.exists()


def test_bad_json_and_cli_flags_are_one_line(tmp_path, capsys):
  path = tmp_path / "broken.json"
  path.write_text('{"name": "x",')
  assert sweep.main(["run", str(path)]) == 2
  assert (
    sweep.main(["run", os.path.join(EXPERIMENTS, "table3.json"), "--set", "nope=1", "--dry-run"])
    == 2
  )
  assert sweep.main(["report", str(tmp_path / "missing")]) == 2
  err = capsys.readouterr().err.splitlines()
  assert len(err) == 3 and all(e.startswith("error: ") for e in err), err
  assert "does not parse" in err[0] and "unknown override 'nope'" in err[1]


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(EXPERIMENTS, "*.json"))))
def test_shipped_specs_plan(tmp_path, capsys, path):
  out = tmp_path / "results"
  assert sweep.main(["run", path, "--dry-run", "--out", str(out)]) == 0
  lines = capsys.readouterr().out.splitlines()
  spec = sweep.load_spec(path)
  seed_runs = 1 if spec.vmap_seeds else len(spec.seeds)  # vmapped seeds are one run
  runs = len(spec.envs) * seed_runs * int(np.prod([len(v) for v in spec.axes.values()]))
  assert len(lines) == runs + 2 and lines[-1].startswith(f"total: {runs} runs")
  assert not out.exists()
  assert sweep.main(["run", path, "--dry-run", "--small", "--out", str(out)]) == 0


def test_table3_spec_is_the_paper_setup():
  spec = sweep.load_spec(os.path.join(EXPERIMENTS, "table3.json"))
  assert spec.envs == ("ant", "halfcheetah", "hopper", "humanoid", "swimmer", "walker2d")
  assert spec.seeds == (0, 1, 2, 3, 4) and spec.mode == "pair"
  runs = sweep.plan(spec, "unused")
  assert {
    (
      r.config.total_steps,
      r.config.switch_ratio,
      r.config.search.num_actions,
      r.config.search.num_simulations,
    )
    for r in runs
  } == {(4_000_000, 0.5, 32, 32)}


def test_cost_estimate_by_hand():
  c = config_lib.make("hopper")
  # 4M / 2048 = 1953 iterations, switch at round(0.5 * 1953) = 976. Pair: PPO runs all 1953,
  # TPO the last 977. A TPO step: the real step + the root's K children + S rounds of K, so
  # 1 + 1 + 32 batched calls and 32 * 33 searched states; evals (num_evals = 2) in both branches.
  cost = sweep.estimate(c, "pair")
  assert (cost.ppo_iterations, cost.tpo_iterations) == (1953, 977)
  assert cost.env_steps == (1953 + 977) * 2048
  assert cost.search_steps == 977 * 2048 * 32 * 33
  assert cost.batched_steps == 1953 * 16 + 977 * 16 * 34 + 2 * 2 * 1000
  # hopper's default solver is 1 / 4 (ENV_DIFFS): its measured call cost, not the XML's.
  assert cost.seconds == pytest.approx(cost.batched_steps * 0.0013)
  xml = config_lib.make("hopper", overrides={"solver_iterations": 0, "solver_ls_iterations": 0})
  assert sweep.estimate(xml, "pair").seconds == pytest.approx(cost.batched_steps * 0.014)
  lazy = sweep.estimate(config_lib.make("hopper", overrides={"expand": "lazy"}), "tpo")
  assert lazy.search_steps == 977 * 2048 * 32 and lazy.batched_steps == (
    976 * 16 + 977 * 16 * 33 + 2 * 1000
  )


def test_cli_overrides_and_small():
  spec = sweep.load_spec(os.path.join(EXPERIMENTS, "fig4_num_actions.json"))
  spec = sweep.apply_cli(
    spec,
    envs="point",
    seeds="0-2",
    sets=["num_actions=8", "learning_rate=1e-3", "vmap_seeds=false"],
    small=True,
  )
  runs = sweep.plan(spec, "unused")
  assert [(r.env, r.seeds, r.point) for r in runs] == [
    ("point", (s,), (("num_actions", 8),)) for s in range(3)
  ]
  c = runs[0].config
  smoke = config_lib.PRESETS["smoke"]
  assert (c.preset, c.total_steps, c.num_envs, c.learning_rate) == (
    "smoke",
    smoke["total_steps"],
    smoke["num_envs"],
    1e-3,
  )
  vmapped = sweep.plan(sweep.apply_cli(spec, sets=["vmap_seeds=true"]), "unused")
  assert len(vmapped) == 1 and vmapped[0].config.num_seeds == 3
  assert vmapped[0].run_dir.endswith(os.path.join("num_actions=8", "seeds0_1_2"))


def test_iqm_bootstrap_and_probability_of_improvement():
  rng = np.random.default_rng(0)
  for n in (1, 3, 4, 5, 10, 17):
    x = rng.normal(size=n)
    np.testing.assert_allclose(stats.iqm(x), scipy.stats.trim_mean(x, 0.25))
  # IQM of [0..9] drops the two lowest and two highest: mean(2..7) = 4.5.
  assert stats.iqm(np.arange(10.0)) == 4.5
  tasks = [rng.normal(0, 1, 5), rng.normal(10, 1, 5)]
  point, low, high = stats.bootstrap_ci(tasks, stats.pooled_iqm)
  assert low <= point <= high
  assert stats.bootstrap_ci([np.full(5, 3.0)], stats.pooled_iqm) == (3.0, 3.0, 3.0)
  # TPO above PPO in every seed of both envs: P = 1; equal everywhere: 1/2 (ties count half).
  tpo, ppo = [np.array([5.0, 6.0]), np.array([2.5, 3.0])], [np.array([1.0, 2.0])] * 2
  assert stats.bootstrap_ci(tpo + ppo, stats.probability_of_improvement) == (1.0, 1.0, 1.0)
  same = [np.ones(3)] * 2
  assert stats.bootstrap_ci(same, stats.probability_of_improvement)[0] == 0.5


def _write_rows(path, rows):
  with open(path, "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)


def test_report_of_vmapped_and_resumed_runs(tmp_path):
  # A vmapped ppo run of 3 seeds logs means; with `train/return/seed<i>` it also has per-seed
  # curves (what train.py should log when num_seeds > 1). Without them it is one mean "seed".
  config = config_lib.make("point", overrides={**TINY, "num_seeds": 3})
  for name, per_seed in (("per_seed", True), ("means", False)):
    run_dir = tmp_path / name / "point" / "base" / "seeds0_1_2"
    run_dir.mkdir(parents=True)
    (run_dir / "run.json").write_text(
      json.dumps(
        {
          "env": "point",
          "seeds": [0, 1, 2],
          "point": {},
          "mode": "ppo",
          "config": config.to_dict(),
          "device": "cpu",
        }
      )
    )
    rows = []
    for it in (1, 2, 3, 2, 3, 4):  # killed after 3, resumed from the checkpoint at 1
      row = {"env_steps": it * 64, "train/return": None if it == 1 else -float(it)}
      if per_seed:
        row.update({f"train/return/seed{i}": -float(it) - i for i in range(3)})
      rows.append(row)
    _write_rows(run_dir / "metrics.jsonl", rows)
    (run_dir / "final_metrics.json").write_text(json.dumps(rows[-1]))
  results = report.load_results(str(tmp_path / "per_seed"))
  assert [r.seed for r in results] == ["0", "1", "2"]
  assert [r.final(report.RETURN_KEY)["ppo"] for r in results] == [-4.0, -5.0, -6.0]
  steps, values = results[1].curves["ppo"]
  np.testing.assert_array_equal(steps, [64, 128, 192, 256])
  np.testing.assert_array_equal(values, [-2.0, -3.0, -4.0, -5.0])
  (mean,) = report.load_results(str(tmp_path / "means"))
  assert mean.seed == "0-2 (mean of 3)" and mean.final(report.RETURN_KEY) == {"ppo": -4.0}
  assert np.isnan(mean.curves["ppo"][1][0])
  paths = report.write_report(str(tmp_path / "per_seed"))
  assert sorted(os.path.basename(p) for p in paths) == [
    "curves.png",
    "final_returns.md",
    "report.json",
  ]
  table = open(paths[1]).read()
  assert "| point | ours | 0-2 | 3 | -6.00 | -5.00 | -4.00 |" in table


def test_single_program_run_resumes_from_its_checkpoint(tmp_path):
  # Modes tpo and ppo are one train() call in the run folder itself (ppo here: it compiles
  # nothing new after the pair runs above). Killed before its last iteration, it resumes.
  out = str(tmp_path / "ppo")
  spec = _tiny_spec(mode="ppo", seeds=1, axes={})
  ((run, outcome),) = sweep.run_sweep(spec, out, report=False)
  assert outcome == "ran" and run.label == "base"
  assert os.path.isfile(os.path.join(run.run_dir, "final_metrics.json"))
  os.remove(os.path.join(run.run_dir, "final_metrics.json"))
  shutil.rmtree(os.path.join(run.run_dir, "checkpoints", str(run.config.num_iterations)))
  assert sweep.run_status(run) == "resume"
  assert [o for _, o in sweep.run_sweep(spec, out, report=False)] == ["resumed"]
  assert sweep.run_status(run) == "done"
  rows = report._rows(os.path.join(run.run_dir, "metrics.jsonl"))
  assert [r["env_steps"] for r in rows] == [64, 128, 192, 256]


def _planned(argv, capsys):
  """sweep.main(argv) as a dry run: (exit code, the plan's runs by sweep.plan, stdout)."""
  captured = {}
  real = sweep.run_sweep

  def spy(spec, out, **kwargs):
    captured["runs"] = sweep.plan(spec, out)
    return real(spec, out, **kwargs)

  sweep.run_sweep = spy
  try:
    rc = sweep.main(argv)
  finally:
    sweep.run_sweep = real
  return rc, captured.get("runs"), capsys.readouterr()


def test_config_file_and_field_flags_as_trains(tmp_path, capsys):
  """--config FILE.json and --FIELD VALUE (booleans as switches) set what --set does: the file
  first, then the flags, then --set; an axis takes the value alone; a field both as a flag and
  as --set is refused."""
  path = tmp_path / "c.json"
  path.write_text(json.dumps({"replay_iterations": 0, "sigma_target": "policy", "seed": 3}))
  spec = os.path.join(EXPERIMENTS, "fig4_num_actions.json")
  base = ["run", spec, "--dry-run", "--out", str(tmp_path / "r"), "--envs", "point"]
  rc, _, out = _planned([*base, "--config", str(path)], capsys)
  assert rc == 2 and "'seed' cannot be an override" in out.err  # the spec's seeds set it
  path.write_text(json.dumps({"replay_iterations": 0, "sigma_target": "policy", "num_actions": 2}))
  argv = [*base, "--config", str(path), "--mean_child", "--no-normalize_rewards"]
  rc, runs, _ = _planned([*argv, "--learning_rate", "1e-3", "--set", "replay_iterations=1"], capsys)
  assert rc == 0 and {r.point for r in runs} == {(("num_actions", 2),)}
  for c in (r.config for r in runs):
    assert (c.replay_iterations, c.search.sigma_target, c.search.mean_child) == (1, "policy", True)
    assert (c.normalize_rewards, c.learning_rate) == (False, 1e-3)
  rc, runs, _ = _planned([*base, "--mode", "ppo", "--set", "num_actions=4"], capsys)
  assert rc == 2  # num_actions is an axis of fig4 and acts in the TPO phase only
  rc, runs, _ = _planned([*base, "--preset", "smoke", "--num_simulations", "4"], capsys)
  assert rc == 0 and {(r.config.preset, r.config.search.num_simulations) for r in runs} == {
    ("smoke", 4)
  }
  rc, _, out = _planned([*base, "--num_simulations", "8", "--set", "num_simulations=4"], capsys)
  assert rc == 2 and "give num_simulations once" in out.err
  assert not (tmp_path / "r").exists()


def test_report_dry_run_lists_and_writes_nothing(tiny, tmp_path, capsys):
  out, _ = tiny
  before = _mtimes(out, "*")
  assert sweep.main(["report", "--dry-run", out]) == 0
  text = capsys.readouterr().out
  assert "4 runs; rewrites its" in text and "1 results folders (4 runs)" in text
  assert _mtimes(out, "*") == before
  empty = tmp_path / "empty"
  empty.mkdir()
  assert sweep.main(["report", "--dry-run", out, str(empty)]) == 2  # as the report would
  assert "no runs under" in capsys.readouterr().err
