"""The report from a hand-made results folder (nothing trains): train/return beside the policy's
eval/return, all-pairs P and the paired win rate per seed set and for both sets together, and a
footer that names each env's own batch layout."""

import json
import os

import numpy as np
import pytest

from tpo_jax import config as config_lib
from tpo_jax import report, stats

# Final values per seed, (PPO, TPO), as the branches' final_metrics.json hold them.
PENDULUM = {
  (0, 1): {
    "train/return": ([-200.0, -210.0], [-150.0, -160.0]),  # TPO above its twin: 2/2
    "eval/return": ([-150.0, -140.0], [-145.0, -151.0]),  # 1/2
  },
  (1000, 1001): {
    "train/return": ([-220.0, -190.0], [-170.0, -200.0]),  # 1/2
    "eval/return": ([-160.0, -130.0], [-120.0, -130.0]),  # 1 win, 1 tie
  },
}
MOUNTAINCAR = {
  (0, 1): {
    "train/return": ([-0.06, -0.05], [-0.04, -0.046]),
    "eval/return": ([-0.02, -0.01], [-0.003, -0.001]),
  },
}


def _write_rows(path, rows):
  with open(path, "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)


def _seed_keys(key, values):
  return {key: float(np.mean(values)), **{f"{key}/seed{i}": v for i, v in enumerate(values)}}


def _write_pair(root, env, seeds, finals, iterations=4, evals=None, averaged=None):
  """One vmapped pair run as sweep.py lays it out: <env>/base/seeds<a>_<b>/{run.json, ppo/, tpo/}
  with metrics.jsonl rows per iteration and final_metrics.json (the last row, with its eval).
  `evals` (iteration -> (PPO's, TPO's) per-seed eval/return) replaces the two evaluations at the
  switch and the end. `averaged` (PPO's, TPO's) per-seed final eval_avg/return, where given."""
  config = config_lib.make(
    env,
    overrides={
      "seed": seeds[0],
      "num_seeds": len(seeds),
      "total_steps": iterations * 2048,
      "num_evals": 2 if evals is None else len(evals),
    },
  )
  run_dir = os.path.join(root, env, "base", "seeds" + "_".join(map(str, seeds)))
  os.makedirs(run_dir)
  record = {
    "spec": "fake",
    "env": env,
    "seeds": list(seeds),
    "point": {},
    "mode": "pair",
    "config": config.to_dict(),
    "device": "cpu",
  }
  with open(os.path.join(run_dir, "run.json"), "w") as f:
    json.dump(record, f)
  n, switch = config.num_iterations, config.switch_iteration
  for b, algo in enumerate(("ppo", "tpo")):
    branch = os.path.join(run_dir, algo)
    os.makedirs(branch)
    rows = []
    for it in range(1 if algo == "ppo" else switch + 1, n + 1):
      # The curve rises to the final value; the last row carries the final evaluation.
      scale = 1.0 + (n - it) * 0.1
      row = {"env_steps": it * config.horizon, "train/iteration": it, "train/phase_tpo": float(b)}
      row.update(_seed_keys("train/return", [v * scale for v in finals["train/return"][b]]))
      if evals is None and it in (switch, n):
        row.update(_seed_keys("eval/return", [v * scale for v in finals["eval/return"][b]]))
        row["eval/episode_length"] = float(config.episode_length)
      elif evals is not None and it in evals:
        row.update(_seed_keys("eval/return", evals[it][b]))
      rows.append(row)
    if averaged is not None:
      rows[-1].update(_seed_keys("eval_avg/return", averaged[b]))
    _write_rows(os.path.join(branch, "metrics.jsonl"), rows)
    with open(os.path.join(branch, "final_metrics.json"), "w") as f:
      json.dump(rows[-1], f)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("results") / "fake_suite")
  for seeds, finals in PENDULUM.items():
    _write_pair(root, "pendulum", seeds, finals)
  for seeds, finals in MOUNTAINCAR.items():
    _write_pair(root, "mountaincar", seeds, finals)
  with open(os.path.join(root, "sweep.json"), "w") as f:
    json.dump({"name": "fake_suite", "envs": ["pendulum", "mountaincar"]}, f)
  report.write_report(root)
  return root


