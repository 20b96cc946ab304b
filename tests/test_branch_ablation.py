"""experiments/branch_ablation.py, the one-factor screens from a shared PPO prefix: a branch cut
off and resumed (`--resume`, for branches longer than one device call) ends where the same branch
run in one go ends, writes each of its rows once, and is not continued under other settings."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import branch_ablation  # noqa: E402

# Pendulum at a toy size: one seed, 2 PPO iterations, then the branch to iteration 7.
SPEC = {
  "name": "resume",
  "env": "pendulum",
  "seeds": 1,
  "key": 3,
  "switch": 2,
  "total": 7,
  "eval_envs": 2,
  "base": {
    "num_envs": 4,
    "unroll_length": 8,
    "minibatch_size": 8,
    "num_epochs": 1,
    "num_simulations": 2,
    "num_actions": 2,
    "episode_length": 16,
  },
  "branches": {"default": {}},
}


def _rows(path):
  with open(path) as f:
    return [json.loads(line) for line in f]


def test_a_resumed_branch_ends_where_one_run_ends(tmp_path, monkeypatch):
  monkeypatch.setattr(branch_ablation, "CACHE", str(tmp_path / "prefix"))
  whole = tmp_path / "whole.jsonl"
  branch_ablation.run(SPEC, str(whole))
  # Cut off: the same branch to iteration 6 (its state saved after iteration 4's row) ...
  cut, state = tmp_path / "cut.jsonl", str(tmp_path / "branch" / "resume")
  branch_ablation.run({**SPEC, "total": 6}, str(cut), resume=state)
  assert os.path.exists(state + ".default.pkl")
  # ... then continued to iteration 7 from that state.
  branch_ablation.run(SPEC, str(cut), resume=state)
  final = lambda rows: next(r for r in rows if r["branch"] == "default" and r["it"] == 6)
  one, resumed = final(_rows(whole)), final(_rows(cut))
  np.testing.assert_array_equal(one["eval"], resumed["eval"])
  np.testing.assert_array_equal(one["train/return"], resumed["train/return"])
  # Iteration 4's row was written before the cut and not again by the resumed run.
  its = [r["it"] for r in _rows(cut) if r["branch"] == "default"]
  assert its.count(4) == 1
  # A saved state is not continued under other settings.
  other = {**SPEC, "branches": {"default": {"c_puct": 1.0}}}
  with pytest.raises(SystemExit, match="other settings"):
    branch_ablation.run(other, str(tmp_path / "other.jsonl"), resume=state)