def _table(results_dir):
  with open(os.path.join(results_dir, "report", "table3.md")) as f:
    return f.read()


def _rows(table, head_starts):
  """The rows (cells) of the markdown table whose header starts with `head_starts`, with it."""
  lines = table.splitlines()
  start = next(i for i, line in enumerate(lines) if line.startswith(head_starts))
  block = []
  for line in lines[start:]:
    if not line.startswith("|"):
      break
    block.append([c.strip() for c in line.strip("|").split("|")])
  return block[0], block[2:]


def _p(tpo, ppo):
  t, p = np.array(tpo)[:, None], np.array(ppo)[None, :]
  return (t > p).mean() + 0.5 * (t == p).mean()


def test_results_keep_eval_returns_and_seed_sets(results_dir):
  results = report.load_results(results_dir)
  pendulum = [r for r in results if r.env == "pendulum"]
  assert sorted({r.seed_set for r in pendulum}) == [(0, 1), (1000, 1001)]
  first = next(r for r in pendulum if r.seed_set == (1000, 1001) and r.seed == "1001")
  assert first.final(report.RETURN_KEY) == {"ppo": -190.0, "tpo": -200.0}
  assert first.final(report.EVAL_KEY) == {"ppo": -130.0, "tpo": -130.0}


def test_table3_rows_per_seed_set_and_both_together(results_dir):
  head, rows = _rows(_table(results_dir), "| Env | Source | Seed set |")
  assert head[:4] == ["Env", "Source", "Seed set", "Seeds"] and "Avg TPO (search)" in head
  assert [(r[0], r[1], r[2], r[3]) for r in rows] == [
    ("pendulum", "ours", "0-1", "2"),
    ("pendulum", "ours", "1000-1001", "2"),
    ("pendulum", "ours", "0-1 + 1000-1001", "4"),
    ("mountaincar", "ours", "0-1", "2"),
  ]
  # min, avg, max of PPO, TPO and Δ; seeds 0-1 of pendulum, then mountaincar at 3 decimals.
  assert rows[0][4:] == [
    "-210.00", "-160.00", "+50.00", "-205.00", "-155.00", "+50.00", "-200.00", "-150.00", "+50.00"
  ]  # fmt: skip
  assert rows[2][7:9] == ["-205.00", "-170.00"]  # avg over all four seeds
  assert rows[3][7:9] == ["-0.055", "-0.043"]


def test_train_and_eval_columns_with_p_and_paired_win_rate(results_dir):
  table = _table(results_dir)
  assert "TPO's `train/return` is played by the tree search" in table
  head, rows = _rows(table, "| Env | Seed set | Seeds |")
  assert head[3:] == [
    "train/return PPO IQM [95% CI]",
    "train/return TPO (played by the search) IQM [95% CI]",
    "train: P(TPO > PPO) [95% CI]",
    "train: TPO > own PPO twin",
    "eval/return PPO IQM [95% CI] (policy mean)",
    "eval/return TPO IQM [95% CI] (policy mean)",
    "eval: P(TPO > PPO) [95% CI]",
    "eval: TPO > own PPO twin",
  ]
  by_set = {(r[0], r[1]): dict(zip(head, r, strict=True)) for r in rows}
  assert list(by_set) == [
    ("pendulum", "0-1"),
    ("pendulum", "1000-1001"),
    ("pendulum", "0-1 + 1000-1001"),
    ("mountaincar", "0-1"),
  ]
  paired = {
    k: (v["train: TPO > own PPO twin"], v["eval: TPO > own PPO twin"]) for k, v in by_set.items()
  }
  assert paired == {
    ("pendulum", "0-1"): ("2/2", "1/2"),
    ("pendulum", "1000-1001"): ("1/2", "1/2 (1 tie)"),
    ("pendulum", "0-1 + 1000-1001"): ("3/4", "2/4 (1 tie)"),
    ("mountaincar", "0-1"): ("2/2", "2/2"),
  }
  row = by_set["pendulum", "0-1"]
  # Two seeds: the IQM is their mean; the point estimate of P is the all-pairs fraction.
  assert row["eval/return PPO IQM [95% CI] (policy mean)"].startswith("-145.00 [")
  assert row["eval/return TPO IQM [95% CI] (policy mean)"].startswith("-148.00 [")
  assert row["train: P(TPO > PPO) [95% CI]"] == "1.00 [1.00, 1.00]"
  assert row["eval: P(TPO > PPO) [95% CI]"].startswith(f"{_p([-145, -151], [-150, -140]):.2f} [")
  both = by_set["pendulum", "0-1 + 1000-1001"]
  ppo = PENDULUM[0, 1]["eval/return"][0] + PENDULUM[1000, 1001]["eval/return"][0]
  tpo = PENDULUM[0, 1]["eval/return"][1] + PENDULUM[1000, 1001]["eval/return"][1]
  assert both["eval: P(TPO > PPO) [95% CI]"].startswith(f"{_p(tpo, ppo):.2f} [")
  iqm = stats.iqm(np.array(tpo))
  assert both["eval/return TPO IQM [95% CI] (policy mean)"].startswith(f"{iqm:.2f} [")

  numbers = json.load(open(os.path.join(results_dir, "report", "report.json")))
  entry = next(
    e
    for e in numbers["aggregates"]["per_env"]
    if (e["env"], e["seed_set"]) == ("pendulum", "1000-1001")
  )
  assert entry["eval/return"]["paired"] == {"wins": 1, "ties": 1, "n": 2}
  assert entry["eval/return"]["p_tpo_gt_ppo"]["p"] == pytest.approx(_p([-120, -130], [-160, -130]))
  assert entry["train/return"]["tpo"]["iqm"] == pytest.approx(-185.0)
  assert {r["seed_set"] for r in numbers["table3"]} == {"0-1", "1000-1001", "0-1 + 1000-1001"}
  # Across envs: the seed set both envs ran, then all seeds.
  across = [(e["seed_set"], e["metric"]) for e in numbers["aggregates"]["across_envs"]]
  assert across == [
    ("0-1", "train/return"),
    ("0-1", "eval/return"),
    ("all seeds", "train/return"),
    ("all seeds", "eval/return"),
  ]
  assert numbers["aggregates"]["across_envs"][3]["paired"] == {"wins": 4, "ties": 1, "n": 6}


def test_late_evaluations_average_the_last_three_after_the_switch(tmp_path):
  """With an evaluation every iteration, the late metric is each branch's mean over its last
  three evaluations; it can reverse a twin that one final snapshot decides (seed 0's TPO branch
  ends at 5, below PPO's 14, after 30 and 32). A run whose third-last evaluation is the switch
  (mountaincar, evaluated at 4, 7 and 8) has none, and its cells say so."""
  root = str(tmp_path / "late_suite")
  train = {"train/return": ([-200.0, -200.0], [-150.0, -150.0])}
  pendulum = {  # 8 iterations, the switch after 4: the last three evaluations are 6, 7, 8
    it: ([10.0 + it, 20.0], [25.0 + it, 25.0]) for it in range(1, 6)
  }
  pendulum.update({6: ([10.0, 20.0], [30.0, 25.0]), 7: ([12.0, 20.0], [32.0, 25.0])})
  pendulum[8] = ([14.0, 20.0], [5.0, 25.0])
  _write_pair(root, "pendulum", (0, 1), train, iterations=8, evals=pendulum)
  mountaincar = {it: ([-0.02, -0.01], [-0.003, -0.001]) for it in (4, 7, 8)}
  _write_pair(root, "mountaincar", (0, 1), train, iterations=8, evals=mountaincar)
  with open(os.path.join(root, "sweep.json"), "w") as f:
    json.dump({"name": "late_suite", "envs": ["pendulum", "mountaincar"]}, f)
  results = {r.env + r.seed: r for r in report.load_results(root)}
  late = {"ppo": 12.0, "tpo": 67.0 / 3}
  assert results["pendulum0"].final(report.LATE_KEY) == pytest.approx(late)
  assert results["pendulum1"].final(report.LATE_KEY) == pytest.approx({"ppo": 20.0, "tpo": 25.0})
  assert results["pendulum0"].final(report.EVAL_KEY) == {"ppo": 14.0, "tpo": 5.0}
  assert results["mountaincar0"].final(report.LATE_KEY) == {}
  report.write_report(root)
  head, rows = _rows(_table(root), "| Env | Seed set | Seeds |")
  assert head[-4:] == [
    "eval/return, last 3 evaluations, PPO IQM [95% CI]",
    "eval/return, last 3 evaluations, TPO IQM [95% CI]",
    "eval, last 3: P(TPO > PPO) [95% CI]",
    "eval, last 3: TPO > own PPO twin",
  ]
  by_env = {r[0]: dict(zip(head, r, strict=True)) for r in rows}
  assert by_env["pendulum"]["eval: TPO > own PPO twin"] == "1/2"
  assert by_env["pendulum"]["eval, last 3: TPO > own PPO twin"] == "2/2"
  assert by_env["pendulum"]["eval, last 3: P(TPO > PPO) [95% CI]"].startswith("1.00 [")
  assert by_env["mountaincar"]["eval, last 3: TPO > own PPO twin"] == "–"
  assert by_env["mountaincar"]["eval/return, last 3 evaluations, TPO IQM [95% CI]"] == "–"


def test_footer_names_each_envs_batch(results_dir):
  (footer,) = [line for line in _table(results_dir).splitlines() if line.startswith("Settings:")]
  assert "per env: pendulum batch 128 envs x 16 steps; mountaincar batch 32 envs x 64 steps" in (
    footer
  )
  assert footer.count("batch") == 2 and "K=32" in footer and "8,192 steps per seed" in footer
  results = report.load_results(results_dir)
  one_env = report._footer([r for r in results if r.env == "pendulum"])
  assert "batch 128 envs x 16 steps" in one_env and "per env" not in one_env


def test_the_averaged_policy_has_its_own_columns_where_a_run_kept_one(tmp_path):
  """`policy_average`'s final evaluation (eval_avg/return) is compared as eval/return is, and a
  run that kept no average has none (its cells say so)."""
  root = str(tmp_path / "avg_suite")
  train = {"train/return": ([-200.0, -200.0], [-150.0, -150.0])}
  evals = {"eval/return": ([-150.0, -140.0], [-145.0, -150.0])}
  _write_pair(
    root, "pendulum", (0, 1), {**train, **evals}, averaged=([-160.0, -150.0], [-140, -145])
  )
  _write_pair(root, "mountaincar", (0, 1), {**train, **evals})
  with open(os.path.join(root, "sweep.json"), "w") as f:
    json.dump({"name": "avg_suite", "envs": ["pendulum", "mountaincar"]}, f)
  results = {r.env + r.seed: r for r in report.load_results(root)}
  assert results["pendulum0"].final(report.AVG_KEY) == {"ppo": -160.0, "tpo": -140.0}
  assert results["mountaincar0"].final(report.AVG_KEY) == {}
  report.write_report(root)
  table = _table(root)
  assert "moving average (`policy_average`)" in table
  head, rows = _rows(table, "| Env | Seed set | Seeds |")
  assert head[-4:] == [
    "eval_avg/return PPO IQM [95% CI] (averaged parameters)",
    "eval_avg/return TPO IQM [95% CI] (averaged parameters)",
    "eval_avg: P(TPO > PPO) [95% CI]",
    "eval_avg: TPO > own PPO twin",
  ]
  by_env = {r[0]: dict(zip(head, r, strict=True)) for r in rows}
  assert by_env["pendulum"]["eval: TPO > own PPO twin"] == "1/2"
  assert by_env["pendulum"]["eval_avg: TPO > own PPO twin"] == "2/2"
  assert by_env["pendulum"]["eval_avg: P(TPO > PPO) [95% CI]"].startswith("1.00 [")
  assert by_env["mountaincar"]["eval_avg: TPO > own PPO twin"] == "–"
